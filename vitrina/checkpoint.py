"""Checkpoints of a run folder: ``checkpoints/field.pt`` (the field's config, box, resolution, tensors -- a
sparse grid's compact rows and its index -- and the occupancy grid: what bake, eval and export read) and
``checkpoints/trainer.pt`` (optimiser and schedule state, for ``--resume``). Both are written to temporary
names, then renamed into place together with Ctrl-C held off, so an interrupt at any moment leaves the
previous pair or the new one, and both name the same step."""
from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import torch

from vitrina.errors import VitrinaError
from vitrina.interrupts import deferred
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.render import OccupancyGrid
from vitrina.render.ndc import NDC

CHECKPOINT_VERSION = 1


def _field_state(field: GridField, occupancy: OccupancyGrid | None, extra: dict | None) -> dict:
    return {
        "version": CHECKPOINT_VERSION,
        "kind": "grid",
        "config": asdict(field.config),
        "box": field.box.clone(),
        "resolution": field.resolution,
        "density": field.density.detach().clone(),
        "color": field.color.detach().clone(),
        "index": None if field.index is None else field.index.clone(),
        "ndc": None if field.ndc is None else field.ndc.state_dict(),
        "occupancy": None if occupancy is None else occupancy.occupied.clone(),
        "extra": extra or {},
    }


def save_field(path: Path, field: GridField, occupancy: OccupancyGrid | None = None, extra: dict | None = None) -> Path:
    """The field alone (no trainer state), atomically."""
    path = Path(path)
    _commit({path: _field_state(field, occupancy, extra)})
    return path


def _commit(states: dict[Path, dict]) -> None:
    """Write each state to a temporary name beside its path, then rename them all into place with
    interrupts held off; temporary files never outlive the call."""
    temps = {path: path.with_name(f".{path.name}.tmp-{os.getpid()}") for path in states}
    try:
        for path, state in states.items():
            path.parent.mkdir(parents=True, exist_ok=True)
            torch.save(state, temps[path])
        with deferred():
            for path, tmp in temps.items():
                os.replace(tmp, path)
    finally:
        for tmp in temps.values():
            tmp.unlink(missing_ok=True)


def save_checkpoint(run: Path, field: GridField, occupancy: OccupancyGrid | None, extra: dict,
                    trainer_state: dict) -> int:
    """Write the run's checkpoint pair and return its step (``extra["step"]``, the trainer state's too)."""
    folder = Path(run) / "checkpoints"
    _commit({folder / "field.pt": _field_state(field, occupancy, extra),
             folder / "trainer.pt": trainer_state})
    return int(extra["step"])


def load_checkpoint(run: Path, resume_hint: str) -> tuple[GridField, OccupancyGrid | None, dict, dict]:
    """``(field (sparse), occupancy, extra, trainer state)`` of the run folder's checkpoint pair, for
    ``--resume``; one line when there is none to resume from, or the pair does not belong together."""
    folder = Path(run) / "checkpoints"
    if not (folder / "field.pt").exists() or not (folder / "trainer.pt").exists():
        raise VitrinaError(f"nothing to resume in {run}: it has no checkpoint; start again with {resume_hint}")
    field, occupancy, extra = load_field(folder / "field.pt", sparse=True)
    try:
        trainer_state = torch.load(folder / "trainer.pt", map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises several types for damaged files
        raise VitrinaError(f"cannot read {folder / 'trainer.pt'} ({exc}); start again with {resume_hint}") from None
    step = trainer_state.get("step") if isinstance(trainer_state, dict) else None
    if step is None or step != extra.get("step"):
        raise VitrinaError(f"{folder}: field.pt (step {extra.get('step')}) and trainer.pt (step {step}) do not "
                           f"belong together; start again with {resume_hint}")
    return field, occupancy, extra, trainer_state


def load_field(path: Path, sparse: bool = False, world_space: str | None = None) -> tuple[GridField, OccupancyGrid | None, dict]:
    """A saved field (``path``: a ``.pt`` file, or a run folder whose ``checkpoints/field.pt`` it reads).
    A sparse grid comes back dense (what baking, export and rendering read) unless ``sparse`` (a resume).
    ``world_space``: what the caller does with the field's voxels (e.g. "bake"), refused for a field in
    NDC (a forward-facing capture), whose voxels are not world-space boxes."""
    path = Path(path)
    if path.is_dir():
        path = path / "checkpoints" / "field.pt"
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise VitrinaError(f"no field checkpoint at {path}; train one first (vitrina train)") from None
    except Exception as exc:  # torch raises several types for damaged files
        raise VitrinaError(f"cannot read checkpoint {path}: {exc}") from None
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION or state.get("kind") != "grid":
        raise VitrinaError(f"{path} is not a vitrina field checkpoint of version {CHECKPOINT_VERSION}")
    r, index = state["resolution"], state.get("index")
    rows = r ** 3 if index is None else int(index.max()) + 1
    if (index is not None and index.shape != (r ** 3,)) or state["density"].shape[0] != rows:
        raise VitrinaError(f"{path} is damaged: its tensors do not fit a {r}^3 grid")
    field = GridField.from_tensors(GridFieldConfig(**state["config"]), state["box"], r, state["density"],
                                   state["color" if "color" in state else "colour"], index, NDC.from_state(state.get("ndc")))
    if world_space and field.ndc is not None:
        raise VitrinaError(f"{path} holds a forward-facing capture's field in normalised device coordinates, "
                           f"which cannot {world_space}: its voxels are not boxes in the world (train with --no-ndc)")
    if not sparse:
        field = field.densified()
    occupancy = None
    if state["occupancy"] is not None:
        occupancy = OccupancyGrid(state["box"], state["occupancy"].shape[0], state["occupancy"])
    return field, occupancy, state["extra"]
