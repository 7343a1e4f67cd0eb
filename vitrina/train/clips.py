"""A clip for dynamic training: resized on load, and matted onto one color for a product that is
composed into another scene."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from vitrina.datasets import Scene, load
from vitrina.errors import VitrinaError


def resize_scene(scene: Scene, factor: float) -> Scene:
    """The scene with images, label maps and intrinsics scaled by ``factor`` (area filter; labels nearest),
    held in memory."""
    if factor == 1.0:
        return scene
    import cv2

    cams = scene.cameras.scaled(factor)
    size = lambda i: (int(cams.width[i]), int(cams.height[i]))  # noqa: E731
    images = np.stack([cv2.resize(scene.load_image(i), size(i), interpolation=cv2.INTER_AREA) for i in range(len(scene))])
    masks = None
    if scene.has_masks:
        masks = np.stack([cv2.resize(m, size(i), interpolation=cv2.INTER_NEAREST) if (m := scene.load_mask(i)) is not None
                          else np.zeros(size(i)[::-1], np.uint8) for i in range(len(scene))])
    return Scene(cameras=cams, image_paths=scene.image_paths, images=images, masks=masks, mask_classes=dict(scene.mask_classes), times=scene.times,
                 points=scene.points, point_colors=scene.point_colors, splits=dict(scene.splits),
                 scene_box=scene.scene_box.copy(), background=scene.background.copy(), format=scene.format,
                 root=scene.root, metadata=dict(scene.metadata))


def frame_step(times) -> float:
    """The clip's time between frames (the median step of its distinct times; 0 for a single time)."""
    unique = np.unique(times)
    return float(np.median(np.diff(unique))) if len(unique) > 1 else 0.0


def dynamic_labels(scene: Scene, configured) -> list[int]:
    if configured:
        return [int(v) for v in configured]
    named = [k for k, v in scene.mask_classes.items() if v == "product"]
    return named or [k for k in scene.mask_classes if k != 0]


MATTE_CANDIDATES = np.array([[0, 0, 0], [1, 1, 1], [1, 0, 1], [0, 1, 0], [0, 0, 1], [1, 0, 0], [0, 1, 1], [1, 1, 0]],
                            np.float32)  # black, white and the six primaries / secondaries


def matte_color_for(scene: Scene, labels, frames) -> np.ndarray:
    """The candidate color farthest from the product's pixels in ``frames`` (by the 2nd percentile of
    the distance): a matte the product's own colors do not blend into (a white dial on white would vanish)."""
    rng = np.random.default_rng(0)
    pixels = np.concatenate([scene.load_image(int(i))[np.isin(scene.load_mask(int(i)), labels)] for i in frames])
    pixels = pixels[rng.choice(len(pixels), min(len(pixels), 20_000), replace=False)] if len(pixels) else pixels
    if not len(pixels):
        return MATTE_CANDIDATES[2].copy()
    distance = np.linalg.norm(pixels[:, None] - MATTE_CANDIDATES[None], axis=-1)  # (P, K)
    return MATTE_CANDIDATES[int(np.argmax(np.percentile(distance, 2, axis=0)))].copy()


def matte_scene(scene: Scene, labels, color, data, frames=None) -> Scene:
    """The clip with every pixel outside ``labels`` set to ``color (3,)`` (None: chosen by
    :func:`matte_color_for` on ``frames``), which is also its background; no sparse points (they are
    the room's and the stand's, which the matte removes)."""
    masks = [scene.load_mask(i) for i in range(len(scene))] if scene.has_masks else [None]
    if any(m is None for m in masks):
        raise VitrinaError(f"{data}: --matte needs label maps on every frame to tell the product from the rest; "
                           f"segment the clip first (vitrina segment)")
    if color is None:
        color = matte_color_for(scene, labels, range(len(scene)) if frames is None else frames)
    color = np.asarray(color, np.float32)
    images = np.stack([np.where(np.isin(m, labels)[..., None], scene.load_image(i), color) for i, m in enumerate(masks)])
    return Scene(cameras=scene.cameras, image_paths=scene.image_paths, images=images, masks=np.stack(masks),
                 mask_classes=dict(scene.mask_classes), times=scene.times, points=None, point_colors=None,
                 splits=dict(scene.splits), scene_box=scene.scene_box.copy(), background=color, format=scene.format,
                 root=scene.root, metadata=dict(scene.metadata))


def load_dynamic_scene(data: Path, image_scale: float, matte_color=None, labels=None) -> Scene:
    """The clip at ``data``, resized; matted onto ``matte_color`` (see :func:`matte_scene`) when given."""
    scene = resize_scene(load(data), image_scale)
    if scene.times is None:
        raise VitrinaError(f"{data} has no per-frame times; a dynamic run needs a D-NeRF style clip")
    return scene if matte_color is None else matte_scene(scene, dynamic_labels(scene, labels), matte_color, data)
