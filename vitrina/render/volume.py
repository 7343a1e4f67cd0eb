"""Render rays through any field that has ``box``, ``query_density(points)`` and ``query_rgb(points, dirs)``."""
from __future__ import annotations

import torch

from vitrina.render.composite import composite, transmittance_mask
from vitrina.render.sampling import OccupancyGrid, sample_rays


def render_rays(field, origins: torch.Tensor, dirs: torch.Tensor, step: float,
                occupancy: OccupancyGrid | None = None, background: torch.Tensor | None = None,
                jitter: bool = False, early_stop: float = 1e-3) -> dict[str, torch.Tensor]:
    """Volume-render unit-length rays ``origins, dirs: (R, 3)`` -> ``rgb (R, 3)``, ``opacity (R,)``,
    ``depth (R,)`` (distance along the ray, scene units), ``distortion (R,)`` (Mip-NeRF 360's, scene
    units: :func:`~vitrina.render.composite.composite`), ``samples_per_ray`` (float).

    Two passes: density alone (no gradient) finds where each ray's transmittance falls below
    ``early_stop``; density and color, with gradients, are then evaluated only before that point.
    On opaque products this removes most samples behind the first surface.
    """
    world = None
    ndc = getattr(field, "ndc", None)  # any field with query_density / query_rgb; a GridField may be in NDC
    if ndc is not None:  # a forward-facing capture's field: rays are mapped into NDC
        world = origins, dirs
        origins, dirs = ndc.rays(origins, dirs)
    samples = sample_rays(origins, dirs, field.box, step, occupancy, jitter=jitter)
    if early_stop > 0 and len(samples):
        with torch.no_grad():
            density = field.query_density(samples.midpoints(origins, dirs))
        samples = samples[transmittance_mask(density, samples, early_stop)]
    points = samples.midpoints(origins, dirs)
    density = field.query_density(points)
    rgb = field.query_rgb(points, dirs[samples.ray_indices])
    out = composite(density, rgb, samples, len(origins), background)
    if world is not None:
        out["depth"] = ndc.world_depth(*world, (origins, dirs), out["depth"], out["opacity"])
    out["samples_per_ray"] = len(samples) / max(len(origins), 1)
    return out
