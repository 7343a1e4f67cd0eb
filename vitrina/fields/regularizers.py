"""Regularisers of the grid field that add their gradient straight into ``.grad`` (no autograd graph:
an autograd TV over a random voxel subset allocates dense full-grid gradients for every term)."""
from __future__ import annotations

import numpy as np
import torch
from numba import njit


@njit(inline="always", fastmath=True, cache=True)
def _tv_pair(grid, grad, i, j, scale):
    """The squared difference of rows i and j over all channels; adds its gradient times ``scale``."""
    loss = 0.0
    for ch in range(grid.shape[1]):
        diff = grid[j, ch] - grid[i, ch]
        loss += diff * diff
        grad[i, ch] -= 2.0 * scale * diff
        grad[j, ch] += 2.0 * scale * diff
    return loss


@njit(fastmath=True, cache=True)
def _tv(grid, grad, r, voxels, weight):
    """Mean over ``voxels`` of the squared differences to the +x, +y, +z neighbours, times ``weight``."""
    loss = 0.0
    scale = weight / voxels.shape[0]
    for k in range(voxels.shape[0]):
        i = voxels[k]
        for off in (r * r, r, 1):
            loss += _tv_pair(grid, grad, i, i + off, scale)
    return loss * scale


@njit(fastmath=True, cache=True)
def _tv_sparse(grid, grad, r, index, vertices, rows, scale):
    """:func:`_tv` of a sparse grid on its ``rows`` (``vertices``: each row's flat vertex): rows on a
    far face of the grid (not a voxel's low corner) add nothing, nor pairs with an unallocated neighbour
    (row 0, the constant empty vertex)."""
    loss = 0.0
    for k in range(rows.shape[0]):
        a = rows[k]
        v = vertices[a - 1]
        if v // (r * r) == r - 1 or (v // r) % r == r - 1 or v % r == r - 1:
            continue
        for off in (r * r, r, 1):
            b = index[v + off]
            if b != 0:
                loss += _tv_pair(grid, grad, a, b, scale)
    return loss * scale


TV_BLOCK = 16  # voxels along z per sampled block


def _uniform_blocks(lo: int, hi: int, size: int, count: int, generator) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` random runs of ``size`` consecutive integers, ``(count, size)``, and the mask of those
    inside ``lo..hi`` (the rest to drop): runs may start before lo and end past hi, so that every integer
    in lo..hi is covered by exactly ``size`` of the possible starts, i.e. uniformly, like single draws."""
    values = torch.randint(lo + 1 - size, hi + 1, (count, 1), generator=generator) + torch.arange(size)
    return values, (values >= lo) & (values <= hi)


def add_tv_grad(param: torch.nn.Parameter, resolution: int, n_voxels: int, weight: float,
                generator: torch.Generator | None = None, index: torch.Tensor | None = None,
                vertices: torch.Tensor | None = None) -> float:
    """Total variation of ``param: (R^3, C)`` on ``n_voxels`` random voxels; adds ``d(weight * tv)``
    to ``param.grad`` and returns the weighted loss (for logging).

    A sparse grid (``param (M + 1, C)`` rows, ``index (R^3,)`` int32, ``vertices (M,)`` the flat vertex
    of rows 1..M): the voxels are drawn from the allocated ones only and weighted M / (R-1)^3 each, so
    the expectation is the dense grid's TV without the pairs that reach an unallocated vertex.

    The voxels come in random blocks of ``TV_BLOCK`` consecutive ones along z (the fastest axis): the
    same expectation as single random voxels, and a block's neighbours share cache lines, so the
    random reads that made up the whole cost drop ~10x (lego-20 at 160^3: 11 ms of an 87 ms step)."""
    if weight == 0 or n_voxels == 0:
        return 0.0
    r = resolution
    if param.grad is None:
        param.grad = torch.zeros_like(param)
    if index is not None:
        m = len(vertices)
        b = min(TV_BLOCK, m)
        blocks = max(1, n_voxels // b)
        # blocks of consecutive rows (mostly consecutive z of a column), uniform over rows 1..m
        rows, inside = _uniform_blocks(1, m, b, blocks, generator)
        rows = rows[inside].numpy().astype(np.int64)
        scale = weight * m / (r - 1) ** 3 / max(len(rows), 1)
        return float(_tv_sparse(param.detach().numpy(), param.grad.numpy(), r, index.numpy(),
                                vertices.numpy(), rows, scale))
    b = min(TV_BLOCK, r - 1)
    blocks = max(1, n_voxels // b)
    ij = torch.randint(0, r - 1, (blocks, 2), generator=generator)  # all +1 neighbours exist
    z, inside = _uniform_blocks(0, r - 2, b, blocks, generator)
    voxels = ((ij[:, :1] * r + ij[:, 1:]) * r + z)[inside].numpy()
    return float(_tv(param.detach().numpy(), param.grad.numpy(), r, voxels.astype(np.int64), weight))
