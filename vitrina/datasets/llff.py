"""LLFF ``poses_bounds.npy`` with ``images_N/`` folders (forward-facing captures such as fern)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vitrina.cameras import Cameras
from vitrina.datasets.points import read_colmap_points3d_bin
from vitrina.datasets.scene import DatasetError, Scene
from vitrina.images import image_size

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}
LLFF_HOLDOUT = 8  # the standard LLFF protocol holds out every 8th image for testing


def llff_to_opengl(poses: np.ndarray) -> np.ndarray:
    """LLFF ``(N, 3, 4)`` [down, right, back | centre] -> OpenGL ``(N, 4, 4)`` [right, up, back]."""
    c2w = np.tile(np.eye(4), (len(poses), 1, 1))
    c2w[:, :3, 0] = poses[:, :, 1]
    c2w[:, :3, 1] = -poses[:, :, 0]
    c2w[:, :3, 2] = poses[:, :, 2]
    c2w[:, :3, 3] = poses[:, :, 3]
    return c2w


def read_llff(path: Path, factor: int | None = None) -> Scene:
    """Read ``poses_bounds.npy`` and the images of ``images_{factor}/`` (smallest folder if None).

    Poses keep COLMAP's world frame, so ``sparse/0/points3D.bin``, when present, is loaded as the
    scene's points. Splits follow the LLFF protocol: every 8th image is ``test``, the rest ``train``.
    """
    root = Path(path)
    try:
        poses_bounds = np.load(root / "poses_bounds.npy")
    except FileNotFoundError:
        raise DatasetError(f"{root} has no poses_bounds.npy") from None
    except Exception as exc:  # numpy raises ValueError, OSError, EOFError, ... on a damaged file
        raise DatasetError(f"cannot read {root}/poses_bounds.npy: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    if not isinstance(poses_bounds, np.ndarray) or poses_bounds.dtype.kind not in "biuf":
        raise DatasetError(f"{root}/poses_bounds.npy does not hold numbers")
    if poses_bounds.ndim != 2 or poses_bounds.shape[1] != 17 or len(poses_bounds) == 0:
        raise DatasetError(f"{root}/poses_bounds.npy has shape {poses_bounds.shape}; LLFF needs (N, 17), N >= 1")
    poses_bounds = poses_bounds.astype(np.float64)
    n = len(poses_bounds)
    poses = poses_bounds[:, :15].reshape(n, 3, 5)
    full_h, full_w, full_f = poses[0, :, 4]
    if not (np.isfinite([full_h, full_w, full_f]).all() and min(full_h, full_w, full_f) > 0):
        raise DatasetError(f"{root}/poses_bounds.npy: height, width, focal {[full_h, full_w, full_f]} must be positive numbers")

    folders = {1: root / "images"} | {int(p.name.split("_")[1]): p for p in root.glob("images_*")
                                       if p.is_dir() and p.name.split("_")[1].isdigit()}
    folders = {k: v for k, v in folders.items() if v.is_dir()}
    if factor is None and folders:
        factor = max(folders)
    if factor not in folders:
        raise DatasetError(f"{root} has no images_{factor}/ folder (found: {', '.join(sorted(p.name for p in folders.values())) or 'none'})")
    image_dir = folders[factor]
    image_paths = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if len(image_paths) != n:
        raise DatasetError(f"{image_dir} has {len(image_paths)} images but poses_bounds.npy has {n} poses")
    w, h = image_size(image_paths[0])
    scale = w / full_w
    if abs(h / full_h - scale) > 0.01:
        raise DatasetError(f"{image_dir}: image size {w}x{h} is not a scaled copy of {full_w:.0f}x{full_h:.0f}")
    focal = full_f * scale
    cameras = Cameras(llff_to_opengl(poses[:, :, :4]), focal, focal, w / 2.0, h / 2.0, w, h)

    points = colors = None
    points_bin = root / "sparse" / "0" / "points3D.bin"
    if points_bin.exists():
        points, colors, _err, _track = read_colmap_points3d_bin(points_bin)
    test = np.arange(0, n, LLFF_HOLDOUT)
    return Scene(cameras=cameras, image_paths=image_paths, points=points, point_colors=colors,
                 splits={"train": np.setdiff1d(np.arange(n), test), "test": test}, format="llff", root=root,
                 metadata={"near_far": poses_bounds[:, 15:].tolist(), "factor": factor})
