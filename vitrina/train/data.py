"""The data side of training: what the scene says about itself (forward-facing or not, its sparse
points, the field's box, NDC), the ray bank of the training views and the batches drawn from it.

Everything here is decided once, before the first step, and logged in ``notes``.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from vitrina.datasets import BACKGROUND, PRODUCT, STAND, Scene
from vitrina.errors import CaptureError, VitrinaError
from vitrina.render.sampling import ray_box
from vitrina.train.config import FORWARD_FACING_DEGREES, TrainConfig
from vitrina.train.rays import RayBank, build_ray_bank


@dataclass
class Batch:
    """One step's rays: ``n`` photometric rays, then (optionally) rays with a depth target."""

    idx: torch.Tensor  # (n,) indices into the bank
    depth_idx: torch.Tensor | None  # (K,) indices of the depth rays, or None
    origins: torch.Tensor  # (n + K, 3)
    dirs: torch.Tensor  # (n + K, 3) unit
    target: torch.Tensor  # (n, 3) colors

    @property
    def n(self) -> int:
        return len(self.idx)


class TrainData:
    """The scene analysed for training and its ray bank (``rays``)."""

    def __init__(self, scene: Scene, config: TrainConfig, train_frames, notes: list[str]):
        self.scene, self.config, self.notes = scene, config, notes
        self.train_frames = np.asarray(train_frames if train_frames is not None else scene.splits["train"])
        kind = config.background
        if kind == "auto":
            kind = "constant" if scene.format in ("blender", "dnerf", "dnerf-npz") else "envmap"
        self.background_kind = kind
        spread = scene.cameras[self.train_frames].view_spread_degrees()
        self.forward_facing = spread < FORWARD_FACING_DEGREES
        if self.forward_facing:
            notes.append(f"forward-facing capture (view axes within {spread:.0f} degrees of their mean)")
        points, colors = self._sparse_points()
        self.ndc = None
        if self.forward_facing and config.ndc and config.box == "scene":
            points, colors = self._setup_ndc(points, colors)
            self.box = self._ndc_box()
        else:
            self.box = self._field_box(points)
        self.points, self.colors = points, colors  # in the field's frame (NDC when the field is)
        weights = dict(zip((BACKGROUND, STAND, PRODUCT), config.semantic_weights)) if config.semantic_weights else None
        self.rays: RayBank = build_ray_bank(scene, self.train_frames, weights)
        self.depth_rays = None  # (K,) indices of the rays with a depth target (vitrina.priors)
        self.schedule = config.ndc_resolution_schedule if self.ndc is not None else config.resolution_schedule
        self.step_ratio = config.ndc_step_ratio if self.ndc is not None else config.step_ratio

    def sample(self, generator: torch.Generator, with_depth: bool) -> Batch:
        """``rays_per_step`` random rays, plus ``depth_rays_per_step`` with a depth target when asked."""
        cfg, rays = self.config, self.rays
        idx = rays.indices(cfg.rays_per_step, generator)
        depth_idx = None
        if with_depth and rays.depth is not None and cfg.depth_rays_per_step > 0 and len(self.depth_rays):
            pick = torch.randint(0, len(self.depth_rays), (cfg.depth_rays_per_step,), generator=generator)
            depth_idx = self.depth_rays[pick]
        both = idx if depth_idx is None else torch.cat([idx, depth_idx])
        return Batch(idx, depth_idx, rays.origins[both], rays.dirs[both], rays.rgb[idx])

    # ---- the depth prior ------------------------------------------------------------------------------

    def add_depth_prior(self, prior, extent: float) -> None:
        """Per training ray: the prior's distance along it and its confidence (``rays.depth``)."""
        from vitrina.priors import prior_depths

        cams, frames = self.scene.cameras, self.train_frames
        if len({(int(cams.height[i]), int(cams.width[i])) for i in frames}) > 1:
            self.notes.append("depth prior: off (training views of different sizes)")
            return
        tolerance = self.config.prior.visibility_tolerance * extent
        points, surface = (torch.from_numpy(d.reshape(-1)) for d in prior_depths(prior, cams, frames, tolerance))
        confident = points > 0
        distance = torch.where(confident, points, surface) / self.rays.z_scale  # z-depth -> ray distance
        confidence = torch.where(confident, 1.0, torch.where(surface > 0, self.config.surface_confidence, 0.0))
        self.rays.depth, self.rays.depth_confidence = distance, confidence.float()
        self.drop_unreachable_depth(self.box)
        confident &= self.rays.depth_confidence > 0
        self.notes.append(f"depth prior: {int(confident.sum())} rays from points, "
                          f"{int(((self.rays.depth_confidence > 0) & ~confident).sum())} from the surface")

    def drop_unreachable_depth(self, box: torch.Tensor) -> None:
        """A depth target the ray cannot reach inside ``box`` would only pull density onto the box's
        faces: its confidence becomes 0."""
        if self.rays.depth is None:
            return
        t_near, t_far = ray_box(self.rays.origins, self.rays.dirs, box)
        d = self.rays.depth
        self.rays.depth_confidence[(d < t_near) | (d > t_far)] = 0.0
        self.depth_rays = (self.rays.depth_confidence > 0).nonzero()[:, 0]

    # ---- the scene's analysis -------------------------------------------------------------------------

    def _sparse_points(self):
        """``(points (P, 3), colors (P, 3) uint8)`` for the priors and ``box="points"``, or ``(None, None)``."""
        cfg, scene = self.config, self.scene
        if not (cfg.init_from_points or (cfg.geometry_prior and cfg.depth_prior) or cfg.box == "points"):
            return None, None
        from vitrina.sfm import scene_points  # imports pycolmap

        try:
            points, colors, where = scene_points(scene, self.train_frames, cfg.points)
        except CaptureError as error:
            self.notes.append(f"sparse points: none ({error})")
            return None, None
        if where == "triangulated":
            self.notes.append(f"sparse points: {len(points)} triangulated on the {len(self.train_frames)} "
                              f"training views with the poses fixed")
        return points, colors

    def _setup_ndc(self, points, colors):
        """A forward-facing capture's field in NDC (vitrina.render.ndc): the near plane at 3/4 of the
        nearest sparse points' distance (their 1st percentile), or of the scene box's nearest corner in
        front without points. Returns the points beyond the near plane (and their colors), in NDC."""
        from vitrina.render.ndc import NDC

        cams = self.scene.cameras[self.train_frames]
        probe = NDC.for_cameras(cams, 1.0)
        if points is not None and len(points):
            depth = probe.depths(torch.as_tensor(np.asarray(points), dtype=torch.float32))
            depth = depth[depth > 0]
            nearest = float(torch.quantile(depth, 0.01)) if len(depth) else None
        else:
            corners = torch.as_tensor(np.array(np.meshgrid(*self.scene.scene_box.T)).reshape(3, -1).T, dtype=torch.float32)
            depth = probe.depths(corners)
            nearest = float(depth[depth > 0].min()) if (depth > 0).any() else None
        if nearest is None:
            raise VitrinaError("this forward-facing capture has no points (nor scene box) in front of its "
                               "cameras to place the NDC near plane: train it with --no-ndc")
        self.ndc = replace(probe, near=0.75 * nearest)
        self.notes.append(f"field in NDC (forward-facing): near plane {self.ndc.near:.3g} in front of the mean camera")
        if points is None:
            return None, None
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float32)
        beyond = self.ndc.depths(pts) > self.ndc.near
        return self.ndc.points(pts[beyond]).numpy(), None if colors is None else np.asarray(colors)[beyond.numpy()]

    def _ndc_box(self) -> torch.Tensor:
        """x, y: what the training rays cross between the near plane and infinity (z from -1 to 1)."""
        from vitrina.render.views import camera_rays

        ends = []
        for i in self.train_frames[:: max(1, len(self.train_frames) // 4)]:
            origins, dirs, _ = camera_rays(self.scene.cameras, int(i))
            on, dn = self.ndc.rays(origins[::97], dirs[::97])
            ends += [on[:, :2], (on + ((1 - on[:, 2:]) / dn[:, 2:].clamp(min=1e-6)) * dn)[:, :2]]
        xy = torch.cat(ends)
        lo, hi = xy.min(0).values.clamp(min=-2), xy.max(0).values.clamp(max=2)
        return torch.tensor([[lo[0], lo[1], -1.0], [hi[0], hi[1], 1.0]])

    def _field_box(self, points) -> torch.Tensor:
        """The field's ``(2, 3)`` box for ``config.box``."""
        cfg = self.config
        box = torch.as_tensor(self.scene.scene_box, dtype=torch.float32)
        if cfg.box == "scene":
            scale = cfg.box_scale if cfg.box_scale is not None else \
                (1.5 if self.background_kind == "envmap" and not self.forward_facing else 1.0)
            centre, half = box.mean(0), 0.5 * (box[1] - box[0]) * scale
            return torch.stack([centre - half, centre + half])
        if points is None or len(points) < 50:
            raise VitrinaError("--box points needs the scene's sparse points (50 or more); "
                               "this capture has none: use the default --box scene")
        lo, hi = np.percentile(np.asarray(points, np.float64), [0.5, 99.5], axis=0)
        margin = cfg.box_margin * (hi - lo)
        lo = np.minimum(lo - margin, box[0].numpy())
        hi = np.maximum(hi + margin, box[1].numpy())
        self.notes.append(f"field box: around the sparse points, {np.round(lo, 2).tolist()} to {np.round(hi, 2).tolist()}")
        return torch.as_tensor(np.stack([lo, hi]), dtype=torch.float32)
