"""The fast path of :func:`vitrina.render.render_rays` for :class:`~vitrina.fields.grid.GridField`:
one Numba kernel marches each ray through the grid (occupancy skipping, trilinear lookups,
compositing, early termination, recording its samples) and a second one replays them (re-marching
rays with more samples than were recorded) to accumulate exact gradients.

Why hand-written: the PyTorch path materialises every sample, corner index and weight as tensors and
its backward is a scattered ``index_add`` (~90 ns a row here); fused per-ray loops touch each sample
once and keep the chain rule in registers. Tests hold it to the PyTorch path, values and gradients.

The gradient of one ray's outputs ``o = (rgb, depth, opacity)`` with respect to sample i's density is
``delta * (T_{i+1} v_i - (o - A_i))`` with ``v_i = (rgb_i, t_i, 1)`` and ``A_i`` the outputs
composited up to and including sample i (the classic Plenoxels identity), so the backward pass
needs only the forward outputs and one more front-to-back march. Mip-NeRF 360's distortion
``L = sum_ij w_i w_j |t_i - t_j| + sum_i w_i^2 delta / 3`` (a sixth output) has the same form:
``v_i = g_i = dL/dw_i`` (from the running sums of w and w t and the ray's depth and opacity) and, in
place of ``o - A_i``, ``sum_{k>i} g_k w_k``, which is 2L less its running sum (``sum_k g_k w_k = 2L``).
"""
from __future__ import annotations

import math

import numba
import numpy as np
import torch
from numba import njit, prange

from vitrina.fields.grid import SH_RATIO
from vitrina.render.sampling import OccupancyGrid, ray_box

N_LINEAR = 5  # the outputs that are sums of per-sample terms: rgb, depth, opacity
N_OUT = 6  # and Mip-NeRF 360's distortion
# samples per ray the forward records for the backward (36 bytes each; a 4096-ray batch: 19 MB);
# rays with more are re-marched
SAVED_SAMPLES = 128


@njit(inline="always", cache=True)
def corner_offsets(r):
    """Flat-index offsets of a voxel's 8 corners from its low corner in an r^3 grid, dz fastest."""
    return np.array([0, 1, r, r + 1, r * r, r * r + 1, r * r + r, r * r + r + 1])


@njit(inline="always", fastmath=True, cache=True)
def softplus(x):
    """Density from raw density: log(1 + e^x), linear past 20 (where the two agree in float32)."""
    return x if x > 20.0 else math.log1p(math.exp(x))


@njit(inline="always", fastmath=True, cache=True)
def _corners(px, py, pz, bmin, bsize, r):
    """Flat index of the low corner and the fractional position of a world point in an r^3 grid."""
    gx = min(max((px - bmin[0]) / bsize[0], 0.0), 1.0) * (r - 1)
    gy = min(max((py - bmin[1]) / bsize[1], 0.0), 1.0) * (r - 1)
    gz = min(max((pz - bmin[2]) / bsize[2], 0.0), 1.0) * (r - 1)
    ix, iy, iz = min(int(gx), r - 2), min(int(gy), r - 2), min(int(gz), r - 2)
    return (ix * r + iy) * r + iz, gx - ix, gy - iy, gz - iz


@njit(inline="always", cache=True)
def _occupied(px, py, pz, bmin, bsize, occ, g):
    fx, fy, fz = (px - bmin[0]) / bsize[0], (py - bmin[1]) / bsize[1], (pz - bmin[2]) / bsize[2]
    if fx < 0 or fy < 0 or fz < 0 or fx >= 1 or fy >= 1 or fz >= 1:
        return False
    return occ[(int(fx * g) * g + int(fy * g)) * g + int(fz * g)]


@njit(inline="always", fastmath=True, cache=True)
def _weights(fx, fy, fz, w):
    """Trilinear weights of the 8 corners, dz fastest (the order of fields.grid.trilinear)."""
    k = 0
    for a in range(2):
        wa = fx if a else 1.0 - fx
        for b in range(2):
            wb = fy if b else 1.0 - fy
            for c in range(2):
                w[k] = wa * wb * (fz if c else 1.0 - fz)
                k += 1


@njit(inline="always", fastmath=True, cache=True)
def _basis(dx, dy, dz, degree, basis):
    basis[0] = 1.0
    if degree == 1:
        basis[1] = -SH_RATIO * dy
        basis[2] = SH_RATIO * dz
        basis[3] = -SH_RATIO * dx


@njit(inline="always", cache=True)
def _rows(base, corner_off, index, rows):
    """The 8 corners' rows of density and color: their flat vertex indices, or through a sparse
    grid's ``index`` (an empty ``index``: the grid is dense)."""
    for c in range(8):
        rows[c] = base + corner_off[c]
    if index.shape[0]:
        for c in range(8):
            rows[c] = index[rows[c]]


@njit(inline="always", fastmath=True, cache=True)
def _lookup(density, color, rows, w, basis, ncoef, shift, coef, rgb):
    """One sample's trilinear lookup: returns its raw density plus ``shift`` (the softplus input) and
    writes its rgb (sigmoid of the SH-weighted color coefficients) into ``rgb``; ``coef``: scratch."""
    raw = 0.0
    for c in range(8):
        raw += w[c] * density[rows[c]]
    for j in range(3 * ncoef):
        coef[j] = 0.0
    for c in range(8):
        idx = rows[c]
        for j in range(3 * ncoef):
            coef[j] += w[c] * color[idx, j]
    for ch in range(3):
        logit = 0.0
        for j in range(ncoef):
            logit += basis[j] * coef[ch * ncoef + j]
        rgb[ch] = 1.0 / (1.0 + math.exp(-logit))
    return raw + shift


@njit(inline="always", fastmath=True, cache=True)
def _d_raw(gr, total, acc, rgb, t, x, trans_next, step, d_sigma_extra):
    """d loss / d (raw density) of one sample: ``gr`` the ray's output gradient, ``total`` its outputs,
    ``acc`` its outputs composited up to and including the sample, ``rgb`` the sample's color,
    ``t`` its distance, ``x`` its softplus input; ``d_sigma_extra``: more d loss / d sigma (the distortion's)."""
    # d loss / d sigma_i = delta * (T_{i+1} g.v_i - g.(total - A_i))
    gv = gr[0] * rgb[0] + gr[1] * rgb[1] + gr[2] * rgb[2] + gr[3] * t + gr[4]
    grest = 0.0
    for j in range(N_LINEAR):
        grest += gr[j] * (total[j] - acc[j])
    d_sigma = step * (trans_next * gv - grest) + d_sigma_extra
    return d_sigma / (1.0 + math.exp(-x))  # softplus' = sigmoid


@njit(inline="always", fastmath=True, cache=True)
def _distortion_term(t, weight, step, w_before, wt_before):
    """Sample i's share of the distortion (``w_before``, ``wt_before``: sum of w and w t before it)."""
    return 2.0 * weight * (t * w_before - wt_before) + weight * weight * step / 3.0


@njit(inline="always", fastmath=True, cache=True)
def _d_distortion(gr, total, acc, t, weight, trans_next, step, w_before, wt_before, half_g_acc):
    """d (gr[5] * distortion) / d sigma_i, and the running ``sum_k<=i g_k w_k / 2`` (``acc``: the linear
    outputs composited up to and including sample i, ``total`` the ray's)."""
    g = 2.0 * (t * w_before - wt_before + (total[3] - acc[3]) - t * (total[4] - acc[4])) + 2.0 / 3.0 * weight * step
    half_g_acc += 0.5 * g * weight
    return gr[5] * step * (trans_next * g - 2.0 * (total[5] - half_g_acc)), half_g_acc


@njit(fastmath=True, cache=True)
def _march(ray, origins, dirs, t_near, t_far, offsets, density, color, index, r, degree, bmin, bsize, occ, og,
           step, shift, thr, bg, out, grad_out, grad_density, grad_color, backward, saved_base, saved):
    """Forward (``backward=False``: writes ``out[ray]``) or backward (accumulates gradients) of one ray.

    The forward also records its first ``saved.shape[1]`` samples (corner index; fx, fy, fz, raw
    density, rgb, t) so that the backward can replay them (:func:`_replay`) instead of re-marching."""
    corner_off = corner_offsets(r)
    rows = np.empty(8, np.int64)
    w = np.empty(8, np.float32)
    basis = np.empty(4, np.float32)
    ncoef = (degree + 1) * (degree + 1)
    rgb = np.empty(3, np.float32)
    coef = np.empty(12, np.float32)
    ox, oy, oz = origins[ray, 0], origins[ray, 1], origins[ray, 2]
    dx, dy, dz = dirs[ray, 0], dirs[ray, 1], dirs[ray, 2]
    _basis(dx, dy, dz, degree, basis)
    tn, tf = t_near[ray], t_far[ray]
    n_steps = int(math.ceil((tf - tn) / step)) if tf > tn else 0
    trans = 1.0
    acc = np.zeros(N_OUT, np.float32)
    half_g = 0.0  # backward: the distortion's running sum_k g_k w_k / 2
    count = 0
    for k in range(n_steps):
        t = tn + (k + offsets[ray]) * step
        if t >= tf:
            break
        px, py, pz = ox + t * dx, oy + t * dy, oz + t * dz
        if not _occupied(px, py, pz, bmin, bsize, occ, og):
            continue
        if trans < thr:
            break
        base, fx, fy, fz = _corners(px, py, pz, bmin, bsize, r)
        _weights(fx, fy, fz, w)
        _rows(base, corner_off, index, rows)
        x = _lookup(density, color, rows, w, basis, ncoef, shift, coef, rgb)
        sigma = softplus(x)
        if not backward and count < saved.shape[1]:
            saved_base[ray, count] = base
            rec = saved[ray, count]
            rec[0], rec[1], rec[2], rec[3] = fx, fy, fz, x
            rec[4], rec[5], rec[6], rec[7] = rgb[0], rgb[1], rgb[2], t
        alpha = 1.0 - math.exp(-sigma * step)
        weight = trans * alpha
        trans_next = trans * (1.0 - alpha)
        count += 1
        w_before, wt_before = acc[4], acc[3]
        if not backward:
            acc[5] += _distortion_term(t, weight, step, w_before, wt_before)
        acc[0] += weight * rgb[0]
        acc[1] += weight * rgb[1]
        acc[2] += weight * rgb[2]
        acc[3] += weight * t
        acc[4] += weight
        if backward:
            half_g = _accumulate(grad_out[ray], out[ray], acc, rgb, t, x, weight, trans_next, step, w, rows, basis,
                                 ncoef, grad_density, grad_color, w_before, wt_before, half_g)
        trans = trans_next
    if not backward:
        for ch in range(3):
            acc[ch] += trans * bg[ray, ch]
        for j in range(N_OUT):
            out[ray, j] = acc[j]
    return count


@njit(inline="always", fastmath=True, cache=True)
def _accumulate(gr, total, acc, rgb, t, x, weight, trans_next, step, w, rows, basis, ncoef,
                grad_density, grad_color, w_before, wt_before, half_g):
    """Add one sample's share of the gradient (``acc``: outputs composited up to and including it);
    returns the distortion's running sum (see :func:`_d_distortion`)."""
    d_dist = 0.0
    if gr[5] != 0.0:
        d_dist, half_g = _d_distortion(gr, total, acc, t, weight, trans_next, step, w_before, wt_before, half_g)
    d_raw = _d_raw(gr, total, acc, rgb, t, x, trans_next, step, d_dist)
    for c in range(8):
        grad_density[rows[c]] += w[c] * d_raw
    for ch in range(3):
        d_logit = gr[ch] * weight * rgb[ch] * (1.0 - rgb[ch])
        for j in range(ncoef):
            d_coef = d_logit * basis[j]
            for c in range(8):
                grad_color[rows[c], ch * ncoef + j] += w[c] * d_coef
    return half_g


@njit(fastmath=True, cache=True)
def _replay(ray, dirs, index, r, degree, step, out, grad_out, grad_density, grad_color, count, saved_base, saved):
    """The backward of one ray from the samples its forward recorded: the same arithmetic as
    :func:`_march` without the march (empty-space steps, occupancy tests, 32 gathers per sample)."""
    corner_off = corner_offsets(r)
    rows = np.empty(8, np.int64)
    w = np.empty(8, np.float32)
    basis = np.empty(4, np.float32)
    ncoef = (degree + 1) * (degree + 1)
    rgb = np.empty(3, np.float32)
    _basis(dirs[ray, 0], dirs[ray, 1], dirs[ray, 2], degree, basis)
    trans = 1.0
    acc = np.zeros(N_OUT, np.float32)
    half_g = 0.0
    for k in range(count):
        rec = saved[ray, k]
        base, x, t = saved_base[ray, k], rec[3], rec[7]
        _weights(rec[0], rec[1], rec[2], w)
        _rows(base, corner_off, index, rows)
        rgb[0], rgb[1], rgb[2] = rec[4], rec[5], rec[6]
        sigma = softplus(x)
        alpha = 1.0 - math.exp(-sigma * step)
        weight = trans * alpha
        trans_next = trans * (1.0 - alpha)
        w_before, wt_before = acc[4], acc[3]
        acc[0] += weight * rgb[0]
        acc[1] += weight * rgb[1]
        acc[2] += weight * rgb[2]
        acc[3] += weight * t
        acc[4] += weight
        half_g = _accumulate(grad_out[ray], out[ray], acc, rgb, t, x, weight, trans_next, step, w, rows, basis,
                             ncoef, grad_density, grad_color, w_before, wt_before, half_g)
        trans = trans_next


@njit(parallel=True, cache=True)
def _forward(origins, dirs, t_near, t_far, offsets, density, color, index, r, degree, bmin, bsize, occ, og, step,
             shift, thr, bg, out, counts, saved_base, saved):
    dummy_g = np.zeros((1, N_OUT), np.float32)
    dummy_d = np.zeros(1, np.float32)
    dummy_c = np.zeros((1, 1), np.float32)
    for ray in prange(origins.shape[0]):
        counts[ray] = _march(ray, origins, dirs, t_near, t_far, offsets, density, color, index, r, degree, bmin,
                             bsize, occ, og, step, shift, thr, bg, out, dummy_g, dummy_d, dummy_c, False,
                             saved_base, saved)


@njit(parallel=True, cache=True)
def _backward(origins, dirs, t_near, t_far, offsets, density, color, index, r, degree, bmin, bsize, occ, og, step,
              shift, thr, bg, out, grad_out, grad_density, grad_color, counts, saved_base, saved):
    """Rays split into one contiguous chunk per buffer; each chunk accumulates into its own buffer.
    A ray whose samples were all recorded is replayed, a longer one re-marched."""
    n_chunks = grad_density.shape[0]
    n = origins.shape[0]
    for chunk in prange(n_chunks):
        for ray in range(chunk * n // n_chunks, (chunk + 1) * n // n_chunks):
            if counts[ray] <= saved.shape[1]:
                _replay(ray, dirs, index, r, degree, step, out, grad_out, grad_density[chunk], grad_color[chunk],
                        counts[ray], saved_base, saved)
            else:
                _march(ray, origins, dirs, t_near, t_far, offsets, density, color, index, r, degree, bmin, bsize, occ,
                       og, step, shift, thr, bg, out, grad_out, grad_density[chunk], grad_color[chunk], True,
                       saved_base, saved)


class _FusedRender(torch.autograd.Function):
    """``(density (R^3, 1), color (R^3, C), background (N, 3))`` -> ``outputs (N, 6)`` (rgb, depth,
    opacity, distortion), ``samples (N,)``. A sparse grid: ``(M + 1, C)`` rows and ``args["index"]``."""

    @staticmethod
    def forward(ctx, density, color, background, args):
        n = args["origins"].shape[0]
        out, counts = np.zeros((n, N_OUT), np.float32), np.zeros(n, np.int64)
        bg = np.ascontiguousarray(background.detach().numpy(), dtype=np.float32)
        capacity = args["capacity"]  # samples recorded per ray for the backward (0 when no gradient is wanted)
        saved_base, saved = np.empty((n, capacity), np.int64), np.empty((n, capacity, 8), np.float32)
        _forward(*_kernel_args(args, density, color), bg, out, counts, saved_base, saved)
        ctx.args, ctx.out, ctx.bg, ctx.counts, ctx.saved = args, out, bg, counts, (saved_base, saved)
        ctx.save_for_backward(density, color)
        counts = torch.from_numpy(counts)
        ctx.mark_non_differentiable(counts)
        return torch.from_numpy(out), counts

    @staticmethod
    def backward(ctx, grad_out, _grad_counts):
        density, color = ctx.saved_tensors
        buffers = ctx.args["gradient_buffers"]
        grad_d, grad_c = grid_grad_buffers(density, color) if buffers is None else buffers.take(density, color)
        gr = np.ascontiguousarray(grad_out.detach().numpy(), dtype=np.float32)
        _backward(*_kernel_args(ctx.args, density, color), ctx.bg, ctx.out, gr, grad_d, grad_c, ctx.counts,
                  *ctx.saved)
        grads = sum_grid_grads(grad_d, grad_c, density, clear=buffers is not None)
        if len(ctx.args["index"]):  # a sparse grid's row 0 is the empty vertex, a constant
            grads[0][0] = 0.0
            grads[1][0] = 0.0
        if buffers is not None:
            buffers.dirty = False
        return (*grads, background_grad(grad_out, ctx.out), None)


def grid_grad_buffers(density: torch.Tensor, color: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Zeroed per-thread gradient buffers of a grid, ``(threads, R^3)`` and ``(threads, R^3, C)``: each
    backward chunk of rays accumulates into its own, so no two threads add into the same voxel."""
    n_chunks = numba.get_num_threads()
    return (np.zeros((n_chunks, density.shape[0]), np.float32),
            np.zeros((n_chunks,) + tuple(color.shape), np.float32))


class GradientBuffers:
    """The buffers of :func:`grid_grad_buffers` kept from one backward to the next (a trainer holds one;
    it reallocates when the grid grows). Allocating and faulting in threads x R^3 x C fresh floats every
    step cost ~10 of a 160^3 step's ~100 ms on lego-20. The gradients a backward returns are views of
    the first thread's buffer, valid until the next backward that takes these buffers: drop them first
    (``zero_grad(set_to_none=True)``), and never accumulate two such backwards into one ``.grad``."""

    def __init__(self):
        self.density = self.color = None
        self.dirty = False  # a backward took them and did not finish: every thread's buffer needs zeroing

    def take(self, density: torch.Tensor, color: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        threads = numba.get_num_threads()
        if (self.density is None or self.density.shape != (threads, density.shape[0])
                or self.color.shape != (threads,) + tuple(color.shape)):
            self.density, self.color = grid_grad_buffers(density, color)
        elif self.dirty:
            self.density.fill(0.0)
            self.color.fill(0.0)
        else:  # the others were cleared when summed into the first; it holds the last gradient
            self.density[0].fill(0.0)
            self.color[0].fill(0.0)
        self.dirty = True
        return self.density, self.color


@njit(parallel=True, cache=True)
def _sum_into_first(grad, clear):
    """``grad (T, n)``: row 0 += the other rows (which become 0 when ``clear``)."""
    for i in prange(grad.shape[1]):
        total = grad[0, i]
        for t in range(1, grad.shape[0]):
            total += grad[t, i]
            if clear:
                grad[t, i] = 0.0
        grad[0, i] = total


def sum_grid_grads(grad_d: np.ndarray, grad_c: np.ndarray, density: torch.Tensor,
                   clear: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The buffers of :func:`grid_grad_buffers` summed into the first thread's (the others zeroed with
    ``clear``): the gradients of density (shaped like it) and color."""
    if grad_d.shape[0] > 1:
        _sum_into_first(grad_d, clear)
        _sum_into_first(grad_c.reshape(grad_c.shape[0], -1), clear)
    return torch.from_numpy(grad_d[0]).view_as(density), torch.from_numpy(grad_c[0])


def background_grad(grad_out: torch.Tensor, out: np.ndarray) -> torch.Tensor:
    """The background shows through what the ray leaves: d rgb / d background = 1 - opacity (``out[:, 4]``)."""
    return grad_out[:, :3] * (1.0 - torch.from_numpy(out[:, 4:5]))


def _kernel_args(args, density, color):
    return (args["origins"], args["dirs"], args["t_near"], args["t_far"], args["offsets"],
            density.detach().numpy().reshape(-1), color.detach().numpy(), args["index"], args["r"], args["degree"],
            args["bmin"], args["bsize"], args["occ"], args["g"], args["step"], args["shift"], args["thr"])


def render_rays_fused(field, origins: torch.Tensor, dirs: torch.Tensor, step: float,
                      occupancy: OccupancyGrid | None = None, background: torch.Tensor | None = None,
                      jitter: bool = False, early_stop: float = 1e-3,
                      gradient_buffers: GradientBuffers | None = None) -> dict[str, torch.Tensor]:
    """Same contract as :func:`vitrina.render.render_rays` (CPU tensors, float32, unit ``dirs``).
    ``gradient_buffers``: reuse these for the grid's gradient (see :class:`GradientBuffers`).

    ``background`` is ``(3,)`` or per ray ``(N, 3)`` (e.g. an environment map looked up by direction);
    gradients flow into it when it requires them.
    """
    world = None
    if field.ndc is not None:  # a forward-facing capture's field lives in NDC
        world = origins, dirs
        origins, dirs = field.ndc.rays(origins, dirs)
    t_near, t_far = ray_box(origins, dirs, field.box)
    offsets = torch.rand(len(origins)) if jitter else torch.full((len(origins),), 0.5)
    occ = occupancy if occupancy is not None else OccupancyGrid(field.box, 1)
    box = field.box.numpy().astype(np.float32)
    args = {
        "origins": np.ascontiguousarray(origins.numpy(), np.float32),
        "dirs": np.ascontiguousarray(dirs.numpy(), np.float32),
        "t_near": t_near.numpy().astype(np.float32), "t_far": t_far.numpy().astype(np.float32),
        "offsets": offsets.numpy().astype(np.float32), "r": field.resolution,
        "index": field.index.numpy() if field.sparse else np.empty(0, np.int32), "degree": field.config.sh_degree,
        "bmin": box[0], "bsize": box[1] - box[0], "occ": occ.occupied.reshape(-1).numpy(),
        "g": occ.resolution, "step": float(step), "shift": float(field.config.density_shift),
        "thr": float(early_stop), "gradient_buffers": gradient_buffers,
        "capacity": SAVED_SAMPLES if torch.is_grad_enabled() and (field.density.requires_grad or
                                                                   field.color.requires_grad) else 0,
    }
    if background is None:
        background = torch.zeros(3)
    background = background.expand(len(origins), 3) if background.dim() == 1 else background
    out, counts = _FusedRender.apply(field.density, field.color, background, args)
    depth = out[:, 3] if world is None else field.ndc.world_depth(*world, (origins, dirs), out[:, 3], out[:, 4])
    return {"rgb": out[:, :3], "depth": depth, "opacity": out[:, 4], "distortion": out[:, 5],
            "samples_per_ray": float(counts.float().mean()) if len(counts) else 0.0}
