"""Masks that are given rather than computed: a user's folder and a dataset's own; IoU metrics.

Every mask becomes a vitrina label map: uint8 ``(H, W)`` with 0 background, 1 stand, 2 product.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vitrina.datasets.scene import BACKGROUND, PRODUCT, SEMANTIC_CLASSES, STAND, Scene
from vitrina.errors import VitrinaError
from vitrina.images import read_raw

MASK_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"}
STAND_NAMES = ("stand", "table", "plinth", "pedestal", "support")  # dataset class names read as the stand
MAX_NAMES = 4  # an error names this many files, then counts the rest


class SegmentError(VitrinaError, ValueError):
    """Masks that cannot be used as given (count, names, size). The message is one actionable line."""


def _names(paths: list[Path]) -> str:
    more = len(paths) - MAX_NAMES
    return ", ".join(p.name for p in paths[:MAX_NAMES]) + (f" and {more} more" if more > 0 else "")


def _read_gray(path: Path) -> np.ndarray:
    """A mask file as uint8 ``(H, W)``: the alpha channel of RGBA (a cut-out), else the first."""
    raw = read_raw(path, "mask")
    if raw.ndim == 3:
        raw = raw[..., 3] if raw.shape[-1] == 4 and raw[..., 3].min() < 255 else raw[..., 0]
    if raw.dtype != np.uint8:  # boolean, 16- or 32-bit: small values are labels, large ones "on"/"off"
        raw = raw.astype(np.uint8) if raw.max() <= 255 else np.where(raw > raw.max() // 2, 255, 0).astype(np.uint8)
    return raw


def check_size(mask: np.ndarray, scene: Scene, i: int, what: str) -> None:
    h, w = int(scene.cameras.height[i]), int(scene.cameras.width[i])
    if mask.shape != (h, w):
        raise SegmentError(f"{what} is {mask.shape[1]}x{mask.shape[0]} but its image {scene.frame_names()[i]} "
                           f"is {w}x{h}: masks must have their image's size")


def read_user_masks(folder: Path, scene: Scene, frames) -> dict[int, np.ndarray]:
    """The masks in ``folder`` for ``frames`` (scene indices): frame index -> label map.

    A mask is matched to its image by name (``<image stem>.<png|jpg|...>``; a scene's frame name,
    see :meth:`Scene.frame_names`, also matches). The folder is read as one kind: label maps when its
    values are all in {0, 1, 2} and 2 occurs; binary product masks otherwise (0/1, or > 127 is the
    product, which also reads JPEG-compressed 0/255 masks). RGBA cut-outs use their alpha.
    Raises :class:`SegmentError` when the folder has no masks, a mask matches no image, or a size
    differs from its image's. Frames without a mask are simply absent from the result.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SegmentError(f"mask folder {folder} does not exist")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MASK_SUFFIXES and not p.name.startswith("."))
    if not files:
        raise SegmentError(f"{folder} holds no mask images (PNG/JPG named after their images)")
    index = {name: i for i, name in enumerate(scene.frame_names())}
    if scene.image_paths is not None:
        index |= {p.stem: i for i, p in enumerate(scene.image_paths) if p.stem not in index}
    unmatched = [p for p in files if p.stem not in index]
    if unmatched:
        raise SegmentError(f"{len(unmatched)} of {len(files)} masks in {folder} match no image ({_names(unmatched)}); "
                           f"name each mask after its image, e.g. {scene.frame_names()[0]}.png")
    wanted = set(int(i) for i in frames)
    raw = {index[p.stem]: (p, _read_gray(p)) for p in files if index[p.stem] in wanted}
    for i, (path, mask) in raw.items():
        check_size(mask, scene, i, f"mask {path.name}")
    values = set()
    for _, mask in raw.values():
        values |= set(np.unique(mask).tolist())
    if values <= {0, 1, 2} and 2 in values:
        return {i: mask.copy() for i, (_, mask) in raw.items()}
    threshold = 0 if values <= {0, 1} else 127
    return {i: np.where(mask > threshold, PRODUCT, BACKGROUND).astype(np.uint8) for i, (_, mask) in raw.items()}


def semantic_table(classes: dict[int, str]) -> np.ndarray:
    """A 256-entry lookup ``value -> vitrina label`` for a dataset's label values and class names:
    "background" -> 0, a stand-like name (:data:`STAND_NAMES`) -> 1, any other named class -> 2
    (D-NeRF's objects are products); values without a class map to 255 (invalid)."""
    table = np.full(256, 255, np.uint8)
    for value, name in classes.items():
        name = str(name).lower()
        label = BACKGROUND if name == "background" else STAND if any(s in name for s in STAND_NAMES) else PRODUCT
        if 0 <= int(value) < 256:
            table[int(value)] = label
    return table


def is_semantic(classes: dict[int, str]) -> bool:
    """Whether a dataset's label values already are vitrina's (0 background, 1 stand, 2 product)."""
    return all(SEMANTIC_CLASSES.get(int(k)) == v for k, v in classes.items())


def dataset_labels(scene: Scene, i: int) -> np.ndarray | None:
    """The dataset's own mask of frame i as a vitrina label map, or None when it has none.

    Label maps and binary masks (DTU ``mask/``, D-NeRF ``masks/``, a scene's ``semantic_path``) are
    read as they are through :func:`semantic_table`; an RGBA image whose alpha is not all opaque
    (Blender) gives product where alpha >= 0.5.
    """
    if scene.has_masks:
        raw = scene.load_mask(i)
        if raw is None:
            return None
        check_size(raw, scene, i, f"the dataset's mask of {scene.frame_names()[i]}")
        labels = semantic_table(scene.mask_classes)[raw]
        if np.any(labels == 255):
            bad = sorted(set(np.unique(raw[labels == 255]).tolist()))
            known = ", ".join(f"{k} {v}" for k, v in sorted(scene.mask_classes.items()))
            raise SegmentError(f"the dataset's mask of {scene.frame_names()[i]} has values {bad} outside its "
                               f"classes ({known})")
        return labels
    rgba = scene.load_rgba(i)
    if rgba.shape[-1] == 4 and rgba[..., 3].min() < 1.0:
        return np.where(rgba[..., 3] >= 0.5, PRODUCT, BACKGROUND).astype(np.uint8)
    return None


def iou(pred: np.ndarray, truth: np.ndarray, label: int) -> float:
    """Intersection over union of ``label`` in two label maps (1 when neither has it)."""
    a, b = pred == label, truth == label
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def class_ious(pred: np.ndarray, truth: np.ndarray, labels=(BACKGROUND, STAND, PRODUCT)) -> dict[int, float]:
    return {k: iou(pred, truth, k) for k in labels}
