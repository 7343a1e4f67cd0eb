"""Animating an asset's dynamic objects at a time, on top of the static scene.

For a time in seconds each dynamic object is resampled into the static object's levels: at every
static voxel centre inside the object's region (mapped into object space by the inverse of its
transform), the displacement grids give Δ for the clip time, the canonical levels are read at
``x + Δ`` and the result joins the static voxel as one medium (densities add, colors density-weighted,
as :mod:`vitrina.render.joint` renders fields). The merged levels then render with the static
kernel, skipping and LOD included. The web viewer does the same per sample in its shader
(docs/asset-format.md, "Dynamic objects").
"""
from __future__ import annotations

import math

import numpy as np

from vitrina.asset import Asset, Deformation, DynamicObject
from vitrina.player.scene import PlayerScene, RenderConfig, SparseLevel, dequantize_level


def clip_time(obj: DynamicObject, seconds: float) -> float:
    """Normalised clip time u in [0, 1) at ``seconds``: the clip loops at ``loop_hz``."""
    return float((seconds * obj.loop_hz) % 1.0)


def _trilinear_vertices(grid: np.ndarray, box: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``grid: (DX, DY, DZ, C)`` of values at vertices spanning ``box`` -> ``(P, C)`` at ``points`` (clamped)."""
    dims = np.array(grid.shape[:3])
    g = np.clip((points - box[0]) / (box[1] - box[0]), 0, 1) * (dims - 1)
    base = np.minimum(np.floor(g).astype(np.int64), dims - 2)
    f = g - base
    out = np.zeros((len(points), grid.shape[3]), np.float64)
    for corner in range(8):
        o = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        w = np.prod(np.where(o, f, 1 - f), axis=1)
        idx = base + o
        out += w[:, None] * grid[idx[:, 0], idx[:, 1], idx[:, 2]]
    return out


def displacement_at(deformation: Deformation, u: float, points: np.ndarray) -> np.ndarray:
    """Δ ``(P, 3)`` (object units) at object-space ``points`` and clip time ``u``: the two keyframes
    around ``u * (K - 1)`` interpolated linearly, each trilinearly."""
    k = deformation.keyframes
    pos = u * (k - 1)
    lo = min(int(math.floor(pos)), max(k - 2, 0))
    w = pos - lo if k > 1 else 0.0
    span = np.array(deformation.displacement_max) - np.array(deformation.displacement_min)
    box = np.array(deformation.box)
    frames = [deformation.displacement[min(lo + j, k - 1)].astype(np.float64) / 255 * span + deformation.displacement_min
              for j in (0, 1)]
    return (1 - w) * _trilinear_vertices(frames[0], box, points) + w * _trilinear_vertices(frames[1], box, points)


def gain_at(deformation: Deformation, u: float) -> np.ndarray:
    if deformation.gain is None:
        return np.ones(3)
    k = deformation.keyframes
    pos = u * (k - 1)
    lo = min(int(math.floor(pos)), max(k - 2, 0))
    w = pos - lo if k > 1 else 0.0
    return (1 - w) * deformation.gain[lo] + w * deformation.gain[min(lo + 1, k - 1)]


def in_region(deformation: Deformation, points: np.ndarray) -> np.ndarray:
    box = np.array(deformation.region_box)
    dims = np.array(deformation.region.shape)
    rel = (points - box[0]) / (box[1] - box[0])
    inside = ((rel >= 0) & (rel < 1)).all(1)
    idx = np.clip((rel * dims).astype(np.int64), 0, dims - 1)
    return inside & (deformation.region[idx[:, 0], idx[:, 1], idx[:, 2]] > 0)


def sample_level(level: SparseLevel, points: np.ndarray) -> np.ndarray:
    """``(P, 4)`` rgb + density of a level at world ``points`` (the player's trilinear rule: density 0
    outside and in empty bricks, color renormalised over the voxels that exist)."""
    b = level.brick_size
    g = (points - level.origin) / level.voxel_size - 0.5
    base = np.floor(g).astype(np.int64)
    f = g - base
    dims = np.array(level.dims)
    rgb, density, wsum = np.zeros((len(points), 3)), np.zeros(len(points)), np.zeros(len(points))
    for corner in range(8):
        o = np.array([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1])
        w = np.prod(np.where(o, f, 1 - f), axis=1)
        v = base + o
        ok = ((v >= 0) & (v < dims)).all(1)
        brick = np.full(len(points), -1)
        bv = v[ok] // b
        brick[ok] = level.indirection[bv[:, 0], bv[:, 1], bv[:, 2]]
        ok &= brick >= 0
        local = v[ok] % b
        values = level.rgba[brick[ok], (local[:, 0] * b + local[:, 1]) * b + local[:, 2]]
        density[ok] += w[ok] * values[:, 3]
        rgb[ok] += w[ok, None] * values[:, :3]
        wsum[ok] += w[ok]
    rgb = rgb / np.maximum(wsum, 1e-12)[:, None]
    return np.concatenate([rgb, density[:, None]], 1)


def _world_to_object(transform) -> tuple[np.ndarray, np.ndarray, float]:
    m = np.asarray(transform, np.float64).reshape(4, 4)
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    return np.linalg.inv(m), m[:3, :3], scale


def merge_dynamic(level: SparseLevel, k: int, obj: DynamicObject, canonical: list[SparseLevel], u: float) -> SparseLevel:
    """Static ``level`` (index k) with ``obj`` at clip time ``u`` joined into its voxels."""
    inv, linear, scale = _world_to_object(obj.transform)
    d = obj.deformation
    corners = np.stack(np.meshgrid(*np.array(d.region_box).T, indexing="ij"), -1).reshape(-1, 3)
    world = corners @ linear.T + np.asarray(obj.transform, np.float64).reshape(4, 4)[:3, 3]
    lo = np.clip(np.floor((world.min(0) - level.origin) / level.voxel_size).astype(np.int64), 0, level.dims)
    hi = np.clip(np.ceil((world.max(0) - level.origin) / level.voxel_size).astype(np.int64), 0, level.dims)
    if np.any(hi <= lo):
        return level
    ijk = np.stack(np.meshgrid(*[np.arange(a, c) for a, c in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    centres = level.origin + (ijk + 0.5) * level.voxel_size
    local = centres @ inv[:3, :3].T + inv[:3, 3]
    inside = in_region(d, local)
    ijk, local = ijk[inside], local[inside]
    if not len(ijk):
        return level
    moved = local + displacement_at(d, u, local)
    dyn = sample_level(canonical[min(k, len(canonical) - 1)], moved)
    sigma_d = dyn[:, 3] / scale  # density per world unit
    rgb_d = dyn[:, :3] * gain_at(d, u)
    b = level.brick_size
    bricks = ijk // b
    ind = level.indirection.copy()
    needed = np.unique(bricks[(sigma_d > 0) & (ind[bricks[:, 0], bricks[:, 1], bricks[:, 2]] < 0)], axis=0)
    rgba = level.rgba
    if len(needed):
        ind[needed[:, 0], needed[:, 1], needed[:, 2]] = np.arange(len(needed)) + len(rgba)
        rgba = np.concatenate([rgba, np.zeros((len(needed), b ** 3, 4), np.float32)])
    else:
        rgba = rgba.copy()
    brick = ind[bricks[:, 0], bricks[:, 1], bricks[:, 2]]
    ok = brick >= 0
    voxel = ((ijk[:, 0] % b) * b + ijk[:, 1] % b) * b + ijk[:, 2] % b
    static = rgba[brick[ok], voxel[ok]]
    sigma = static[:, 3] + sigma_d[ok]
    color = (static[:, 3:4] * static[:, :3] + sigma_d[ok, None] * rgb_d[ok]) / np.maximum(sigma, 1e-12)[:, None]
    color = np.where((sigma > 0)[:, None], color, static[:, :3])
    rgba[brick[ok], voxel[ok]] = np.concatenate([color, sigma[:, None]], 1).astype(np.float32)
    return SparseLevel(level.voxel_size, level.origin, level.dims, level.brick_size, ind, rgba)


class AnimatedScene:
    """An asset with dynamic objects: :meth:`at` gives the playable scene at a time in seconds."""

    def __init__(self, asset: Asset):
        self.asset = asset
        self.static = [dequantize_level(q) for q in asset.static.levels]
        self.canonical = [[dequantize_level(q) for q in obj.levels] for obj in asset.dynamic]
        self.box = np.asarray(asset.box, np.float64)
        PlayerScene.from_asset(asset)  # the static object's own checks (transform)

    def at(self, seconds: float | None = None, clip: float | None = None) -> PlayerScene:
        """The scene at ``seconds`` of playback (each object loops at its ``loop_hz``), or at the
        normalised clip time ``clip`` in [0, 1] for every object (a dataset frame's ``time``)."""
        levels = self.static
        for obj, canonical in zip(self.asset.dynamic, self.canonical):
            u = clip if clip is not None else clip_time(obj, seconds or 0.0)
            levels = [merge_dynamic(level, k, obj, canonical, u) for k, level in enumerate(levels)]
        return PlayerScene(levels, self.asset.static.lod_bands, self.asset.box, self.asset.background)

    def render(self, cameras, i: int, config: RenderConfig = RenderConfig(), background=None,
               seconds: float | None = None, clip: float | None = None) -> dict:
        return self.at(seconds, clip).render(cameras, i, config, background)
