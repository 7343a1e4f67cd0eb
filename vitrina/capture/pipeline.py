"""``process``: photos or a video -> a posed, normalised ``scene/`` with its capture report.

Stages: intake (read, orient, working copies) -> checks (size, blur, exposure) -> SfM (features,
matching, mapping) -> undistortion -> normalisation and sparse depth -> semantic masks
(:mod:`vitrina.segment`, unless ``segment`` is off) -> write. Each stage reports
progress through ``log`` and its time in the report. The output appears only when everything
succeeded (written beside it, then renamed into place).
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vitrina.capture import intake
from vitrina.sfm import reconstruct as sfm
from vitrina.sfm.depth import sparse_depth
from vitrina.capture.intake import Log, Shot
from vitrina.errors import CaptureError
from vitrina.capture.normalize import compute_normalization, normalize_scene
from vitrina.configs import jsonable
from vitrina.datasets.transforms import replace_dir, write_scene
from vitrina.outputs import check_folder

REPORT_NAME = "capture_report.json"
MAX_NAMES_IN_ERROR = 6  # a one-line error names this many images, then counts the rest
MAX_DEPTH = 65535 * 1e-3  # the deepest value depth/ can store (16-bit millimetres); farther would clip


@dataclass
class CaptureConfig:
    """Settings of :func:`process` (sizes in pixels of the long image side).

    - ``frames``: frames taken from a video; ``max_size``: output image size; ``sfm_max_size``: the
      size SfM works at (larger is slower, rarely more accurate for 800 px output).
    - ``camera_model`` / ``single_camera``: COLMAP model, shared by all images (one phone, one zoom).
    - ``matcher``: "auto" (exhaustive for photos, sequential for video), "exhaustive", "sequential".
    - ``blur_threshold``: a photo below this fraction of the set's median sharpness is blurred;
      ``drop_blurry`` drops it (default) instead of only noting it. ``clipped_threshold``: fraction
      of black/white pixels above which a photo (more clipped than the set) is dropped.
    - ``min_images`` usable images and ``min_registered`` fraction placed, else a :class:`CaptureError`.
    - ``depth_min_track`` / ``depth_max_error``: which SfM points make the sparse depth maps.
    - ``segment``: product / stand / background label maps (``masks/``) from the SfM points.
    """

    frames: int = 20
    max_size: int = 800
    sfm_max_size: int = 1024
    camera_model: str = "SIMPLE_RADIAL"
    single_camera: bool = True
    matcher: str = "auto"
    max_features: int = 8192
    blur_threshold: float = 0.3
    drop_blurry: bool = True
    clipped_threshold: float = 0.5
    min_images: int = 8
    min_registered: float = 0.6
    depth_min_track: int = 3
    depth_max_error: float = 2.0
    seed: int = 0
    overwrite: bool = False
    segment: bool = True

    def __post_init__(self):
        if self.matcher not in ("auto", *sfm.MATCHERS):
            raise CaptureError(f"unknown matcher '{self.matcher}'; choose auto, {', '.join(sfm.MATCHERS)}")
        if self.frames < self.min_images:
            raise CaptureError(f"--frames {self.frames} is too few: SfM needs at least {self.min_images} images")
        if self.max_size < 64 or self.sfm_max_size < 64:
            raise CaptureError("--max-size must be at least 64 pixels")


def _check_paths(source: Path, out: Path, overwrite: bool) -> None:
    if not source.exists():
        raise CaptureError(f"{source} does not exist: give a folder of JPG/PNG photos or an mp4/mov video")
    if source.is_file() and source.suffix.lower() not in intake.VIDEO_SUFFIXES:
        raise CaptureError(f"{source} is neither a folder of photos nor a video (.mp4, .mov, .m4v)")
    src, dst = source.resolve(), out.resolve()
    if src == dst or src.is_relative_to(dst):
        raise CaptureError(f"the output {out} would replace the input {source}; choose another output folder")
    check_folder(out, "scene", overwrite, inputs=[source])


def _names(shots: list[Shot], causes: dict[str, str] | None = None) -> str:
    label = [f"{s.source} ({causes[s.name]})" if causes else s.source for s in shots]
    more = len(label) - MAX_NAMES_IN_ERROR
    return ", ".join(label[:MAX_NAMES_IN_ERROR]) + (f" and {more} more" if more > 0 else "")


def process(source: Path, out: Path, config: CaptureConfig | None = None, log: Log | None = None) -> dict:
    """Turn ``source`` (a folder of photos, or a video) into a ``scene/`` at ``out``; returns the report.

    Raises :class:`CaptureError` (one actionable line) when the capture cannot make a scene: too
    few usable images, under ``min_registered`` of them placed by SfM, an existing output.
    """
    cfg = config or CaptureConfig()
    log = log or (lambda _msg: None)
    source, out = Path(source), Path(out)
    _check_paths(source, out, cfg.overwrite)
    is_video = source.is_file()
    timings: dict[str, float] = {}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="vitrina-process-") as tmp:
        work = Path(tmp)
        (work / "images").mkdir()
        stage = time.perf_counter()
        intake_log = lambda msg: log(f"intake: {msg}")  # noqa: E731
        skipped: list[dict] = []
        if is_video:
            shots = intake.read_video(source, work / "images", cfg.frames, cfg.sfm_max_size, cfg.max_size, intake_log)
        else:
            shots, skipped = intake.read_photos(source, work / "images", cfg.sfm_max_size, cfg.max_size, intake_log)
        timings["intake"] = time.perf_counter() - stage
        if not shots:
            raise CaptureError(f"no readable JPG/PNG photos in {source}")

        stage = time.perf_counter()
        intake.check_shots(shots, cfg.blur_threshold, cfg.clipped_threshold, cfg.drop_blurry)
        timings["checks"] = time.perf_counter() - stage
        dropped = [s for s in shots if s.status == "dropped"]
        usable = [s for s in shots if s.status == "usable"]
        log(f"checks: {len(usable)} of {len(shots)} images usable"
            + (f"; dropped {_names(dropped, {s.name: s.reason for s in dropped})}" if dropped else ""))
        if len(usable) < cfg.min_images:
            why = f", {len(dropped)} dropped: {_names(dropped, {s.name: s.reason for s in dropped})}" if dropped else ""
            raise CaptureError(f"only {len(usable)} usable images{why}; vitrina needs at least {cfg.min_images}: "
                               "take 15-20 sharp photos around the product")

        matcher = cfg.matcher if cfg.matcher != "auto" else ("sequential" if is_video else "exhaustive")
        names = [s.path.name for s in usable]
        try:
            rec, db = sfm.reconstruct(work / "images", work, names, camera_model=cfg.camera_model,
                                      single_camera=cfg.single_camera, matcher=matcher,
                                      max_features=cfg.max_features, seed=cfg.seed, log=log, timings=timings)
        except RuntimeError as exc:  # pycolmap reports its failures as RuntimeError
            raise CaptureError(f"structure from motion failed: {str(exc).splitlines()[0]}") from None
        placed = set() if rec is None else {img.name for img in rec.images.values() if img.has_pose}
        failed = [s for s in usable if s.path.name not in placed]
        median_sharpness = float(np.median([s.sharpness for s in shots])) or 1.0
        causes = {}
        if failed:
            found = sfm.diagnose(db, rec, [s.path.name for s in failed],
                                 {s.path.name: s.sharpness / median_sharpness for s in usable})
            causes = {s.name: found[s.path.name] for s in failed}
        for shot in usable:
            shot.status = "registered" if shot.path.name in placed else "not registered"
            shot.reason = causes.get(shot.name)
        if len(placed) < cfg.min_registered * len(usable):
            raise CaptureError(
                f"only {len(placed)} of {len(usable)} images could be placed ({len(placed) / len(usable):.0%}, "
                f"need {cfg.min_registered:.0%}): {_names(failed, causes)}; retake them sharp, each overlapping "
                "the next by about two thirds, with textured surfaces in view")
        if failed:
            log(f"mapping: not placed: {_names(failed, causes)}")

        stage = time.perf_counter()
        log(f"undistort: {len(placed)} images to at most {cfg.max_size} px")
        scene, model = sfm.undistort(rec, work / "images", work / "undistorted", cfg.max_size)
        timings["undistort"] = time.perf_counter() - stage

        stage = time.perf_counter()
        reliable = model.reliable(cfg.depth_min_track, cfg.depth_max_error)
        norm = compute_normalization(scene.cameras, model, reliable)
        scene, model = normalize_scene(scene, model, norm)
        depths = sparse_depth(scene.cameras, model, cfg.depth_min_track, cfg.depth_max_error)
        depths[depths > MAX_DEPTH] = 0.0  # unknown rather than a wrong, clipped value
        scene.depths = depths
        scene.format = "capture"
        scene.metadata = {"normalization": norm.as_dict(), "capture_report": REPORT_NAME}
        log(f"normalise: centre, +z up, scale {norm.scale:.4g}; sparse depth from {int(reliable.sum())} points")
        timings["normalize"] = time.perf_counter() - stage

        if cfg.segment:
            stage = time.perf_counter()
            _segment(scene, log)
            timings["segment"] = time.perf_counter() - stage
        report = _report(source, out, cfg, matcher, shots, skipped, rec, scene, model, reliable, norm)
        if cfg.segment:
            report["segment"] = {k: scene.metadata["segment"][k] for k in ("sources", "fractions", "geometry")}
        log(f"write: {out}")
        _write(scene, report, out, cfg.overwrite, timings, started)
    return report


def _segment(scene, log: Log) -> None:
    """Label maps for every view into ``scene.masks`` (written by write_scene as ``masks/``), the
    segmentation's record into ``scene.metadata["segment"]``."""
    from vitrina.datasets.scene import SEMANTIC_CLASSES
    from vitrina.segment import SegmentConfig, segment
    from vitrina.segment.output import record

    seg = segment(scene, SegmentConfig(), log=lambda msg: log(f"segment: {msg}"))
    scene.masks, scene.mask_paths, scene.mask_classes = seg.labels, None, dict(SEMANTIC_CLASSES)
    scene.metadata["segment"] = record(seg, [f"masks/{name}.png" for name in scene.frame_names()])
    log(f"segment: product {seg.report['fractions']['product']:.0%}, stand {seg.report['fractions']['stand']:.0%} "
        "of the pixels")


def _report(source, out, cfg, matcher, shots, skipped, rec, scene, model, reliable, norm) -> dict:
    median = float(np.median([s.sharpness for s in shots])) or 1.0
    by_name = {p.stem: k for k, p in enumerate(scene.image_paths)}
    images = []
    for s in shots:
        entry = {"name": s.name, "source": s.source, "size": list(s.size), "status": s.status,
                 "reason": s.reason, "sharpness_relative": round(s.sharpness / median, 4),
                 "clipped_fraction": round(s.clipped, 4), "notes": s.notes}
        if s.name in by_name:
            k = by_name[s.name]
            entry["points_seen"] = int(len(model.observations[k]))
            entry["depth_pixels"] = int(np.count_nonzero(scene.depths[k]))
        images.append(entry)
    count = lambda status: sum(s.status == status for s in shots)  # noqa: E731
    camera = next(iter(rec.cameras.values()))
    cams = scene.cameras
    return {
        "input": str(source), "output": str(out), "kind": "video" if source.is_file() else "photos",
        "counts": {"images": len(shots), "registered": count("registered"), "not_registered": count("not registered"),
                   "dropped": count("dropped"), "skipped_files": len(skipped)},
        "images": images, "skipped_files": skipped,
        "sfm": {"matcher": matcher, "camera_model": camera.model.name, "camera_params": [float(p) for p in camera.params],
                "cameras": rec.num_cameras(), "points": int(len(model.points)),
                "reliable_points": int(reliable.sum()),
                "mean_track_length": float(np.mean(model.track_lengths)),
                "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error())},
        "output_camera": {"model": "PINHOLE", "width": int(cams.width[0]), "height": int(cams.height[0]),
                          "fl_x": float(cams.fx[0]), "fl_y": float(cams.fy[0])},
        "normalization": norm.as_dict(),
        "depth": {"min_track": cfg.depth_min_track, "max_error_px": cfg.depth_max_error,
                  "median_pixels_per_view": float(np.median([np.count_nonzero(d) for d in scene.depths]))},
        "config": asdict(cfg),
    }


def _write(scene, report: dict, out: Path, overwrite: bool, timings: dict, started: float) -> None:
    """Write scene + report to a staging folder beside ``out``, then rename it into place."""
    stage = time.perf_counter()
    staging = out.parent / f".{out.name}.staging-{os.getpid()}"
    try:
        write_scene(scene, staging)
        check_folder(out, "scene", overwrite)  # again: it may have appeared or changed while we worked
        timings["write"] = time.perf_counter() - stage
        timings["total"] = time.perf_counter() - started
        report["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
        with open(staging / REPORT_NAME, "w") as f:
            json.dump(jsonable(report), f, indent=2)
        replace_dir(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
