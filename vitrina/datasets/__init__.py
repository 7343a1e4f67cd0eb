"""Readers for the multi-view formats users already have, all producing one :class:`Scene`.

``load(path)`` detects the format; ``write_scene(scene, out)`` writes vitrina's ``scene/`` layout.
"""
from __future__ import annotations

from pathlib import Path

from vitrina.datasets.checks import check_files
from vitrina.datasets.colmap import find_model, read_colmap
from vitrina.datasets.dnerf_npz import find_npz, read_dnerf_npz
from vitrina.datasets.llff import read_llff
from vitrina.datasets.neus import read_neus
from vitrina.datasets.scene import BACKGROUND, PRODUCT, SEMANTIC_CLASSES, STAND, DatasetError, Scene
from vitrina.datasets.transforms import read_blender, read_nerfstudio, write_scene
from vitrina.datasets.views import select_views

FORMATS = ("nerfstudio", "blender", "dnerf-npz", "llff", "neus", "colmap")

__all__ = ["BACKGROUND", "FORMATS", "PRODUCT", "SEMANTIC_CLASSES", "STAND", "DatasetError", "Scene",
           "detect_format", "load", "select_views", "write_scene"]


def detect_format(path: Path) -> str:
    """The format of the dataset at ``path`` (one of :data:`FORMATS`), or a :class:`DatasetError`."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path} does not exist")
    if path.is_file():
        if path.suffix == ".json":
            return "nerfstudio"
        if path.suffix == ".npz" and find_npz(path):
            return "dnerf-npz"
        raise DatasetError(f"{path}: not a dataset file (expected transforms.json or a D-NeRF .npz)")
    if (path / "transforms.json").exists():
        return "nerfstudio"
    if any((path / f"transforms_{s}.json").exists() for s in ("train", "val", "test")):
        return "blender"
    if (path / "cameras_sphere.npz").exists():
        return "neus"
    if (path / "poses_bounds.npy").exists():
        return "llff"
    if find_model(path) is not None:
        return "colmap"
    if find_npz(path) is not None:
        return "dnerf-npz"
    raise DatasetError(
        f"{path}: no known dataset here (looked for transforms.json, transforms_train.json, "
        "cameras_sphere.npz, poses_bounds.npy, a COLMAP sparse/0 model, a D-NeRF .npz)")


def load(path: Path, format: str | None = None, **options) -> Scene:
    """Read the dataset at ``path``; ``format`` overrides detection, ``options`` go to the reader
    (``background=`` for RGBA formats, ``factor=`` for LLFF, ``image_dir=`` for COLMAP).

    Every image, label map and depth map is checked (:func:`vitrina.datasets.checks.check_files`): a
    missing, damaged or wrongly sized one is a :class:`DatasetError`; warnings go to ``metadata["warnings"]``."""
    fmt = format or detect_format(path)
    readers = {"nerfstudio": read_nerfstudio, "blender": read_blender, "dnerf-npz": read_dnerf_npz,
               "llff": read_llff, "neus": read_neus, "colmap": read_colmap}
    if fmt not in readers:
        raise DatasetError(f"unknown format '{fmt}'; choose one of: {', '.join(FORMATS)}")
    try:
        scene = readers[fmt](Path(path), **options)
    except TypeError as exc:
        raise DatasetError(f"{fmt} reader: {exc}") from None
    warnings = check_files(scene)
    if warnings:
        scene.metadata["warnings"] = scene.metadata.get("warnings", []) + warnings
    return scene
