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
            except Exception:  # a damaged archive (zipfile, zlib, numpy raise their own types): not this one
                continue
    return None


def infer_splits(times: np.ndarray) -> dict[str, np.ndarray]:
    """Splits stored back to back: each split's times run upwards and restart at each new split."""
    starts = [0] + [k for k in range(1, len(times)) if times[k] < times[k - 1]] + [len(times)]
    if len(starts) - 1 > len(SPLIT_NAMES):  # not a back-to-back layout: keep everything as train
        return {"train": np.arange(len(times))}
    return {name: np.arange(a, b) for name, a, b in zip(SPLIT_NAMES, starts[:-1], starts[1:])}


def _declared_bytes(data, key: str) -> tuple[int, int]:
    """(bytes the member ``key`` declares in its .npy header, bytes it holds), without reading its data."""
    info = data.zip.getinfo(f"{key}.npy")
    with data.zip.open(info) as member:
        version = np.lib.format.read_magic(member)
        read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, _, dtype = read_header(member)
    return int(np.prod(shape, dtype=np.float64) * dtype.itemsize), info.file_size


def _array(data, key: str, npz: Path, ndim: int | None) -> np.ndarray:
    """``data[key]`` as a float array of ``ndim`` dimensions (None: any), or a :class:`DatasetError` naming it."""
    try:
        declared, held = _declared_bytes(data, key)
        if declared > held:
            raise DatasetError(f"{npz}: '{key}' declares {declared} bytes but holds {held}: the file is damaged")
        array = data[key]
    except DatasetError:
        raise
    except Exception as exc:  # a damaged member: zipfile, zlib and numpy raise their own types
        raise DatasetError(f"{npz}: cannot read '{key}': {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    if array.dtype.kind not in "biuf":
        raise DatasetError(f"{npz}: '{key}' holds {array.dtype} values, not numbers")
    if ndim is not None and array.ndim != ndim:
        raise DatasetError(f"{npz}: '{key}' has shape {array.shape}; expected {ndim} dimensions")
    with np.errstate(over="ignore"):  # values beyond float32 become Inf, which the scene's checks refuse
        return array.astype(np.float32 if key == "images" else np.float64)


def read_dnerf_npz(path: Path) -> Scene:
    npz = find_npz(path)
    if npz is None:
        raise DatasetError(f"{path}: no .npz with keys {', '.join(REQUIRED_KEYS)}")
    try:
        data = np.load(npz)
    except Exception as exc:  # find_npz opened it a moment ago; it may be damaged further in
        raise DatasetError(f"cannot read {npz}: {exc}") from None
    with data:
        images = _array(data, "images", npz, 4)
        poses = _array(data, "poses", npz, 3)
        times = _array(data, "times", npz, 1)
        focal = _array(data, "focal", npz, None)
    if focal.size != 1:
        raise DatasetError(f"{npz}: 'focal' has shape {focal.shape}; expected one number")
    if images.shape[-1] not in (3, 4) or poses.shape[1:] != (4, 4) or not len(poses) == len(images) == len(times):
        raise DatasetError(f"{npz}: images {images.shape}, poses {poses.shape}, times {times.shape} do not match: "
                           "expected (N, H, W, 3), (N, 4, 4), (N,)")
    n, h, w = images.shape[:3]
    focal = float(focal.reshape(()))
    cameras = Cameras(poses, focal, focal, w / 2.0, h / 2.0, w, h)
    return Scene(cameras=cameras, images=images, times=times, splits=infer_splits(times),
                 scene_box=np.array([[-1.5] * 3, [1.5] * 3]), background=np.zeros(3), format="dnerf-npz",
                 root=npz.parent, metadata={"npz": npz.name})
