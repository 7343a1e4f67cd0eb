"""``vitrina render``: render an asset from given, orbit or dataset cameras to PNG frames or an MP4."""
from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
from PIL import Image

from vitrina.asset import Asset, read_asset
from vitrina.cameras import Cameras
from vitrina.errors import VitrinaError
from vitrina.memory import check_memory, default_limit
from vitrina.outputs import SIGNATURE, atomic_file, atomic_text, make_folder
from vitrina.player.cameras import cameras_from_json, orbit_cameras
from vitrina.player.scene import PlayerScene, RenderConfig


MAX_SIDE = 16384  # pixels: WebGL's common texture limit; bounds a frame's buffers
PIXEL_BYTES = 64  # a frame's buffers per pixel: the kernel's output and count, the image, its PSNR copies
VOXEL_BYTES = {False: 2 * 4 * 4, True: 2 * 13 * 4}  # a stored voxel decoded, twice (per level, then the pool)


def check_render_options(step_ratio: float, fps: int) -> None:
    if not math.isfinite(step_ratio) or not 0.01 <= step_ratio <= 100:
        raise VitrinaError(f"--step-ratio {step_ratio}: give a step between 0.01 and 100 level-0 voxels")
    if not 1 <= fps <= 240:
        raise VitrinaError(f"--fps {fps}: give 1 to 240 frames a second")


def parse_size(text: str) -> tuple[int, int]:
    """``"WxH"`` -> ``(W, H)``, each side 1 to :data:`MAX_SIDE` pixels."""
    try:
        size = tuple(int(v) for v in text.lower().split("x"))
        assert len(size) == 2 and min(size) > 0
    except (ValueError, AssertionError):
        raise VitrinaError(f"--size {text}: expected WxH, e.g. 720x860") from None
    if max(size) > MAX_SIDE:
        raise VitrinaError(f"--size {text}: at most {MAX_SIDE} pixels a side")
    return size


def render_peak_bytes(asset: Asset, cameras: Cameras, video: bool) -> int:
    """The render's peak memory, estimated before anything is decoded: the decoded brick pool, the
    largest frame's buffers and, for a video, every frame held until the encoder runs."""
    levels = [lv for obj in [asset.static, *asset.dynamic] for lv in obj.levels]
    voxels = sum(lv.brick_count * lv.brick_size ** 3 for lv in levels)
    pixels = (cameras.width.astype(np.int64) * cameras.height.astype(np.int64))
    frames = 3 * int(pixels.sum()) if video else 0
    return voxels * VOXEL_BYTES[any(lv.view is not None for lv in levels)] + PIXEL_BYTES * int(pixels.max()) + frames


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return (np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8)


def select_cameras(camera: str | None = None, orbit: int | None = None, data: Path | None = None,
                   split: str = "test", every: int = 8, size: tuple[int, int] = (720, 860), box=None):
    """(cameras, output stems, ground-truth loader or None, background override or None) for exactly one
    of ``camera`` (JSON file or text), ``orbit`` (N views around ``box``) or ``data`` (a dataset split)."""
    if sum(v is not None for v in (camera, orbit, data)) != 1:
        raise VitrinaError("give exactly one of --camera, --orbit, --data")
    if camera is not None:
        cams, stems = cameras_from_json(camera)
        return cams, stems, None, None
    if orbit is not None:
        if not 1 <= orbit <= 10000:
            raise VitrinaError(f"--orbit {orbit}: give 1 to 10000 views")
        return orbit_cameras(box, orbit, *size), [f"orbit_{k:03d}" for k in range(orbit)], None, None
    from vitrina.datasets import load

    scene = load(data)
    if every < 1:
        raise VitrinaError(f"--every {every}: give a positive step")
    if split not in scene.splits:
        raise VitrinaError(f"no split '{split}' in {data}; it has: {', '.join(scene.splits)}")
    frames = scene.splits[split][::every]
    names = scene.frame_names()  # the stems vitrina eval writes, so renders line up file by file
    return (scene.cameras[frames], [names[i] for i in frames], (lambda k: scene.load_image(int(frames[k]))),
            scene.background)


def data_times(data: Path | None, split: str = "test", every: int = 8):
    """Per-frame times of the cameras :func:`select_cameras` takes from ``data`` (None: no times)."""
    if data is None:
        return None
    from vitrina.datasets import load

    scene = load(data)
    return None if scene.times is None or split not in scene.splits else scene.times[scene.splits[split][::every]]


def render_asset(asset_path: Path, out: Path, cameras: Cameras, stems: list[str], ground_truth=None,
                 background=None, config: RenderConfig = RenderConfig(), fps: int = 30, log=print,
                 times=None, max_memory: int | None = None) -> dict:
    """Render every camera; ``out`` is a folder (``<stem>.png`` and ``render.json``) or an ``.mp4``.
    Returns the summary (per-frame ms, samples per ray, PSNR against ``ground_truth(k)`` when given).

    Dynamic objects are shown at ``times[k]`` (normalised clip time, a dataset frame's ``time``) for
    camera k, or without ``times`` at ``k / fps`` seconds of playback (an orbit video animates).
    ``out`` was checked by the caller (:func:`vitrina.outputs.check_file` / ``check_folder``)."""
    asset = read_asset(asset_path)
    out = Path(out)
    video = out.suffix.lower() == ".mp4"
    if max(int(cameras.width.max()), int(cameras.height.max())) > MAX_SIDE:
        raise VitrinaError(f"a camera is {int(cameras.width.max())}x{int(cameras.height.max())}: at most {MAX_SIDE} "
                           "pixels a side")
    check_memory(render_peak_bytes(asset, cameras, video), max_memory or default_limit(),
                 f"rendering {len(cameras)} frame(s) of up to {int(cameras.width.max())}x{int(cameras.height.max())}",
                 "render fewer or smaller frames, or PNG frames instead of a video")
    if asset.dynamic:
        from vitrina.player.dynamic import AnimatedScene

        animated = AnimatedScene(asset)
        scene_at = (lambda k: animated.at(clip=float(times[k]))) if times is not None else \
            (lambda k: animated.at(seconds=k / fps))
    else:
        static = PlayerScene.from_asset(asset)
        scene_at = lambda k: static  # noqa: E731
    if video and ground_truth is not None:
        ground_truth = None  # a video is for looking at; per-frame PSNR goes with PNG output
    if not video:
        make_folder(out, "frames", replace=True)
    frames, records = [], []
    for k in range(len(cameras)):
        result = scene_at(k).render(cameras, k, config, background)
        image = _to_uint8(result["rgb"])
        record = {"frame": stems[k], "ms": round(result["seconds"] * 1000, 1),
                  "samples_per_ray": round(float(result["samples"].mean()), 2)}
        if ground_truth is not None:
            from vitrina.evaluate import psnr

            record["psnr"] = round(psnr(result["rgb"], ground_truth(k)), 3)
        if video:
            frames.append(image)
        else:
            with atomic_file(out / f"{stems[k]}.png") as tmp:
                Image.fromarray(image).save(tmp, format="PNG")
        records.append(record)
        log(f"  {stems[k]}: {record['ms']:.0f} ms, {record['samples_per_ray']:.1f} samples/ray"
            + (f", PSNR {record['psnr']:.2f} dB" if "psnr" in record else ""))
    if video:
        _write_mp4(out, frames, fps)
    summary = {"asset": str(asset_path), "out": str(out), "frames": len(records),
               "ms_mean": round(float(np.mean([r["ms"] for r in records])), 1),
               "samples_per_ray_mean": round(float(np.mean([r["samples_per_ray"] for r in records])), 2),
               "config": asdict(config), "per_frame": records}
    if ground_truth is not None:
        summary["psnr_mean"] = round(float(np.mean([r["psnr"] for r in records])), 3)
    if not video:
        atomic_text(out / "render.json", json.dumps(summary, indent=2))
    return summary


def _write_mp4(path: Path, frames: list[np.ndarray], fps: int) -> None:
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio needs)
    except ImportError:
        raise VitrinaError("writing .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                           "or give a folder for PNG frames") from None

    with atomic_file(path) as tmp:
        with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", quality=8, macro_block_size=2,
                                pixelformat="yuv420p", output_params=["-metadata", f"comment={SIGNATURE}"]) as writer:
            for frame in frames:
                writer.append_data(frame)
