"""Regularisers of the grid field that add their gradient straight into ``.grad`` (no autograd graph:
an autograd TV over a random voxel subset allocates dense full-grid gradients for every term)."""
from __future__ import annotations

import numpy as np
import torch
from numba import njit


@njit(fastmath=True, cache=True)
def _tv(grid, grad, r, voxels, weight):
    """Mean over ``voxels`` of the squared differences to the +x, +y, +z neighbours, times ``weight``."""
    loss = 0.0
    scale = weight / voxels.shape[0]
    c = grid.shape[1]
    for k in range(voxels.shape[0]):
        i = voxels[k]
        for off in (r * r, r, 1):
            j = i + off
            for ch in range(c):
                diff = grid[j, ch] - grid[i, ch]
                loss += diff * diff
                grad[i, ch] -= 2.0 * scale * diff
                grad[j, ch] += 2.0 * scale * diff
    return loss * scale


TV_BLOCK = 16  # voxels along z per sampled block


def add_tv_grad(param: torch.nn.Parameter, resolution: int, n_voxels: int, weight: float,
                generator: torch.Generator | None = None) -> float:
    """Total variation of ``param: (R^3, C)`` on ``n_voxels`` random voxels; adds ``d(weight * tv)``
    to ``param.grad`` and returns the weighted loss (for logging).

    The voxels come in random blocks of ``TV_BLOCK`` consecutive ones along z (the fastest axis): the
    same expectation as single random voxels, and a block's neighbours share cache lines, so the
    random reads that made up the whole cost drop ~10x (lego-20 at 160^3: 11 ms of an 87 ms step)."""
    if weight == 0 or n_voxels == 0:
        return 0.0
    r = resolution
    b = min(TV_BLOCK, r - 1)
    blocks = max(1, n_voxels // b)
    ij = torch.randint(0, r - 1, (blocks, 2), generator=generator)  # all +1 neighbours exist
    # blocks may start before 0 and end past r - 2 (the part outside is dropped), so that every z is
    # covered by exactly b of the possible starts: uniform, like single voxels
    z = torch.randint(1 - b, r - 1, (blocks, 1), generator=generator) + torch.arange(b)
    inside = (z >= 0) & (z <= r - 2)
    voxels = ((ij[:, :1] * r + ij[:, 1:]) * r + z)[inside].numpy()
    if param.grad is None:
        param.grad = torch.zeros_like(param)
    return float(_tv(param.detach().numpy(), param.grad.numpy(), r, voxels.astype(np.int64), weight))
