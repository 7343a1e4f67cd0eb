"""Typed run folders: ``vitrina.runs.open(path)`` -> :class:`StaticRun` | :class:`DynamicRun` |
:class:`Composition`, what every verb reads a run through (its config, field, background, renderer).

A field checkpoint's metadata (``field.pt``'s ``extra``) is read into :class:`CheckpointMeta` in one
place, with the defaults of checkpoints written before a key existed.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import torch

from vitrina.configs import current_names
from vitrina.errors import VitrinaError


@dataclass
class CheckpointMeta:
    """What ``checkpoints/field.pt`` records besides the field."""

    step: int = 0
    background: torch.Tensor | None = None  # (3,) the constant background
    envmap: torch.Tensor | None = None  # (1, 3, H, 2H) the environment map's logits, or None
    background_seen: torch.Tensor | None = None  # (3,) the envmap's mean over the training rays
    step_ratio: float = 0.5  # march step in voxels (checkpoints from before it was stored used half a voxel)
    early_stop: float = 1e-3
    dynamic: dict | None = None  # a dynamic run's deformation (vitrina.train.dynamic)

    @classmethod
    def from_extra(cls, extra: dict) -> "CheckpointMeta":
        known = {k: v for k, v in extra.items() if k in cls.__dataclass_fields__}
        return cls(**known)

    def background_model(self):
        """The run's background: its environment map (a module of ray directions) or its color ``(3,)``."""
        from vitrina.fields.background import EnvironmentMap

        if self.envmap is None:
            return self.background if self.background is not None else torch.ones(3)
        envmap = EnvironmentMap(self.envmap.shape[2])
        with torch.no_grad():
            envmap.logits.copy_(self.envmap)
        return envmap


@dataclass
class Run:
    path: Path
    config: dict  # config.json: data, views, "train" settings, "resolved", "kind"

    @property
    def data(self) -> Path:
        return Path(self.config["data"])

    def field(self, sparse: bool = False, world_space: str | None = None):
        """``(field, occupancy, CheckpointMeta)`` of the run's checkpoint (the grid dense unless ``sparse``)."""
        from vitrina.checkpoint import load_field

        field, occupancy, extra = load_field(self.path, sparse=sparse, world_space=world_space)
        return field, occupancy, CheckpointMeta.from_extra(extra)


class StaticRun(Run):
    kind = "static"

    def renderer(self):
        """``(cameras, i) -> rgb (H, W, 3)``: the saved field rendered as training rendered it."""
        from vitrina.render.views import render_image

        field, occupancy, meta = self.field()
        background, step = meta.background_model(), field.voxel_size * meta.step_ratio
        return lambda cameras, i: render_image(field, cameras, i, step, occupancy, background, meta.early_stop)["rgb"]


class DynamicRun(Run):
    kind = "dynamic"

    def placed(self):
        """``(PlacedField of the deformed field at identity, CheckpointMeta)``."""
        from vitrina.fields.deformation import (DeformationField, DeformationFieldConfig, DeformedField,
                                                DynamicRegion, TimeAppearance)
        from vitrina.render.joint import PlacedField

        field, occupancy, meta = self.field()
        state = meta.dynamic
        if state is None:
            raise VitrinaError(f"{self.path} holds a static field; train it with --dynamic")
        deformation = DeformationField.from_state(DeformationFieldConfig(**state["deformation_config"]), state["deformation"])
        appearance = None
        if state["appearance"] is not None:
            appearance = TimeAppearance(state["appearance"]["logits"].shape[0])
            appearance.load_state_dict(state["appearance"])
        dynamic = DeformedField(field, deformation, DynamicRegion.from_state(state["region"]), appearance)
        return PlacedField(dynamic, occupancy), meta

    def renderer(self):
        """``(cameras, i, time) -> rgb (H, W, 3)`` for the dynamic object."""
        from vitrina.render.deformed import render_image_deformed

        placed, meta = self.placed()
        background, step = meta.background_model(), placed.field.canonical.voxel_size * meta.step_ratio
        return lambda cameras, i, time: render_image_deformed(placed.field, cameras, i, time, step, placed.occupancy,
                                                              background, meta.early_stop)["rgb"]


@dataclass
class Composition:
    path: Path
    spec: dict  # composition.json
    kind = "composition"


def _read_json(path: Path, what: str) -> dict:
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise VitrinaError(f"{path} cannot be read ({exc}); {what}") from None
    if not isinstance(value, dict):
        raise VitrinaError(f"{path} is not a JSON object; {what}")
    return current_names(value)


def open(path: Path) -> StaticRun | DynamicRun | Composition:  # noqa: A001 (the module's verb: runs.open)
    """The run folder (or composition) at ``path``; one line when it is neither."""
    path = Path(path)
    if (path / "composition.json").is_file():
        return Composition(path, _read_json(path / "composition.json", "compose the runs again"))
    if not (path / "config.json").is_file():
        raise VitrinaError(f"{path} is not a run folder (no config.json) nor a composition; "
                           "train one with vitrina train")
    config = _read_json(path / "config.json", "train the run again")
    if not isinstance(config.get("train"), dict) or "data" not in config:
        raise VitrinaError(f"{path}/config.json is not a vitrina run's config; train the run again")
    return DynamicRun(path, config) if config.get("kind") == "dynamic" else StaticRun(path, config)


def is_dynamic_run(path: Path) -> bool:
    try:
        return isinstance(open(path), DynamicRun)
    except VitrinaError:
        return False
