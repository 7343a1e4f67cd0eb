"""Sparse depth per view from SfM points: a scene's ``depth/`` maps (docs/architecture.md)."""
from __future__ import annotations

import numpy as np

from vitrina.cameras import Cameras
from vitrina.sfm.reconstruct import SparseModel


def sparse_depth(cameras: Cameras, model: SparseModel, min_track: int = 3, max_error: float = 2.0) -> np.ndarray:
    """``(N, H, W)`` float32 z-depth in scene units, 0 where unknown.

    Each frame gets the points it observed itself (its SfM track, so no occlusion test is needed)
    that pass :meth:`SparseModel.reliable`, projected with its camera into the pixel they fall in;
    where two points share a pixel the nearer wins. All cameras must have the same size.
    """
    if len(set(zip(cameras.width.tolist(), cameras.height.tolist()))) > 1:
        raise ValueError("sparse_depth needs cameras of one size")
    n, h, w = len(cameras), int(cameras.height[0]), int(cameras.width[0])
    keep = model.reliable(min_track, max_error)
    depth = np.zeros((n, h, w), dtype=np.float32)
    for i in range(n):
        idx = model.observations[i]
        idx = idx[keep[idx]]
        if not len(idx):
            continue
        uv, z = cameras.project(model.points[idx], i)
        col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        col, row, z = col[inside], row[inside], z[inside]
        order = np.argsort(-z)  # far first, so that the nearest point is written last
        depth[i, row[order], col[order]] = z[order]
    return depth
