"""Normalised device coordinates for forward-facing captures (NeRF's NDC, Mildenhall et al. 2020, app. C).

A forward-facing capture (LLFF's fern) sees from a few centimetres of camera motion a scene that
reaches from the nearest leaf to the far wall. A voxel grid over that frustum in world units is
either far too coarse near the cameras or wasted far from them. NDC maps the reference camera's
frustum, from its ``near`` plane to infinity, onto the cube ``[-1, 1]^3``: x and y are image
coordinates, z is ``1 + 2 near / z`` (disparity), so a voxel covers about the same number of pixels at
every depth. A straight ray in the world is a straight ray in NDC, so the grid, the occupancy, the
fused kernel and every regulariser work there unchanged; only rays and points are mapped.

Densities are per unit of NDC distance along the (normalised) NDC ray, as in NeRF: a field trained
in NDC renders only through this map.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from vitrina.cameras import Cameras


@dataclass(eq=False)  # tensors inside: compare state_dict()s
class NDC:
    rotation: torch.Tensor  # (3, 3) columns: the reference camera's right, up, back axes (world)
    centre: torch.Tensor  # (3,) the reference camera's position (world)
    near: float  # distance of the near plane in front of it (scene units)
    scale_x: float  # 2 fx / W: image x at the edge of the reference view -> NDC x = +-1
    scale_y: float  # 2 fy / H

    @classmethod
    def for_cameras(cls, cameras: Cameras, near: float) -> "NDC":
        """The mean pose of ``cameras`` (LLFF's ``poses_avg``: mean centre, mean viewing axis, mean up)
        with the first camera's intrinsics, and the near plane at ``near`` in front of it."""
        back = cameras.c2w[:, :3, 2].sum(0)
        back /= np.linalg.norm(back)
        right = np.cross(cameras.c2w[:, :3, 1].sum(0), back)
        right /= np.linalg.norm(right)
        up = np.cross(back, right)
        rotation = np.stack([right, up, back], axis=1)
        return cls(torch.as_tensor(rotation, dtype=torch.float32),
                   torch.as_tensor(cameras.c2w[:, :3, 3].mean(0), dtype=torch.float32), float(near),
                   float(2 * cameras.fx[0] / cameras.width[0]), float(2 * cameras.fy[0] / cameras.height[0]))

    def depths(self, points: torch.Tensor) -> torch.Tensor:
        """``points (P, 3)`` world -> ``(P,)`` distance in front of the reference camera (along its axis)."""
        return -((points - self.centre) @ self.rotation)[:, 2]

    def points(self, points: torch.Tensor) -> torch.Tensor:
        """``points (P, 3)`` world, in front of the near plane -> NDC ``(P, 3)``."""
        p = (points - self.centre) @ self.rotation
        z = p[:, 2]
        return torch.stack([-self.scale_x * p[:, 0] / z, -self.scale_y * p[:, 1] / z, 1 + 2 * self.near / z], -1)

    def rays(self, origins: torch.Tensor, dirs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World rays ``(N, 3)`` (looking forward, ``dirs`` unit) -> NDC origins on the near plane
        (z = -1) and unit NDC directions ``(N, 3)``."""
        o = (origins - self.centre) @ self.rotation
        d = dirs @ self.rotation
        dz = d[:, 2].clamp(max=-1e-6)  # a forward ray; a sideways one is clamped, not divided by 0
        o = o + (-(self.near + o[:, 2]) / dz)[:, None] * d
        ox, oy = o[:, 0] / o[:, 2], o[:, 1] / o[:, 2]
        o_ndc = torch.stack([-self.scale_x * ox, -self.scale_y * oy, 1 + 2 * self.near / o[:, 2]], -1)
        d_ndc = torch.stack([-self.scale_x * (d[:, 0] / dz - ox), -self.scale_y * (d[:, 1] / dz - oy),
                             -2 * self.near / o[:, 2]], -1)
        return o_ndc, d_ndc / d_ndc.norm(dim=-1, keepdim=True)

    def world_distance(self, origins: torch.Tensor, dirs: torch.Tensor, distance: torch.Tensor,
                       ndc_rays: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """``distance (N,)`` along the NDC rays of world rays ``origins, dirs (N, 3)`` -> the distance
        along the world rays to the same points (what a depth map reports). ``ndc_rays``: their
        :meth:`rays`, when the caller has them already."""
        o_ndc, d_ndc = ndc_rays if ndc_rays is not None else self.rays(origins, dirs)
        z_ndc = (o_ndc[:, 2] + distance * d_ndc[:, 2]).clamp(max=1 - 1e-6)
        z = 2 * self.near / (z_ndc - 1)  # the reference camera's z (negative in front of it)
        o = (origins - self.centre) @ self.rotation
        dz = (dirs @ self.rotation)[:, 2].clamp(max=-1e-6)
        return (z - o[:, 2]) / dz

    def world_depth(self, origins: torch.Tensor, dirs: torch.Tensor, ndc_rays: tuple[torch.Tensor, torch.Tensor],
                    depth: torch.Tensor, opacity: torch.Tensor) -> torch.Tensor:
        """A composited ``depth (N,)`` along the NDC rays (opacity x mean NDC distance) as opacity x
        mean world distance, what every renderer returns."""
        return opacity * self.world_distance(origins, dirs, depth / opacity.clamp(min=1e-6), ndc_rays)

    def state_dict(self) -> dict:
        return {"rotation": self.rotation.tolist(), "centre": self.centre.tolist(), "near": self.near,
                "scale_x": self.scale_x, "scale_y": self.scale_y}

    @classmethod
    def from_state(cls, state: dict | None) -> "NDC | None":
        if not state:
            return None
        return cls(torch.tensor(state["rotation"]), torch.tensor(state["centre"]), state["near"],
                   state["scale_x"], state["scale_y"])
