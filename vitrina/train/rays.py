"""All training rays of a scene in memory: origins, unit directions, colours and per-ray priors."""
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
    weight: torch.Tensor | None = None  # (N,) semantic weight of the appearance loss; None = uniform
    depth: torch.Tensor | None = None  # (N,) prior distance along the ray (scene units), 0 = none
    depth_confidence: torch.Tensor | None = None  # (N,) weight of that prior in L_geo
    alpha: torch.Tensor | None = None  # (N,) the images' alpha in [0, 1] (RGBA captures); None: the images have none

    def __len__(self) -> int:
        return self.origins.shape[0]

    def indices(self, n: int, generator: torch.Generator) -> torch.Tensor:
        return torch.randint(0, len(self), (n,), generator=generator)

    def batch(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
        idx = self.indices(n, generator)
        return self.origins[idx], self.dirs[idx], self.rgb[idx]


def build_ray_bank(scene: Scene, frames, class_weights: dict[int, float] | None = None) -> RayBank:
    """Rays of every pixel of ``frames``, with the images' alpha when every one of them has it. With
    ``class_weights`` (label value -> weight) and label maps in the scene, each ray gets the weight of
    its pixel's class (the semantic prior of L_app); frames without a mask get the mean weight."""
    parts, weights, alphas = [], [], []
    use_masks = bool(class_weights) and scene.has_masks
    lut = np.zeros(256, np.float32)
    if use_masks:
        lut[:] = float(np.mean(list(class_weights.values())))  # unknown labels: the mean
        for label, w in class_weights.items():
            lut[label] = w
    for i in frames:
        o, d, z = camera_rays(scene.cameras, int(i))
        rgba = scene.load_rgba(int(i))
        rgb = torch.from_numpy(np.ascontiguousarray(scene.composite(rgba).reshape(-1, 3), dtype=np.float32))
        parts.append((o, d, rgb, z))
        alphas.append(torch.from_numpy(np.ascontiguousarray(rgba[..., 3].reshape(-1), dtype=np.float32))
                      if rgba.shape[-1] == 4 else None)
        if use_masks:
            mask = scene.load_mask(int(i))
            weights.append(torch.from_numpy(lut[mask.reshape(-1)]) if mask is not None
                           else torch.full((len(o),), lut[255]))
    bank = RayBank(*(torch.cat(p) for p in zip(*parts)))
    if alphas and all(a is not None for a in alphas):
        bank.alpha = torch.cat(alphas)
    if use_masks:
        bank.weight = torch.cat(weights)
    return bank
