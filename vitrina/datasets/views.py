"""``--views SPEC``: which frames of a scene a command works on."""
from __future__ import annotations

import re

import numpy as np

from vitrina.datasets.scene import DatasetError, Scene

HELP = "all, a split (train), a slice (0:20:2), a split's slice (train[::5]) or frame indices (0,5,10)"


def select_views(scene: Scene, spec: str | None) -> np.ndarray:
    """Frame indices ``(K,)`` named by ``spec`` (see :data:`HELP`); None or "all" is every frame.

    Slices are Python's, over all frames or over a split's frames. Raises :class:`DatasetError` for
    an unknown split, a malformed spec, an index out of range or an empty selection.
    """
    n = len(scene)
    text = (spec or "all").replace(" ", "")
    if text == "all":
        return np.arange(n)
    match = re.fullmatch(r"([A-Za-z_][\w-]*)?(?:\[([-\d:]*)\])?", text)
    if match and (match.group(1) or match.group(2) is not None):
        name, inner = match.groups()
        if name and name not in scene.splits:
            raise DatasetError(f"--views {spec}: no split '{name}'; this scene has: {', '.join(scene.splits)}")
        members = scene.splits[name] if name else np.arange(n)
        picked = members if inner is None else members[_slice(inner, spec)]
    elif re.fullmatch(r"-?\d*(:-?\d*){1,2}", text):
        picked = np.arange(n)[_slice(text, spec)]
    elif re.fullmatch(r"\d+(,\d+)*", text):
        picked = np.array([int(x) for x in text.split(",")], dtype=np.int64)
        if np.any(picked >= n):
            raise DatasetError(f"--views {spec}: frame indices go from 0 to {n - 1}")
    else:
        raise DatasetError(f"--views {spec}: give {HELP}")
    if not len(picked):
        raise DatasetError(f"--views {spec} selects no frames of the {n}")
    return np.asarray(picked, dtype=np.int64)


def _slice(text: str, spec: str) -> slice:
    parts = text.split(":")
    if len(parts) > 3 or any(p and not re.fullmatch(r"-?\d+", p) for p in parts):
        raise DatasetError(f"--views {spec}: '{text}' is not a slice like 0:20:2")
    if len(parts) == 1:  # "[3]": one frame
        k = int(parts[0])
        return slice(k, k + 1 if k != -1 else None)
    return slice(*(int(p) if p else None for p in parts))
