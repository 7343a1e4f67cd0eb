"""Field -> asset: LOD levels sampled from the field, bake error control, pruning, quantization.

Order matters: the error control compares the *unpruned, unquantized* level 0 with the field
(that is the bake error eps_b), pruning then zeroes low densities, and quantization comes last, so
that each step's cost can be measured on its own.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field as dc_field

import numpy as np
import torch

from vitrina.asset import Asset, QuantizedLevel, StaticObject
from vitrina.bake.config import BakeConfig
from vitrina.bake.sampling import candidate_bricks, has_view_dependence, probe_occupancy, sample_bricks
from vitrina.cameras import Cameras
from vitrina.evaluate import psnr
from vitrina.fields.grid import GridField
from vitrina.memory import check_memory, default_limit
from vitrina.player import PlayerScene, RenderConfig, SparseLevel, orbit_cameras
from vitrina.quantize import VIEW_COEFFICIENTS, quantize_density, quantize_rgb, quantize_view
from vitrina.render import OccupancyGrid, render_rays
from vitrina.render.fused import render_rays_fused
from vitrina.runs import CheckpointMeta

# a sampled voxel's peak bytes: the raw level (float32 rgba, or + 9 view coefficients), its pruned copy,
# the quantized one and the check renders' decode
BAKED_VOXEL_BYTES = {False: 3 * 4 * 4, True: 3 * 13 * 4}
MAX_HALVINGS = 12  # of the pruning threshold (a factor of 4096) before pruning is given up


def asset_background(meta: CheckpointMeta, log=print) -> tuple[float, float, float]:
    """The constant background an asset stores for a run's checkpoint metadata. An environment map is
    not baked: its mean over the training rays stands in for it (said in the log; docs/benchmarks.md,
    "View-dependent assets")."""
    seen = meta.background_seen
    if meta.envmap is not None:
        if seen is not None:
            color = tuple(round(float(v), 3) for v in np.asarray(seen).reshape(3))
            log(f"  note: the run's environment map is baked as one color, its mean over the training views' rays "
                f"{list(color)}")
            return tuple(float(v) for v in np.asarray(seen).reshape(3))
        log("  note: the run's environment map is not baked; the asset shows its constant background color")
    color = meta.background if meta.background is not None else (1.0, 1.0, 1.0)
    return tuple(float(v) for v in np.asarray(color).reshape(3))


def note_view_dependent(grid, log=print, kept: bool = True) -> None:
    """Say what happens to the view-dependent color of ``grid`` (a :class:`GridField`), if it has any:
    baked (``kept``: 9 more bytes a voxel), or only its diffuse part (an asset with a moving product,
    whose viewers keep one color per voxel)."""
    if grid.config.sh_degree == 0:
        return
    if kept:
        log("  view-dependent color (--sh-degree 1): baked, 9 more bytes a voxel")
    else:
        log("  note: this field's color is view-dependent (--sh-degree 1), but an asset with a moving product "
            "keeps one color per voxel: only its diffuse part is baked, which can look far worse than the field "
            "(DTU-20: 13 dB vs 24); train the static scene with --sh-degree 0")


@dataclass
class BakeResult:
    asset: Asset  # what goes into the file (pruned, quantized)
    raw: list[SparseLevel]  # every level as sampled: unpruned, unquantized
    pruned: list[SparseLevel]  # pruned, unquantized
    report: dict = dc_field(default_factory=dict)


def level_grid(box: np.ndarray, resolution: int, k: int, brick_size: int):
    """Voxel size, origin and dims of level k: cubic voxels of ``longest side / (resolution / 2^k)``."""
    extent = box[1] - box[0]
    vs = float(extent.max()) / resolution * 2 ** k
    dims = tuple(int(v) for v in np.maximum(np.ceil(extent / vs - 1e-6), 1))
    bricks = tuple(-(-n // brick_size) for n in dims)
    return vs, box[0].astype(np.float64), dims, bricks


@torch.no_grad()
def render_field(field, cameras: Cameras, i: int, step: float, occupancy: OccupancyGrid | None,
                 background, early_stop: float, chunk: int = 1 << 16) -> np.ndarray:
    """The field's own render of camera i, ``(H, W, 3)``: the fused kernel for a grid field, the PyTorch
    path for any other."""
    o, d = cameras.image_rays(i)
    d = d / np.linalg.norm(d, axis=-1, keepdims=True)
    o, d = (torch.from_numpy(np.ascontiguousarray(a.reshape(-1, 3), np.float32)) for a in (o, d))
    render = render_rays_fused if isinstance(field, GridField) else render_rays
    bg = torch.as_tensor(np.asarray(background, np.float32))
    rgb = torch.cat([render(field, o[a:a + chunk], d[a:a + chunk], step, occupancy, bg, early_stop=early_stop)["rgb"]
                     for a in range(0, len(o), chunk)])
    return rgb.view(int(cameras.height[i]), int(cameras.width[i]), 3).numpy()


def _sparse(vs, origin, dims, b, bricks, mask: np.ndarray, values: np.ndarray) -> SparseLevel:
    """A level from the bricks at ``mask`` and their ``values: (N, B^3, 4 or 13)`` (rgba, then the
    view vectors if any), in raster order."""
    ind = np.full(bricks, -1, np.int32)
    ind[mask] = np.arange(int(mask.sum()), dtype=np.int32)
    view = np.ascontiguousarray(values[..., 4:]) if values.shape[-1] > 4 else None
    return SparseLevel(vs, origin, dims, b, ind, np.ascontiguousarray(values[..., :4]), view)


def check_cameras(cameras: Cameras, count: int, width: int) -> Cameras:
    """``count`` of ``cameras`` evenly spaced, each resized to ``width`` pixels wide (same field of view)."""
    picks = cameras[np.unique(np.linspace(0, len(cameras) - 1, count).round().astype(int))]
    return picks.scaled(width / picks.width)


class CheckViews:
    """Low-resolution views for the bake's own quality checks: the field's renders, and the player's
    render of a level with the same step and termination (so differences are the bake's). The views are
    ``cameras`` (the capture's own, when the run's dataset is at hand: see :func:`check_cameras`), else
    an orbit around the box."""

    def __init__(self, field, occupancy, voxel_size: float, config: BakeConfig, background,
                 cameras: Cameras | None = None):
        self.box = np.asarray(field.box.numpy(), np.float64)
        self.background = background
        self.cams = cameras if cameras is not None else \
            orbit_cameras(self.box, config.check_views, config.check_size, config.check_size)
        self.render_cfg = RenderConfig(step_ratio=config.step_ratio, early_stop=1e-3, lod=False)
        step = config.step_ratio * voxel_size
        self.refs = [render_field(field, self.cams, i, step, occupancy, background, 1e-3)
                     for i in range(len(self.cams))]

    def render(self, level: SparseLevel) -> list[dict]:
        scene = PlayerScene([level], [], self.box, self.background)
        return [scene.render(self.cams, i, self.render_cfg) for i in range(len(self.cams))]

    @staticmethod
    def psnr(outs: list[dict], refs: list[np.ndarray]) -> float:
        return float(np.mean([psnr(o["rgb"], r) for o, r in zip(outs, refs)]))


def error_control(field, views: CheckViews, level: SparseLevel, config: BakeConfig, rng, log) -> dict:
    """Bake error control: re-sample with ``adaptive_samples`` every brick whose surface pixels in the
    check views have PSNR(level, field) below the target. A pixel belongs to the brick that holds its
    expected surface point. Updates ``level.rgba`` in place."""
    outs = views.render(level)
    before = views.psnr(outs, views.refs)
    report = {"psnr_before": round(before, 2), "bricks_resampled": 0, "psnr_after": round(before, 2)}
    if config.samples >= config.adaptive_samples:
        return report
    b, nb = level.brick_size, level.bricks
    se, hits = np.zeros(int(np.prod(nb))), np.zeros(int(np.prod(nb)))
    for i, (out, ref) in enumerate(zip(outs, views.refs)):
        o, d = views.cams.image_rays(i)
        d = d / np.linalg.norm(d, axis=-1, keepdims=True)
        hit = out["opacity"] > 0.5
        surface = o[hit] + d[hit] * (out["depth"][hit] / out["opacity"][hit])[:, None]
        cell = np.clip(np.floor((surface - level.origin) / (level.voxel_size * b)).astype(np.int64), 0,
                       np.array(nb) - 1)
        flat = np.ravel_multi_index(cell.T, nb)
        err = ((np.clip(out["rgb"], 0, 1) - np.clip(ref, 0, 1)) ** 2).mean(-1)[hit]
        se += np.bincount(flat, err, len(se))
        hits += np.bincount(flat, minlength=len(se))
    with np.errstate(divide="ignore", invalid="ignore"):
        brick_psnr = 10 * np.log10(1.0 / np.maximum(se / hits, 1e-12))
    bad = (hits > 0) & (brick_psnr < config.psnr_target) & (level.indirection.ravel() >= 0)
    positions = np.argwhere(bad.reshape(nb))
    if len(positions):
        log(f"  bake error control: {len(positions)} bricks below {config.psnr_target:g} dB, "
            f"re-sampling with Ns={config.adaptive_samples}")
        ids = level.indirection[tuple(positions.T)]
        values = sample_bricks(field, level.origin, level.voxel_size, b, positions, config.adaptive_samples, rng,
                               config.chunk_points, view=level.view is not None)
        level.rgba[ids] = values[..., :4]
        if level.view is not None:
            level.view[ids] = values[..., 4:]
        after = views.psnr(views.render(level), views.refs)
        report.update(bricks_resampled=int(len(positions)), psnr_after=round(after, 2))
    return report


def pruning_threshold(raw0: SparseLevel, views: CheckViews, config: BakeConfig, log) -> dict:
    """sigma_th = mean + k * std of level 0's sampled densities (or ``prune_sigma``), then halved while
    pruning at it costs more than ``prune_psnr`` (PSNR of the pruned level against the unpruned one
    on the check views).

    The statistics leave out known-empty space: its share would depend only on how generous the
    scene box is. One threshold serves all levels, since density is per scene unit at every level.
    """
    sigma = raw0.rgba[..., 3]
    mu, sd = (float(sigma.mean()), float(sigma.std())) if sigma.size else (0.0, 0.0)
    if config.prune_sigma is not None:
        rule = float(config.prune_sigma)
    elif config.prune_k is not None:
        rule = mu + config.prune_k * sd
    else:
        rule = 0.0
    threshold, cost = rule, None
    if rule > 0 and config.prune_psnr is not None:
        unpruned = views.render(raw0)
        for _ in range(MAX_HALVINGS):
            cost = views.psnr(views.render(prune(raw0, threshold)), [o["rgb"] for o in unpruned])
            if cost >= config.prune_psnr:
                break
            threshold *= 0.5
        else:
            threshold, cost = 0.0, math.inf
        if threshold < rule:
            log(f"  pruning: sigma_th {rule:.4g} cost more than {config.prune_psnr:g} dB; lowered to {threshold:.4g}")
    return {"sigma_mean": mu, "sigma_std": sd, "sigma_rule": rule, "sigma_th": threshold,
            "psnr_vs_unpruned": None if cost is None else round(min(cost, 99.0), 2)}


def prune(level: SparseLevel, threshold: float) -> SparseLevel:
    """Zero densities below ``threshold`` and drop the bricks left with none."""
    rgba = level.rgba.copy()
    rgba[..., 3][rgba[..., 3] < threshold] = 0.0
    keep = (rgba[..., 3] > 0).any(1)
    mask = np.zeros(level.bricks, bool)
    mask[level.indirection >= 0] = keep[level.indirection[level.indirection >= 0]]
    order = level.indirection[mask]  # bricks in raster order, as _sparse numbers them
    values = rgba[order] if level.view is None else np.concatenate([rgba[order], level.view[order]], -1)
    return _sparse(level.voxel_size, level.origin, level.dims, level.brick_size, level.bricks, mask, values)


def quantize_level(level: SparseLevel, bits, gamma: float) -> QuantizedLevel:
    b, n = level.brick_size, level.rgba.shape[0]
    rgb, (rlo, rhi) = quantize_rgb(level.rgba[..., :3], bits)
    dens, (dlo, dhi) = quantize_density(level.rgba[..., 3], gamma)
    view, vlo, vhi = None, (), ()
    if level.view is not None:
        view, (vlo, vhi) = quantize_view(level.view)
        view = view.reshape(n, b, b, b, VIEW_COEFFICIENTS)
    return QuantizedLevel(level.voxel_size, tuple(level.origin.tolist()), level.dims, b, level.indirection,
                          rgb.reshape(n, b, b, b), dens.reshape(n, b, b, b), tuple(bits), rlo, rhi, gamma, dlo, dhi,
                          view, vlo, vhi)


def bake(field, config: BakeConfig = BakeConfig(), occupancy: OccupancyGrid | None = None,
         background=(1.0, 1.0, 1.0), log=print, cameras: Cameras | None = None) -> BakeResult:
    """Bake any field with ``box``, ``query_density`` and ``query_rgb`` into an :class:`Asset`.

    ``occupancy`` (the run's, if it has one) says where the field can be non-empty; without it the
    field is probed. ``cameras`` (e.g. the capture's training cameras) are where the error control and
    the pruning check look from: ``check_views`` of them at ``check_size`` pixels wide; without them,
    an orbit around the box, where a scene in a large box shows small (DTU-20, pico4: pruning costs
    0.85 dB on the held-out views while the orbit views called it 38 dB from the unpruned level).
    Returns the asset and the intermediate levels (for measuring each step's cost).
    A grid field with view-dependent color keeps it (``config.view_dependent``).
    """
    rng = np.random.default_rng(config.seed)
    box = np.asarray(field.box.numpy(), np.float64)
    t0 = time.perf_counter()
    timings, raw = {}, []
    b = config.brick_size
    vs0, origin0, _, bricks0 = level_grid(box, config.resolution, 0, b)
    bands = config.lod.bands(vs0, config.levels)  # before the long part: a bad LOD setting fails at once
    if occupancy is None:
        occupancy = probe_occupancy(field, origin0, vs0, bricks0, b)
        timings["probe_s"] = round(time.perf_counter() - t0, 2)
    level_reports = []
    view = config.view_dependent and has_view_dependence(field)
    grids = [level_grid(box, config.resolution, k, b) for k in range(config.levels)]  # (vs, origin, dims, bricks)
    masks = [candidate_bricks(occupancy, origin, vs, bricks, b) for vs, origin, _, bricks in grids]
    occupied = sum(int(m.sum()) for m in masks)
    check_memory(occupied * b ** 3 * BAKED_VOXEL_BYTES[view], config.max_memory or default_limit(),
                 f"baking {config.resolution}^3 ({occupied} occupied bricks)", "bake a smaller --resolution or --preset")
    for k, ((vs, origin, dims, bricks), mask) in enumerate(zip(grids, masks)):
        t = time.perf_counter()
        values = sample_bricks(field, origin, vs, b, np.argwhere(mask), config.samples, rng, config.chunk_points, view)
        raw.append(_sparse(vs, origin, dims, b, bricks, mask, values))
        log(f"  level {k}: {dims[0]}x{dims[1]}x{dims[2]} voxels of {vs:.4g}, {int(mask.sum())} of "
            f"{int(np.prod(bricks))} bricks sampled (Ns={config.samples}), {time.perf_counter() - t:.1f} s")
        level_reports.append({"level": k, "voxel_size": vs, "dims": list(dims), "bricks_total": int(np.prod(bricks)),
                              "bricks_sampled": int(mask.sum()), "sample_s": round(time.perf_counter() - t, 2)})
    timings["sample_s"] = round(time.perf_counter() - t0, 2)
    t = time.perf_counter()
    check = None if cameras is None else check_cameras(cameras, config.check_views, config.check_size)
    views = CheckViews(field, occupancy, raw[0].voxel_size, config, background, check)
    control = error_control(field, views, raw[0], config, rng, log)
    timings["error_control_s"] = round(time.perf_counter() - t, 2)
    t = time.perf_counter()
    pruning = pruning_threshold(raw[0], views, config, log)
    timings["pruning_s"] = round(time.perf_counter() - t, 2)
    pruned = [prune(level, pruning["sigma_th"]) for level in raw]
    quantized = [quantize_level(level, config.rgb_bits, config.density_gamma) for level in pruned]
    for rep, r, p, q in zip(level_reports, raw, pruned, quantized):
        sampled = r.rgba.shape[0] * b ** 3
        zeroed = int((p.rgba[..., 3] == 0).sum()) + (r.rgba.shape[0] - p.rgba.shape[0]) * b ** 3
        rep.update(bricks_stored=int(p.rgba.shape[0]), voxels_sampled=sampled,
                   pruned_fraction=round(zeroed / max(sampled, 1), 4), bytes=q.nbytes,
                   rgb_min=list(q.rgb_min), rgb_max=list(q.rgb_max), density_max=q.density_max)
    timings["total_s"] = round(time.perf_counter() - t0, 2)
    report = {"config": asdict(config), "levels": level_reports, "error_control": control, "pruning": pruning,
              "timings": timings}
    lod = {"fov_deg": config.lod.fov_deg, "eye_width_px": config.lod.eye_width_px,
           "vvis_px": list(config.lod.vvis_px), "band": list(config.lod.band)}
    asset = Asset((tuple(box[0]), tuple(box[1])), tuple(float(v) for v in background),
                  StaticObject(quantized, bands), lod, report)
    return BakeResult(asset, raw, pruned, report)
