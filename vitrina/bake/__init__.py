"""Bake a trained field into a compact ``.vitrina`` asset: a LOD pyramid sampled from the field
(Ns jittered samples per voxel, re-sampled where the bake error is high), empty-voxel pruning,
5-6-5 / gamma quantization and sparse brick storage, with the paper's device presets.

    from vitrina.bake import bake, preset
    result = bake(field, preset("pico4"), occupancy)
    write_asset("scene.vitrina", result.asset)
"""
from __future__ import annotations

import time
from pathlib import Path

from vitrina.bake.bake import BakeResult, asset_background, bake, note_view_dependent, render_field
from vitrina.bake.config import PRESETS, BakeConfig, LodConfig, preset

__all__ = ["PRESETS", "BakeConfig", "BakeResult", "LodConfig", "asset_background", "bake", "bake_run", "preset",
           "render_field"]


def training_cameras(run: Path, log=print):
    """The cameras a run trained from (its ``config.json``'s dataset and training frames), for the
    bake's checks; None (said in the log) when the run has no config or its dataset is not at hand."""
    import json

    from vitrina.datasets import load
    from vitrina.errors import VitrinaError

    config = Path(run) / "config.json"
    if not config.exists():
        return None
    saved = json.loads(config.read_text())
    try:
        cameras = load(Path(saved["data"])).cameras[list(saved["train_frames"])]
    except (VitrinaError, OSError, KeyError, IndexError, ValueError) as exc:
        log(f"  note: the run's dataset is not at hand ({str(exc).splitlines()[0][:80]}); the bake checks "
            "orbit views")
        return None
    if cameras.is_distorted.any():
        return None  # the player draws pinhole cameras only
    log(f"  bake checks: from the run's {len(cameras)} training cameras")
    return cameras


def bake_run(run: Path, out: Path, config: BakeConfig, log=print) -> dict:
    """Bake the field of a run folder (or a ``field.pt``) into ``out``; returns the bake report with
    the file's size."""
    from vitrina.asset import write_asset
    from vitrina.runs import CheckpointMeta
    from vitrina.checkpoint import load_field

    field, occupancy, extra = load_field(run, world_space="be baked")
    note_view_dependent(field, log, kept=config.view_dependent)
    cameras = training_cameras(run, log)
    start = time.perf_counter()
    result = bake(field, config, occupancy, background=asset_background(CheckpointMeta.from_extra(extra), log),
                  log=log, cameras=cameras)
    write_asset(out, result.asset)
    report = dict(result.report)
    report.update(path=str(out), bytes=Path(out).stat().st_size, seconds=round(time.perf_counter() - start, 2))
    return report
