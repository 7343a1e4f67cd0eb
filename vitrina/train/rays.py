"""All training rays of a scene in memory: origins, unit directions, colours, per-pixel weights."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vitrina.datasets import Scene
from vitrina.render.views import camera_rays


@dataclass
class RayBank:
    origins: torch.Tensor  # (N, 3) world
    dirs: torch.Tensor  # (N, 3) unit
    rgb: torch.Tensor  # (N, 3) in [0, 1], composited on the scene background
    z_scale: torch.Tensor  # (N,) z-depth per unit of distance along the ray (depth = distance * z_scale)

    def __len__(self) -> int:
        return self.origins.shape[0]

    def batch(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        idx = torch.randint(0, len(self), (n,), generator=generator)
        return self.origins[idx], self.dirs[idx], self.rgb[idx]


def build_ray_bank(scene: Scene, frames) -> RayBank:
    parts = []
    for i in frames:
        o, d, z = camera_rays(scene.cameras, int(i))
        rgb = torch.from_numpy(np.ascontiguousarray(scene.load_image(int(i)).reshape(-1, 3), dtype=np.float32))
        parts.append((o, d, rgb, z))
    return RayBank(*(torch.cat(p) for p in zip(*parts)))
