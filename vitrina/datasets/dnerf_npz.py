"""D-NeRF packed as one ``.npz`` (``images (N,H,W,3)``, ``poses (N,4,4)`` c2w, ``times (N,)``, ``focal``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vitrina.cameras import Cameras
from vitrina.datasets.scene import DatasetError, Scene

REQUIRED_KEYS = ("images", "poses", "times", "focal")
SPLIT_NAMES = ("train", "val", "test")


def find_npz(path: Path) -> Path | None:
    """The D-NeRF ``.npz`` at ``path`` (a file, or the one such file in a folder), else None."""
    path = Path(path)
    candidates = [path] if path.is_file() else sorted(path.glob("*.npz")) if path.is_dir() else []
    for candidate in candidates:
        if candidate.suffix == ".npz":
            try:
                with np.load(candidate) as data:
                    if all(k in data.files for k in REQUIRED_KEYS):
                        return candidate
            except (OSError, ValueError):
                continue
    return None


def infer_splits(times: np.ndarray) -> dict[str, np.ndarray]:
    """Splits stored back to back: each split's times run upwards and restart at each new split."""
    starts = [0] + [k for k in range(1, len(times)) if times[k] < times[k - 1]] + [len(times)]
    if len(starts) - 1 > len(SPLIT_NAMES):  # not a back-to-back layout: keep everything as train
        return {"train": np.arange(len(times))}
    return {name: np.arange(a, b) for name, a, b in zip(SPLIT_NAMES, starts[:-1], starts[1:])}


def read_dnerf_npz(path: Path) -> Scene:
    npz = find_npz(path)
    if npz is None:
        raise DatasetError(f"{path}: no .npz with keys {', '.join(REQUIRED_KEYS)}")
    with np.load(npz) as data:
        images = np.asarray(data["images"], dtype=np.float32)
        poses = np.asarray(data["poses"], dtype=np.float64)
        times = np.asarray(data["times"], dtype=np.float64)
        focal = float(data["focal"])
    if images.ndim != 4 or images.shape[-1] not in (3, 4) or len(poses) != len(images) != len(times):
        raise DatasetError(f"{npz}: images {images.shape}, poses {poses.shape}, times {times.shape} do not match")
    n, h, w = images.shape[:3]
    cameras = Cameras(poses, focal, focal, w / 2.0, h / 2.0, w, h)
    return Scene(cameras=cameras, images=images, times=times, splits=infer_splits(times),
                 scene_box=np.array([[-1.5] * 3, [1.5] * 3]), background=np.zeros(3), format="dnerf-npz",
                 root=npz.parent, metadata={"npz": npz.name})
