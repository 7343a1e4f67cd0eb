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


def add_tv_grad(param: torch.nn.Parameter, resolution: int, n_voxels: int, weight: float,
                generator: torch.Generator | None = None) -> float:
    """Total variation of ``param: (R^3, C)`` on ``n_voxels`` random voxels; adds ``d(weight * tv)``
    to ``param.grad`` and returns the weighted loss (for logging)."""
    if weight == 0 or n_voxels == 0:
        return 0.0
    r = resolution
    ijk = torch.randint(0, r - 1, (n_voxels, 3), generator=generator)  # all +1 neighbours exist
    voxels = ((ijk[:, 0] * r + ijk[:, 1]) * r + ijk[:, 2]).numpy()
    if param.grad is None:
        param.grad = torch.zeros_like(param)
    return float(_tv(param.detach().numpy(), param.grad.numpy(), r, voxels.astype(np.int64), weight))
