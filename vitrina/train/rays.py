"""All training rays of a scene in memory: origins, unit directions, colors and per-ray priors."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vitrina.datasets import DatasetError, Scene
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


def check_frame_rays(label: str, origins, dirs, z_scale, rgb, image_shape, mask) -> None:
    """One frame's rays before they join the bank: as many as its pixels, and every number finite
    (a NaN or Inf here would reach the kernels). A :class:`DatasetError` naming the frame otherwise."""
    if len(rgb) != len(origins):
        raise DatasetError(f"{label}: its image is {image_shape[1]}x{image_shape[0]} but its camera has "
                           f"{len(origins)} pixels")
    if mask is not None and mask.size != len(origins):
        raise DatasetError(f"{label}: its label map is {mask.shape[1]}x{mask.shape[0]} but its image is "
                           f"{image_shape[1]}x{image_shape[0]}")
    if not (torch.isfinite(origins).all() and torch.isfinite(dirs).all() and torch.isfinite(z_scale).all()):
        raise DatasetError(f"{label}: its rays have NaN or Inf origins or directions; check its pose and intrinsics")
    if not torch.isfinite(rgb).all():
        raise DatasetError(f"{label}: its image has NaN or Inf pixel values")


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
    names = scene.frame_names()
    for i in frames:
        o, d, z = camera_rays(scene.cameras, int(i))
        rgba = scene.load_rgba(int(i))
        rgb = torch.from_numpy(np.ascontiguousarray(scene.composite(rgba).reshape(-1, 3), dtype=np.float32))
        mask = scene.load_mask(int(i)) if use_masks else None
        check_frame_rays(f"frame {int(i)} ({names[int(i)]})", o, d, z, rgb, rgba.shape, mask)
        parts.append((o, d, rgb, z))
        alphas.append(torch.from_numpy(np.ascontiguousarray(rgba[..., 3].reshape(-1), dtype=np.float32))
                      if rgba.shape[-1] == 4 else None)
        if use_masks:
            weights.append(torch.from_numpy(lut[mask.reshape(-1)]) if mask is not None
                           else torch.full((len(o),), lut[255]))
    bank = RayBank(*(torch.cat(p) for p in zip(*parts)))
    if alphas and all(a is not None for a in alphas):
        bank.alpha = torch.cat(alphas)
    if use_masks:
        bank.weight = torch.cat(weights)
    return bank
