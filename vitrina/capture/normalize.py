"""Scene normalisation: the product at the origin, the region of interest in the unit box, +z up.

SfM's world frame is arbitrary (first image pair, arbitrary scale). vitrina's scenes put what the
cameras look at at the origin, scale it so that region fits ``[-1, 1]^3`` and point +z along the
cameras' mean up direction (a phone is held upright). The similarity is kept, so anything computed
in the normalised scene maps back to the SfM frame with its inverse.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vitrina.cameras import Cameras
from vitrina.sfm.reconstruct import SparseModel
from vitrina.datasets.scene import Scene, focus_point

MIN_POINTS_PER_CAMERA = 5  # fewer visible points give no usable depth for that camera's look-at point
ALONG_AXIS_WEIGHT = 0.05  # see look_at_center: a weak pull along each axis, a strong one across it
EXTENT_PERCENTILE = 98  # the region's half-size ignores the farthest 2% of its points (SfM outliers)
MARGIN = 1.1  # and is padded by 10%, so what stands at the region's edge stays inside the box


@dataclass
class Normalization:
    """``x_scene = matrix @ x_sfm`` (homogeneous): ``matrix = [s R | -s R c]``.

    ``center (3,)`` is the look-at point and ``up (3,)`` the cameras' mean up, both in the SfM frame;
    ``scale`` is ``s`` (scene units per SfM unit), ``rotation`` is ``R`` (3, 3).
    """

    matrix: np.ndarray
    center: np.ndarray
    up: np.ndarray
    scale: float
    rotation: np.ndarray

    def points(self, xyz: np.ndarray) -> np.ndarray:
        """SfM-frame points ``(P, 3)`` -> normalised scene."""
        return xyz @ self.matrix[:3, :3].T + self.matrix[:3, 3]

    def c2w(self, c2w: np.ndarray) -> np.ndarray:
        """SfM-frame camera-to-world ``(N, 4, 4)`` -> normalised scene (rotations stay orthonormal)."""
        out = np.array(c2w, dtype=np.float64)
        out[:, :3, :3] = self.rotation @ out[:, :3, :3]
        out[:, :3, 3] = self.points(out[:, :3, 3])
        return out

    def as_dict(self) -> dict:
        return {"scene_from_sfm": self.matrix.tolist(), "scale": self.scale, "center_sfm": self.center.tolist(),
                "up_sfm": self.up.tolist()}


def look_at_points(cameras: Cameras, model: SparseModel, reliable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each camera with enough reliable points: the point on its optical axis at the median depth
    of what it sees -> ``(M, 3)`` points and the ``(M,)`` indices of those cameras."""
    out, used = [], []
    for i in range(len(cameras)):
        idx = model.observations[i]
        idx = idx[reliable[idx]]
        if len(idx) < MIN_POINTS_PER_CAMERA:
            continue
        _, z = cameras.project(model.points[idx], i)
        z = z[z > 0]
        if len(z) < MIN_POINTS_PER_CAMERA:
            continue
        forward = -cameras.c2w[i, :3, 2]  # OpenGL cameras look down -z
        out.append(cameras.c2w[i, :3, 3] + np.median(z) * forward / np.linalg.norm(forward))
        used.append(i)
    return np.array(out).reshape(-1, 3), np.array(used, dtype=np.int64)


def look_at_center(cameras: Cameras, targets: np.ndarray, used: np.ndarray, iterations: int = 5) -> np.ndarray:
    """The point the cameras aim at, ``(3,)``: robust least squares over the cameras ``used``.

    Each camera pulls the point towards its optical axis (weight 1 across the axis) and, weakly
    (``ALONG_AXIS_WEIGHT``), towards its look-at point ``targets`` along it. Around an object the
    axes cross and fix the point (the median depth would overshoot to the background behind it); in a
    forward-facing capture they are near parallel and the look-at depths fix it. Iteratively
    reweighted (Cauchy), so a few cameras aimed elsewhere barely move it.
    """
    axes = -cameras.c2w[used, :3, 2]
    axes = axes / np.linalg.norm(axes, axis=1, keepdims=True)
    along = axes[:, :, None] * axes[:, None, :]
    across = np.eye(3)[None] - along
    metric = across + ALONG_AXIS_WEIGHT * along  # (M, 3, 3)
    weights = np.ones(len(used))
    floor = 0.01 * np.median(np.linalg.norm(cameras.centers[used] - targets, axis=1)) + 1e-12
    for _ in range(iterations):
        a = np.einsum("m,mij->ij", weights, metric)
        b = np.einsum("m,mij,mj->i", weights, metric, targets)
        center = np.linalg.solve(a, b)
        miss = np.linalg.norm(np.einsum("mij,mj->mi", across, center - targets), axis=1)
        scale = max(np.median(miss), floor)
        weights = 1.0 / (1.0 + (miss / (2.0 * scale)) ** 2)
    return center


def compute_normalization(cameras: Cameras, model: SparseModel, reliable: np.ndarray) -> Normalization:
    """The similarity that normalises an SfM scene (see the module docstring).

    - centre: where the optical axes meet, with the look-at depths as a weak tie along the axes
      (:func:`look_at_center`).
    - up: the mean of the cameras' up vectors, rotated onto +z (the smallest such rotation).
    - scale: the region of interest is what a camera sees around the centre: the points within the
      half-width of the median view at the median look-at distance. Its 98th-percentile extent along
      any axis, padded by ``MARGIN``, becomes 1. Without enough points the half-width itself is used.
    """
    targets, used = look_at_points(cameras, model, reliable)
    if len(used) >= 2:
        center = look_at_center(cameras, targets, used)
    else:  # almost no points: the optical axes' nearest point alone
        center = focus_point(cameras)
    up = cameras.c2w[:, :3, 1].mean(axis=0)
    up = up / np.linalg.norm(up)
    rotation = Rotation.align_vectors([[0.0, 0.0, 1.0]], [up])[0].as_matrix()

    distance = np.median(np.linalg.norm(cameras.centers - center, axis=1))
    half_fov = np.median(np.maximum(cameras.width / (2 * cameras.fx), cameras.height / (2 * cameras.fy)))
    view_radius = distance * half_fov
    local = (model.points[reliable] - center) @ rotation.T
    near = local[np.linalg.norm(local, axis=1) <= view_radius]
    extent = np.percentile(np.abs(near), EXTENT_PERCENTILE, axis=0).max() if len(near) >= 20 else view_radius
    scale = 1.0 / max(MARGIN * extent, 1e-9)
    matrix = np.eye(4)
    matrix[:3, :3] = scale * rotation
    matrix[:3, 3] = -scale * rotation @ center
    return Normalization(matrix=matrix, center=center, up=up, scale=float(scale), rotation=rotation)


def normalize_scene(scene: Scene, model: SparseModel, norm: Normalization) -> tuple[Scene, SparseModel]:
    """``scene`` and its ``model`` in the normalised frame; the scene box becomes ``[-1, 1]^3``."""
    cams = scene.cameras
    cameras = Cameras(norm.c2w(cams.c2w), cams.fx, cams.fy, cams.cx, cams.cy, cams.width, cams.height,
                      cams.distortion)
    points = norm.points(model.points)
    out_model = dataclasses.replace(model, points=points)
    out = dataclasses.replace(scene, cameras=cameras, points=points, point_colors=model.colors,
                              scene_box=np.array([[-1.0] * 3, [1.0] * 3]),
                              metadata=dict(scene.metadata) | {"normalization": norm.as_dict()})
    return out, out_model
