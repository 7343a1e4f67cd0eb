"""Pinhole / radial-tangential camera model, projection and ray generation.

Conventions (everywhere inside vitrina):
- Poses are camera-to-world 4x4 matrices in the OpenGL convention: camera x right, y up, the camera
  looks down its -z axis (as nerfstudio and Blender). COLMAP/OpenCV poses (x right, y down, z forward)
  are converted at the reader.
- Pixel coordinates: (u, v) in pixels, origin at the top-left corner of the top-left pixel, so the
  centre of pixel (i, j) is (j + 0.5, i + 0.5).
- Distortion follows nerfstudio's ``distortion_params`` order ``[k1, k2, k3, k4, p1, p2]`` with the
  OpenCV radial-tangential model (k4 is kept for the file format and must be 0).
- "Depth" means z-depth: distance along the camera's viewing axis, in scene units.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vitrina.errors import DatasetError

# Flip between OpenCV (x right, y down, z forward) and OpenGL (x right, y up, z back) camera axes.
CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


def _as_array(value, n: int, what: str, dtype=np.float64, shape: tuple = ()) -> np.ndarray:
    """``value`` as ``(n, *shape)`` numbers (a single number is repeated), or a :class:`DatasetError`."""
    try:
        with np.errstate(invalid="ignore"):
            arr = np.asarray(value, dtype=dtype)
        if arr.ndim == 0 and not shape:
            arr = np.full(n, arr, dtype=dtype)
        return arr.reshape(n, *shape)
    except (TypeError, ValueError):
        raise DatasetError(f"cameras: {what} must be {n or 'N'} x {' x '.join(map(str, shape)) or '1'} numbers, "
                           f"got {_describe(value)}") from None


def _describe(value) -> str:
    if isinstance(value, str):
        return repr(value[:40])
    try:
        return f"shape {np.shape(value)}"
    except ValueError:
        return "a ragged list"


@dataclass
class Cameras:
    """N cameras. ``c2w: (N, 4, 4)`` OpenGL camera-to-world; intrinsics in pixels, ``(N,)`` each."""

    c2w: np.ndarray
    fx: np.ndarray
    fy: np.ndarray
    cx: np.ndarray
    cy: np.ndarray
    width: np.ndarray
    height: np.ndarray
    distortion: np.ndarray = field(default=None)  # (N, 6) [k1, k2, k3, k4, p1, p2]

    def __post_init__(self):
        try:
            n = np.asarray(self.c2w, dtype=np.float64).size // 16
        except (TypeError, ValueError):
            n = 0
        self.c2w = _as_array(self.c2w, n, "poses", shape=(4, 4))
        self.fx, self.fy = _as_array(self.fx, n, "fx"), _as_array(self.fy, n, "fy")
        self.cx, self.cy = _as_array(self.cx, n, "cx"), _as_array(self.cy, n, "cy")
        self.width = _as_array(self.width, n, "widths", np.int64)
        self.height = _as_array(self.height, n, "heights", np.int64)
        if self.distortion is None:
            self.distortion = np.zeros((n, 6))
        self.distortion = _as_array(self.distortion, n, "distortion", shape=(6,))
        if np.any(self.distortion[:, 3] != 0):
            raise DatasetError("fisheye distortion (k4 != 0) is not supported; undistort the images first")

    def __len__(self) -> int:
        return self.c2w.shape[0]

    def __getitem__(self, idx) -> "Cameras":
        idx = np.atleast_1d(np.arange(len(self))[idx])
        return Cameras(self.c2w[idx], self.fx[idx], self.fy[idx], self.cx[idx], self.cy[idx],
                       self.width[idx], self.height[idx], self.distortion[idx])

    @staticmethod
    def concat(cams: list["Cameras"]) -> "Cameras":
        cat = lambda name: np.concatenate([getattr(c, name) for c in cams])  # noqa: E731
        return Cameras(*(cat(n) for n in ("c2w", "fx", "fy", "cx", "cy", "width", "height", "distortion")))

    @property
    def centers(self) -> np.ndarray:
        """Camera centres in world space, (N, 3)."""
        return self.c2w[:, :3, 3]

    @property
    def view_axes(self) -> np.ndarray:
        """Unit viewing directions in world space, (N, 3) (OpenGL cameras look down -z)."""
        axes = -self.c2w[:, :3, 2]
        return axes / np.linalg.norm(axes, axis=1, keepdims=True)

    def view_spread_degrees(self) -> float:
        """The largest angle between a camera's viewing axis and the cameras' mean axis, degrees:
        ~10 for a forward-facing capture (LLFF's fern), 60-90 for cameras around an object."""
        axes = self.view_axes
        mean = axes.mean(0)
        mean = mean / max(np.linalg.norm(mean), 1e-12)
        return float(np.degrees(np.arccos(np.clip(axes @ mean, -1.0, 1.0))).max())

    @property
    def is_distorted(self) -> np.ndarray:
        return np.any(self.distortion != 0, axis=1)

    def K(self, i: int) -> np.ndarray:
        """3x3 intrinsic matrix of camera i (pixels)."""
        return np.array([[self.fx[i], 0, self.cx[i]], [0, self.fy[i], self.cy[i]], [0, 0, 1.0]])

    def w2c_cv(self, i: int) -> np.ndarray:
        """4x4 world-to-camera matrix of camera i in the OpenCV convention."""
        return np.linalg.inv(self.c2w[i] @ CV_TO_GL)

    def project(self, points: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Project world points ``(P, 3)`` into camera i -> ``uv: (P, 2)`` pixels, ``depth: (P,)``.

        Points behind the camera get depth <= 0; their uv is meaningless.
        """
        pts = np.asarray(points, dtype=np.float64)
        cam = pts @ self.w2c_cv(i)[:3, :3].T + self.w2c_cv(i)[:3, 3]
        depth = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = cam[:, :2] / depth[:, None]
        xy = distort(xy, self.distortion[i])
        uv = np.stack([xy[:, 0] * self.fx[i] + self.cx[i], xy[:, 1] * self.fy[i] + self.cy[i]], axis=-1)
        return uv, depth

    def pixel_rays(self, i: int, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rays through pixel positions ``uv: (R, 2)`` of camera i -> ``origins, dirs: (R, 3)``.

        ``dirs`` are scaled so that one unit along them is one unit of z-depth (the camera-space
        direction has z = -1 in OpenGL), hence ``origin + depth * dir`` is the point at that depth.
        """
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        xy = np.stack([(uv[:, 0] - self.cx[i]) / self.fx[i], (uv[:, 1] - self.cy[i]) / self.fy[i]], -1)
        if self.is_distorted[i]:
            xy = undistort(xy, self.distortion[i])
        d_cv = np.concatenate([xy, np.ones((len(xy), 1))], axis=-1)
        d_gl = d_cv * np.array([1.0, -1.0, -1.0])
        dirs = d_gl @ self.c2w[i, :3, :3].T
        origins = np.broadcast_to(self.c2w[i, :3, 3], dirs.shape).copy()
        return origins, dirs

    def image_rays(self, i: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """Rays through every ``stride``-th pixel centre of camera i -> ``(H', W', 3)`` each."""
        h, w = int(self.height[i]), int(self.width[i])
        jj, ii = np.meshgrid(np.arange(0, w, stride) + 0.5, np.arange(0, h, stride) + 0.5)
        o, d = self.pixel_rays(i, np.stack([jj.ravel(), ii.ravel()], -1))
        return o.reshape(*jj.shape, 3), d.reshape(*jj.shape, 3)

    def scaled(self, factor) -> "Cameras":
        """The same cameras for images resized by ``factor`` (e.g. 0.5 halves width and height): a number,
        or ``(N,)`` one per camera."""
        return Cameras(self.c2w.copy(), self.fx * factor, self.fy * factor, self.cx * factor,
                       self.cy * factor, np.round(self.width * factor), np.round(self.height * factor),
                       self.distortion.copy())


def distort(xy: np.ndarray, params: np.ndarray) -> np.ndarray:
    """OpenCV radial-tangential distortion of normalised image points ``(P, 2)``."""
    k1, k2, k3, _k4, p1, p2 = params
    if not np.any(params):
        return xy
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([x * radial + dx, y * radial + dy], axis=-1)


def undistort(xy_distorted: np.ndarray, params: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Invert :func:`distort` by fixed-point iteration (converges for phone-camera distortion)."""
    xy = xy_distorted.copy()
    for _ in range(iterations):
        err = distort(xy, params) - xy_distorted
        xy = xy - err
    return xy


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenGL camera-to-world matrix of a camera at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    back = eye - target
    back /= np.linalg.norm(back)
    right = np.cross(up, back)
    if np.linalg.norm(right) < 1e-9:  # looking straight along `up`: pick any perpendicular
        right = np.cross(np.array([0.0, 1.0, 0.0]), back)
    right /= np.linalg.norm(right)
    true_up = np.cross(back, right)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = right, true_up, back, eye
    return c2w


def focal_from_fov(fov_x: float, width: float) -> float:
    """Focal length in pixels from a horizontal field of view in radians."""
    with np.errstate(divide="ignore", over="ignore"):  # a view near 0 wide: an infinite focal, for the checks to refuse
        return 0.5 * width / np.tan(0.5 * fov_x)
