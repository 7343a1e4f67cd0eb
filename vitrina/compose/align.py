"""Marker alignment: corresponding 3-D points (or 2-D clicks in two views, triangulated) of the
dynamic capture and the static scene -> the similarity that places the dynamic object, by Umeyama's
least squares inside RANSAC (scikit-image's ``SimilarityTransform`` and ``ransac``), and its error
re-projected into the static scene's cameras in pixels (the paper reports < 1 px)."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from skimage.measure import ransac
from skimage.transform import SimilarityTransform

from vitrina.cameras import Cameras
from vitrina.errors import VitrinaError


@dataclass
class Similarity:
    """``world = scale * rotation @ x + translation``."""

    scale: float
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.translation

    def as_dict(self) -> dict:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(), "translation": self.translation.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Similarity":
        return cls(float(d["scale"]), np.asarray(d["rotation"], np.float64), np.asarray(d["translation"], np.float64))


def fit_similarity(source: np.ndarray, target: np.ndarray, threshold: float | None = None,
                   trials: int = 500, seed: int = 0) -> tuple[Similarity, np.ndarray]:
    """``target ≈ s R source + t`` from ``(N, 3)`` correspondences, N >= 4 (3 define it, the 4th checks it).

    RANSAC draws 3 pairs, fits by Umeyama, and keeps the largest set within ``threshold`` (default
    1% of the target points' extent); the result is refitted on that set. Returns the similarity and
    the bool inlier mask ``(N,)``.
    """
    src, dst = np.asarray(source, np.float64), np.asarray(target, np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise VitrinaError(f"markers: need two lists of 3-D points of the same length, got {src.shape} and {dst.shape}")
    if len(src) < 4:
        raise VitrinaError(f"markers: {len(src)} pairs given, at least 4 are needed (3 fix the transform, more check it)")
    extent = float(np.ptp(dst, axis=0).max())
    if extent <= 0:
        raise VitrinaError("markers: the static scene's points all coincide")
    threshold = 0.01 * extent if threshold is None else threshold
    model, inliers = ransac((src, dst), SimilarityTransform, min_samples=3, residual_threshold=threshold,
                            max_trials=trials, rng=seed)
    if model is None or inliers is None or inliers.sum() < 3:
        raise VitrinaError("markers: no 3 pairs agree on one similarity; check that the points correspond")
    m = model.params
    scale = float(np.cbrt(np.linalg.det(m[:3, :3])))
    return Similarity(scale, m[:3, :3] / scale, m[:3, 3].copy()), inliers


def triangulate(cameras: Cameras, views: tuple[int, int], uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """3-D points ``(N, 3)`` from pixel clicks ``(N, 2)`` in two views (linear DLT, OpenCV)."""
    import cv2

    def projection(i):
        return cameras.K(i) @ cameras.w2c_cv(i)[:3]

    a, b = (np.asarray(uv, np.float64).reshape(-1, 2) for uv in (uv_a, uv_b))
    if len(a) != len(b):
        raise VitrinaError(f"markers: {len(a)} clicks in one view and {len(b)} in the other")
    homogeneous = cv2.triangulatePoints(projection(views[0]), projection(views[1]), a.T, b.T)
    return (homogeneous[:3] / homogeneous[3]).T


def reprojection_error(cameras: Cameras, placed: np.ndarray, reference: np.ndarray,
                       reference_uv: dict[int, np.ndarray] | None = None) -> dict:
    """Pixel distance between the placed dynamic markers and the static ones, in every camera that
    sees a marker (in front, inside the image); against the clicked pixels where they are given
    (``reference_uv``: view -> ``(N, 2)``). Returns mean, max and the number of measurements."""
    errors = []
    for i in range(len(cameras)):
        uv_placed, z_placed = cameras.project(placed, i)
        if reference_uv is not None and i in reference_uv:
            uv_ref, z_ref = np.asarray(reference_uv[i], np.float64), np.ones(len(placed))
        else:
            uv_ref, z_ref = cameras.project(reference, i)
        w, h = float(cameras.width[i]), float(cameras.height[i])
        seen = (z_placed > 0) & (z_ref > 0) & (uv_ref[:, 0] >= 0) & (uv_ref[:, 0] < w) & (uv_ref[:, 1] >= 0) & (uv_ref[:, 1] < h)
        errors.extend(np.linalg.norm(uv_placed[seen] - uv_ref[seen], axis=1).tolist())
    if not errors:
        raise VitrinaError("markers: no static camera sees the markers; check they lie in the scene")
    return {"mean_px": float(np.mean(errors)), "max_px": float(np.max(errors)), "measurements": len(errors)}
