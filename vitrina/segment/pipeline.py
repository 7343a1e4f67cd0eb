"""``segment``: product / stand / background label maps for the frames of a posed scene.

Per frame the first of these that exists wins: a user's mask (``user_masks`` folder), the dataset's
own mask (unless ``use_dataset_masks`` is off), an automatic one. Automatic masks come from:

1. sparse points (the scene's, or :func:`vitrina.capture.triangulate_known_poses` for posed
   datasets without points) -> support plane, product points and box, stand (:mod:`.geometry`);
2. a first GrabCut per view inside the product box's projection (:func:`.refine.first_trimap`);
3. a voxel volume over the box that keeps what most views call product, projected into every view,
   and a second GrabCut around that silhouette (the multi-view consistency; ``multiview=False``
   skips it): it removes what one view alone calls product and fills what one view alone misses;
4. the stand prism projected into every view, then a GrabCut of stand against background in a
   prism twice as wide (``stand_cut``): the prism is only the hull of the stand's SfM points,
   which stop short of its edges. The product is drawn over the stand.
Given masks take part in step 3 with ``given_weight`` votes each. bench/segment.py measures each
step against its absence.
"""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vitrina.datasets.scene import BACKGROUND, PRODUCT, STAND, Scene
from vitrina.errors import CaptureError
from vitrina.segment import refine
from vitrina.segment.geometry import Box, Geometry, GeometryConfig, analyse
from vitrina.segment.masks import SegmentError, dataset_labels, read_user_masks


@dataclass
class SegmentConfig:
    """Settings of :func:`segment` (sizes in pixels of the working images' long side).

    - ``work_size``: images are cut at this size and the labels scaled back up.
    - ``iterations``: GrabCut iterations per cut; ``seed_radius``: px around each product point's
      pixel that is surely product.
    - ``multiview``: the voxel volume and second cut; ``volume_resolution`` cells along the product
      box's longest side; ``keep``: fraction of the views' weight that must call a voxel product.
    - ``band``: px of the ring around the volume's silhouette that the second cut may reassign.
    - ``given_weight``: votes of a user's or the dataset's mask in the volume (an automatic one: 1).
    - ``min_points``: fewer scene points than this are triangulated anew from the images.
    - ``stand_cut``: refine the stand by color within its prism grown by ``stand_reach`` of its
      width (and down to the product's height below the support).
    - ``product_box``: ``(x0, y0, z0, x1, y1, z1)`` scene units, replaces the box found from points.
    - ``use_dataset_masks``: read the dataset's own masks (else compute automatic ones for them).
    """

    work_size: int = 400
    iterations: int = 5
    seed_radius: int = 1
    multiview: bool = True
    volume_resolution: int = 64
    keep: float = 0.9
    band: int = 2
    given_weight: float = 3.0
    min_points: int = 50
    stand_cut: bool = True
    stand_reach: float = 1.0
    product_box: tuple[float, ...] | None = None
    use_dataset_masks: bool = True
    geometry: GeometryConfig = field(default_factory=GeometryConfig)

    def __post_init__(self):
        if self.product_box is not None:
            box = np.asarray(self.product_box, dtype=np.float64).ravel()
            if box.shape != (6,) or not np.all(np.isfinite(box)) or np.any(box[3:] <= box[:3]):
                raise SegmentError("--product-box needs x0,y0,z0,x1,y1,z1 with x0 < x1, y0 < y1, z0 < z1 (scene units)")
        if self.work_size < 32:
            raise SegmentError("the working size must be at least 32 pixels")


@dataclass
class Segmentation:
    """Label maps of the segmented ``frames`` (scene indices): ``labels[k]`` uint8 ``(H, W)`` of frame
    ``frames[k]`` at its image's size, ``sources[k]`` one of "user", "dataset", "automatic"; ``report``
    is JSON-ready (sources, geometry, class fractions, timings, config)."""

    frames: np.ndarray
    labels: list[np.ndarray]
    sources: list[str]
    report: dict


def segment(scene: Scene, config: SegmentConfig | None = None, frames=None, user_masks: Path | None = None,
            log=None) -> Segmentation:
    """Label maps for ``frames`` of ``scene`` (default: all); see the module docstring."""
    cfg = config or SegmentConfig()
    log = log or (lambda _msg: None)
    started = time.perf_counter()
    frames = np.arange(len(scene)) if frames is None else np.asarray(frames, dtype=np.int64).reshape(-1)
    if not len(frames):
        raise SegmentError("no views to segment")
    given: dict[int, tuple[np.ndarray, str]] = {}
    if user_masks is not None:
        given = {i: (m, "user") for i, m in read_user_masks(user_masks, scene, frames).items()}
        log(f"{len(given)} of {len(frames)} views have a mask in {user_masks}")
    if cfg.use_dataset_masks:
        for i in frames:
            if int(i) not in given and (labels := dataset_labels(scene, int(i))) is not None:
                given[int(i)] = (labels, "dataset")
    todo = [int(i) for i in frames if int(i) not in given]
    report: dict = {"geometry": None, "timings_s": {}}
    result: dict[int, np.ndarray] = {i: m for i, (m, _) in given.items()}
    if todo:
        log(f"automatic masks for {len(todo)} views" + (f" ({len(given)} given)" if given else ""))
        sub = scene.subset(frames)
        position = {int(i): k for k, i in enumerate(frames)}
        auto, geo, timings = automatic(sub, cfg, [position[i] for i in todo],
                                       {position[i]: m for i, (m, _) in given.items()}, log)
        result |= {int(frames[k]): m for k, m in auto.items()}
        report["geometry"], report["timings_s"] = geo.summary(), timings
    labels = [result[int(i)] for i in frames]
    sources = [given[int(i)][1] if int(i) in given else "automatic" for i in frames]
    pixels = sum(m.size for m in labels)
    report |= {"views": len(frames), "sources": {s: sources.count(s) for s in ("user", "dataset", "automatic")},
               "fractions": {name: round(sum(int(np.count_nonzero(m == k)) for m in labels) / pixels, 4)
                             for k, name in ((BACKGROUND, "background"), (STAND, "stand"), (PRODUCT, "product"))},
               "config": asdict(cfg)}
    report["timings_s"]["total"] = round(time.perf_counter() - started, 3)
    return Segmentation(frames, labels, sources, report)


def scene_points(scene: Scene, cfg: SegmentConfig, log) -> np.ndarray | None:
    """The scene's sparse points, or SfM points triangulated with its known poses; None when
    triangulation fails (too little texture)."""
    from vitrina.sfm import scene_points as points_of

    if scene.points is None or len(scene.points) < cfg.min_points:
        log(f"triangulating SfM points in {len(scene)} views with the known poses")
    try:
        return points_of(scene, min_points=cfg.min_points)[0]
    except CaptureError as exc:
        log(f"no SfM points ({str(exc).splitlines()[0]}): the product box is the scene box")
        return None


def automatic(scene: Scene, cfg: SegmentConfig, todo: list[int], given: dict[int, np.ndarray],
              log) -> tuple[dict[int, np.ndarray], Geometry, dict]:
    """Automatic label maps of frames ``todo`` (full size), using ``given`` label maps of others;
    returns them with the geometry and the stage timings (s)."""
    timings: dict[str, float] = {}
    clock = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[name] = round(now - clock, 3)
        clock = now

    points = scene_points(scene, cfg, log)
    lap("points")
    cams = refine.working_cameras(scene.cameras, cfg.work_size)
    size = lambda i: (int(cams.width[i]), int(cams.height[i]))  # noqa: E731
    images = [refine.to_working(scene.load_image(i), size(i)) for i in range(len(scene))]
    box = Box.from_corners(cfg.product_box) if cfg.product_box is not None else None
    geo = analyse(points, scene.cameras, cfg.geometry, product_box=box, fallback_box=scene.scene_box,
                  background_likeness=lambda p: refine.border_likeness(images, cams, p))
    for note in geo.notes:
        log(note)
    lap("geometry")

    # Product masks at working size: given ones resized, automatic ones cut.
    product = {i: cv2.resize((m == PRODUCT).astype(np.uint8), size(i), interpolation=cv2.INTER_NEAREST).astype(bool)
               for i, m in given.items()}
    first = {}
    for i in todo:
        region = refine.box_region(cams, i, geo.box)
        seeds = refine.disc_mask(region.shape, cams, i, geo.product_points, cfg.seed_radius)
        first[i] = refine.grabcut(images[i], refine.first_trimap(images[i], region, seeds), cfg.iterations)
    lap("grabcut")
    log(f"first cut of {len(todo)} views: {timings['grabcut']:.1f} s")
    masks = first
    if cfg.multiview:
        centers, cell = refine.voxel_centers(geo.box, cfg.volume_resolution)
        both = product | first
        views = [both[i] for i in range(len(scene))]
        weights = np.array([cfg.given_weight if i in given else 1.0 for i in range(len(scene))])
        occupied = centers[refine.carve(centers, cams, views, weights, cfg.keep)]
        hulls = {i: refine.splat(occupied, cell, cams, i) for i in todo}
        lap("volume")
        log(f"volume: {len(occupied)} of {len(centers)} voxels are product; second cut")
        masks = {i: refine.grabcut(images[i], refine.hull_trimap(hulls[i], first[i], cfg.band), cfg.iterations)
                 for i in todo}
        lap("second_grabcut")

    out = {}
    if geo.stand is not None:
        reach = geo.stand.grown(cfg.stand_reach, -geo.stats["product_height"])
    for i in todo:
        labels = np.zeros(masks[i].shape, np.uint8)
        if geo.stand is not None:
            stand = refine.stand_region(cams, i, geo.stand)
            if cfg.stand_cut:
                seeds = refine.disc_mask(stand.shape, cams, i, geo.stand.points, cfg.seed_radius)
                trimap = refine.stand_trimap(stand, refine.stand_region(cams, i, reach), seeds, masks[i])
                stand = refine.grabcut(images[i], trimap, cfg.iterations)
            labels[stand] = STAND
        labels[masks[i]] = PRODUCT
        out[i] = upsample_labels(labels, (int(scene.cameras.width[i]), int(scene.cameras.height[i])))
    lap("labels")
    return out, geo, timings


def upsample_labels(labels: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """A label map resized to ``size = (w, h)``: each class's indicator is interpolated bilinearly
    and the largest wins, which keeps edges smooth (nearest neighbour would make them blocky)."""
    if (labels.shape[1], labels.shape[0]) == tuple(size):
        return labels
    classes = np.array([BACKGROUND, STAND, PRODUCT], np.uint8)
    scores = np.stack([cv2.resize((labels == k).astype(np.float32), size, interpolation=cv2.INTER_LINEAR)
                       for k in classes])
    return classes[np.argmax(scores, axis=0)]
