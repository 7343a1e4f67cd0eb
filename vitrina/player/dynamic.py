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


def sample_level(level: SparseLevel, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(P, 4)`` rgb + density of a level at world ``points`` (the player's trilinear rule: density 0
    outside and in empty bricks, color renormalised over the voxels that exist), and ``(P,)`` whether
    any of the 8 voxels exists (else the color is 0 and means nothing)."""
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
    valid = wsum > 1e-12
    rgb = np.where(valid[:, None], rgb / np.maximum(wsum, 1e-12)[:, None], 0.0)
    return np.concatenate([rgb, density[:, None]], 1), valid


def _world_to_object(transform) -> tuple[np.ndarray, np.ndarray, float]:
    m = np.asarray(transform, np.float64).reshape(4, 4)
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    return np.linalg.inv(m), m[:3, :3], scale


def _object_voxels(level: SparseLevel, k: int, obj: DynamicObject, canonical: list[SparseLevel], u: float):
    """The voxels of ``level`` (index k) whose centres lie in ``obj``'s region: ``(ijk (N, 3), density
    per world unit (N,), color (N, 3), whether the canonical read found a voxel (N,))`` at clip time u."""
    inv, linear, scale = _world_to_object(obj.transform)
    d = obj.deformation
    corners = np.stack(np.meshgrid(*np.array(d.region_box).T, indexing="ij"), -1).reshape(-1, 3)
    world = corners @ linear.T + np.asarray(obj.transform, np.float64).reshape(4, 4)[:3, 3]
    lo = np.clip(np.floor((world.min(0) - level.origin) / level.voxel_size).astype(np.int64), 0, level.dims)
    hi = np.clip(np.ceil((world.max(0) - level.origin) / level.voxel_size).astype(np.int64), 0, level.dims)
    if np.any(hi <= lo):
        return np.zeros((0, 3), np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros(0, bool)
    ijk = np.stack(np.meshgrid(*[np.arange(a, c) for a, c in zip(lo, hi)], indexing="ij"), -1).reshape(-1, 3)
    centres = level.origin + (ijk + 0.5) * level.voxel_size
    local = centres @ inv[:3, :3].T + inv[:3, 3]
    inside = in_region(d, local)
    ijk, local = ijk[inside], local[inside]
    moved = local + displacement_at(d, u, local)
    dyn, valid = sample_level(canonical[min(k, len(canonical) - 1)], moved)
    return ijk, dyn[:, 3] / scale, dyn[:, :3] * gain_at(d, u), valid


def merge_dynamic(level: SparseLevel, k: int, objects: list[tuple[DynamicObject, list[SparseLevel], float]]) -> SparseLevel:
    """Static ``level`` (index k) with each ``(object, its canonical levels, clip time u)`` joined into
    its voxels, one object after the other in file order (docs/asset-format.md, "Dynamic objects").

    Where the static level has no brick, one is added if some voxel of it gets density; a voxel of
    such a brick takes the color the object reads there even where that density is 0 (as a static
    bake stores the field's color in every voxel of a stored brick), so that the trilinear reads
    next to the object's surface do not mix in black."""
    b = level.brick_size
    parts = [_object_voxels(level, k, obj, canonical, u) for obj, canonical, u in objects]
    parts = [p for p in parts if len(p[0])]
    if not parts:
        return level
    dims = np.array(level.dims, np.int64)
    ids = [(p[0][:, 0] * dims[1] + p[0][:, 1]) * dims[2] + p[0][:, 2] for p in parts]
    voxels = np.unique(np.concatenate(ids))
    ijk = np.stack([voxels // (dims[1] * dims[2]), (voxels // dims[2]) % dims[1], voxels % dims[2]], 1)
    bricks = ijk // b
    slot = ((ijk[:, 0] % b) * b + ijk[:, 1] % b) * b + ijk[:, 2] % b
    static_brick = level.indirection[bricks[:, 0], bricks[:, 1], bricks[:, 2]]
    stored = static_brick >= 0
    sigma, color = np.zeros(len(voxels)), np.zeros((len(voxels), 3))
    static = level.rgba[static_brick[stored], slot[stored]]
    sigma[stored], color[stored] = static[:, 3], static[:, :3]
    for (_, sigma_d, rgb_d, valid), where in zip(parts, ids):
        at = np.searchsorted(voxels, where)
        total = sigma[at] + sigma_d
        # one medium: densities add, colors weighted by density; where both are 0 the static color,
        # or in an added brick the object's color (where its read found a voxel)
        joined = (sigma[at, None] * color[at] + sigma_d[:, None] * rgb_d) / np.maximum(total, 1e-12)[:, None]
        empty = np.where((~stored[at] & valid)[:, None], rgb_d, color[at])
        color[at] = np.where((total > 0)[:, None], joined, empty)
        sigma[at] = total
    ind = level.indirection.copy()
    needed = np.unique(bricks[~stored & (sigma > 0)], axis=0)
    rgba = np.concatenate([level.rgba, np.zeros((len(needed), b ** 3, 4), np.float32)])
    if len(needed):
        ind[needed[:, 0], needed[:, 1], needed[:, 2]] = np.arange(len(needed)) + len(level.rgba)
    brick = ind[bricks[:, 0], bricks[:, 1], bricks[:, 2]]
    ok = brick >= 0
    rgba[brick[ok], slot[ok]] = np.concatenate([color[ok], sigma[ok, None]], 1).astype(np.float32)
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
        objects = [(obj, canonical, clip if clip is not None else clip_time(obj, seconds or 0.0))
                   for obj, canonical in zip(self.asset.dynamic, self.canonical)]
        levels = [merge_dynamic(level, k, objects) for k, level in enumerate(self.static)]
        return PlayerScene(levels, self.asset.static.lod_bands, self.asset.box, self.asset.background)

    def render(self, cameras, i: int, config: RenderConfig = RenderConfig(), background=None,
               seconds: float | None = None, clip: float | None = None) -> dict:
        return self.at(seconds, clip).render(cameras, i, config, background)
