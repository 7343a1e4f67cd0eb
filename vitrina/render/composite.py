"""Front-to-back alpha compositing of packed samples (emission-absorption volume rendering)."""
from __future__ import annotations

import torch


def composite(density: torch.Tensor, rgb: torch.Tensor, samples, n_rays: int,
              background: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Composite packed samples into per-ray outputs.

    ``density: (S,)`` per scene unit, ``rgb: (S, 3)``, ``samples``:
    :class:`~vitrina.render.sampling.RaySamples` of unit-length rays (so ``t`` is in scene units),
    contiguous and front to back per ray.

    Transmittance uses a per-ray exclusive cumulative sum: one global cumsum of ``sigma * delta`` minus
    its value at each ray's first sample. The cumsum runs in float64 because over hundreds of
    thousands of samples a float32 running sum loses the per-ray differences.
    Returns ``rgb (R, 3)``, ``opacity (R,)``, ``depth (R,)`` (expected distance; 0 where empty) and
    ``weights (S,)``.
    """
    ray = samples.ray_indices
    delta = samples.t_ends - samples.t_starts
    tau = density * delta  # optical thickness of each interval
    excl = torch.cumsum(tau.double(), 0) - tau.double()  # exclusive cumsum over all samples
    first = torch.ones_like(ray, dtype=torch.bool)
    first[1:] = ray[1:] != ray[:-1]
    seg_start = torch.cummax(torch.where(first, torch.arange(len(ray)), torch.zeros_like(ray)), 0).values
    excl = (excl - excl[seg_start]).to(tau.dtype)
    trans = torch.exp(-excl)
    alpha = 1.0 - torch.exp(-tau)
    weights = trans * alpha
    t_mid = 0.5 * (samples.t_starts + samples.t_ends)
    out_rgb = torch.zeros(n_rays, 3, dtype=rgb.dtype).index_add_(0, ray, weights[:, None] * rgb)
    opacity = torch.zeros(n_rays, dtype=rgb.dtype).index_add_(0, ray, weights)
    depth = torch.zeros(n_rays, dtype=rgb.dtype).index_add_(0, ray, weights * t_mid)
    if background is not None:
        out_rgb = out_rgb + (1.0 - opacity)[:, None] * background
    return {"rgb": out_rgb, "opacity": opacity, "depth": depth, "weights": weights}


def composite_reference(density: torch.Tensor, rgb: torch.Tensor, samples, n_rays: int,
                        background: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The obviously-correct version of :func:`composite`: a Python loop over rays (for tests)."""
    rgb_rows, op_rows, depth_rows = [], [], []
    for r in range(n_rays):
        sel = samples.ray_indices == r
        tau = density[sel] * (samples.t_ends[sel] - samples.t_starts[sel])
        trans = torch.exp(-torch.cat([torch.zeros(1), torch.cumsum(tau, 0)[:-1]]))
        w = trans * (1 - torch.exp(-tau))
        t_mid = 0.5 * (samples.t_starts[sel] + samples.t_ends[sel])
        rgb_rows.append((w[:, None] * rgb[sel]).sum(0))
        op_rows.append(w.sum())
        depth_rows.append((w * t_mid).sum())
    out_rgb, opacity, depth = torch.stack(rgb_rows), torch.stack(op_rows), torch.stack(depth_rows)
    if background is not None:
        out_rgb = out_rgb + (1.0 - opacity)[:, None] * background
    return {"rgb": out_rgb, "opacity": opacity, "depth": depth}
