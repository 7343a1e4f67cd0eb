"""Volume rendering of several fields at once (a static scene plus placed dynamic objects), at a time.

Every field is sampled at the same points along each ray and composited as one medium: densities add
and the color of a sample is the density-weighted mean of the fields' colors. That is the
emission-absorption model of two media sharing space (absorption sigma_a + sigma_b, emission
sigma_a c_a + sigma_b c_b), so a surface of either field occludes the other correctly in depth, and
where one field is empty the other is rendered exactly as alone. The paper's fixed blend
(``blend=0.95``: color = 0.95 dynamic + 0.05 static wherever the dynamic object has density) is
offered as an option; it ignores how much of each medium a sample holds, so a faint dynamic fringe
tints the static surface behind it.

A field is placed by a similarity ``world = scale * R @ object + translation``; densities are per
world unit (``sigma_world = sigma_object / scale``).
"""
from __future__ import annotations

from dataclasses import dataclass, field as dc_field
from typing import Callable

import numpy as np
import torch

from vitrina.cameras import Cameras
from vitrina.fields.deformation import DeformedField
from vitrina.render.composite import composite, transmittance_mask
from vitrina.render.sampling import OccupancyGrid, sample_rays
from vitrina.render.views import image_from_rays


@dataclass
class PlacedField:
    """A :class:`~vitrina.fields.grid.GridField` or :class:`DeformedField` and its occupancy, placed in
    the world by a similarity (object -> world)."""

    field: torch.nn.Module
    occupancy: OccupancyGrid | None = None
    scale: float = 1.0
    rotation: torch.Tensor = dc_field(default_factory=lambda: torch.eye(3))  # (3, 3)
    translation: torch.Tensor = dc_field(default_factory=lambda: torch.zeros(3))  # (3,) world units

    @property
    def dynamic(self) -> bool:
        return isinstance(self.field, DeformedField)

    @property
    def is_identity(self) -> bool:
        return self.scale == 1.0 and bool((self.rotation == torch.eye(3)).all()) and not bool(self.translation.any())

    def to_object(self, points: torch.Tensor) -> torch.Tensor:
        """World ``(P, 3)`` -> object coordinates (row vectors: ``R^T (p - t) / s``)."""
        if self.is_identity:
            return points
        return (points - self.translation) @ self.rotation / self.scale

    def world_box(self) -> torch.Tensor:
        """``(2, 3)`` axis-aligned box around the field's box in the world."""
        box = self.field.box
        corners = torch.stack(torch.meshgrid(*[box[:, k] for k in range(3)], indexing="ij"), -1).view(-1, 3)
        world = self.scale * corners @ self.rotation.T + self.translation
        return torch.stack([world.amin(0), world.amax(0)])

    def may_be_occupied(self, points: torch.Tensor) -> torch.Tensor:
        p = self.to_object(points)
        if self.dynamic:
            return self.field.may_be_occupied(self.occupancy, p)
        if self.occupancy is not None:
            return self.occupancy.lookup(p)
        return ((p >= self.field.box[0]) & (p < self.field.box[1])).all(-1)

    def query(self, points: torch.Tensor, times: torch.Tensor, dirs: torch.Tensor | None,
              with_rgb: bool = True) -> tuple[torch.Tensor, torch.Tensor | None]:
        """World points ``(P, 3)``, times ``(P,)``, unit world ``dirs`` -> density ``(P,)`` per world
        unit and rgb ``(P, 3)``; zero density (and color) outside the field's box."""
        p = self.to_object(points)
        box = self.field.box
        inside = ((p >= box[0]) & (p <= box[1])).all(-1).nonzero()[:, 0]
        density = torch.zeros(len(points), dtype=points.dtype)
        rgb = torch.zeros(len(points), 3, dtype=points.dtype) if with_rgb else None
        if len(inside) == 0:
            return density, rgb
        d = None if dirs is None else (dirs[inside] if self.is_identity else dirs[inside] @ self.rotation)
        if self.dynamic:
            sigma, color = self.field.query(p[inside], times[inside], d, with_rgb)
        else:
            sigma = self.field.query_density(p[inside])
            color = self.field.query_rgb(p[inside], d) if with_rgb else None
        density = density.index_add(0, inside, sigma / self.scale)
        if with_rgb:
            rgb = rgb.index_add(0, inside, color)
        return density, rgb


class _UnionOccupancy:
    """What :func:`sample_rays` needs of an occupancy grid (``lookup``), for several placed fields."""

    def __init__(self, objects: list[PlacedField]):
        self.objects = objects

    def lookup(self, points: torch.Tensor) -> torch.Tensor:
        keep = self.objects[0].may_be_occupied(points)
        for obj in self.objects[1:]:
            keep |= obj.may_be_occupied(points)
        return keep


def union_box(objects: list[PlacedField]) -> torch.Tensor:
    boxes = torch.stack([obj.world_box() for obj in objects])
    return torch.stack([boxes[:, 0].amin(0), boxes[:, 1].amax(0)])


def mix(densities: list[torch.Tensor], colors: list[torch.Tensor], blend: float | None = None):
    """One medium from several: density ``(S,)`` = sum, color ``(S, 3)`` = density-weighted mean.

    ``blend``: the paper's fixed blend instead — the first field is the static scene; where the others
    have density, color = ``blend * their color + (1 - blend) * the static color``.
    """
    if len(densities) == 1:
        return densities[0], colors[0]
    if blend is None:
        total = torch.stack(densities).sum(0)
        weighted = torch.stack([d[:, None] * c for d, c in zip(densities, colors)]).sum(0)
        return total, weighted / total.clamp(min=1e-10)[:, None]
    dyn = torch.stack(densities[1:]).sum(0)
    dyn_rgb = torch.stack([d[:, None] * c for d, c in zip(densities[1:], colors[1:])]).sum(0) / dyn.clamp(min=1e-10)[:, None]
    rgb = torch.where((dyn > 0)[:, None], blend * dyn_rgb + (1 - blend) * colors[0], colors[0])
    return densities[0] + dyn, rgb


def render_rays_joint(objects: list[PlacedField], origins: torch.Tensor, dirs: torch.Tensor, times: torch.Tensor,
                      step: float, background: torch.Tensor | None = None, jitter: bool = False,
                      early_stop: float = 1e-3, blend: float | None = None) -> dict[str, torch.Tensor]:
    """Unit rays ``origins, dirs: (R, 3)`` at ``times: (R,)`` in [0, 1] -> ``rgb (R, 3)``, ``opacity (R,)``,
    ``depth (R,)``, ``samples_per_ray`` (the contract of :func:`vitrina.render.render_rays`).

    Samples are skipped where no field may be occupied; a first pass without gradients finds where
    each ray's transmittance falls below ``early_stop``, the second evaluates only the samples before.
    """
    samples = sample_rays(origins, dirs, union_box(objects), step, _UnionOccupancy(objects), jitter=jitter)
    if early_stop > 0 and len(samples):
        with torch.no_grad():
            points = samples.midpoints(origins, dirs)
            ts = times[samples.ray_indices]
            density = sum(obj.query(points, ts, None, with_rgb=False)[0] for obj in objects)
        samples = samples[transmittance_mask(density, samples, early_stop)]
    points = samples.midpoints(origins, dirs)
    ts, ds = times[samples.ray_indices], dirs[samples.ray_indices]
    queried = [obj.query(points, ts, ds) for obj in objects]
    density, rgb = mix([q[0] for q in queried], [q[1] for q in queried], blend)
    out = composite(density, rgb, samples, len(origins), background)
    out["samples_per_ray"] = len(samples) / max(len(origins), 1)
    return out


def render_image_joint(objects: list[PlacedField], cameras: Cameras, i: int, time: float, step: float,
                       background: Callable[[torch.Tensor], torch.Tensor] | torch.Tensor,
                       early_stop: float = 1e-3, blend: float | None = None,
                       chunk: int = 16384) -> dict[str, np.ndarray]:
    """Camera i at ``time`` in [0, 1] -> ``rgb (H, W, 3)`` in [0, 1], ``depth``, ``opacity (H, W)``
    (:func:`~vitrina.render.views.image_from_rays`)."""
    return image_from_rays(lambda o, d, bg: render_rays_joint(objects, o, d, torch.full((len(o),), float(time)), step,
                                                              bg, early_stop=early_stop, blend=blend),
                           cameras, i, background, chunk)
