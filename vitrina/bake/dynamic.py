"""Bake a dynamic run: the static part of its capture as the asset's static object, the product as a
dynamic object — its canonical field baked like any field, Δ as per-keyframe displacement grids.

Why grids and not the MLP in the shader: Δ's MLP costs ~25 k multiply-adds per sample, a
displacement grid lookup two trilinear reads (16 values) and a lerp (bench/dynamic.py, case "cost":
14 vs 6 µs a sample on the loaded 2-core CPU, where the gather is memory-bound).
"""
from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from vitrina.asset import Deformation, DynamicObject
from vitrina.bake.bake import asset_background, bake, note_view_dependent
from vitrina.bake.config import BakeConfig
from vitrina.errors import VitrinaError
from vitrina.fields.deformation import DeformedField
from vitrina.fields.grid import GridField


class _StaticPart(torch.nn.Module):
    """The run's field outside the dynamic region (where Δ = 0, canonical = world): what stands still."""

    def __init__(self, dynamic: DeformedField):
        super().__init__()
        self.dynamic = dynamic
        self.box = dynamic.canonical.box

    def query_density(self, points):
        return self.dynamic.canonical.query_density(points) * (~self.dynamic.region.contains(points))

    def query_rgb(self, points, dirs=None):
        return self.dynamic.canonical.query_rgb(points, dirs)


class _Crop(torch.nn.Module):
    """A grid field seen only inside ``box`` (the canonical positions the region maps to)."""

    def __init__(self, field: GridField, box: torch.Tensor):
        super().__init__()
        self.field, self.box = field, box

    def query_density(self, points):
        inside = ((points >= self.box[0]) & (points <= self.box[1])).all(-1)
        return self.field.query_density(points) * inside

    def query_rgb(self, points, dirs=None):
        return self.field.query_rgb(points, dirs)


@torch.no_grad()
def displacement_grids(dynamic: DeformedField, keyframes: int, dims: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Δ at the ``dims^3`` vertices of the deformation's box at ``keyframes`` times in [0, 1], zero at
    vertices outside the region (a rigid turn: everywhere) -> ``(K, D, D, D, 3)`` float, and the canonical points' min / max corner."""
    box = dynamic.deformation.box
    ticks = torch.linspace(0, 1, dims)
    vertices = box[0] + torch.stack(torch.meshgrid(ticks, ticks, ticks, indexing="ij"), -1).view(-1, 3) * (box[1] - box[0])
    inside = dynamic.region.contains(vertices)
    if dynamic.deformation.rigid is not None:
        # a turn holds everywhere: zero beyond the region would blend into it across the region's edge
        # and send those points into the product (streaks along the swept cylinder's wall)
        inside[:] = True
    grids, lo, hi = [], vertices.min(0).values, vertices.max(0).values
    for t in np.linspace(0.0, 1.0, keyframes):
        delta = torch.zeros_like(vertices)
        delta[inside] = dynamic.deformation(vertices[inside], torch.full((int(inside.sum()),), float(t)))
        grids.append(delta.view(dims, dims, dims, 3).numpy())
        moved = vertices[inside] + delta[inside]
        if len(moved):
            lo, hi = torch.minimum(lo, moved.min(0).values), torch.maximum(hi, moved.max(0).values)
    return np.stack(grids), lo.numpy(), hi.numpy()


def quantize_displacement(grids: np.ndarray) -> tuple[np.ndarray, tuple, tuple]:
    lo, hi = grids.reshape(-1, 3).min(0), grids.reshape(-1, 3).max(0)
    span = np.where(hi > lo, hi - lo, 1.0)
    q = np.round((grids - lo) / span * 255).clip(0, 255).astype(np.uint8)
    return q, tuple(float(v) for v in lo), tuple(float(v) for v in lo + span * (hi > lo))


def keyframes_for(dynamic: DeformedField, keyframes: int | None = None) -> int:
    """``keyframes``, or by default 16 (Δ's motion is smooth in time) and one every 10 degrees of a turn:
    displacements interpolated linearly between keyframes cut the turn's arc by its chord (at 10
    degrees, 0.4 % of the radius)."""
    if keyframes is not None:
        return keyframes
    rigid = dynamic.deformation.rigid
    return 16 if rigid is None else max(16, int(np.ceil(abs(float(rigid.turns)) * 36)) + 1)


@torch.no_grad()
def bake_dynamic_object(dynamic: DeformedField, config: BakeConfig, background=(1.0, 1.0, 1.0),
                        keyframes: int | None = None, deformation_dims: int = 32, time_range=(0.0, 1.0),
                        transform=None, log=print) -> tuple[DynamicObject, dict]:
    """``(the dynamic object, its report)``: the canonical field over the positions the region maps to,
    Δ as ``keyframes`` displacement grids; ``transform`` (object -> world 4x4, a similarity) places it."""
    start = time.perf_counter()
    keyframes = keyframes_for(dynamic, keyframes)
    grids, lo, hi = displacement_grids(dynamic, keyframes, deformation_dims)
    canonical_box = torch.stack([torch.maximum(torch.as_tensor(lo), dynamic.canonical.box[0]),
                                 torch.minimum(torch.as_tensor(hi), dynamic.canonical.box[1])]).float()
    log("  dynamic object: canonical field")
    canonical = bake(_Crop(dynamic.canonical, canonical_box), config, None, background=background, log=log)
    q, qmin, qmax = quantize_displacement(grids)
    gain = None
    if dynamic.appearance is not None:
        gain = dynamic.appearance(torch.linspace(0, 1, keyframes)).numpy().astype(np.float32)
    region = dynamic.region
    box = dynamic.deformation.box.numpy().astype(np.float64)
    deformation = Deformation(tuple(map(tuple, box)), q, qmin, qmax, tuple(map(tuple, region.box.numpy().astype(np.float64))),
                              region.mask.occupied.numpy().astype(np.uint8), gain)
    obj = DynamicObject(canonical.asset.static.levels, canonical.asset.static.lod_bands, canonical.asset.box, deformation,
                        tuple(float(v) for v in time_range), 1.0 / (time_range[1] - time_range[0]))
    if transform is not None:
        obj.transform = tuple(float(v) for v in np.asarray(transform, np.float64).reshape(16))
    return obj, {"keyframes": keyframes, "deformation_dims": deformation_dims, "displacement_range": [qmin, qmax],
                 "canonical": canonical.report, "deformation_bytes": int(q.nbytes + deformation.region.nbytes),
                 "seconds": round(time.perf_counter() - start, 2)}


@torch.no_grad()
def bake_dynamic(dynamic: DeformedField, config: BakeConfig, occupancy=None, background=(1.0, 1.0, 1.0),
                 keyframes: int | None = None, deformation_dims: int = 32, time_range=(0.0, 1.0), log=print):
    """``(asset with the static part, the dynamic object in it, report)`` for a run's deformed field."""
    log("  static part (outside the dynamic region)")
    result = bake(_StaticPart(dynamic), config, occupancy, background=background, log=log)
    obj, report_dynamic = bake_dynamic_object(dynamic, config, background, keyframes, deformation_dims, time_range, log=log)
    result.asset.dynamic = [obj]
    report = dict(result.report) | {"dynamic": report_dynamic}
    result.asset.bake = report
    return result.asset, report


def bake_dynamic_run(run: Path, out: Path, config: BakeConfig, keyframes: int | None = None, log=print) -> dict:
    from vitrina import runs
    from vitrina.asset import write_asset

    start = time.perf_counter()
    folder = runs.open(run)
    if not isinstance(folder, runs.DynamicRun):
        raise VitrinaError(f"{run} holds a static field; train it with --dynamic")
    placed, meta = folder.placed()
    note_view_dependent(placed.field.canonical, log, kept=False)
    asset, report = bake_dynamic(placed.field, config, placed.occupancy, asset_background(meta, log), keyframes, log=log)
    write_asset(out, asset)
    report = dict(report)
    report.update(path=str(out), bytes=Path(out).stat().st_size, seconds=round(time.perf_counter() - start, 2))
    return report


def bake_composition(path: Path, out: Path, config: BakeConfig, keyframes: int | None = None, log=print) -> dict:
    """A composition (``vitrina compose``): the static run's field as the static object and the dynamic
    run's product as a dynamic object placed by the composition's similarity."""
    from vitrina.asset import write_asset
    from vitrina.compose.composition import load_composition

    start = time.perf_counter()
    (static, dynamic), meta, _, _, blend = load_composition(path)
    if blend is not None:
        log(f"  note: the asset composites densities additively; the composition's fixed blend {blend} is not baked")
    background = asset_background(meta, log)
    for grid in (static.field, dynamic.field.canonical):
        note_view_dependent(grid, log, kept=False)
    log("  static scene")
    # the viewers draw view-dependent color in assets without moving objects only
    result = bake(static.field, replace(config, view_dependent=False), static.occupancy, background=background, log=log)
    transform = np.eye(4)
    transform[:3, :3] = dynamic.scale * dynamic.rotation.numpy().astype(np.float64)
    transform[:3, 3] = dynamic.translation.numpy()
    obj, report_dynamic = bake_dynamic_object(dynamic.field, config, background, keyframes, transform=transform, log=log)
    result.asset.dynamic = [obj]
    report = dict(result.report) | {"dynamic": report_dynamic}
    result.asset.bake = report
    write_asset(out, result.asset)
    report.update(path=str(out), bytes=Path(out).stat().st_size, seconds=round(time.perf_counter() - start, 2))
    return report
