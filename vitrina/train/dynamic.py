"""Training the dynamic product: the static grid field as canonical space, Δ(x, t) inside the dynamic
region, the temporal consistency loss L_time (eq. 3) and an optional time-dependent color gain.

The loop, schedule and priors are the static trainer's; :class:`DynamicModel` changes what a step
renders (:func:`~vitrina.render.deformed.render_rays_deformed`: Numba march and compositing around Δ in
PyTorch, per-ray times) and its losses, and adds Δ's optimiser; :class:`DynamicGrowth` and
:class:`DynamicOccupancy` keep the dynamic region sampled. A dynamic run folder is the static one plus
``checkpoints/field.pt``'s ``extra["dynamic"]``: Δ's config and weights, the color gain, the region.
"""
from __future__ import annotations

from dataclasses import asdict

import numpy as np
import torch
import torch.nn.functional as F

from vitrina.datasets import Scene
from vitrina.errors import VitrinaError
from vitrina.fields.deformation import (DeformationField, DeformedField, DynamicRegion, TimeAppearance,
                                        region_from_masks, temporal_loss)
from vitrina.render.deformed import render_image_deformed, render_rays_deformed
from vitrina.train.clips import dynamic_labels, frame_step
from vitrina.train.config import DynamicTrainConfig
from vitrina.train.data import Batch, TrainData
from vitrina.train.model import StaticModel
from vitrina.train.schedule import Growth, Occupancy
from vitrina.train.trainer import Trainer

__all__ = ["DynamicModel", "DynamicTrainConfig", "DynamicTrainer", "choose_region", "train_dynamic"]


def choose_region(scene: Scene, frames, box: torch.Tensor, config: DynamicTrainConfig, log=print) -> DynamicRegion:
    """The dynamic region for ``config.region`` (see :class:`DynamicTrainConfig`)."""
    kind = config.region
    if kind == "box" or (kind == "auto" and config.region_box is not None):
        if config.region_box is None:
            raise VitrinaError("region 'box' needs a region box: pass --dynamic-box x0,y0,z0,x1,y1,z1")
        region_box = torch.tensor(config.region_box, dtype=torch.float32).reshape(2, 3)
        if not bool((region_box[1] > region_box[0]).all()):
            raise VitrinaError("the dynamic box's max corner must exceed its min corner on every axis")
        return DynamicRegion(region_box, 1)
    if kind in ("auto", "masks") and scene.has_masks:
        region = region_from_masks(scene, frames, box.numpy(), dynamic_labels(scene, config.dynamic_labels),
                                   config.region_resolution)
        if region is not None and not bool(region.mask.occupied.any()):
            labels = ", ".join(map(str, dynamic_labels(scene, config.dynamic_labels)))
            raise VitrinaError(f"the dynamic region from the label maps is empty (label {labels} agrees in no part of "
                               "the box between nearby frames): check that the label maps belong to these images, "
                               "or give the region with --dynamic-box x0,y0,z0,x1,y1,z1")
        if region is not None:
            log(f"dynamic region from the label maps: {region.mask.fraction:.1%} of the box")
            return region
        if kind == "masks":
            raise VitrinaError("no frame's label maps show a moving object; give --dynamic-box instead")
    elif kind == "masks":
        raise VitrinaError("the scene has no label maps; run vitrina segment, or give --dynamic-box")
    elif kind not in ("auto", "scene"):
        raise VitrinaError(f"unknown dynamic region '{kind}': use auto, masks, box or scene")
    if kind == "auto":
        log("no label maps: the deformation acts in the whole scene box")
    return DynamicRegion(box, 1)


def occupied_box(region: DynamicRegion) -> torch.Tensor:
    """``(2, 3)`` box around the region's occupied cells (the frame Δ's inputs are normalised to)."""
    cells = region.mask.occupied.nonzero()
    g, box = region.mask.resolution, region.box
    lo, hi = cells.min(0).values.float() / g, (cells.max(0).values + 1).float() / g
    return torch.stack([box[0] + lo * (box[1] - box[0]), box[0] + hi * (box[1] - box[0])])


class DynamicModel(StaticModel):
    """The canonical grid of :class:`StaticModel` seen through Δ inside the dynamic region."""

    def __init__(self, data: TrainData, config: DynamicTrainConfig, notes: list[str], generator: torch.Generator):
        scene = data.scene
        if scene.times is None:
            raise VitrinaError("--dynamic needs per-frame times (D-NeRF 'time' in transforms, or a synth clip)")
        super().__init__(data, config, notes, generator)
        frames = data.train_frames
        self.region = choose_region(scene, frames, self.box, config, lambda msg: notes.append(msg))
        self.deformation = DeformationField(config.deformation, occupied_box(self.region))
        k = config.deformation.appearance_keyframes
        self.appearance = TimeAppearance(k) if k else None
        self.deform_optimizer = self._make_deform_optimizer()
        counts = torch.as_tensor([int(scene.cameras.width[i] * scene.cameras.height[i]) for i in frames])
        times = torch.as_tensor(scene.times[frames], dtype=torch.float32)
        self.ray_times = torch.repeat_interleave(times, counts)  # (N,) the time of every bank ray
        self.frame_dt = frame_step(scene.times[frames])  # "t + 1" of eq. 3
        self.ray_alpha = None  # (N,) the matte's alpha of every bank ray (1: the product)
        if config.matte and config.matte_alpha > 0:
            labels = dynamic_labels(scene, config.dynamic_labels)
            self.ray_alpha = torch.cat([torch.from_numpy(np.isin(scene.load_mask(int(i)), labels).reshape(-1))
                                        for i in frames]).float()
        if self.region.mask.resolution > 1 and not self.initialised_from_points:
            # a region from the label maps holds everything labelled; with no points to say where the
            # rest is, start with the region alone occupied (D-NeRF: 5x fewer samples than the whole box)
            self.occupancy.occupied[:] = False
        self.include_region()

    def _make_deform_optimizer(self):
        params = list(self.deformation.parameters()) + (list(self.appearance.parameters()) if self.appearance else [])
        return torch.optim.Adam(params, lr=self.config.deformation_lr)

    @property
    def dynamic_field(self) -> DeformedField:
        return DeformedField(self.field, self.deformation, self.region, self.appearance)

    def include_region(self) -> None:
        """Observed positions of the moving product change with time: its region is always sampled."""
        centres = self.occupancy.cell_centers()
        self.occupancy.occupied |= self.region.contains(centres).view(self.occupancy.occupied.shape)

    def region_points(self, n: int) -> torch.Tensor:
        """``(n, 3)`` uniform random points in the region's cells."""
        mask = self.region.mask
        cells = mask.occupied.view(-1).nonzero()[:, 0]
        pick = cells[torch.randint(0, len(cells), (n,), generator=self.generator)]
        g = mask.resolution
        ijk = torch.stack([pick // (g * g), (pick // g) % g, pick % g], -1).float()
        rel = (ijk + torch.rand(n, 3, generator=self.generator)) / g
        return mask.box[0] + rel * (mask.box[1] - mask.box[0])

    def outputs(self, batch: Batch) -> dict:
        return render_rays_deformed(self.dynamic_field, batch.origins, batch.dirs, self.ray_times[batch.idx],
                                    self.sample_step, self.occupancy, self.background_for(batch.dirs), jitter=True,
                                    early_stop=self.config.early_stop)

    def losses(self, batch: Batch, out: dict, weights: tuple[float, float, float]) -> dict:
        cfg, gamma = self.config, weights[2]
        loss = F.mse_loss(out["rgb"], batch.target)
        total = loss + gamma * self.opacity_entropy_loss(out["opacity"])
        if self.ray_alpha is not None:
            total = total + cfg.matte_alpha * F.mse_loss(out["opacity"], self.ray_alpha[batch.idx])
        l_time = 0.0
        if cfg.time_weight > 0 and self.frame_dt > 0:
            pts = self.region_points(cfg.time_points)
            ts = self.ray_times[torch.randint(0, len(self.ray_times), (cfg.time_points,), generator=self.generator)]
            l_time_t = temporal_loss(self.dynamic_field, pts, ts, self.frame_dt, self.sample_step)
            total = total + cfg.time_weight * l_time_t
            l_time = l_time_t.item()
        return {"loss": total, "mse": loss.item(), "l_time": l_time}

    def before_backward(self, lr: float) -> None:
        for group in self.deform_optimizer.param_groups:
            group["lr"] = self.config.deformation_lr * lr / self.config.lr
        self.deform_optimizer.zero_grad(set_to_none=False)

    def after_step(self) -> None:
        self.deform_optimizer.step()

    def extra_state(self) -> dict:
        return {"deform_optimizer": self.deform_optimizer.state_dict()}

    def load_extra_state(self, state: dict, extra: dict | None) -> None:
        dynamic = None if extra is None else extra.get("dynamic")
        if dynamic is not None:
            self.deformation.load_state_dict(dynamic["deformation"])
            if self.appearance is not None and dynamic.get("appearance") is not None:
                self.appearance.load_state_dict(dynamic["appearance"])
            self.region = DynamicRegion.from_state(dynamic["region"])
        self.deform_optimizer = self._make_deform_optimizer()
        self.deform_optimizer.load_state_dict(state["deform_optimizer"])

    def checkpoint_extra(self) -> dict:
        return {"dynamic": {"deformation_config": asdict(self.config.deformation),
                            "deformation": self.deformation.state_dict(),
                            "appearance": None if self.appearance is None else self.appearance.state_dict(),
                            "region": self.region.state(), "frame_dt": self.frame_dt,
                            "parameters": self.dynamic_field.parameter_count}}

    def render_frame(self, cameras, i: int, time: float | None = None) -> np.ndarray:
        t = float(self.data.scene.times[i]) if time is None else time
        return render_image_deformed(self.dynamic_field, cameras, i, t, self.sample_step, self.occupancy,
                                     self.envmap if self.envmap is not None else self.background,
                                     self.config.early_stop)["rgb"]


class DynamicGrowth(Growth):
    """The box shrinks to the occupied cells: first mark the whole region, so that it keeps every place
    the product goes (the next occupancy update carves the region again)."""

    def grow(self, trainer: Trainer, resolution: int) -> None:
        trainer.model.include_region()
        super().grow(trainer, resolution)


class DynamicOccupancy(Occupancy):
    """Outside the region: the canonical density (static parts do not move). Inside: the cells the
    deformed density occupies at some time (``occupancy_times`` times, a jittered point per cell),
    dilated by one cell, so that Δ is evaluated only where the product can be."""

    @torch.no_grad()
    def update(self, trainer: Trainer) -> None:
        super().update(trainer)
        model, cfg = trainer.model, trainer.config
        occ = model.occupancy
        centres = occ.cell_centers()
        in_region = model.region.contains(centres)
        points = centres[in_region]
        cell = (occ.box[1] - occ.box[0]) / occ.resolution
        observed = torch.zeros(len(points), dtype=torch.bool)
        dynamic = model.dynamic_field
        for t in np.linspace(0.0, 1.0, cfg.occupancy_times):
            p = points + (torch.rand(points.shape, generator=trainer.generator) - 0.5) * cell
            density, _ = dynamic.query(p, torch.full((len(p),), float(t)), with_rgb=False)
            observed |= (1.0 - torch.exp(-density * model.sample_step)) > cfg.occupancy_alpha
        grid = torch.zeros(occ.resolution ** 3)
        grid[in_region] = observed.float()
        grid = F.max_pool3d(grid.view((1, 1) + occ.occupied.shape), 3, 1, 1).view(occ.occupied.shape) > 0
        region = in_region.view(occ.occupied.shape)
        occ.occupied = (occ.occupied & ~region) | (region & grid)


class DynamicTrainer(Trainer):
    """:class:`Trainer` with the dynamic model and strategies."""

    model_class = DynamicModel

    def __init__(self, scene: Scene, config: DynamicTrainConfig, train_frames=None, log=print):
        super().__init__(scene, config, train_frames, log, DynamicGrowth(), DynamicOccupancy())

    region = property(lambda self: self.model.region)
    frame_dt = property(lambda self: self.model.frame_dt)
    dynamic_field = property(lambda self: self.model.dynamic_field)

    def render_frame(self, i: int, time: float | None = None) -> np.ndarray:
        """Frame i at its own time (or ``time``), ``(H, W, 3)``."""
        return self.model.render_frame(self.scene.cameras, i, time)


def train_dynamic(scene: Scene, config: DynamicTrainConfig, train_frames=None, log=print) -> DynamicTrainer:
    trainer = DynamicTrainer(scene, config, train_frames, log)
    trainer.fit()
    return trainer
