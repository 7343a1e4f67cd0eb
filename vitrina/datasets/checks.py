"""What every dataset must satisfy before anything trains on it, whatever its reader.

:func:`check_cameras` (run by every :class:`~vitrina.datasets.Scene`): poses finite, rigid (a rotation
orthonormal within :data:`ROTATION_TOLERANCE`, not singular, not a reflection, last row 0 0 0 1),
within :data:`POSITION_LIMIT`; intrinsics finite and focal lengths positive; sizes positive and
within the pixel limit. :func:`check_files` (run by :func:`vitrina.datasets.load`): every image,
label map and depth map exists, opens, and has its frame's size. Errors are one
:class:`DatasetError` line naming the first bad frame; warnings are returned as lines.
"""
from __future__ import annotations

import numpy as np

from vitrina.cameras import Cameras
from vitrina.errors import DatasetError
from vitrina.images import image_size, max_pixels

# max |R^T R - I| of a pose's rotation; the shared datasets stay under 2e-6 (DTU's decomposed ones too)
ROTATION_TOLERANCE = 1e-3
# scene units; beyond this float32 rays lose the precision to place a sample
POSITION_LIMIT = 1e6


def _refuse(errors: list[str]) -> None:
    if errors:
        more = f" (and {len(errors) - 1} more problem{'s' * (len(errors) > 2)})" if len(errors) > 1 else ""
        raise DatasetError(errors[0] + more)


def pose_problem(c2w: np.ndarray) -> str | None:
    """What is wrong with one camera-to-world ``(4, 4)`` matrix, or None."""
    if not np.isfinite(c2w).all():
        return "its pose has NaN or Inf values"
    if not np.any(c2w):
        return "its pose is all zeros"
    rotation = c2w[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # entries near the float limit: judged as inf below
        det = float(np.linalg.det(rotation))
        deviation = float(np.abs(rotation.T @ rotation - np.eye(3)).max())
    if abs(det) < 1e-6:
        return "its pose's rotation is singular (determinant 0)"
    if deviation > ROTATION_TOLERANCE:
        return (f"its pose's rotation is not orthonormal (|R^T R - I| = {deviation:.3g}, "
                f"tolerance {ROTATION_TOLERANCE:g}): a scaled or sheared matrix, not a camera pose")
    if det < 0:
        return "its pose's rotation is a reflection (determinant -1), not a rotation"
    if np.abs(c2w[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-6:
        return f"its pose's last row is [{', '.join(f'{v:.6g}' for v in c2w[3])}], not [0, 0, 0, 1]"
    if np.abs(c2w[:3, 3]).max() > POSITION_LIMIT:
        return f"its camera sits {np.abs(c2w[:3, 3]).max():.3g} scene units away, beyond {POSITION_LIMIT:g}"
    return None


def camera_problem(cameras: Cameras, i: int, limit: int) -> str | None:
    """What is wrong with camera ``i`` (pose, intrinsics, size), or None."""
    problem = pose_problem(cameras.c2w[i])
    if problem:
        return problem
    intrinsics = np.array([cameras.fx[i], cameras.fy[i], cameras.cx[i], cameras.cy[i]])
    if not np.isfinite(intrinsics).all():
        return f"its intrinsics fx, fy, cx, cy = {intrinsics.tolist()} are not all finite"
    if cameras.fx[i] <= 0 or cameras.fy[i] <= 0:
        return f"its focal length {cameras.fx[i]:g}, {cameras.fy[i]:g} px is not positive"
    if not np.isfinite(cameras.distortion[i]).all():
        return "its distortion parameters are not all finite"
    w, h = int(cameras.width[i]), int(cameras.height[i])
    if w <= 0 or h <= 0:
        return f"its image size {w}x{h} is not positive"
    if w * h > limit:
        return f"its image size {w}x{h} is above the {limit / 1e6:.3g} MP limit (set VITRINA_MAX_PIXELS to raise it)"
    return None


def frame_label(names: list[str], i: int) -> str:
    return f"frame {i} ({names[i]})"


def check_cameras(cameras: Cameras, names: list[str]) -> None:
    """Raise a :class:`DatasetError` naming the first camera that cannot be trained on."""
    if len(cameras) == 0:
        raise DatasetError("the dataset has no frames")
    limit = max_pixels()
    errors = [f"{frame_label(names, i)}: {p}" for i in range(len(cameras))
              if (p := camera_problem(cameras, i, limit))]
    _refuse(errors)


def check_files(scene) -> list[str]:
    """Open the header of every image, label map and depth map of ``scene``: a missing, unreadable or
    wrongly sized one raises a :class:`DatasetError` naming its frame. Returns warnings (lines)."""
    cams, names = scene.cameras, scene.frame_names()
    errors, warnings, off_centre = [], [], []
    for i in range(len(scene)):
        label = frame_label(names, i)
        expected = (int(cams.width[i]), int(cams.height[i]))
        try:
            if scene.image_paths is not None:
                size = image_size(scene.image_paths[i])
            else:
                size = tuple(np.shape(scene.images[i])[1::-1])
        except DatasetError as exc:
            errors.append(f"{label}: {exc}")
            continue
        if size != expected:
            errors.append(f"{label}: its image is {size[0]}x{size[1]} but the dataset declares {expected[0]}x{expected[1]}")
            continue
        for kind, paths, arrays in (("label map", scene.mask_paths, scene.masks),
                                    ("depth map", scene.depth_paths, scene.depths)):
            try:
                if paths is not None and paths[i] is not None:
                    other = image_size(paths[i], kind)
                elif arrays is not None:
                    other = tuple(np.shape(arrays[i])[1::-1])
                else:
                    continue
            except DatasetError as exc:
                errors.append(f"{label}: {exc}")
                continue
            if other != size:
                errors.append(f"{label}: its {kind} is {other[0]}x{other[1]} but its image is {size[0]}x{size[1]}; "
                              f"{kind}s must have their image's size")
        if not (0 <= cams.cx[i] <= expected[0] and 0 <= cams.cy[i] <= expected[1]):
            off_centre.append(i)
    if off_centre:
        i = off_centre[0]
        warnings.append(f"{len(off_centre)} frame(s) have their principal point outside the image, the first "
                        f"{frame_label(names, i)} at ({cams.cx[i]:g}, {cams.cy[i]:g}) in {cams.width[i]}x{cams.height[i]}")
    if scene.images is not None:
        images = np.asarray(scene.images)
        if images.ndim != 4 or images.shape[-1] not in (3, 4):
            errors.append(f"images have shape {images.shape}; expected (N, H, W, 3 or 4)")
        else:
            bad = np.flatnonzero(~np.isfinite(images).reshape(len(images), -1).all(1))
            if len(bad):
                errors.append(f"{frame_label(names, int(bad[0]))}: its image has NaN or Inf pixel values")
    if scene.times is not None:
        times = np.asarray(scene.times)
        bad = np.flatnonzero(~np.isfinite(times))
        if len(bad):
            errors.append(f"{frame_label(names, int(bad[0]))}: its time is {times[bad[0]]}, not a number in [0, 1]")
        elif times.min() < 0 or times.max() > 1:
            warnings.append(f"frame times run from {times.min():g} to {times.max():g}, outside [0, 1]")
    _refuse(errors)
    return warnings
