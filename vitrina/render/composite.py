"""Front-to-back alpha compositing of packed samples (emission-absorption volume rendering)."""
from __future__ import annotations

import torch


def composite(density: torch.Tensor, rgb: torch.Tensor, samples, n_rays: int,
              background: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Composite packed samples into per-ray outputs.

    ``density: (S,)`` per scene unit, ``rgb: (S, 3)``, ``samples``:
    :class:`~vitrina.render.sampling.RaySamples` of unit-length rays (so ``t`` is in scene units),
    contiguous and front to back per ray.

    Transmittance comes from :func:`optical_depth_before`, a packed per-ray exclusive cumsum.
    Returns ``rgb (R, 3)``, ``opacity (R,)``, ``depth (R,)`` (expected distance; 0 where empty),
    ``distortion (R,)`` (Mip-NeRF 360's, scene units: ``sum_ij w_i w_j |t_i - t_j| + sum_i w_i^2
    delta_i / 3``) and ``weights (S,)``.
    """
    ray = samples.ray_indices
    tau = density * (samples.t_ends - samples.t_starts)  # optical thickness of each interval
    trans = torch.exp(-optical_depth_before(tau, ray))
    alpha = 1.0 - torch.exp(-tau)
    weights = trans * alpha
    t_mid = 0.5 * (samples.t_starts + samples.t_ends)
    out_rgb = torch.zeros(n_rays, 3, dtype=rgb.dtype).index_add_(0, ray, weights[:, None] * rgb)
    opacity = torch.zeros(n_rays, dtype=rgb.dtype).index_add_(0, ray, weights)
    depth = torch.zeros(n_rays, dtype=rgb.dtype).index_add_(0, ray, weights * t_mid)
    # Mip-NeRF 360's distortion, sum_ij w_i w_j |t_i - t_j| + sum_i w_i^2 delta_i / 3, in O(S): the
    # pairs are 2 sum_i w_i (t_i W_<i - S_<i) with the exclusive per-ray sums W of w and S of w t
    before_w, before_wt = optical_depth_before(weights, ray), optical_depth_before(weights * t_mid, ray)
    per_sample = 2 * weights * (t_mid * before_w - before_wt) + weights ** 2 * (samples.t_ends - samples.t_starts) / 3
    distortion = torch.zeros(n_rays, dtype=rgb.dtype).index_add_(0, ray, per_sample)
    if background is not None:
        out_rgb = out_rgb + (1.0 - opacity)[:, None] * background
    return {"rgb": out_rgb, "opacity": opacity, "depth": depth, "distortion": distortion, "weights": weights}


def composite_reference(density: torch.Tensor, rgb: torch.Tensor, samples, n_rays: int,
                        background: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The obviously-correct version of :func:`composite`: a Python loop over rays (for tests)."""
    rgb_rows, op_rows, depth_rows, dist_rows = [], [], [], []
    for r in range(n_rays):
        sel = samples.ray_indices == r
        tau = density[sel] * (samples.t_ends[sel] - samples.t_starts[sel])
        trans = torch.exp(-torch.cat([torch.zeros(1), torch.cumsum(tau, 0)[:-1]]))
        w = trans * (1 - torch.exp(-tau))
        t_mid = 0.5 * (samples.t_starts[sel] + samples.t_ends[sel])
        rgb_rows.append((w[:, None] * rgb[sel]).sum(0))
        op_rows.append(w.sum())
        depth_rows.append((w * t_mid).sum())
        delta = samples.t_ends[sel] - samples.t_starts[sel]
        pairs = (w[:, None] * w[None, :] * (t_mid[:, None] - t_mid[None, :]).abs()).sum()
        dist_rows.append(pairs + (w ** 2 * delta).sum() / 3)
    out_rgb, opacity, depth = torch.stack(rgb_rows), torch.stack(op_rows), torch.stack(depth_rows)
    if background is not None:
        out_rgb = out_rgb + (1.0 - opacity)[:, None] * background
    return {"rgb": out_rgb, "opacity": opacity, "depth": depth, "distortion": torch.stack(dist_rows)}


def optical_depth_before(tau: torch.Tensor, ray: torch.Tensor) -> torch.Tensor:
    """Per-ray exclusive cumulative sum of ``tau: (S,)`` over packed, contiguous rays ``ray: (S,)``
    (optical depth, or any other per-sample quantity).

    One global cumsum minus its value at each ray's first sample, in float64: over hundreds of
    thousands of samples a float32 running sum would lose the per-ray differences.
    """
    tau64 = tau.double()
    excl = torch.cumsum(tau64, 0) - tau64
    first = torch.ones_like(ray, dtype=torch.bool)
    first[1:] = ray[1:] != ray[:-1]
    seg_start = torch.cummax(torch.where(first, torch.arange(len(ray)), torch.zeros_like(ray)), 0).values
    return (excl - excl[seg_start]).to(tau.dtype)


@torch.no_grad()
def transmittance_mask(density: torch.Tensor, samples, threshold: float) -> torch.Tensor:
    """bool ``(S,)``: samples whose transmittance on arrival is still >= ``threshold`` (early ray
    termination: what lies behind an opaque surface cannot change the pixel by more than that)."""
    tau = density * (samples.t_ends - samples.t_starts)
    return torch.exp(-optical_depth_before(tau, samples.ray_indices)) >= threshold
