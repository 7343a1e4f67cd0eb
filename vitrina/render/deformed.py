"""The fast path of :func:`vitrina.render.joint.render_rays_joint` for one dynamic object
(:class:`~vitrina.fields.deformation.DeformedField` at identity): F(x, t) = F_canonical(x + Δ(x, t)).

The fused kernel of :mod:`vitrina.render.fused` cannot evaluate Δ (a PyTorch MLP), so a step is split
in three:

1. :func:`march` (Numba, no gradient): each ray's occupied samples, packed (per-ray ``starts``),
   with their distance ``t``, world position and whether they lie in the dynamic region — the
   samples of :func:`~vitrina.render.sampling.sample_rays` with the object's occupancy;
2. PyTorch: Δ only for the samples inside the region, canonical points ``x' = x + Δ(x, t)``
   (with gradients through :meth:`~vitrina.fields.deformation.DeformationField.displace`, the MLP
   with a backward over the rows that get a gradient);
3. :class:`_PointsRender` (Numba, a ``torch.autograd.Function``): trilinear density and color of the
   canonical grid at the given points, compositing, early termination; its backward gives the grid's
   density and color gradients (as :mod:`~vitrina.render.fused` does) and each point's gradient (the
   spatial derivative of the trilinear interpolation), which autograd carries into Δ's parameters,
   and the gradients of the per-ray appearance gain and background.

Early termination needs the deformed density, hence Δ, on every region sample the march finds; the
MLP's backward (twice its forward) then runs only over the samples before each ray stopped
(:meth:`~vitrina.fields.deformation.DeformationField.displace`: the kernel's point gradient is zero
behind that point). The PyTorch path instead evaluates Δ twice, without a graph to find the stops and
with one on the samples before them.

Tests hold it to :func:`~vitrina.render.joint.render_rays_joint`, values and gradients.
"""
from __future__ import annotations

import math

import numpy as np
import torch
from numba import njit, prange

from vitrina.render.fused import (N_LINEAR, _basis, _corners, _d_raw, _lookup, _occupied, _rows, _weights,
                                  background_grad, corner_offsets, grid_grad_buffers, softplus, sum_grid_grads)
from vitrina.render.sampling import OccupancyGrid, ray_box
from vitrina.render.views import image_from_rays

DISPLACE_BATCH = 65536  # region samples per MLP call without gradients (bounds the activations' memory)


# ---- 1. the march --------------------------------------------------------------------------------------


@njit(inline="always", cache=True)
def _steps(ray, t_near, t_far, step):
    tn, tf = t_near[ray], t_far[ray]
    return int(math.ceil((tf - tn) / step)) if tf > tn else 0


@njit(parallel=True, cache=True)
def _count(origins, dirs, t_near, t_far, offsets, bmin, bsize, occ, og, step, counts):
    for ray in prange(origins.shape[0]):
        ox, oy, oz = origins[ray, 0], origins[ray, 1], origins[ray, 2]
        dx, dy, dz = dirs[ray, 0], dirs[ray, 1], dirs[ray, 2]
        n = 0
        for k in range(_steps(ray, t_near, t_far, step)):
            t = t_near[ray] + (k + offsets[ray]) * step
            if t >= t_far[ray]:
                break
            if _occupied(ox + t * dx, oy + t * dy, oz + t * dz, bmin, bsize, occ, og):
                n += 1
        counts[ray] = n


@njit(parallel=True, cache=True)
def _fill(origins, dirs, t_near, t_far, offsets, bmin, bsize, occ, og, step, rmin, rsize, rocc, rg, starts,
          ts, points, inside, ray_of):
    """The same march as :func:`_count`, writing the samples from ``starts[ray]`` on."""
    for ray in prange(origins.shape[0]):
        ox, oy, oz = origins[ray, 0], origins[ray, 1], origins[ray, 2]
        dx, dy, dz = dirs[ray, 0], dirs[ray, 1], dirs[ray, 2]
        j = starts[ray]
        for k in range(_steps(ray, t_near, t_far, step)):
            t = t_near[ray] + (k + offsets[ray]) * step
            if t >= t_far[ray]:
                break
            px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
            if not _occupied(px, py, pz, bmin, bsize, occ, og):
                continue
            ts[j] = t
            points[j, 0], points[j, 1], points[j, 2] = px, py, pz
            inside[j] = _occupied(px, py, pz, rmin, rsize, rocc, rg)
            ray_of[j] = ray
            j += 1


def _grid_args(grid: OccupancyGrid) -> tuple:
    box = grid.box.numpy().astype(np.float32)
    return box[0], box[1] - box[0], np.ascontiguousarray(grid.occupied.reshape(-1).numpy()), grid.resolution


class Samples:
    """Packed samples of ``N`` rays (numpy): ray ``i``'s are ``starts[i]:starts[i + 1]``, front to back.

    ``t (S,)`` distance along the (unit) ray, ``points (S, 3)`` world, ``inside (S,)`` bool: in the
    dynamic region, ``ray_of (S,)`` the ray of each sample.
    """

    def __init__(self, starts, t, points, inside, ray_of):
        self.starts, self.t, self.points, self.inside, self.ray_of = starts, t, points, inside, ray_of

    def __len__(self) -> int:
        return len(self.t)


def march(origins: torch.Tensor, dirs: torch.Tensor, box: torch.Tensor, step: float, occupancy: OccupancyGrid,
          region: OccupancyGrid, jitter: bool = False) -> Samples:
    """Unit rays ``origins, dirs: (N, 3)`` through ``box (2, 3)`` in steps of ``step`` (scene units):
    the samples in occupied cells of ``occupancy`` (fused.py's march: step grid from the box entry,
    shifted by a random fraction of a step per ray with ``jitter``, else by half a step), each
    marked inside ``region`` or not."""
    t_near, t_far = ray_box(origins, dirs, box)
    offsets = torch.rand(len(origins)) if jitter else torch.full((len(origins),), 0.5)
    o = np.ascontiguousarray(origins.numpy(), np.float32)
    d = np.ascontiguousarray(dirs.numpy(), np.float32)
    tn, tf, off = (np.ascontiguousarray(a.numpy(), np.float32) for a in (t_near, t_far, offsets))
    occ = _grid_args(occupancy)
    counts = np.zeros(len(o), np.int64)
    _count(o, d, tn, tf, off, *occ, float(step), counts)
    starts = np.zeros(len(o) + 1, np.int64)
    np.cumsum(counts, out=starts[1:])
    n = int(starts[-1])
    ts, points = np.empty(n, np.float32), np.empty((n, 3), np.float32)
    inside, ray_of = np.empty(n, np.bool_), np.empty(n, np.int64)
    _fill(o, d, tn, tf, off, *occ, float(step), *_grid_args(region), starts, ts, points, inside, ray_of)
    return Samples(starts, ts, points, inside, ray_of)


# ---- 3. compositing given points -------------------------------------------------------------------


@njit(fastmath=True, cache=True)
def _ray(ray, starts, points, ts, inside, dirs, gain, density, color, r, degree, bmin, bsize, step, shift, thr,
         bg, out, used, grad_out, grad_density, grad_color, grad_points, grad_gain, backward):
    """Forward (``backward=False``: writes ``out[ray]`` and ``used[ray]``, the samples composited
    before the transmittance fell below ``thr``) or backward (the first ``used[ray]`` samples'
    gradients) of one ray."""
    corner_off = corner_offsets(r)
    no_index = np.empty(0, np.int32)  # the canonical grid is dense
    rows = np.empty(8, np.int64)
    w = np.empty(8, np.float32)
    basis = np.empty(4, np.float32)
    ncoef = (degree + 1) * (degree + 1)
    rgb = np.empty(3, np.float32)  # the grid's color (sigmoid)
    col = np.empty(3, np.float32)  # the sample's color: rgb times the gain inside the region
    coef = np.empty(12, np.float32)
    d_coef = np.empty(12, np.float32)
    g_corner = np.empty(8, np.float32)
    _basis(dirs[ray, 0], dirs[ray, 1], dirs[ray, 2], degree, basis)
    sx, sy, sz = (r - 1) / bsize[0], (r - 1) / bsize[1], (r - 1) / bsize[2]
    trans = 1.0
    acc = np.zeros(N_LINEAR, np.float32)
    end = starts[ray] + used[ray] if backward else starts[ray + 1]
    count = 0
    for j in range(starts[ray], end):
        if not backward and trans < thr:
            break
        px, py, pz = points[j, 0], points[j, 1], points[j, 2]
        base, fx, fy, fz = _corners(px, py, pz, bmin, bsize, r)
        _weights(fx, fy, fz, w)
        _rows(base, corner_off, no_index, rows)
        x = _lookup(density, color, rows, w, basis, ncoef, shift, coef, rgb)
        for ch in range(3):
            col[ch] = rgb[ch] * gain[ray, ch] if inside[j] else rgb[ch]
        sigma = softplus(x)
        alpha = 1.0 - math.exp(-sigma * step)
        weight = trans * alpha
        trans_next = trans * (1.0 - alpha)
        t = ts[j]
        acc[0] += weight * col[0]
        acc[1] += weight * col[1]
        acc[2] += weight * col[2]
        acc[3] += weight * t
        acc[4] += weight
        count += 1
        trans = trans_next
        if not backward:
            continue
        gr = grad_out[ray]
        d_raw = _d_raw(gr, out[ray], acc, col, t, x, trans_next, step, 0.0)
        for ch in range(3):
            g = gain[ray, ch] if inside[j] else 1.0
            d_logit = gr[ch] * weight * g * rgb[ch] * (1.0 - rgb[ch])
            if inside[j]:
                grad_gain[ray, ch] += gr[ch] * weight * rgb[ch]
            for k in range(ncoef):
                d_coef[ch * ncoef + k] = d_logit * basis[k]
        # grid gradients, and each corner's value of d loss / d (interpolated channels) for the point's
        for c in range(8):
            idx = base + corner_off[c]
            grad_density[idx] += w[c] * d_raw
            v = d_raw * density[idx]
            for k in range(3 * ncoef):
                grad_color[idx, k] += w[c] * d_coef[k]
                v += d_coef[k] * color[idx, k]
            g_corner[c] = v
        # d / d(fx, fy, fz) of the trilinear weights (corners dz fastest: c = 4a + 2b + c')
        gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
        dfx = (gy * (gz * (g_corner[4] - g_corner[0]) + fz * (g_corner[5] - g_corner[1]))
               + fy * (gz * (g_corner[6] - g_corner[2]) + fz * (g_corner[7] - g_corner[3])))
        dfy = (gx * (gz * (g_corner[2] - g_corner[0]) + fz * (g_corner[3] - g_corner[1]))
               + fx * (gz * (g_corner[6] - g_corner[4]) + fz * (g_corner[7] - g_corner[5])))
        dfz = (gx * (gy * (g_corner[1] - g_corner[0]) + fy * (g_corner[3] - g_corner[2]))
               + fx * (gy * (g_corner[5] - g_corner[4]) + fy * (g_corner[7] - g_corner[6])))
        # the grid clamps points into its box: no gradient across its faces
        ux, uy, uz = (px - bmin[0]) / bsize[0], (py - bmin[1]) / bsize[1], (pz - bmin[2]) / bsize[2]
        grad_points[j, 0] = dfx * sx if 0.0 <= ux <= 1.0 else 0.0
        grad_points[j, 1] = dfy * sy if 0.0 <= uy <= 1.0 else 0.0
        grad_points[j, 2] = dfz * sz if 0.0 <= uz <= 1.0 else 0.0
    if not backward:
        for ch in range(3):
            acc[ch] += trans * bg[ray, ch]
        for k in range(N_LINEAR):
            out[ray, k] = acc[k]
        used[ray] = count


@njit(parallel=True, cache=True)
def _forward(starts, points, ts, inside, dirs, gain, density, color, r, degree, bmin, bsize, step, shift, thr,
             bg, out, used):
    dummy_g = np.zeros((1, N_LINEAR), np.float32)
    dummy_d = np.zeros(1, np.float32)
    dummy_c = np.zeros((1, 1), np.float32)
    dummy_p = np.zeros((1, 3), np.float32)
    for ray in prange(len(starts) - 1):
        _ray(ray, starts, points, ts, inside, dirs, gain, density, color, r, degree, bmin, bsize, step, shift, thr,
             bg, out, used, dummy_g, dummy_d, dummy_c, dummy_p, dummy_p, False)


@njit(parallel=True, cache=True)
def _backward(starts, points, ts, inside, dirs, gain, density, color, r, degree, bmin, bsize, step, shift, thr,
              bg, out, used, grad_out, grad_density, grad_color, grad_points, grad_gain):
    """Rays split into one contiguous chunk per grid-gradient buffer (points and rays are each one
    ray's own: no conflicts)."""
    n_chunks = grad_density.shape[0]
    n = len(starts) - 1
    for chunk in prange(n_chunks):
        for ray in range(chunk * n // n_chunks, (chunk + 1) * n // n_chunks):
            _ray(ray, starts, points, ts, inside, dirs, gain, density, color, r, degree, bmin, bsize, step, shift,
                 thr, bg, out, used, grad_out, grad_density[chunk], grad_color[chunk], grad_points, grad_gain, True)


def _kernel_args(args, density, color, points, gain):
    s = args["samples"]
    return (s.starts, np.ascontiguousarray(points.detach().numpy(), np.float32), s.t, s.inside, args["dirs"],
            np.ascontiguousarray(gain.detach().numpy(), np.float32), density.detach().numpy().reshape(-1),
            color.detach().numpy(), args["r"], args["degree"], args["bmin"], args["bsize"], args["step"],
            args["shift"], args["thr"])


def _composite(args, density, color, points, gain, background) -> tuple[np.ndarray, np.ndarray]:
    n = len(args["samples"].starts) - 1
    out, used = np.zeros((n, N_LINEAR), np.float32), np.zeros(n, np.int64)
    bg = np.ascontiguousarray(background.detach().numpy(), np.float32)
    _forward(*_kernel_args(args, density, color, points, gain), bg, out, used)
    return out, used


class _PointsRender(torch.autograd.Function):
    """``(density (R^3, 1), color (R^3, C), points (S, 3) canonical, gain (N, 3), background (N, 3))``
    -> ``outputs (N, 5)`` (rgb, depth, opacity), ``used (N,)`` samples composited per ray."""

    @staticmethod
    def forward(ctx, density, color, points, gain, background, args):
        out, used = _composite(args, density, color, points, gain, background)
        ctx.args, ctx.out, ctx.used = args, out, used
        ctx.save_for_backward(density, color, points, gain)
        used = torch.from_numpy(used)
        ctx.mark_non_differentiable(used)
        return torch.from_numpy(out), used

    @staticmethod
    def backward(ctx, grad_out, _grad_used):
        density, color, points, gain = ctx.saved_tensors
        grad_d, grad_c = grid_grad_buffers(density, color)
        grad_p = np.zeros(tuple(points.shape), np.float32)
        grad_g = np.zeros(tuple(gain.shape), np.float32)
        gr = np.ascontiguousarray(grad_out.detach().numpy(), dtype=np.float32)
        _backward(*_kernel_args(ctx.args, density, color, points, gain), np.zeros((1, 3), np.float32), ctx.out,
                  ctx.used, gr, grad_d, grad_c, grad_p, grad_g)
        return (*sum_grid_grads(grad_d, grad_c, density), torch.from_numpy(grad_p), torch.from_numpy(grad_g),
                background_grad(grad_out, ctx.out), None)


# ---- the entry point -----------------------------------------------------------------------------------


def _displaced(field, samples: Samples, times: torch.Tensor, grad: bool) -> torch.Tensor:
    """Canonical points ``(S, 3)``: ``x + Δ(x, t)`` for the samples inside the region, ``x`` elsewhere.
    ``grad``: with a graph into Δ's parameters (:meth:`DeformationField.displace`), else without one,
    in batches of ``DISPLACE_BATCH`` samples."""
    points = torch.from_numpy(samples.points)
    inside = torch.from_numpy(np.flatnonzero(samples.inside))
    if len(inside) == 0:
        return points
    x, t = points[inside], times[torch.from_numpy(samples.ray_of)[inside]]
    if grad:
        delta = field.deformation.displace(x, t)
    else:
        with torch.no_grad():
            delta = torch.cat([field.deformation(x[a:a + DISPLACE_BATCH], t[a:a + DISPLACE_BATCH])
                               for a in range(0, len(x), DISPLACE_BATCH)])
    return points.index_add(0, inside, delta.to(points.dtype))


def render_rays_deformed(field, origins: torch.Tensor, dirs: torch.Tensor, times: torch.Tensor, step: float,
                         occupancy: OccupancyGrid | None = None, background: torch.Tensor | None = None,
                         jitter: bool = False, early_stop: float = 1e-3) -> dict[str, torch.Tensor]:
    """:func:`~vitrina.render.joint.render_rays_joint` of ``[PlacedField(field, occupancy)]``, fast.

    ``field``: a :class:`~vitrina.fields.deformation.DeformedField` (its canonical grid float32);
    unit rays ``origins, dirs: (N, 3)`` (world = object coordinates) at ``times: (N,)`` in [0, 1];
    ``step`` in scene units; ``occupancy``: where samples are taken (None: the whole box; with the
    field's ``only_region``, its region decides); ``background`` ``(3,)`` or per ray ``(N, 3)``
    (e.g. an environment map), differentiable. Returns ``rgb (N, 3)``, ``depth (N,)`` (opacity-
    weighted distance, scene units), ``opacity (N,)`` and ``samples_per_ray`` (composited samples,
    after early termination). Gradients reach the canonical grid's density and color, Δ's and the
    appearance gain's parameters, and the background.
    """
    canonical = field.canonical
    if canonical.density.dtype != torch.float32:
        raise TypeError(f"the fast dynamic renderer is float32 only (the canonical grid is {canonical.density.dtype}); "
                        "render_rays_joint takes any dtype")
    if field.only_region:
        occupancy = field.region.mask
    elif occupancy is None:
        occupancy = OccupancyGrid(field.box, 1)
    samples = march(origins, dirs, field.box, step, occupancy, field.region.mask, jitter)
    n = len(origins)
    if background is None:
        background = torch.zeros(3)
    background = background.expand(n, 3) if background.dim() == 1 else background
    gain = field.appearance(times) if field.appearance is not None else torch.ones(n, 3)
    box = canonical.box.numpy().astype(np.float32)
    args = {"samples": samples, "dirs": np.ascontiguousarray(dirs.numpy(), np.float32), "r": canonical.resolution,
            "degree": canonical.config.sh_degree, "bmin": box[0], "bsize": box[1] - box[0], "step": float(step),
            "shift": float(canonical.config.density_shift), "thr": float(early_stop)}
    grad = torch.is_grad_enabled()
    deform_grad = grad and any(p.requires_grad for p in field.deformation.parameters())
    canon = _displaced(field, samples, times, deform_grad)
    if grad:
        out, used = _PointsRender.apply(canonical.density, canonical.color, canon, gain, background, args)
    else:
        out, used = (torch.from_numpy(a) for a in _composite(args, canonical.density, canonical.color, canon, gain,
                                                             background))
    return {"rgb": out[:, :3], "depth": out[:, 3], "opacity": out[:, 4],
            "samples_per_ray": float(used.sum()) / max(n, 1)}


def render_image_deformed(field, cameras, i: int, time: float, step: float, occupancy: OccupancyGrid | None,
                          background, early_stop: float = 1e-3, chunk: int = 65536) -> dict[str, np.ndarray]:
    """Camera i at ``time`` in [0, 1] -> ``rgb (H, W, 3)`` in [0, 1], ``depth``, ``opacity (H, W)`` (as
    :func:`~vitrina.render.joint.render_image_joint` of the one object). ``background``: a ``(3,)``
    color or a function of unit ray directions ``(N, 3) -> (N, 3)``."""
    return image_from_rays(lambda o, d, bg: render_rays_deformed(field, o, d, torch.full((len(o),), float(time)), step,
                                                                 occupancy, bg, early_stop=early_stop),
                           cameras, i, background, chunk)
