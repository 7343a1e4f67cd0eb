"""Sparse point clouds: PLY in and out (plyfile), and COLMAP's ``points3D.bin``."""
from __future__ import annotations

import os
import stat
import struct
from pathlib import Path

import numpy as np
from plyfile import PlyData, PlyElement

from vitrina.datasets.scene import DatasetError


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertices of a PLY file -> ``points: (P, 3)`` float64, ``colors: (P, 3)`` uint8 or None."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # a FIFO or /dev/zero would be read forever
            raise DatasetError(f"point cloud {path} is not a regular file")
        vertex = PlyData.read(str(path))["vertex"]
        points = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=-1).astype(np.float64)
    except FileNotFoundError:
        raise DatasetError(f"point cloud not found: {path}") from None
    except DatasetError:
        raise
    except Exception as exc:  # plyfile raises several types for malformed files
        raise DatasetError(f"cannot read point cloud {path}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
    names = vertex.data.dtype.names
    colors = None
    if all(c in names for c in ("red", "green", "blue")):
        colors = np.stack([vertex["red"], vertex["green"], vertex["blue"]], axis=-1).astype(np.uint8)
    return points, colors


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY with float64 xyz (lossless) and optional uint8 rgb."""
    fields = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    if colors is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    data = np.empty(len(points), dtype=fields)
    data["x"], data["y"], data["z"] = np.asarray(points, dtype=np.float64).T
    if colors is not None:
        data["red"], data["green"], data["blue"] = np.asarray(colors, dtype=np.uint8).T
    PlyData([PlyElement.describe(data, "vertex")]).write(str(path))


def read_colmap_points3d_bin(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """COLMAP ``points3D.bin`` on its own -> ``xyz (P, 3), rgb (P, 3) uint8, error (P,), track_len (P,)``.

    pycolmap reads only whole models; LLFF releases ship ``points3D.bin`` without ``images.bin``.
    Layout per point: id u64, xyz 3xf64, rgb 3xu8, error f64, track length u64, then (i32, i32) pairs.
    """
    try:
        blob = Path(path).read_bytes()
    except FileNotFoundError:
        raise DatasetError(f"not found: {path}") from None
    try:
        (count,) = struct.unpack_from("<Q", blob, 0)
        offset = 8
        xyz, rgb, err, track = np.zeros((count, 3)), np.zeros((count, 3), np.uint8), np.zeros(count), np.zeros(
            count, np.int64)
        record = struct.Struct("<Q3d3BdQ")
        for k in range(count):
            _pid, x, y, z, r, g, b, e, n = record.unpack_from(blob, offset)
            offset += record.size + 8 * n
            xyz[k], rgb[k], err[k], track[k] = (x, y, z), (r, g, b), e, n
    except struct.error:
        raise DatasetError(f"{path} is truncated or not a COLMAP points3D.bin") from None
    return xyz, rgb, err, track
