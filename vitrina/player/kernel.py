"""The player's ray marcher: one Numba thread per pixel (``prange``), the fastest CPU renderer measured
here (docs/benchmarks.md, "Platform"), and the algorithm the WebGL viewer runs per fragment.

Per ray: clip to the scene box; step along ``t = t_near + (n + 1/2) * step`` (n = 0, 1, ...); at
LOD level k only every 2^k-th n is a sample (so the step doubles per level while staying on one grid);
each sample reads its level(s) by trilinear interpolation over the bricks, blends two levels inside a
band, and is composited front to back; the ray stops once transmittance falls below ``early_stop``.

Empty-space skipping consults a two-level hierarchy per level (macro cells of ``MACRO^3`` bricks,
then bricks) whose "empty" means that no sample inside can read a non-zero density. After a jump
the ray snaps back onto the same ``n`` grid and the same "n is a multiple of 2^k" rule, and every
skipped sample would have had density exactly 0, so the image is identical with skipping on or off.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

MACRO = 4  # bricks per macro cell and axis
VIEW_EPS = 1e-3  # view-dependent color: the diffuse color is clamped to [eps, 1 - eps] before its logit


@njit(inline="always", fastmath=True, cache=True)
def _level_at(t, bands, use_lod):
    """(level k, weight of level k): inside band k the sample blends k (weight w) with k + 1."""
    if not use_lod:
        return 0, 1.0
    k = 0
    nb = bands.shape[0]
    while k < nb and t >= bands[k, 1]:
        k += 1
    if k < nb and t > bands[k, 0]:
        return k, (bands[k, 1] - t) / (bands[k, 1] - bands[k, 0])
    return k, 1.0


@njit(inline="always", fastmath=True, cache=True)
def _next_edge(t, bands, use_lod):
    """The first band edge beyond t (a jump must not cross one: the set of levels read changes there)."""
    if use_lod:
        for k in range(bands.shape[0]):
            for e in range(2):
                if bands[k, e] > t:
                    return bands[k, e]
    return np.inf


@njit(inline="always", fastmath=True, cache=True)
def _cell_exit(k, t, px, py, pz, dx, dy, dz, org, vs, sdims, cell, skip_off, skip, mdims, mac_off, macro):
    """(whether the skip cell of level k around the point is empty, t where the ray leaves it): an
    empty macro cell, else the cell itself, whether empty or not."""
    c = cell[k]
    gx, gy, gz = (px - org[k, 0]) / vs[k], (py - org[k, 1]) / vs[k], (pz - org[k, 2]) / vs[k]
    sx = min(max(int(math.floor(gx / c)), 0), sdims[k, 0] - 1)
    sy = min(max(int(math.floor(gy / c)), 0), sdims[k, 1] - 1)
    sz = min(max(int(math.floor(gz / c)), 0), sdims[k, 2] - 1)
    mx, my, mz = sx // MACRO, sy // MACRO, sz // MACRO
    empty = True
    if macro[mac_off[k] + (mx * mdims[k, 1] + my) * mdims[k, 2] + mz] == 0:
        size, cx, cy, cz = c * MACRO, mx, my, mz
    else:
        size, cx, cy, cz = c, sx, sy, sz
        empty = skip[skip_off[k] + (sx * sdims[k, 1] + sy) * sdims[k, 2] + sz] == 0
    exit_t = min(_axis_exit(gx, cx, size, dx), _axis_exit(gy, cy, size, dy), _axis_exit(gz, cz, size, dz)) * vs[k]
    # a hair short of the boundary: landing inside the same cell again only costs one more look-up
    return empty, t + max(exit_t - 1e-4 * vs[k], 0.0)


@njit(inline="always", fastmath=True, cache=True)
def _axis_exit(g, c, cell, d):
    """Distance (in voxels per unit of d) from voxel coordinate g to the far face of cell c along d."""
    if d > 0:
        return ((c + 1) * cell - g) / d
    if d < 0:
        return (c * cell - g) / d
    return np.inf


@njit(inline="always", fastmath=True, cache=True)
def _slab(o, d, lo, hi):
    inv = 1.0 / d if abs(d) > 1e-12 else 1e12
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    return min(t0, t1), max(t0, t1)


@njit(inline="always", fastmath=True, cache=True)
def _axis(g, n, shift):
    """Trilinear setup along one axis at voxel coordinate ``g`` (voxel i's centre is at i + 1/2):
    fraction, and for the two voxels read (low, high): brick index and index inside the brick, or
    -1 for a voxel outside the level. Bricks are 2^shift voxels wide: shifts, not divisions, which
    were the largest single cost of a sample."""
    i = int(math.floor(g - 0.5))
    f = g - 0.5 - i
    mask = (1 << shift) - 1
    lo_b, lo_l, hi_b, hi_l = -1, 0, -1, 0
    if 0 <= i < n:
        lo_b, lo_l = i >> shift, i & mask
    if 0 <= i + 1 < n:
        hi_b, hi_l = (i + 1) >> shift, (i + 1) & mask
    return f, lo_b, lo_l, hi_b, hi_l


@njit(inline="always", fastmath=True, cache=True)
def _view_color(c, offset):
    """Diffuse ``c`` in [0, 1] seen with logit ``offset`` (a_c . d): sigmoid(logit(c) + offset), as
    c / (c + (1 - c) e^-offset), one exp and no log (c clamped to [eps, 1 - eps] first)."""
    c = min(max(c, VIEW_EPS), 1.0 - VIEW_EPS)
    return c / (c + (1.0 - c) * math.exp(-offset))


@njit(inline="always", fastmath=True, cache=True)
def _sample(k, px, py, pz, org, vs, bdims, bshift, ind_off, ind, pool, has_view, dx, dy, dz):
    """Trilinear (density, r, g, b, the logit offsets a . d of r, g, b, any corner exists) of level k at a
    world point seen along the unit direction d. Missing bricks read density 0; color weights are
    renormalised over the corners that exist, so a stored brick next to an empty one shows no dark
    fringe. With ``has_view`` the offsets interpolate the view vectors a with the color's weights (the
    caller sees the color as ``sigmoid(logit(rgb) + a . d)``, :func:`_view_color`); else they are 0."""
    sh = bshift[k]
    b = 1 << sh
    nby, nbz = bdims[k, 1], bdims[k, 2]
    fx, bx0, lx0, bx1, lx1 = _axis((px - org[k, 0]) / vs[k], bdims[k, 0] << sh, sh)
    fy, by0, ly0, by1, ly1 = _axis((py - org[k, 1]) / vs[k], nby << sh, sh)
    fz, bz0, lz0, bz1, lz1 = _axis((pz - org[k, 2]) / vs[k], nbz << sh, sh)
    if bx0 == bx1 and by0 == by1 and bz0 == bz1 and bx0 >= 0 and by0 >= 0 and bz0 >= 0:
        # all 8 corners in one brick (about 2/3 of samples at B = 8): one indirection read
        brick = ind[ind_off[k] + (bx0 * nby + by0) * nbz + bz0]
        if brick < 0:
            return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
        v = (((brick << sh) + lx0) << (2 * sh)) + (ly0 << sh) + lz0
        sigma, r, g, bl = 0.0, 0.0, 0.0, 0.0
        vr, vg, vb = 0.0, 0.0, 0.0
        for a in range(2):
            wa = fx if a else 1.0 - fx
            for c in range(2):
                wab = wa * (fy if c else 1.0 - fy)
                for e in range(2):
                    w = wab * (fz if e else 1.0 - fz)
                    i = v + (a * b + c) * b + e
                    sigma += w * pool[i, 3]
                    r += w * pool[i, 0]
                    g += w * pool[i, 1]
                    bl += w * pool[i, 2]
                    if has_view:
                        vr += w * (pool[i, 4] * dx + pool[i, 5] * dy + pool[i, 6] * dz)
                        vg += w * (pool[i, 7] * dx + pool[i, 8] * dy + pool[i, 9] * dz)
                        vb += w * (pool[i, 10] * dx + pool[i, 11] * dy + pool[i, 12] * dz)
        return sigma, r, g, bl, vr, vg, vb, True
    sigma, r, g, bl, wsum = 0.0, 0.0, 0.0, 0.0, 0.0
    vr, vg, vb = 0.0, 0.0, 0.0
    for a in range(2):
        bx, lx, wa = (bx1, lx1, fx) if a else (bx0, lx0, 1.0 - fx)
        if bx < 0:
            continue
        for c in range(2):
            by, ly, wb = (by1, ly1, fy) if c else (by0, ly0, 1.0 - fy)
            if by < 0:
                continue
            wab = wa * wb
            for e in range(2):
                bz, lz, wc = (bz1, lz1, fz) if e else (bz0, lz0, 1.0 - fz)
                if bz < 0:
                    continue
                brick = ind[ind_off[k] + (bx * nby + by) * nbz + bz]
                if brick < 0:
                    continue
                w = wab * wc
                v = (((brick << sh) + lx) << (2 * sh)) + (ly << sh) + lz
                sigma += w * pool[v, 3]
                r += w * pool[v, 0]
                g += w * pool[v, 1]
                bl += w * pool[v, 2]
                if has_view:
                    vr += w * (pool[v, 4] * dx + pool[v, 5] * dy + pool[v, 6] * dz)
                    vg += w * (pool[v, 7] * dx + pool[v, 8] * dy + pool[v, 9] * dz)
                    vb += w * (pool[v, 10] * dx + pool[v, 11] * dy + pool[v, 12] * dz)
                wsum += w
    if wsum <= 1e-12:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, False
    return sigma, r / wsum, g / wsum, bl / wsum, vr / wsum, vg / wsum, vb / wsum, True


@njit(parallel=True, fastmath=True, cache=True)
def march(c2w, fx, fy, cx, cy, width, height, box, org, vs, bdims, bshift, ind_off, ind, pool, has_view,
          sdims, cell,
          skip_off, skip, mdims, mac_off, macro, bands, step, early_stop, use_skip, use_lod, bg, out, count):
    """Render one pinhole camera (OpenGL c2w ``(3, 4)``) into ``out: (H*W, 5)`` = rgb, depth (expected
    distance), opacity, and ``count: (H*W,)`` samples evaluated per ray."""
    for p in prange(width * height):
        u = (p % width + 0.5 - cx) / fx
        v = -(p // width + 0.5 - cy) / fy
        dx = c2w[0, 0] * u + c2w[0, 1] * v - c2w[0, 2]
        dy = c2w[1, 0] * u + c2w[1, 1] * v - c2w[1, 2]
        dz = c2w[2, 0] * u + c2w[2, 1] * v - c2w[2, 2]
        norm = math.sqrt(dx * dx + dy * dy + dz * dz)
        dx, dy, dz = dx / norm, dy / norm, dz / norm
        ox, oy, oz = c2w[0, 3], c2w[1, 3], c2w[2, 3]
        ax, bx = _slab(ox, dx, box[0, 0], box[1, 0])
        ay, by = _slab(oy, dy, box[0, 1], box[1, 1])
        az, bz = _slab(oz, dz, box[0, 2], box[1, 2])
        tn, tf = max(ax, ay, az, 0.0), min(bx, by, bz)
        trans = 1.0
        acc_r = 0.0
        acc_g = 0.0
        acc_b = 0.0
        depth = 0.0
        samples = 0
        n = 0
        occupied_until = -1.0  # samples before this t lie in a cell already found occupied
        while tf > tn:
            t = tn + (n + 0.5) * step
            if t >= tf:
                break
            k, w = _level_at(t, bands, use_lod)
            stride = 1 << k
            if n % stride:
                n += stride - n % stride
                continue
            px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
            if use_skip and t >= occupied_until:
                empty, t_exit = _cell_exit(k, t, px, py, pz, dx, dy, dz, org, vs, sdims, cell, skip_off, skip,
                                           mdims, mac_off, macro)
                if w < 1.0:  # a band reads two levels: the cell is empty only if it is in both
                    empty2, t_exit2 = _cell_exit(k + 1, t, px, py, pz, dx, dy, dz, org, vs, sdims, cell, skip_off,
                                                 skip, mdims, mac_off, macro)
                    empty = empty and empty2
                    t_exit = min(t_exit, t_exit2)
                # the set of levels read changes at a band edge: no jump or cached verdict crosses one
                t_exit = min(t_exit, _next_edge(t, bands, use_lod))
                if empty:
                    n = max(int(math.ceil((t_exit - tn) / step - 0.5)), n + 1)
                    continue
                occupied_until = t_exit
            samples += 1
            sigma, cr, cg, cb, vr, vg, vb, valid = _sample(k, px, py, pz, org, vs, bdims, bshift, ind_off, ind,
                                                           pool, has_view, dx, dy, dz)
            if w < 1.0:  # inside a band: blend with the next coarser level (eq. 10)
                sigma2, cr2, cg2, cb2, vr2, vg2, vb2, valid2 = _sample(k + 1, px, py, pz, org, vs, bdims, bshift,
                                                                       ind_off, ind, pool, has_view, dx, dy, dz)
                sigma = w * sigma + (1.0 - w) * sigma2
                if has_view and sigma > 0.0:  # each level's color seen along the ray, then blended
                    cr, cg, cb = _view_color(cr, vr), _view_color(cg, vg), _view_color(cb, vb)
                    cr2, cg2, cb2 = _view_color(cr2, vr2), _view_color(cg2, vg2), _view_color(cb2, vb2)
                if valid and valid2:
                    cr, cg, cb = w * cr + (1.0 - w) * cr2, w * cg + (1.0 - w) * cg2, w * cb + (1.0 - w) * cb2
                elif valid2:
                    cr, cg, cb = cr2, cg2, cb2
            elif has_view and sigma > 0.0:  # (color is not used where the sample is empty)
                cr, cg, cb = _view_color(cr, vr), _view_color(cg, vg), _view_color(cb, vb)
            if sigma > 0.0:
                alpha = 1.0 - math.exp(-sigma * step * stride)
                weight = trans * alpha
                acc_r += weight * cr
                acc_g += weight * cg
                acc_b += weight * cb
                depth += weight * t
                trans *= 1.0 - alpha
                if trans < early_stop:
                    break
            n += stride
        out[p, 0] = acc_r + trans * bg[0]
        out[p, 1] = acc_g + trans * bg[1]
        out[p, 2] = acc_b + trans * bg[2]
        out[p, 3] = depth
        out[p, 4] = 1.0 - trans
        count[p] = samples
