"""NeuS / IDR ``cameras_sphere.npz`` with ``image/`` and ``mask/`` (e.g. DTU)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.linalg

from vitrina.cameras import CV_TO_GL, Cameras
from vitrina.datasets.scene import DatasetError, Scene
from vitrina.images import image_size

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}


def decompose_projection(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``P = K [R | t]`` (3x4) -> ``K`` (3x3, positive diagonal, K[2,2] = 1) and OpenCV c2w (4x4)."""
    K, R = scipy.linalg.rq(P[:3, :3])
    signs = np.diag(np.sign(np.diag(K)))  # RQ is unique up to signs: make the focal lengths positive
    K, R = K @ signs, signs @ R
    t = np.linalg.solve(K, P[:3, 3])
    if np.linalg.det(R) < 0:  # P was given up to a negative scale
        R, t = -R, -t
    K = K / K[2, 2]
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    return K, c2w


def _matrix(cams: dict, key: str, root: Path) -> np.ndarray:
    value = cams[key]
    if value.dtype.kind not in "biuf" or value.shape != (4, 4):
        raise DatasetError(f"{root}/cameras_sphere.npz: {key} is {value.dtype} {value.shape}; expected 4x4 numbers")
    return value if value.dtype.kind == "f" else value.astype(np.float64)


def read_neus(path: Path) -> Scene:
    """Cameras are ``world_mat_i @ scale_mat_i`` (the object inside the unit sphere).

    The stored intrinsics belong to the images as first calibrated (DTU: 1600x1200); they are
    rescaled by the power of two that maps that size onto the images on disk.
    """
    root = Path(path)
    try:
        cams = dict(np.load(root / "cameras_sphere.npz"))
    except FileNotFoundError:
        raise DatasetError(f"{root} has no cameras_sphere.npz") from None
    except Exception as exc:  # zipfile, zlib and numpy raise their own types on a damaged file
        raise DatasetError(f"cannot read {root}/cameras_sphere.npz: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    image_dir = root / "image" if (root / "image").is_dir() else root / "images"
    if not image_dir.is_dir():
        raise DatasetError(f"{root} has no image/ folder")
    image_paths = sorted(p for p in image_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    n = len(image_paths)
    if n == 0:
        raise DatasetError(f"{image_dir} has no PNG or JPEG images")
    if any(f"world_mat_{i}" not in cams for i in range(n)):
        raise DatasetError(f"{root}/cameras_sphere.npz lacks world_mat_i for some of the {n} images")
    w, h = image_size(image_paths[0])
    c2w, fx, fy, cx, cy = np.zeros((n, 4, 4)), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    for i in range(n):
        world_mat = _matrix(cams, f"world_mat_{i}", root)
        scale_mat = _matrix(cams, f"scale_mat_{i}", root) if f"scale_mat_{i}" in cams else np.eye(4)
        with np.errstate(all="ignore"):  # a non-finite product is refused just below
            projection = (world_mat @ scale_mat)[:3, :4]
        try:
            if not np.isfinite(projection).all() or abs(np.linalg.det(projection[:, :3])) < 1e-12:
                raise np.linalg.LinAlgError
            K, pose_cv = decompose_projection(projection)
        except np.linalg.LinAlgError:
            raise DatasetError(f"{root}/cameras_sphere.npz: world_mat_{i} @ scale_mat_{i} is not a finite, "
                               f"invertible projection (frame {i}, {image_paths[i].name})") from None
        c2w[i] = pose_cv @ CV_TO_GL
        fx[i], fy[i], cx[i], cy[i] = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # The principal point sits near the image centre, so 2*cx estimates the calibrated width.
    factor = 2.0 ** np.round(np.log2(w / (2.0 * np.median(cx))))
    cameras = Cameras(c2w, fx * factor, fy * factor, cx * factor, cy * factor, w, h)

    mask_paths = None
    if (root / "mask").is_dir():
        masks = sorted(p for p in (root / "mask").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if len(masks) != n:
            raise DatasetError(f"{root}/mask has {len(masks)} masks for {n} images")
        mask_paths = masks
    return Scene(cameras=cameras, image_paths=image_paths, mask_paths=mask_paths, mask_encoding="binary",
                 mask_classes={0: "background", 2: "product"},
                 scene_box=np.array([[-1.0] * 3, [1.0] * 3]), format="neus", root=root,
                 metadata={"intrinsics_scale": float(factor)})
