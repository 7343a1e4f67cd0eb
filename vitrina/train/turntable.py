"""``--motion turntable``: a product turning on a turntable, trained as the still product it is.

A rigid turn moves the product, not the cameras; seen from the product, each frame's camera turns the
other way. So the clip becomes a still capture in the product's own frame (time 0): camera-to-world
``M(t)^-1 · c2w`` with ``M(t)`` the turn at the frame's time, estimated from the label maps
(:func:`~vitrina.fields.motion.estimate_turntable`), and the static trainer — sparse grid, fused kernel,
several times a deformed step's speed (``docs/benchmarks.md``, "Motion") — fits it, with the product's
label maps as its alpha. Only the product turns: the rest of each frame is matted (as ``--matte``).

The run is written as a dynamic one whose deformation is the turn (its MLP residual zero) and whose
region is the cylinder the product sweeps, so bake, compose, render and the viewers read it as any
dynamic run.
"""
from __future__ import annotations

import dataclasses
from dataclasses import asdict

import numpy as np
import torch

from vitrina.datasets import Scene
from vitrina.errors import VitrinaError
from vitrina.fields.deformation import DeformationField, DeformedField, DynamicRegion, region_from_masks
from vitrina.fields.motion import Turntable, estimate_turntable
from vitrina.fields.occupancy import OccupancyGrid
from vitrina.train.clips import dynamic_labels, frame_step
from vitrina.train.config import DynamicTrainConfig, TrainConfig
from vitrina.train.dynamic import occupied_box
from vitrina.train.model import StaticModel
from vitrina.train.schedule import Growth
from vitrina.train.trainer import Trainer

# a clip's defaults that are the deformed trainer's own; the still product keeps the static ones
_DYNAMIC_DEFAULTS = DynamicTrainConfig()


def still_config(config: DynamicTrainConfig) -> TrainConfig:
    """The static trainer's settings for the turned clip: its defaults, with every setting the user
    changed from the clip's defaults; world space and a fixed box (the turn sweeps all of it)."""
    values = {}
    for f in dataclasses.fields(TrainConfig):
        value = getattr(config, f.name)
        if value != getattr(_DYNAMIC_DEFAULTS, f.name):
            values[f.name] = value
    return dataclasses.replace(TrainConfig(), **values, ndc=False, shrink_box=False, box="scene", box_scale=1.0,
                               points="scene", semantic_weights=None, depth_prior=False)


def turned_scene(scene: Scene, turn: Turntable, labels, box: np.ndarray) -> Scene:
    """The clip as a still capture of the product at time 0: cameras turned back by the turn at their
    frame's time, images with the product's label maps as alpha, ``box`` ``(2, 3)`` as the scene box."""
    c2w = np.stack([np.linalg.inv(turn.object_to_world(float(t))) @ c for t, c in zip(scene.times, scene.cameras.c2w)])
    images = np.stack([np.concatenate([scene.load_image(i)[..., :3],
                                       np.isin(scene.load_mask(i), labels)[..., None].astype(np.float32)], -1)
                       for i in range(len(scene))])
    return Scene(cameras=dataclasses.replace(scene.cameras, c2w=c2w), images=images, masks=scene.masks,
                 mask_classes=dict(scene.mask_classes), times=None, points=None, point_colors=None,
                 splits=dict(scene.splits), scene_box=box, background=scene.background.copy(), format=scene.format,
                 root=scene.root, metadata=dict(scene.metadata))


def swept_region(turn: Turntable, radius: float, z0: float, z1: float, box: torch.Tensor, resolution: int) -> DynamicRegion:
    """The cylinder about the turn's axis that holds the product at every time, one cell wider, as a
    region grid over ``box``."""
    cell = float(((box[1] - box[0]) / resolution).max())
    centres = OccupancyGrid(box, resolution).cell_centers()
    across = (centres[:, :2] - turn.pivot.detach()[:2]).norm(dim=1)
    occupied = (across <= radius + cell) & (centres[:, 2] >= z0 - cell) & (centres[:, 2] <= z1 + cell)
    return DynamicRegion(box, resolution, occupied.view((resolution,) * 3))


class TurntableModel(StaticModel):
    """The still product's model; its checkpoint is a dynamic run's (the turn as the deformation)."""

    turn: Turntable
    region: DynamicRegion
    deformation: DeformationField  # the turn, its MLP residual zero
    dynamic_config: DynamicTrainConfig
    frame_dt: float

    @property
    def dynamic_field(self) -> DeformedField:
        return DeformedField(self.field, self.deformation, self.region)

    def saved_occupancy(self):
        """World space: wherever the product goes, i.e. the turn's cylinder (the trained occupancy is the
        product's own frame)."""
        occupied = self.occupancy.occupied | self.region.contains(self.occupancy.cell_centers()).view(
            self.occupancy.occupied.shape)
        return OccupancyGrid(self.occupancy.box, self.occupancy.resolution, occupied)

    def checkpoint_extra(self) -> dict:
        return {"dynamic": {"deformation_config": asdict(self.dynamic_config.deformation),
                            "deformation": self.deformation.state_dict(), "appearance": None,
                            "region": self.region.state(), "frame_dt": self.frame_dt, "turntable": self.turn.describe(),
                            "parameters": self.dynamic_field.parameter_count}}


class HullGrowth(Growth):
    """The occupancy starts as the product's visual hull (known from the first step): the grid is
    sparse from the first growth, however few steps came before it."""

    @staticmethod
    def occupancy_known(trainer: Trainer) -> bool:
        return bool(trainer.model.occupancy.occupied.any())


class TurntableTrainer(Trainer):
    """:class:`Trainer` on the clip turned into the product's frame (see the module docstring)."""

    model_class = TurntableModel

    def __init__(self, scene: Scene, config: DynamicTrainConfig, train_frames=None, log=print):
        if scene.times is None:
            raise VitrinaError("--motion turntable needs per-frame times (D-NeRF 'time' in transforms, or a synth clip)")
        if not scene.has_masks:
            raise VitrinaError("--motion turntable starts from the product's label maps and this clip has none: give "
                               "it label maps (vitrina process makes them), or use --motion free")
        frames = scene.splits["train"] if train_frames is None else np.asarray(train_frames)
        labels = dynamic_labels(scene, config.dynamic_labels)
        notes: list[str] = []
        turn, (radius, z0, z1) = estimate_turntable(scene, frames, labels, log=notes.append)
        scene_box = torch.as_tensor(scene.scene_box, dtype=torch.float32)
        region = swept_region(turn, radius, z0, z1, scene_box, config.region_resolution)
        box = occupied_box(region)
        self.clip = scene
        turned = turned_scene(scene, turn, labels, box.numpy().astype(np.float64))
        super().__init__(turned, still_config(config), frames, log, growth=HullGrowth())
        # the product's visual hull in its own frame is where it can be: sampled from the first step
        occupancy = self.model.occupancy
        hull = region_from_masks(turned, frames, occupancy.box.numpy(), labels, occupancy.resolution,
                                 window=2 * len(frames))
        if hull is not None and bool(hull.mask.occupied.any()):
            occupancy.occupied = hull.mask.occupied.clone()
        self.notes[:0] = notes + [f"dynamic region: the turn's cylinder, radius {radius:.3f}, "
                                  f"{region.mask.fraction:.1%} of the box; the product trained still in its own frame"]
        model = self.model
        model.turn, model.region, model.dynamic_config = turn, region, config
        model.deformation = DeformationField(config.deformation, region.box, turn)
        model.frame_dt = frame_step(scene.times[frames])
        model.resolved["turntable"] = {"value": turn.describe(), "why": "estimated from the label maps"}

    dynamic_field = property(lambda self: self.model.dynamic_field)
    region = property(lambda self: self.model.region)

    def render_frame(self, i: int, time: float | None = None) -> np.ndarray:
        """Frame i (at its own time: the turned camera sees the product as frame i did), ``(H, W, 3)``."""
        if time is not None and time != float(self.clip.times[i]):
            raise ValueError("a turntable run renders a frame at its own time; use vitrina.runs for others")
        return super().render_frame(i)
