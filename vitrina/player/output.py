"""``vitrina render``: render an asset from given, orbit or dataset cameras to PNG frames or an MP4."""
from __future__ import annotations

import json
import os
from dataclasses import asdict
from pathlib import Path

import numpy as np
from PIL import Image

from vitrina.asset import read_asset
from vitrina.cameras import Cameras
from vitrina.errors import VitrinaError
from vitrina.player.cameras import cameras_from_json, orbit_cameras
from vitrina.player.scene import PlayerScene, RenderConfig


def atomic_write(path: Path, write) -> None:
    """Write through ``write(tmp_path)`` to a temporary name beside ``path``, then rename."""
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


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
                 times=None) -> dict:
    """Render every camera; ``out`` is a folder (``<stem>.png`` and ``render.json``) or an ``.mp4``.
    Returns the summary (per-frame ms, samples per ray, PSNR against ``ground_truth(k)`` when given).

    Dynamic objects are shown at ``times[k]`` (normalised clip time, a dataset frame's ``time``) for
    camera k, or without ``times`` at ``k / fps`` seconds of playback (an orbit video animates)."""
    asset = read_asset(asset_path)
    if asset.dynamic:
        from vitrina.player.dynamic import AnimatedScene

        animated = AnimatedScene(asset)
        scene_at = (lambda k: animated.at(clip=float(times[k]))) if times is not None else \
            (lambda k: animated.at(seconds=k / fps))
    else:
        static = PlayerScene.from_asset(asset)
        scene_at = lambda k: static  # noqa: E731
    out = Path(out)
    video = out.suffix.lower() == ".mp4"
    if video and ground_truth is not None:
        ground_truth = None  # a video is for looking at; per-frame PSNR goes with PNG output
    (out.parent if video else out).mkdir(parents=True, exist_ok=True)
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
            atomic_write(out / f"{stems[k]}.png", lambda p, im=image: Image.fromarray(im).save(p, format="PNG"))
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
        atomic_write(out / "render.json", lambda p: p.write_text(json.dumps(summary, indent=2)))
    return summary


def _write_mp4(path: Path, frames: list[np.ndarray], fps: int) -> None:
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio needs)
    except ImportError:
        raise VitrinaError("writing .mp4 needs imageio-ffmpeg (pip install imageio-ffmpeg); "
                           "or give a folder for PNG frames") from None

    def write(tmp: Path):
        with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", quality=8, macro_block_size=2,
                                pixelformat="yuv420p") as writer:
            for frame in frames:
                writer.append_data(frame)

    atomic_write(path, write)
