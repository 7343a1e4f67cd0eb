"""A playable scene: LOD levels as float brick grids, their skip hierarchy, and rendering of cameras."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from vitrina.asset import Asset, QuantizedLevel
from vitrina.cameras import Cameras
from vitrina.errors import VitrinaError
from vitrina.player.kernel import MACRO, march
from vitrina.quantize import VIEW_COEFFICIENTS, dequantize_density, dequantize_rgb, dequantize_view


@dataclass
class SparseLevel:
    """One LOD level in float form. Voxel (i, j, k) covers ``origin + [i, i+1) * voxel_size``.

    ``indirection: (BX, BY, BZ)`` int32 brick id or -1; ``rgba: (N, B^3, 4)`` float32, color in [0, 1]
    and density per scene unit, brick voxels x-major; ``view: (N, B^3, 9)`` float32 or None: per channel
    c the 3-vector a_c of view-dependent color ``sigmoid(logit(rgb_c) + a_c . d)`` (d: unit ray direction).
    """

    voxel_size: float
    origin: np.ndarray  # (3,)
    dims: tuple[int, int, int]
    brick_size: int
    indirection: np.ndarray
    rgba: np.ndarray
    view: np.ndarray | None = None

    @property
    def bricks(self) -> tuple[int, int, int]:
        return tuple(int(v) for v in self.indirection.shape)


def dequantize_level(q: QuantizedLevel) -> SparseLevel:
    # the voxel count spelt out: a level with no bricks (all its content elsewhere) has nothing to infer -1 from
    n, voxels = q.brick_count, q.brick_size ** 3
    rgba = np.empty((n, voxels, 4), np.float32)
    rgba[..., :3] = dequantize_rgb(q.rgb.reshape(n, voxels), q.rgb_bits, q.rgb_min, q.rgb_max)
    rgba[..., 3] = dequantize_density(q.density.reshape(n, voxels), q.density_gamma, q.density_min, q.density_max)
    view = None if q.view is None else dequantize_view(q.view.reshape(n, voxels, VIEW_COEFFICIENTS),
                                                       q.view_min, q.view_max)
    return SparseLevel(q.voxel_size, np.asarray(q.origin, np.float64), tuple(q.dims), q.brick_size,
                       np.array(q.indirection, np.int32), rgba, view)


def skip_cell(level: SparseLevel, k: int) -> int:
    """Voxels per skip cell of level k: one level-0 brick in world size at every level, so that coarse
    levels skip as finely as level 0 (a level-2 brick spans 4 level-0 bricks)."""
    return max(level.brick_size >> k, 1)


def skip_grid(level: SparseLevel, cell: int) -> np.ndarray:
    """uint8 ``(BX, BY, BZ) * brick_size / cell``: 1 where a sample inside the cell (``cell`` voxels a
    side, dividing the brick size) can read a non-zero density.

    Trilinear reads reach one voxel beyond a cell on each side, so a cell is also marked when a
    neighbour (26-connected) has non-zero density in its voxel layer touching it.
    """
    b = level.brick_size
    m = b // cell  # cells per brick and axis
    grid = tuple(n * m for n in level.bricks)
    occ = np.zeros(tuple(n + 2 for n in grid), bool)  # one cell of padding on each side
    ids = np.flatnonzero(level.indirection.ravel() >= 0)
    if len(ids):
        nonzero = (level.rgba[level.indirection.ravel()[ids], :, 3] > 0).reshape(-1, m, cell, m, cell, m, cell)
        base = (np.stack(np.unravel_index(ids, level.bricks), -1) * m + 1)  # (n, 3) first cell of each brick
        layer = {-1: slice(0, 1), 0: slice(None), 1: slice(cell - 1, cell)}
        for ox in (-1, 0, 1):
            for oy in (-1, 0, 1):
                for oz in (-1, 0, 1):
                    hit = nonzero[:, :, layer[ox], :, layer[oy], :, layer[oz]].any(axis=(2, 4, 6))
                    brick, cx, cy, cz = np.nonzero(hit)
                    p = base[brick] + np.stack([cx, cy, cz], -1) + (ox, oy, oz)
                    occ[p[:, 0], p[:, 1], p[:, 2]] = True
    return occ[1:-1, 1:-1, 1:-1].astype(np.uint8)


def macro_grid(skip: np.ndarray) -> np.ndarray:
    """uint8 ``(ceil(SX/M), ...)``: max of a skip grid over blocks of ``MACRO^3`` cells."""
    shape = [-(-n // MACRO) * MACRO for n in skip.shape]
    padded = np.zeros(shape, np.uint8)
    padded[:skip.shape[0], :skip.shape[1], :skip.shape[2]] = skip
    m = [n // MACRO for n in shape]
    return padded.reshape(m[0], MACRO, m[1], MACRO, m[2], MACRO).max(axis=(1, 3, 5))


@dataclass
class RenderConfig:
    step_ratio: float = 1.0  # ray-marching step in level-0 voxels, as the paper (level k: 2^k times further)
    early_stop: float = 0.05  # stop a ray once transmittance falls below this (eq. 20); 0: never
    skip: bool = True  # empty-space skipping through the occupancy hierarchy
    lod: bool = True  # LOD by distance with blending bands; False: level 0 everywhere


class PlayerScene:
    """Levels packed for the kernel: one concatenated brick pool, indirection and skip grids, with
    per-level offsets."""

    def __init__(self, levels: list[SparseLevel], lod_bands, box, background):
        self.levels = levels
        self.box = np.asarray(box, np.float64).reshape(2, 3)
        self.background = np.asarray(background, np.float32)
        self.bands = np.asarray(lod_bands, np.float64).reshape(-1, 2)[:len(levels) - 1]
        offsets = np.cumsum([0] + [lv.rgba.shape[0] for lv in levels])
        cells = [skip_cell(lv, k) for k, lv in enumerate(levels)]
        skips = [skip_grid(lv, c) for lv, c in zip(levels, cells)]
        macros = [macro_grid(s) for s in skips]
        # per pool voxel: r, g, b, density, then with view-dependent color its 9 coefficients (zeros for
        # a level without); one row per voxel, so a sample's reads stay on one or two cache lines
        self.has_view = any(lv.view is not None for lv in levels)
        rows = [lv.rgba.reshape(-1, 4) if not self.has_view else np.concatenate(
            [lv.rgba, lv.view if lv.view is not None else np.zeros(lv.rgba.shape[:2] + (VIEW_COEFFICIENTS,))],
            -1).reshape(-1, 4 + VIEW_COEFFICIENTS) for lv in levels]
        self.pool = np.ascontiguousarray(np.concatenate(rows), np.float32)
        self.ind = np.concatenate([np.where(lv.indirection >= 0, lv.indirection + off, -1).ravel()
                                   for lv, off in zip(levels, offsets)]).astype(np.int64)
        self.skip = np.concatenate([s.ravel() for s in skips])
        self.macro = np.concatenate([m.ravel() for m in macros])
        self.ind_off = np.cumsum([0] + [lv.indirection.size for lv in levels])[:-1].astype(np.int64)
        self.skip_off = np.cumsum([0] + [s.size for s in skips])[:-1].astype(np.int64)
        self.sdims = np.array([s.shape for s in skips], np.int64)
        self.cell = np.array(cells, np.int64)
        self.mac_off = np.cumsum([0] + [m.size for m in macros])[:-1].astype(np.int64)
        self.org = np.array([lv.origin for lv in levels], np.float64)
        self.vs = np.array([lv.voxel_size for lv in levels], np.float64)
        self.bdims = np.array([lv.bricks for lv in levels], np.int64)
        self.mdims = np.array([m.shape for m in macros], np.int64)
        self.bshift = np.array([lv.brick_size.bit_length() - 1 for lv in levels], np.int64)

    @classmethod
    def from_asset(cls, asset: Asset) -> "PlayerScene":
        static = asset.static
        if not np.allclose(np.reshape(static.transform, (4, 4)), np.eye(4)):
            raise VitrinaError("this player draws static objects in world space only (transform must be identity)")
        return cls([dequantize_level(q) for q in static.levels], static.lod_bands, asset.box, asset.background)

    def render(self, cameras: Cameras, i: int, config: RenderConfig = RenderConfig(), background=None) -> dict:
        """Camera i (pinhole) -> ``rgb (H, W, 3)``, ``depth (H, W)`` (expected distance along the unit ray,
        scene units; 0 where empty), ``opacity (H, W)``, ``samples (H, W)`` int, ``seconds``."""
        if cameras.is_distorted[i]:
            raise VitrinaError(f"camera {i} has lens distortion; the player renders pinhole cameras only")
        w, h = int(cameras.width[i]), int(cameras.height[i])
        out = np.empty((w * h, 5), np.float32)
        count = np.empty(w * h, np.int32)
        bg = self.background if background is None else np.asarray(background, np.float32)
        start = time.perf_counter()
        march(np.ascontiguousarray(cameras.c2w[i, :3], np.float64), float(cameras.fx[i]), float(cameras.fy[i]),
              float(cameras.cx[i]), float(cameras.cy[i]), w, h, self.box, self.org, self.vs, self.bdims,
              self.bshift, self.ind_off, self.ind, self.pool, self.has_view, self.sdims, self.cell, self.skip_off, self.skip,
              self.mdims, self.mac_off, self.macro,
              self.bands, float(config.step_ratio * self.vs[0]), float(config.early_stop), bool(config.skip),
              bool(config.lod) and len(self.bands) > 0, bg, out, count)
        seconds = time.perf_counter() - start
        return {"rgb": out[:, :3].reshape(h, w, 3), "depth": out[:, 3].reshape(h, w),
                "opacity": out[:, 4].reshape(h, w), "samples": count.reshape(h, w), "seconds": seconds}
