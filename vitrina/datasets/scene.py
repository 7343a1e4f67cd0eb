"""The one in-memory scene type every reader produces and every later stage consumes."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from vitrina.cameras import Cameras
from vitrina.datasets.checks import check_cameras
from vitrina.errors import DatasetError
from vitrina.images import read_image, read_raw

# Semantic label values of vitrina's own masks (docs/architecture.md, "Run folders and files").
BACKGROUND, STAND, PRODUCT = 0, 1, 2
SEMANTIC_CLASSES = {BACKGROUND: "background", STAND: "stand", PRODUCT: "product"}


@dataclass
class Scene:
    """Posed images of one capture.

    Per-frame data is indexed 0..N-1 in the order of ``cameras``. Images come either from files
    (``image_paths``) or from memory (``images: (N, H, W, 3|4)`` float32 in [0, 1]).

    - masks: label maps, one per frame (``mask_paths``) or in memory (``masks: (N, H, W)`` uint8);
      ``mask_classes`` names each label value. ``mask_encoding`` says how files are decoded:
      ``"labels"`` (values as stored), ``"binary"`` (a product mask: >127 -> PRODUCT, else 0).
    - depth: z-depth in scene units, 0 = unknown. Files are decoded with ``depth_encoding``:
      ``"mm16"`` (16-bit PNG, value * depth_scale) or ``"blender8"`` (8-bit ray distance, see
      :func:`vitrina.datasets.blender.decode_blender_depth`). In memory: ``depths: (N, H, W)``.
    - times: ``(N,)`` per-frame time in [0, 1] for dynamic captures.
    - points: ``(P, 3)`` sparse world points, ``point_colors: (P, 3)`` uint8.
    - splits: name -> int64 frame indices (e.g. "train", "val", "test").
    - scene_box: ``(2, 3)`` min/max corner of the region to reconstruct, scene units.
    - background: RGB in [0, 1] that RGBA images are composited onto.

    Construction refuses, in one :class:`DatasetError` line naming the frame, a camera no stage could
    use (:func:`vitrina.datasets.checks.check_cameras`), and a malformed background, point cloud or box.
    """

    cameras: Cameras
    image_paths: list[Path] | None = None
    images: np.ndarray | None = None
    mask_paths: list[Path | None] | None = None
    masks: np.ndarray | None = None
    mask_encoding: str = "labels"
    mask_classes: dict[int, str] = field(default_factory=lambda: dict(SEMANTIC_CLASSES))
    depth_paths: list[Path | None] | None = None
    depths: np.ndarray | None = None
    depth_encoding: str = "mm16"
    depth_scale: float = 1e-3
    times: np.ndarray | None = None
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    splits: dict[str, np.ndarray] = field(default_factory=dict)
    scene_box: np.ndarray | None = None
    background: np.ndarray = field(default_factory=lambda: np.ones(3, dtype=np.float32))
    format: str = "unknown"
    root: Path | None = None
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.cameras)
        if self.image_paths is None and self.images is None:
            raise DatasetError("a scene needs images: give image_paths or images")
        if self.image_paths is not None:
            self.image_paths = [Path(p) for p in self.image_paths]
        for name in ("image_paths", "images", "mask_paths", "masks", "depth_paths", "depths", "times"):
            value = getattr(self, name)
            if value is not None and len(value) != n:
                raise DatasetError(f"{name} has {len(value)} entries for {n} cameras")
        if self.times is not None:
            self.times = np.asarray(self.times, dtype=np.float64)
        if not self.splits:
            self.splits = {"train": np.arange(n)}
        self.splits = {k: np.asarray(v, dtype=np.int64) for k, v in self.splits.items()}
        self.background = _numbers(self.background, (3,), "the background color", np.float32)
        if self.mask_classes is None:
            self.mask_classes = dict(SEMANTIC_CLASSES)
        check_cameras(self.cameras, self.frame_names())
        if self.points is not None:
            self.points = _numbers(self.points, (-1, 3), "the sparse points")
        if self.scene_box is None:
            self.scene_box = estimate_scene_box(self.cameras, self.points)
        self.scene_box = _numbers(self.scene_box, (2, 3), "the scene box")
        if not (self.scene_box[1] > self.scene_box[0]).all():
            raise DatasetError(f"the scene box {self.scene_box.tolist()} is empty: its max corner must exceed its min corner")

    def __len__(self) -> int:
        return len(self.cameras)

    @property
    def has_masks(self) -> bool:
        return self.masks is not None or (self.mask_paths is not None and any(self.mask_paths))

    @property
    def has_depth(self) -> bool:
        return self.depths is not None or (self.depth_paths is not None and any(self.depth_paths))

    # ---- per-frame loading -------------------------------------------------------------------
    def load_rgba(self, i: int) -> np.ndarray:
        """Image i as float32 ``(H, W, 3|4)`` in [0, 1], exactly as stored (alpha kept)."""
        if self.images is not None:
            return np.asarray(self.images[i], dtype=np.float32)
        return read_image(self.image_paths[i])

    def load_image(self, i: int) -> np.ndarray:
        """Image i as float32 RGB ``(H, W, 3)``; RGBA is composited onto ``background``."""
        return self.composite(self.load_rgba(i))

    def composite(self, img: np.ndarray) -> np.ndarray:
        """``(H, W, 3|4)`` in [0, 1] -> RGB ``(H, W, 3)``: RGBA composited onto ``background``."""
        if img.shape[-1] == 4:
            alpha = img[..., 3:]
            img = img[..., :3] * alpha + self.background * (1.0 - alpha)
        return img

    def load_mask(self, i: int) -> np.ndarray | None:
        """Label map of frame i, uint8 ``(H, W)``, or None when the frame has none."""
        if self.masks is not None:
            return np.asarray(self.masks[i], dtype=np.uint8)
        if self.mask_paths is None or self.mask_paths[i] is None:
            return None
        raw = read_raw(self.mask_paths[i], "label map")
        if raw.ndim == 3:
            raw = raw[..., 0]
        if self.mask_encoding == "binary":
            return np.where(raw > 127, PRODUCT, BACKGROUND).astype(np.uint8)
        return raw.astype(np.uint8)

    def load_depth(self, i: int) -> np.ndarray | None:
        """z-depth of frame i in scene units, float32 ``(H, W)``, 0 = unknown; None if absent."""
        if self.depths is not None:
            return np.asarray(self.depths[i], dtype=np.float32)
        if self.depth_paths is None or self.depth_paths[i] is None:
            return None
        raw = read_raw(self.depth_paths[i], "depth map")
        if self.depth_encoding == "blender8":
            from vitrina.datasets.transforms import decode_blender_depth

            return decode_blender_depth(raw, self.cameras, i)
        return (raw.astype(np.float64) * self.depth_scale).astype(np.float32)

    # ---- subsets -----------------------------------------------------------------------------
    def subset(self, indices) -> "Scene":
        """A scene of the given frames (in that order); splits are re-indexed, points kept."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        pick = lambda seq: None if seq is None else (  # noqa: E731
            seq[idx] if isinstance(seq, np.ndarray) else [seq[k] for k in idx])
        position = {int(old): new for new, old in enumerate(idx)}
        splits = {name: np.array([position[int(k)] for k in members if int(k) in position], dtype=np.int64)
                  for name, members in self.splits.items()}
        return Scene(cameras=self.cameras[idx], image_paths=pick(self.image_paths), images=pick(self.images),
                     mask_paths=pick(self.mask_paths), masks=pick(self.masks), mask_encoding=self.mask_encoding,
                     mask_classes=dict(self.mask_classes), depth_paths=pick(self.depth_paths),
                     depths=pick(self.depths), depth_encoding=self.depth_encoding, depth_scale=self.depth_scale,
                     times=pick(self.times), points=self.points, point_colors=self.point_colors,
                     splits={k: v for k, v in splits.items() if len(v)}, scene_box=self.scene_box.copy(),
                     background=self.background.copy(), format=self.format, root=self.root,
                     metadata=dict(self.metadata) | ({"frame_names": [self.frame_names()[k] for k in idx]}
                                                     if "frame_names" in self.metadata else {}))

    def downscaled(self, factor: int) -> "Scene":
        """The scene with images (area-averaged), masks and depth (nearest) ``factor`` times smaller,
        held in memory; cameras scaled to match. Sizes must divide by ``factor``."""
        if factor == 1:
            return self
        w, h = int(self.cameras.width[0]), int(self.cameras.height[0])
        if w % factor or h % factor or (self.cameras.width != w).any() or (self.cameras.height != h).any():
            raise DatasetError(f"cannot downscale {w}x{h} images by {factor}: sizes must be equal and divisible")
        size = (w // factor, h // factor)

        def shrink(array: np.ndarray, resample) -> np.ndarray:
            if array.ndim == 2:
                return np.asarray(Image.fromarray(array).resize(size, resample))
            return np.stack([shrink(array[..., c], resample) for c in range(array.shape[-1])], -1)

        images = np.stack([shrink(self.load_rgba(i).astype(np.float32), Image.Resampling.BOX) for i in range(len(self))])
        masks = depths = None
        if self.has_masks:
            masks = np.stack([shrink(self.load_mask(i) if self.load_mask(i) is not None else np.zeros((h, w), np.uint8),
                                     Image.Resampling.NEAREST) for i in range(len(self))])
        if self.has_depth:
            depths = np.stack([shrink(d if (d := self.load_depth(i)) is not None else np.zeros((h, w), np.float32),
                                      Image.Resampling.NEAREST) for i in range(len(self))])
        return Scene(cameras=self.cameras.scaled(1.0 / factor), images=images, masks=masks, mask_encoding="labels",
                     mask_classes=dict(self.mask_classes), depths=depths, times=self.times, points=self.points,
                     point_colors=self.point_colors, splits=dict(self.splits), scene_box=self.scene_box.copy(),
                     background=self.background.copy(), format=self.format, root=self.root,
                     metadata=dict(self.metadata) | {"downscaled": factor, "frame_names": self.frame_names()})

    def split(self, name: str) -> "Scene":
        """The frames of one named split as a scene of their own."""
        if name not in self.splits:
            raise DatasetError(f"no split '{name}' in this {self.format} scene; it has: {', '.join(self.splits)}")
        sub = self.subset(self.splits[name])
        sub.splits = {name: np.arange(len(sub))}
        return sub

    def frame_names(self) -> list[str]:
        """A unique stem per frame, for output files (``<frame stem>.png``).

        The image file's stem; where stems repeat (Blender's ``train/r_0`` and ``test/r_0``) the
        parent folder is prefixed (``train_r_0``).
        """
        if len(self.metadata.get("frame_names", ())) == len(self):  # in-memory copies keep their source's
            return list(self.metadata["frame_names"])
        if self.image_paths is None:
            return [f"frame_{i:05d}" for i in range(len(self))]
        stems = [p.stem for p in self.image_paths]
        if len(set(stems)) == len(stems):
            return stems
        names = [f"{p.parent.name}_{p.stem}" for p in self.image_paths]
        if len(set(names)) != len(names):
            return [f"{i:05d}_{s}" for i, s in enumerate(stems)]
        return names


def _numbers(value, shape: tuple, what: str, dtype=np.float64) -> np.ndarray:
    """``value`` as finite numbers of ``shape`` (-1: any length), or a :class:`DatasetError` naming ``what``."""
    try:
        array = np.asarray(value, dtype=dtype)
        array = array.reshape(shape)
    except (TypeError, ValueError):
        raise DatasetError(f"{what} must be {' x '.join('N' if n < 0 else str(n) for n in shape)} numbers, "
                           f"not {str(value)[:60]}") from None
    if not np.isfinite(array).all():
        raise DatasetError(f"{what} has NaN or Inf values")
    return array


def estimate_scene_box(cameras: Cameras, points: np.ndarray | None = None) -> np.ndarray:
    """A ``(2, 3)`` box around what the cameras look at.

    With sparse points: their 2nd-98th percentile, padded by 10%. Without: a cube around the point
    nearest to all optical axes (least squares), half as wide as the mean camera distance to it.
    """
    if points is not None and len(points) >= 10:
        lo, hi = np.percentile(points, 2, axis=0), np.percentile(points, 98, axis=0)
        pad = 0.1 * (hi - lo) + 1e-6
        return np.stack([lo - pad, hi + pad])
    focus = focus_point(cameras)
    half = 0.5 * np.mean(np.linalg.norm(cameras.centers - focus, axis=1)) + 1e-6
    return np.stack([focus - half, focus + half])


def focus_point(cameras: Cameras) -> np.ndarray:
    """The world point closest (least squares) to every camera's optical axis, ``(3,)``."""
    centers = cameras.centers
    axes = cameras.view_axes
    projectors = np.eye(3)[None] - axes[:, :, None] * axes[:, None, :]
    a = projectors.sum(0)
    b = np.einsum("nij,nj->i", projectors, centers)
    if len(cameras) < 2 or np.linalg.cond(a) > 1e8:  # parallel axes (e.g. one camera)
        return centers.mean(0) + axes.mean(0)
    return np.linalg.solve(a, b)
