"""Evaluating a field on a level's voxels: which bricks can hold anything, and the mean of Ns jittered
samples per voxel (eqs. 4-5).

Only bricks that overlap occupied cells of the field's occupancy grid are evaluated: everything
else is known empty, and on a product scene that is most of the box (a dense 512^3 bake with
Ns = 16 would be 2.1 billion field queries).
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit, prange

from vitrina.fields.grid import SH_RATIO, GridField
from vitrina.render import OccupancyGrid
from vitrina.render.fused import _corners, _rows, _weights, corner_offsets, softplus


def halton(n: int) -> np.ndarray:
    """The first ``n`` points of the Halton sequence in bases 2, 3, 5: ``(n, 3)`` in [0, 1)."""
    out = np.zeros((n, 3))
    for axis, base in enumerate((2, 3, 5)):
        for i in range(n):
            f, k, x = 1.0, i + 1, 0.0
            while k:
                f /= base
                x += f * (k % base)
                k //= base
            out[i, axis] = x
    return out


@torch.no_grad()
def probe_occupancy(field, origin: np.ndarray, voxel_size: float, bricks: tuple[int, int, int],
                    brick_size: int, alpha: float = 1e-4) -> OccupancyGrid:
    """An occupancy grid for a field that has none: cells 2 voxels wide, probed at their centres, a
    cell occupied where the probe's opacity over one voxel exceeds ``alpha``, then dilated by one
    cell so that thin parts between probes are kept. Costs resolution^3 / 8 density queries."""
    g = np.array(bricks) * max(brick_size // 2, 1)  # cells per axis
    cell = 2 * voxel_size
    ty, tz = [origin[a] + (np.arange(g[a]) + 0.5) * cell for a in (1, 2)]
    yz = np.stack(np.meshgrid(ty, tz, indexing="ij"), -1).reshape(-1, 2)
    hit = np.zeros(g, bool)
    for i in range(g[0]):  # one x-slab at a time bounds memory
        pts = np.concatenate([np.full((len(yz), 1), origin[0] + (i + 0.5) * cell), yz], 1)
        dens = field.query_density(torch.from_numpy(pts).float()).numpy()
        hit[i] = ((1 - np.exp(-dens * voxel_size)) > alpha).reshape(g[1], g[2])
    n = int(g.max())  # an OccupancyGrid is cubic: pad to the largest axis (the padding is empty)
    cube = torch.zeros((n, n, n))
    cube[:g[0], :g[1], :g[2]] = torch.from_numpy(hit).float()
    occupied = F.max_pool3d(cube[None, None], 3, 1, 1)[0, 0] > 0
    box = torch.tensor(np.stack([origin, origin + n * cell]), dtype=torch.float32)
    return OccupancyGrid(box, n, occupied)


def candidate_bricks(occupancy: OccupancyGrid, origin: np.ndarray, voxel_size: float,
                     bricks: tuple[int, int, int], brick_size: int) -> np.ndarray:
    """bool ``bricks``: the level's bricks that overlap an occupied cell of ``occupancy``."""
    g = occupancy.resolution
    box = occupancy.box.double().numpy()
    cells = np.argwhere(occupancy.occupied.numpy())
    size = (box[1] - box[0]) / g
    span = voxel_size * brick_size
    lo = np.floor((box[0] + cells * size - origin) / span).astype(np.int64)
    hi = np.floor((box[0] + (cells + 1) * size - origin) / span - 1e-9).astype(np.int64)
    lo, hi = np.maximum(lo, 0), np.minimum(hi, np.array(bricks) - 1)
    out = np.zeros(bricks, bool)
    reach = int((hi - lo).max(initial=0))
    for dx in range(reach + 1):
        for dy in range(reach + 1):
            for dz in range(reach + 1):
                p = lo + (dx, dy, dz)
                ok = np.all(p <= hi, axis=1)
                out[p[ok, 0], p[ok, 1], p[ok, 2]] = True
    return out


def has_view_dependence(field) -> bool:
    """Whether ``field`` is a grid field with view-dependent color (degree-1 spherical harmonics)."""
    return isinstance(field, GridField) and field.config.sh_degree == 1


def sample_bricks(field, origin: np.ndarray, voxel_size: float, brick_size: int, positions: np.ndarray,
                  samples: int, rng: np.random.Generator, chunk_points: int = 1 << 21,
                  view: bool = False) -> np.ndarray:
    """Voxel values of the bricks at integer ``positions: (M, 3)``: ``(M, B^3, 4)`` float32 holding the
    mean RGB (diffuse color, in [0, 1]) and mean density (per scene unit) of ``samples`` points per
    voxel: a Halton set, shifted per voxel by a random offset modulo 1 (stratified and jittered).
    With ``view`` (a field with :func:`has_view_dependence`) ``(M, B^3, 13)``: also the mean of each
    color channel's view-dependence vector a_c (world x, y, z; logit units), so that the field's
    color along unit direction d is ``sigmoid(logit(diffuse_c) + a_c . d)`` (exact at a point).

    A :class:`~vitrina.fields.grid.GridField` is read by a Numba kernel (same values as its
    ``query_*`` methods, ~20x faster here); any other field through ``query_density``/``query_rgb``.
    """
    b = brick_size
    local = np.stack(np.meshgrid(*[np.arange(b)] * 3, indexing="ij"), -1).reshape(-1, 3)  # x-major
    base = halton(samples)
    if view and not has_view_dependence(field):
        raise ValueError("view=True needs a grid field with sh_degree 1")
    out = np.empty((len(positions), b ** 3, 13 if view else 4), np.float32)
    per = max(chunk_points // (b ** 3 * samples), 1)
    grid = isinstance(field, GridField)
    for a in range(0, len(positions), per):
        pos = positions[a:a + per]
        corner = origin + (pos[:, None, :] * b + local[None]) * voxel_size  # (m, B^3, 3)
        shift = rng.random((len(pos), b ** 3, 3))
        if grid:
            out[a:a + per] = _grid_means(field, corner.reshape(-1, 3), shift.reshape(-1, 3), base,
                                         voxel_size, view).reshape(len(pos), b ** 3, -1)
        else:
            out[a:a + per] = _query_means(field, corner, shift, base, voxel_size)
    return out


@torch.no_grad()
def _query_means(field, corner: np.ndarray, shift: np.ndarray, base: np.ndarray, voxel_size: float) -> np.ndarray:
    m, v, ns = corner.shape[0], corner.shape[1], base.shape[0]
    jitter = np.mod(base[None, None] + shift[:, :, None], 1.0)
    pts = torch.from_numpy((corner[:, :, None] + jitter * voxel_size).reshape(-1, 3).astype(np.float32))
    out = np.empty((m, v, 4), np.float32)
    out[..., :3] = field.query_rgb(pts, None).view(m, v, ns, 3).mean(2).numpy()
    out[..., 3] = field.query_density(pts).view(m, v, ns).mean(-1).numpy()
    return out


def _grid_means(field: GridField, corner: np.ndarray, shift: np.ndarray, base: np.ndarray,
                voxel_size: float, view: bool = False) -> np.ndarray:
    box = field.box.numpy().astype(np.float64)
    ncoef = (field.config.sh_degree + 1) ** 2  # the diffuse (DC) coefficient of channel c is column c * ncoef
    out = np.empty((len(corner), 13 if view else 4), np.float32)
    _grid_kernel(corner, shift, base, voxel_size, field.density.detach().numpy().reshape(-1),
                 field.color.detach().numpy(), field.resolution, ncoef, box[0], box[1] - box[0],
                 float(field.config.density_shift), view, out)
    return out


@njit(parallel=True, fastmath=True, cache=True)
def _grid_kernel(corner, shift, base, vs, density, color, r, ncoef, bmin, bsize, shift_sigma, view, out):
    """Per voxel: mean over the jittered points of softplus(trilinear density + shift) and of
    sigmoid(trilinear DC color), exactly as GridField.query_density / query_rgb(dirs=None) (the
    training kernel's own trilinear helpers); with ``view``, also the mean view vectors a_c: the field's
    logit is DC + SH_C1 / SH_C0 * (-k1 y + k2 z - k3 x) (fields.grid.sh_to_rgb), so a_c = SH_C1 / SH_C0 *
    (-k3, -k1, k2)."""
    ns = base.shape[0]
    corner_off = corner_offsets(r)
    no_index = np.empty(0, np.int64)
    for v in prange(corner.shape[0]):
        acc_s, acc_r, acc_g, acc_b = 0.0, 0.0, 0.0, 0.0
        acc_v = np.zeros(9 if view else 0)
        w = np.empty(8, np.float32)
        rows = np.empty(8, np.int64)
        point = np.empty(3)
        for s in range(ns):
            for a in range(3):  # the jittered point: base + shift, wrapped into the voxel
                u = base[s, a] + shift[v, a]
                point[a] = corner[v, a] + (u - 1.0 if u >= 1.0 else u) * vs
            low, fx, fy, fz = _corners(point[0], point[1], point[2], bmin, bsize, r)
            _weights(fx, fy, fz, w)
            _rows(low, corner_off, no_index, rows)
            sigma, cr, cg, cb = 0.0, 0.0, 0.0, 0.0
            for c in range(8):
                flat = rows[c]
                sigma += w[c] * density[flat]
                cr += w[c] * color[flat, 0]
                cg += w[c] * color[flat, ncoef]
                cb += w[c] * color[flat, 2 * ncoef]
                if view:
                    for ch in range(3):
                        acc_v[3 * ch] -= w[c] * SH_RATIO * color[flat, 4 * ch + 3]
                        acc_v[3 * ch + 1] -= w[c] * SH_RATIO * color[flat, 4 * ch + 1]
                        acc_v[3 * ch + 2] += w[c] * SH_RATIO * color[flat, 4 * ch + 2]
            acc_s += softplus(sigma + shift_sigma)
            acc_r += 1.0 / (1.0 + math.exp(-cr))
            acc_g += 1.0 / (1.0 + math.exp(-cg))
            acc_b += 1.0 / (1.0 + math.exp(-cb))
        out[v, 0] = acc_r / ns
        out[v, 1] = acc_g / ns
        out[v, 2] = acc_b / ns
        out[v, 3] = acc_s / ns
        if view:
            for j in range(9):
                out[v, 4 + j] = acc_v[j] / ns
