"""Field checkpoints: one ``.pt`` file holding the field's config, box, resolution, tensors (a sparse
grid's compact rows and its index) and the occupancy grid, written atomically (temp file + rename) so an
interrupted save never corrupts a run."""
from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import torch

from vitrina.errors import VitrinaError
from vitrina.fields.grid import GridField, GridFieldConfig
from vitrina.render import OccupancyGrid
from vitrina.render.ndc import NDC

CHECKPOINT_VERSION = 1


def save_field(path: Path, field: GridField, occupancy: OccupancyGrid | None = None, extra: dict | None = None) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "version": CHECKPOINT_VERSION,
        "kind": "grid",
        "config": asdict(field.config),
        "box": field.box.clone(),
        "resolution": field.resolution,
        "density": field.density.detach().clone(),
        "colour": field.colour.detach().clone(),
        "index": None if field.index is None else field.index.clone(),
        "ndc": None if field.ndc is None else field.ndc.state_dict(),
        "occupancy": None if occupancy is None else occupancy.occupied.clone(),
        "extra": extra or {},
    }
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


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
                                   state["colour"], index, NDC.from_state(state.get("ndc")))
    if world_space and field.ndc is not None:
        raise VitrinaError(f"{path} holds a forward-facing capture's field in normalised device coordinates, "
                           f"which cannot {world_space}: its voxels are not boxes in the world (train with --no-ndc)")
    if not sparse:
        field = field.densified()
    occupancy = None
    if state["occupancy"] is not None:
        occupancy = OccupancyGrid(state["box"], state["occupancy"].shape[0], state["occupancy"])
    return field, occupancy, state["extra"]
