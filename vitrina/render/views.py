"""Whole images from a grid field: every pixel centre of one camera, rendered in chunks."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from vitrina.cameras import Cameras
from vitrina.render.fused import render_rays_fused
from vitrina.render.sampling import OccupancyGrid


def camera_rays(cameras: Cameras, i: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rays of every pixel centre of camera i: ``origins, unit dirs (H*W, 3)``, ``z_scale (H*W,)``
    (z-depth per unit of distance along the ray)."""
    o, d = cameras.image_rays(i)
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a.reshape(-1, a.shape[-1]), dtype=np.float32))  # noqa: E731
    return as_t(o), as_t(d / norm), as_t(1.0 / norm)[:, 0]


@torch.no_grad()
def image_from_rays(render_rays: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], dict], cameras: Cameras,
                    i: int, background: Callable[[torch.Tensor], torch.Tensor] | torch.Tensor,
                    chunk: int = 65536) -> dict[str, np.ndarray]:
    """Camera i rendered ``chunk`` rays at a time by ``render_rays(origins, dirs, background) -> {"rgb",
    "depth", "opacity"}`` (any renderer of the :func:`vitrina.render.render_rays` contract) ->
    ``rgb (H, W, 3)`` in [0, 1], ``depth (H, W)`` z-depth (0 where the ray hit nothing), ``opacity (H, W)``.

    ``background``: a ``(3,)`` color or a function of unit ray directions ``(N, 3) -> (N, 3)``.
    """
    origins, dirs, z_scale = camera_rays(cameras, i)
    parts = []
    for a in range(0, len(origins), chunk):
        o, d = origins[a:a + chunk], dirs[a:a + chunk]
        parts.append(render_rays(o, d, background(d) if callable(background) else background))
    h, w = int(cameras.height[i]), int(cameras.width[i])
    rgb = torch.cat([p["rgb"] for p in parts]).clamp(0, 1).view(h, w, 3).numpy()
    opacity = torch.cat([p["opacity"] for p in parts]).view(h, w).numpy()
    # composited depth is the opacity-weighted mean distance; normalise it where the ray hit something
    distance = torch.cat([p["depth"] for p in parts]).view(h, w).numpy() / np.maximum(opacity, 1e-6)
    depth = np.where(opacity > 0.5, distance * z_scale.view(h, w).numpy(), 0.0)
    return {"rgb": rgb, "depth": depth.astype(np.float32), "opacity": opacity}


def render_image(field, cameras: Cameras, i: int, step: float, occupancy: OccupancyGrid | None,
                 background: Callable[[torch.Tensor], torch.Tensor] | torch.Tensor,
                 early_stop: float = 1e-3, chunk: int = 65536) -> dict[str, np.ndarray]:
    """Camera i of a grid field -> ``rgb``, ``depth``, ``opacity`` (:func:`image_from_rays`)."""
    return image_from_rays(lambda o, d, bg: render_rays_fused(field, o, d, step, occupancy, bg, early_stop=early_stop),
                           cameras, i, background, chunk)
