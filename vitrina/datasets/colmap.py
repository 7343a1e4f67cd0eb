"""A COLMAP model (``sparse/0`` with ``cameras``, ``images``, ``points3D``, binary or text), via pycolmap."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vitrina.cameras import CV_TO_GL, Cameras
from vitrina.datasets.scene import DatasetError, Scene

MODEL_FILES = ("cameras", "images", "points3D")


def find_model(path: Path) -> Path | None:
    """The folder holding a complete COLMAP model at or below ``path`` (``sparse/0``, ``sparse``, itself)."""
    path = Path(path)
    for candidate in (path, path / "sparse" / "0", path / "sparse", path / "colmap" / "sparse" / "0"):
        if all((candidate / f"{name}.bin").exists() for name in MODEL_FILES) or all(
                (candidate / f"{name}.txt").exists() for name in MODEL_FILES):
            return candidate
    return None


def intrinsics_from_colmap(camera) -> tuple[float, float, float, float, list[float]]:
    """``fx, fy, cx, cy`` and nerfstudio-order distortion ``[k1, k2, k3, k4, p1, p2]`` of a pycolmap camera."""
    p = list(camera.params)
    model = camera.model.name
    if model == "SIMPLE_PINHOLE":
        return p[0], p[0], p[1], p[2], [0.0] * 6
    if model == "PINHOLE":
        return p[0], p[1], p[2], p[3], [0.0] * 6
    if model == "SIMPLE_RADIAL":
        return p[0], p[0], p[1], p[2], [p[3], 0, 0, 0, 0, 0]
    if model == "RADIAL":
        return p[0], p[0], p[1], p[2], [p[3], p[4], 0, 0, 0, 0]
    if model == "OPENCV":
        return p[0], p[1], p[2], p[3], [p[4], p[5], 0, 0, p[6], p[7]]
    raise DatasetError(f"COLMAP camera model {model} is not supported; run COLMAP's image_undistorter first")


def read_colmap(path: Path, image_dir: Path | None = None) -> Scene:
    """Registered images of a COLMAP model, sorted by name; points with colors from ``points3D``.

    Images are looked up in ``image_dir`` or, by default, ``images/`` beside ``sparse/``.
    """
    from vitrina.interrupts import import_pycolmap

    pycolmap = import_pycolmap()

    model_dir = find_model(path)
    if model_dir is None:
        raise DatasetError(f"{path}: no COLMAP model (cameras, images, points3D .bin or .txt) found")
    try:
        rec = pycolmap.Reconstruction(str(model_dir))
    except Exception as exc:  # pycolmap raises RuntimeError/ValueError on damaged models
        raise DatasetError(f"cannot read COLMAP model {model_dir}: {exc}") from None
    if image_dir is None:
        root = model_dir.parent.parent if model_dir.parent.name == "sparse" else model_dir.parent
        image_dir = root / "images"
    images = sorted((img for img in rec.images.values() if img.has_pose), key=lambda img: img.name)
    if not images:
        raise DatasetError(f"COLMAP model {model_dir} has no registered images")
    n = len(images)
    c2w, fx, fy, cx, cy = np.zeros((n, 4, 4)), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    w, h, dist = np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros((n, 6))
    for k, img in enumerate(images):
        camera = rec.cameras[img.camera_id]
        fx[k], fy[k], cx[k], cy[k], dist[k] = intrinsics_from_colmap(camera)
        w[k], h[k] = camera.width, camera.height
        w2c = np.eye(4)
        w2c[:3, :4] = img.cam_from_world().matrix()
        c2w[k] = np.linalg.inv(w2c) @ CV_TO_GL
    pts = rec.points3D.values()
    points = np.array([p.xyz for p in pts]).reshape(-1, 3)
    colors = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
    return Scene(cameras=Cameras(c2w, fx, fy, cx, cy, w, h, dist),
                 image_paths=[Path(image_dir) / img.name for img in images],
                 points=points if len(points) else None, point_colors=colors if len(points) else None,
                 format="colmap", root=model_dir, metadata={"colmap_model": str(model_dir)})
