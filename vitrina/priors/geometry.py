"""Geometric priors from the sparse SfM points (the paper's geometric initialisation and depth prior).

sparse points -> statistical outlier filter -> normals, consistently oriented -> Poisson surface
(open3d) -> trimmed to the well-supported part and to the points' bounds -> dense points sampled on
it, and per training view a prior depth map: the Poisson surface's depth (dense, less certain) and
the filtered points' own depths where the surface says they are visible (sparse, more certain).

Why Poisson: a few hundred to a few thousand SfM points leave most of the surface uncovered; a
watertight surface through them says where the rest of it probably is, so the field starts with
density there and rays get a depth target between the points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vitrina.cameras import Cameras


@dataclass
class GeometryPriorConfig:
    outlier_neighbours: int = 16  # statistical outlier filter: neighbours per point ...
    outlier_std_ratio: float = 2.0  # ... and how many std of the mean neighbour distance is an outlier
    normal_neighbours: int = 16
    poisson_depth: int = 8  # octree depth of the Poisson solve (8: ~6 s on 200k points here)
    trim_quantile: float = 0.1  # drop the Poisson vertices with the lowest point support (its density)
    bounds_margin: float = 0.05  # keep the surface inside the points' bounding box plus this fraction
    dense_points: int = 50_000  # points sampled on the surface for the initialisation
    min_points: int = 50  # fewer filtered points than this: no prior
    visibility_tolerance: float = 0.02  # a point is visible if no more than this (x box size) behind the surface


@dataclass
class GeometryPrior:
    """``points (P, 3)`` the filtered sparse points, ``colors (P, 3)`` uint8; ``vertices (V, 3)`` and
    ``triangles (F, 3)`` the trimmed Poisson surface; ``dense_points (Q, 3)`` / ``dense_colors (Q, 3)``
    uint8 sampled on it. World units throughout."""

    points: np.ndarray
    colors: np.ndarray
    vertices: np.ndarray
    triangles: np.ndarray
    dense_points: np.ndarray
    dense_colors: np.ndarray
    removed_outliers: int

    def summary(self) -> dict:
        return {"points": len(self.points), "removed_outliers": self.removed_outliers,
                "surface_triangles": len(self.triangles), "dense_points": len(self.dense_points)}


def build_geometry_prior(points: np.ndarray, colors: np.ndarray | None,
                         config: GeometryPriorConfig = GeometryPriorConfig()) -> GeometryPrior | None:
    """The prior of ``points (P, 3)`` (``colors (P, 3)`` uint8 or None), or None when too few points
    survive the outlier filter, or they make no surface."""
    import open3d as o3d  # heavy import (~1 s): only when priors are used

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    colors = np.full((len(points), 3), 128, np.uint8) if colors is None else np.asarray(colors, np.uint8)
    if len(points) < config.min_points:
        return None
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(colors.astype(np.float64) / 255.0)
    cloud, kept = cloud.remove_statistical_outlier(config.outlier_neighbours, config.outlier_std_ratio)
    kept = np.asarray(kept, dtype=np.int64)
    if len(kept) < config.min_points:
        return None
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(config.normal_neighbours))
    try:
        # Poisson needs consistently oriented normals; orienting towards one point broke surfaces
        # (docs/benchmarks.md, "Platform")
        cloud.orient_normals_consistent_tangent_plane(config.normal_neighbours)
        with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
            mesh, support = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=config.poisson_depth)
    except RuntimeError:  # degenerate clouds (e.g. nearly planar): qhull's "topology error" in the orientation
        return None
    support = np.asarray(support)
    mesh.remove_vertices_by_mask(support < np.quantile(support, config.trim_quantile))
    lo, hi = points[kept].min(0), points[kept].max(0)
    pad = config.bounds_margin * (hi - lo)
    mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(lo - pad, hi + pad))
    mesh.remove_unreferenced_vertices()
    if len(mesh.triangles) == 0:
        return None
    dense = mesh.sample_points_uniformly(config.dense_points)
    return GeometryPrior(
        points=points[kept], colors=colors[kept],
        vertices=np.asarray(mesh.vertices, dtype=np.float32), triangles=np.asarray(mesh.triangles, dtype=np.int32),
        dense_points=np.asarray(dense.points, dtype=np.float32),
        dense_colors=(np.asarray(dense.colors) * 255).round().clip(0, 255).astype(np.uint8),
        removed_outliers=len(points) - len(kept))


def prior_depths(prior: GeometryPrior, cameras: Cameras, frames, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Per view of ``frames``: ``(points, surface)``, each ``(N, H, W)`` float32 z-depth, 0 = unknown.

    ``surface`` is the prior surface's depth (open3d ray casting); ``points`` the filtered sparse
    points' depth (nearest per pixel), leaving out points more than ``tolerance`` (scene units)
    behind the surface, which that view cannot see. All views must have the same size.
    """
    import open3d as o3d

    frames = [int(i) for i in frames]
    h, w = int(cameras.height[frames[0]]), int(cameras.width[frames[0]])
    caster = o3d.t.geometry.RaycastingScene()
    caster.add_triangles(o3d.core.Tensor(prior.vertices), o3d.core.Tensor(prior.triangles.astype(np.uint32)))
    points, surface = np.zeros((2, len(frames), h, w), np.float32)
    for n, i in enumerate(frames):
        if (int(cameras.height[i]), int(cameras.width[i])) != (h, w):
            raise ValueError("prior_depths needs views of one size")
        origins, dirs = cameras.image_rays(i)  # dirs: one unit = one unit of z-depth
        rays = np.concatenate([origins, dirs], -1).reshape(-1, 6).astype(np.float32)
        t = caster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(h, w)
        surface[n] = np.where(np.isfinite(t), t, 0.0)
        uv, z = cameras.project(prior.points, i)
        col, row = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        col, row, z = col[inside], row[inside], z[inside]
        s = surface[n, row, col]
        visible = (s == 0) | (z <= s + tolerance)
        col, row, z = col[visible], row[visible], z[visible]
        order = np.argsort(-z)  # far first, so that the nearest point is written last
        points[n, row[order], col[order]] = z[order]
    return points, surface
