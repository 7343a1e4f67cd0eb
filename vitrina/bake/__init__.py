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

from vitrina.bake.bake import BakeResult, asset_background, bake, note_view_dependent, psnr, render_field
from vitrina.bake.config import PRESETS, BakeConfig, LodConfig, preset

__all__ = ["PRESETS", "BakeConfig", "BakeResult", "LodConfig", "asset_background", "bake", "bake_run", "preset", "psnr",
           "render_field"]


def bake_run(run: Path, out: Path, config: BakeConfig, log=print) -> dict:
    """Bake the field of a run folder (or a ``field.pt``) into ``out``; returns the bake report with
    the file's size."""
    from vitrina.asset import write_asset
    from vitrina.train.checkpoint import load_field

    field, occupancy, extra = load_field(run)
    note_view_dependent(field, log, kept=config.view_dependent)
    start = time.perf_counter()
    result = bake(field, config, occupancy, background=asset_background(extra, log), log=log)
    write_asset(out, result.asset)
    report = dict(result.report)
    report.update(path=str(out), bytes=Path(out).stat().st_size, seconds=round(time.perf_counter() - start, 2))
    return report
