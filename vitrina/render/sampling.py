"""Where to evaluate a field along rays: clip to the scene box, march in fixed steps, keep only the
samples inside occupied cells of a coarse occupancy grid, and pack them (no padding per ray).

Empty-space skipping is the single biggest lever on CPU (4-8x, docs/benchmarks.md, "Platform").
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from vitrina.fields.occupancy import OccupancyGrid


def ray_box(origins: torch.Tensor, dirs: torch.Tensor, box: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab test. ``origins, dirs: (R, 3)``, ``box: (2, 3)`` -> ``t_near, t_far: (R,)`` (far < near: miss).

    ``t`` is in units of ``dirs``' length; t_near is clamped at 0 (cameras may sit inside the box).
    """
    inv = 1.0 / torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    t0, t1 = (box[0] - origins) * inv, (box[1] - origins) * inv
    t_near = torch.minimum(t0, t1).amax(-1).clamp(min=0.0)
    t_far = torch.maximum(t0, t1).amin(-1)
    return t_near, t_far


@dataclass
class RaySamples:
    """Packed samples: sample k lies on ray ``ray_indices[k]`` between ``t_starts[k]`` and ``t_ends[k]``.

    Samples of a ray are contiguous and ordered front to back (required by :func:`composite`).
    """

    ray_indices: torch.Tensor  # (S,) long
    t_starts: torch.Tensor  # (S,)
    t_ends: torch.Tensor  # (S,)

    def __len__(self) -> int:
        return self.ray_indices.shape[0]

    def __getitem__(self, keep: torch.Tensor) -> "RaySamples":
        """The samples selected by a bool mask or index tensor (order, hence packing, is kept)."""
        return RaySamples(self.ray_indices[keep], self.t_starts[keep], self.t_ends[keep])

    def midpoints(self, origins: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        t = 0.5 * (self.t_starts + self.t_ends)
        return origins[self.ray_indices] + t[:, None] * dirs[self.ray_indices]


@torch.no_grad()
def sample_rays(origins: torch.Tensor, dirs: torch.Tensor, box: torch.Tensor, step: float,
                occupancy: OccupancyGrid | None = None, near: float = 0.0,
                jitter: bool = False, chunk: int = 256) -> RaySamples:
    """March every ray through ``box`` in steps of ``step`` (scene units) and keep occupied samples.

    ``dirs`` need not be unit length: steps are measured in world distance. Steps sit on a grid of
    ``t`` that starts at the box entry; ``jitter`` shifts each ray's grid by a random fraction of a
    step (training: anti-aliasing in depth). Returns packed :class:`RaySamples`, ``t`` in units of
    ``dirs``. Rays are processed in chunks to bound memory.
    """
    norms = dirs.norm(dim=-1)
    t_near, t_far = ray_box(origins, dirs, box)
    t_near = torch.maximum(t_near, near / norms)
    dt = step / norms  # (R,) step in t units
    n_steps = ((t_far - t_near) / dt).ceil().clamp(min=0).long()
    offsets = torch.rand_like(t_near) if jitter else torch.full_like(t_near, 0.5)
    pieces = []
    for start in range(0, len(origins), chunk):
        sl = slice(start, start + chunk)
        m = int(n_steps[sl].max()) if len(n_steps[sl]) else 0
        if m == 0:
            continue
        k = torch.arange(m, dtype=torch.float32)
        mid = t_near[sl, None] + (k[None] + offsets[sl, None]) * dt[sl, None]  # (r, m) sample centres
        valid = k[None] < n_steps[sl, None]
        valid &= mid < t_far[sl, None]
        if occupancy is not None:
            pts = origins[sl, None] + mid[..., None] * dirs[sl, None]
            valid &= occupancy.lookup(pts.view(-1, 3)).view(valid.shape)
        rows, cols = valid.nonzero(as_tuple=True)
        t_mid = mid[rows, cols]
        half = 0.5 * dt[sl][rows]
        pieces.append((rows + start, t_mid - half, t_mid + half))
    if not pieces:
        empty = torch.zeros(0)
        return RaySamples(empty.long(), empty, empty)
    ray_indices, t_starts, t_ends = (torch.cat(p) for p in zip(*pieces))
    return RaySamples(ray_indices, t_starts, t_ends)
