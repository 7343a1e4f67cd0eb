"""``vitrina info``: what a dataset holds, for people (a table) and machines (JSON)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vitrina.datasets import Scene, load


def _summary(values: np.ndarray) -> float | list[float] | dict:
    """One value when all frames agree (to 1e-4 relative), a few distinct values as a list, else a range."""
    values = np.asarray(values, dtype=np.float64)
    if np.ptp(values) <= 1e-4 * max(abs(np.median(values)), 1.0):
        return round(float(np.median(values)), 6)
    distinct = np.unique(np.round(values, 4))
    if len(distinct) <= 6:
        return distinct.tolist()
    return {"min": round(float(values.min()), 4), "median": round(float(np.median(values)), 4),
            "max": round(float(values.max()), 4)}


def describe(scene: Scene) -> dict:
    """A JSON-ready description of ``scene``."""
    cams = scene.cameras
    resolutions = sorted({(int(w), int(h)) for w, h in zip(cams.width, cams.height)})
    return {
        "format": scene.format,
        "root": str(scene.root) if scene.root else None,
        "frames": len(scene),
        "splits": {name: len(idx) for name, idx in scene.splits.items()},
        "resolution": [f"{w}x{h}" for w, h in resolutions],
        "intrinsics": {"fx": _summary(cams.fx), "fy": _summary(cams.fy), "cx": _summary(cams.cx),
                       "cy": _summary(cams.cy), "distorted_frames": int(cams.is_distorted.sum())},
        "scene_box": np.round(scene.scene_box, 6).tolist(),
        "masks": scene.has_masks,
        "mask_classes": {str(k): v for k, v in scene.mask_classes.items()} if scene.has_masks else None,
        "depth": scene.has_depth,
        "time": None if scene.times is None else [float(scene.times.min()), float(scene.times.max())],
        "points": 0 if scene.points is None else int(len(scene.points)),
        "images_in_memory": scene.images is not None,
        "warnings": scene.metadata.get("warnings", []),
    }


def info(path: Path, format: str | None = None) -> dict:
    return describe(load(path, format=format))
