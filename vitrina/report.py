"""The run report: ``report.json`` (every number) and ``report.html`` (the same, with pictures).

It gathers what the chain wrote (``scene/capture_report.json``, ``run/metrics.jsonl``,
``run/renders/``, the baked assets) and measures what only the asset can tell: the player's render
of each held-out view (ground truth | render | error), its frame times, and a turntable video. PSNR
is given over the whole frame and inside the product's mask (the scene's label maps), field and asset.
Plots are drawn with PIL (matplotlib is not a dependency: it would be the heaviest one for two
line charts).
"""
from __future__ import annotations

import html
import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from vitrina.datasets.scene import PRODUCT
from vitrina.errors import VitrinaError
from vitrina.evaluate.metrics import psnr, ssim

REPORT_DIR = "report"  # images, plots and the video, beside report.html


@dataclass
class ReportConfig:
    max_holdout: int = 4  # held-out views shown (and rendered by the player)
    turntable_frames: int = 48  # 0: no video
    turntable_size: tuple[int, int] = (320, 384)  # W, H px of the turntable (a phone-sized preview)
    fps: int = 24
    error_gain: float = 4.0  # the error image shows |render - truth| x this (small errors stay visible)


def _atomic_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def _png(path: Path, rgb: np.ndarray) -> None:
    tmp = path.with_name(f".{path.stem}.tmp-{os.getpid()}.png")
    Image.fromarray(np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)).save(tmp)
    os.replace(tmp, path)


def line_plot(series: list[tuple[str, np.ndarray, np.ndarray, tuple]], x_label: str, y_label: str,
              size: tuple[int, int] = (560, 300), log_y: bool = False) -> Image.Image:
    """A line chart: ``series`` of (name, x (N,), y (N,), RGB color), axes with 5 ticks each, a legend."""
    w, h = size
    left, right, top, bottom = 64, 16, 16, 44
    img = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(img)
    xs = np.concatenate([s[1] for s in series])
    ys = np.concatenate([s[2] for s in series])
    transform = (lambda v: np.log10(np.maximum(v, 1e-12))) if log_y else (lambda v: np.asarray(v, float))
    x0, x1 = float(xs.min()), float(xs.max()) if xs.max() > xs.min() else float(xs.min()) + 1
    ty = transform(ys)
    y0, y1 = float(ty.min()), float(ty.max()) if ty.max() > ty.min() else float(ty.min()) + 1
    px = lambda x: left + (np.asarray(x, float) - x0) / (x1 - x0) * (w - left - right)  # noqa: E731
    py = lambda y: h - bottom - (y - y0) / (y1 - y0) * (h - top - bottom)  # noqa: E731
    draw.rectangle([left, top, w - right, h - bottom], outline=(120, 120, 120))
    for k in range(5):
        fx, fy = x0 + (x1 - x0) * k / 4, y0 + (y1 - y0) * k / 4
        draw.line([px(fx), h - bottom, px(fx), h - bottom + 4], fill=(80, 80, 80))
        draw.text((px(fx) - 12, h - bottom + 6), f"{fx:.0f}", fill=(40, 40, 40))
        label = f"{10 ** fy:.2g}" if log_y else f"{fy:.3g}"
        draw.line([left - 4, py(fy), left, py(fy)], fill=(80, 80, 80))
        draw.text((4, py(fy) - 6), label, fill=(40, 40, 40))
    draw.text(((w - len(x_label) * 6) // 2, h - 16), x_label, fill=(0, 0, 0))
    draw.text((left + 6, top + 4), y_label, fill=(0, 0, 0))
    for k, (name, x, y, color) in enumerate(series):
        points = list(zip(px(x).tolist(), py(transform(y)).tolist()))
        if len(points) > 1:
            draw.line(points, fill=color, width=2)
        draw.text((w - right - 150, top + 4 + 14 * k), f"- {name}", fill=color)
    return img


def training_curves(metrics_path: Path, out_dir: Path) -> dict:
    """PSNR and loss against training time (PNG plots) from ``metrics.jsonl``; returns their files."""
    records = [json.loads(line) for line in Path(metrics_path).read_text().splitlines() if line.strip()]
    if not records:
        return {}
    t = np.array([r["time"] for r in records], float)
    plots = {}
    psnr_series = [("train PSNR (batch)", t, np.array([r["psnr"] for r in records]), (31, 119, 180))]
    line_plot(psnr_series, "training time, s", "PSNR, dB").save(out_dir / "curve_psnr.png")
    plots["psnr"] = f"{REPORT_DIR}/curve_psnr.png"
    loss_series = [("loss", t, np.array([r["loss"] for r in records]), (214, 39, 40))]
    line_plot(loss_series, "training time, s", "loss (log)", log_y=True).save(out_dir / "curve_loss.png")
    plots["loss"] = f"{REPORT_DIR}/curve_loss.png"
    return {"plots": plots, "steps": int(records[-1]["step"]), "seconds": float(t[-1]),
            "final_batch_psnr": round(float(records[-1]["psnr"]), 3)}


def error_image(render: np.ndarray, truth: np.ndarray, gain: float) -> np.ndarray:
    """``|render - truth|`` averaged over RGB, times ``gain``, as a black (exact) to yellow (wrong) map."""
    err = np.clip(np.abs(render - truth).mean(-1) * gain, 0, 1)
    return np.stack([np.clip(2 * err, 0, 1), np.clip(2 * err - 0.5, 0, 1) * 0.9 + err * 0.1, err * 0.15], -1)


def product_psnr(render: np.ndarray, truth: np.ndarray, scene, i: int) -> float | None:
    """PSNR inside the product's pixels of frame ``i`` (the scene's label maps, label PRODUCT); None
    when the scene has no labels or the frame shows no product."""
    labels = scene.load_mask(i) if scene.has_masks else None
    if labels is None or labels.shape != truth.shape[:2] or not (labels == PRODUCT).any():
        return None
    return round(psnr(render, truth, labels == PRODUCT), 3)


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return round(float(np.mean(values)), 3) if values else None


def field_held_out(run_dir: Path, scene, metrics: dict) -> dict:
    """The field's held-out numbers from ``run/renders`` (what training rendered and scored there), with
    PSNR inside the product's mask per frame (from the rendered PNGs) and its mean."""
    index = {name: k for k, name in enumerate(scene.frame_names())}
    rows = []
    for stem, m in metrics["frames"].items():
        path = Path(run_dir) / "renders" / f"{stem}.png"
        inside = None
        if stem in index and path.exists():
            render = np.asarray(Image.open(path).convert("RGB"), np.float32) / 255
            inside = product_psnr(render, scene.load_image(index[stem]), scene, index[stem])
        rows.append({"frame": stem, "psnr": m["psnr"], "ssim": m["ssim"], "psnr_product": inside})
    return {"psnr": metrics["psnr"], "ssim": metrics["ssim"], "lpips": metrics["lpips"], "frames": len(rows),
            "psnr_product": _mean(r["psnr_product"] for r in rows), "per_frame": rows}


def environment(run_dir: Path):
    """The run's learned environment map as ``dirs (N, 3) -> rgb (N, 3)`` (NumPy), or None when it has
    a constant background."""
    import torch

    from vitrina.fields.background import EnvironmentMap
    from vitrina.checkpoint import load_field

    logits = load_field(run_dir)[2].get("envmap")
    if logits is None:
        return None
    envmap = EnvironmentMap(logits.shape[2])
    with torch.no_grad():
        envmap.logits.copy_(logits)
    return lambda dirs: envmap(torch.from_numpy(np.ascontiguousarray(dirs, np.float32))).detach().numpy()


def _on_background(render, cameras, i: int, background) -> tuple[np.ndarray, dict]:
    """``(rgb, the player's output)`` of ``render(background color or None)`` for camera i, with the run's
    environment map ``background`` (None: the asset's own color) composited behind the asset."""
    if background is None:
        out = render(None)
        return out["rgb"], out
    out = render(np.zeros(3, np.float32))
    _, dirs = cameras.image_rays(i)
    dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    env = background(dirs.reshape(-1, 3)).reshape(out["rgb"].shape)
    return out["rgb"] + (1.0 - out["opacity"])[..., None] * env, out


def held_out_views(asset: Path, scene, frames, out_dir: Path, config: ReportConfig, background=None) -> dict:
    """The player's render of each held-out frame beside its photo and the error: PSNR (whole frame and
    inside the product's mask) / SSIM of the asset and the player's frame times at the capture's resolution.

    The asset stores no environment map (the viewer draws a constant color around it), so with
    ``background`` (the run's environment map, see :func:`environment`) the asset is rendered on
    black and that map is composited behind it: the photo's surroundings are then not counted as the
    asset's error, and what remains is the reconstruction, bake and quantization inside the box."""
    from vitrina.asset import read_asset
    from vitrina.player import PlayerScene, RenderConfig

    player = PlayerScene.from_asset(read_asset(asset))
    names = scene.frame_names()
    rows = []
    for i in list(frames)[:config.max_holdout]:
        i = int(i)
        truth = scene.load_image(i)
        render, out = _on_background(lambda bg: player.render(scene.cameras, i, RenderConfig(), background=bg),
                                     scene.cameras, i, background)
        stem = names[i]
        strip = np.concatenate([truth, render, error_image(render, truth, config.error_gain)], 1)
        _png(out_dir / f"heldout_{stem}.png", strip)
        rows.append({"frame": stem, "image": f"{REPORT_DIR}/heldout_{stem}.png",
                     "psnr": round(psnr(render, truth), 3), "psnr_product": product_psnr(render, truth, scene, i),
                     "ssim": round(ssim(render, truth), 4),
                     "ms": round(out["seconds"] * 1000, 1), "samples_per_ray": round(float(out["samples"].mean()), 2),
                     "size": [int(scene.cameras.width[i]), int(scene.cameras.height[i])]})
    if not rows:
        return {"frames": []}
    return {"frames": rows, "psnr": round(float(np.mean([r["psnr"] for r in rows])), 3),
            "psnr_product": _mean(r["psnr_product"] for r in rows),
            "ssim": round(float(np.mean([r["ssim"] for r in rows])), 4),
            "ms_mean": round(float(np.mean([r["ms"] for r in rows])), 1),
            "background": "the run's environment map, composited behind the asset" if background is not None
            else "the asset's own background color"}


def moving_product_views(asset: Path, clip, frames, out_dir: Path, config: ReportConfig, background=None) -> dict:
    """The composition's asset (the still scene and the moving product) rendered by the player at the
    clip's held-out ``frames``, each at its own camera (``clip``'s cameras already in the asset's frame)
    and time, beside the clip's frame and the error: PSNR over the frame and inside the product's mask
    (the clip's label maps). ``background`` as in :func:`held_out_views`. For a clip of the same scene as
    the still capture (the demo's), whose frames are then the composite's ground truth."""
    from vitrina.asset import read_asset
    from vitrina.player import RenderConfig
    from vitrina.player.dynamic import AnimatedScene

    animated = AnimatedScene(read_asset(asset))
    names = clip.frame_names()
    rows = []
    for i in list(frames)[:config.max_holdout]:
        i, truth = int(i), clip.load_image(int(i))
        time = float(clip.times[i])
        render, _ = _on_background(lambda bg: animated.render(clip.cameras, i, RenderConfig(), background=bg, clip=time),
                                   clip.cameras, i, background)
        _png(out_dir / f"moving_{names[i]}.png", np.concatenate([truth, render, error_image(render, truth, config.error_gain)], 1))
        rows.append({"frame": names[i], "time": round(time, 4), "image": f"{REPORT_DIR}/moving_{names[i]}.png",
                     "psnr": round(psnr(render, truth), 3), "psnr_product": product_psnr(render, truth, clip, i)})
    return {"frames": rows, "psnr": _mean(r["psnr"] for r in rows), "psnr_product": _mean(r["psnr_product"] for r in rows)}


def turntable(asset: Path, out_dir: Path, config: ReportConfig) -> dict | None:
    """``render --orbit`` to ``turntable.mp4``: the player's frame times on a headset-like orbit."""
    if config.turntable_frames <= 0:
        return None
    from vitrina.asset import read_asset
    from vitrina.player import orbit_cameras
    from vitrina.player.output import render_asset

    cams = orbit_cameras(read_asset(asset).box, config.turntable_frames, *config.turntable_size)
    stems = [f"orbit_{k:03d}" for k in range(config.turntable_frames)]
    summary = render_asset(asset, out_dir / "turntable.mp4", cams, stems, fps=config.fps, log=lambda *_: None)
    return {"video": f"{REPORT_DIR}/turntable.mp4", "frames": summary["frames"], "size": list(config.turntable_size),
            "ms_mean": summary["ms_mean"], "samples_per_ray_mean": summary["samples_per_ray_mean"]}


def build_report(out: Path, scene_dir: Path, run_dir: Path, asset: Path, preset_assets: dict[str, Path],
                 stages: dict, config: ReportConfig = ReportConfig(), bake: dict | None = None,
                 extra: dict | None = None) -> dict:
    """Write ``out/report.json`` and ``out/report.html`` (pictures in ``out/report/``); returns the JSON.

    ``preset_assets``: preset name -> its baked asset (for the size table); ``stages``: name -> status
    and seconds; ``bake``: the bake report of ``asset`` (error control, pruning); ``extra``: more
    top-level entries (``composition``: the demo's composed product)."""
    from vitrina.datasets import load

    out = Path(out)
    pictures = out / REPORT_DIR
    pictures.mkdir(parents=True, exist_ok=True)
    capture_path = Path(scene_dir) / "capture_report.json"
    capture = json.loads(capture_path.read_text()) if capture_path.exists() else None
    run_config = json.loads((Path(run_dir) / "config.json").read_text())
    summary = json.loads((Path(run_dir) / "summary.json").read_text())
    field_metrics_path = Path(run_dir) / "renders" / "metrics.json"
    field_metrics = json.loads(field_metrics_path.read_text()) if field_metrics_path.exists() else None
    scene = load(scene_dir)
    holdout = run_config["holdout_frames"]
    if not holdout:
        raise VitrinaError("the run has no held-out views: the report needs some (train with a holdout)")
    report = {
        "capture": None if capture is None else {
            "counts": capture["counts"], "sfm": capture["sfm"],
            "images": [{k: im.get(k) for k in ("name", "status", "reason", "sharpness_relative")}
                       for im in capture["images"]]},
        "training": training_curves(Path(run_dir) / "metrics.jsonl", pictures) | {
            "train_frames": len(run_config["train_frames"]), "holdout_frames": len(holdout),
            "summary": summary},
        "held_out": {
            "field": None if field_metrics is None else field_held_out(run_dir, scene, field_metrics),
            "asset": held_out_views(asset, scene, holdout, pictures, config, environment(run_dir))},
        "assets": {name: {"path": str(path), "bytes": Path(path).stat().st_size} for name, path in preset_assets.items()},
        "bake": {k: v for k, v in (bake or {}).items() if k in ("error_control", "pruning", "seconds")},
        "turntable": turntable(asset, pictures, config),
        "stages": stages,
        "config": asdict(config),
    } | (extra or {})
    _atomic_text(out / "report.json", json.dumps(report, indent=2))
    _atomic_text(out / "report.html", render_html(report))
    return report


def _table(rows: list[list], header: list[str]) -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(value, digits: int = 2) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return "inf" if math.isinf(value) else f"{value:.{digits}f}"
    return str(value)


def render_html(report: dict) -> str:
    """One self-contained page (pictures by relative path) from the report's JSON: the pictures first (the
    held-out photos beside their renders, the turntable), then the numbers in one short table, then the
    details (the capture's per-photo table folded, training, bake, sizes, frame times, stages)."""
    parts = ["<!doctype html><meta charset='utf-8'><title>vitrina report</title>",
             "<style>body{font:14px system-ui,sans-serif;margin:24px;max-width:1100px}"
             "table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left}"
             "img,video{max-width:100%}h2{margin-top:28px}summary{cursor:pointer}</style>", "<h1>vitrina report</h1>"]
    held, tr = report["held_out"], report["training"]
    a, tt = held["asset"], report.get("turntable")
    if a["frames"]:
        parts.append("<h2>Held-out photos</h2>")
        parts.append(f"<p>Photos the training never saw: ground truth | asset render | error "
                     f"(x {report['config']['error_gain']:g}); the renders use {html.escape(a['background'])}.</p>")
        for f in a["frames"]:
            inside = "" if f.get("psnr_product") is None else \
                f" ({f['psnr_product']:.2f} dB inside the product's mask)"
            parts.append(f"<p>{html.escape(f['frame'])}: PSNR {f['psnr']:.2f} dB{inside}, SSIM {f['ssim']:.3f}"
                         f"<br><img src='{f['image']}'></p>")
    if tt:
        parts.append(f"<h2>Turntable</h2><video src='{tt['video']}' controls loop autoplay muted></video>")
    parts.append("<h2>Numbers</h2>")
    # one row per held-out photo, then the means: whole frame and inside the product's mask
    fld = held["field"] or {}
    by_frame = {r["frame"]: {"field": r} for r in fld.get("per_frame", [])}
    for f in a["frames"]:
        by_frame.setdefault(f["frame"], {})["asset"] = f
    cells = lambda r: [_fmt(r.get("psnr")), _fmt(r.get("psnr_product")), _fmt(r.get("ssim"), 4)]  # noqa: E731
    rows = [[name, *cells(v.get("field", {})), *cells(v.get("asset", {}))] for name, v in by_frame.items()]
    rows.append([f"mean ({fld.get('frames', 0)} field / {len(a['frames'])} asset views)", *cells(fld),
                 *cells(a if a["frames"] else {})])
    parts.append(_table(rows, ["held-out photo", "field PSNR, dB", "field PSNR in the product's mask, dB",
                               "field SSIM", "asset (player) PSNR, dB", "asset PSNR in the product's mask, dB",
                               "asset SSIM"]))
    if fld:
        parts.append(f"<p>LPIPS of the field: {html.escape(str(fld['lpips']))}.</p>")
    moving = (report.get("composition") or {}).get("moving_product")
    if moving:
        turn = moving.get("turntable")
        parts.append("<h3>The moving product</h3>")
        if turn:
            parts.append(f"<p>A turntable: {turn['turns']:+.3f} turns over the clip, estimated from its label maps. "
                         f"The composition's asset (the still scene without its own product, the turning one placed "
                         f"on the stand) at the clip's held-out times: clip frame | player | error.</p>")
        for r in moving["frames"]:
            parts.append(f"<p>{html.escape(r['frame'])} (t = {r['time']:.2f}): PSNR {r['psnr']:.2f} dB, "
                         f"{_fmt(r['psnr_product'])} dB inside the product's mask<br><img src='{r['image']}'></p>")
        rows = [[f"{r['frame']} (t = {r['time']:.2f})", _fmt(r["psnr"]), _fmt(r["psnr_product"])] for r in moving["frames"]]
        rows.append(["mean", _fmt(moving["psnr"]), _fmt(moving["psnr_product"])])
        parts.append(_table(rows, ["held-out time", "asset (player) PSNR, dB", "PSNR in the product's mask, dB"]))
    summary = [f"{tr['train_frames']} training views, {tr['holdout_frames']} held out; "
               f"{tr['summary']['steps']} steps in {_fmt(float(tr['summary']['seconds']), 0)} s of training"]
    if report["assets"]:
        summary.append("assets " + ", ".join(f"{name} {v['bytes'] / 2 ** 20:.1f} MiB" for name, v in report["assets"].items()))
    if a["frames"]:
        summary.append(f"the CPU player {_fmt(a['ms_mean'], 0)} ms a held-out frame")
    parts.append(f"<p>{html.escape('; '.join(summary))}.</p>")
    cap = report.get("capture")
    parts.append("<h2>Capture</h2>")
    if cap:
        c = cap["counts"]
        parts.append(f"<p>{c['registered']} of {c['images']} photos registered, {c['dropped']} dropped by the checks, "
                     f"{c['not_registered']} not placed by SfM; {cap['sfm']['points']} points, reprojection error "
                     f"{cap['sfm']['mean_reprojection_error_px']:.2f} px.</p>")
        parts.append(f"<details><summary>every photo ({len(cap['images'])})</summary>"
                     + _table([[im["name"], im["status"], im["reason"] or "", _fmt(im["sharpness_relative"])]
                               for im in cap["images"]], ["photo", "status", "why", "sharpness / median"])
                     + "</details>")
    else:
        parts.append("<p>No capture report: the scene did not come from <code>vitrina process</code>.</p>")
    parts.append("<h2>Training</h2>")
    for key in ("psnr", "loss"):
        if key in tr.get("plots", {}):
            parts.append(f"<img src='{tr['plots'][key]}' alt='{key} against time'>")
    bake = report.get("bake") or {}
    if bake.get("error_control"):
        parts.append(f"<p>Bake: PSNR of the asset's level 0 against the field {bake['error_control']['psnr_after']} dB "
                     f"(check views); pruning threshold {_fmt(bake['pruning']['sigma_th'], 3)}.</p>")
    parts.append("<h2>Asset size per preset</h2>")
    parts.append(_table([[name, f"{v['bytes'] / 2 ** 20:.2f} MiB", v["path"]] for name, v in report["assets"].items()],
                        ["preset", "size", "file"]))
    parts.append("<h2>Player frame times (CPU reference player)</h2>")
    timing = []
    if a["frames"]:
        size = a["frames"][0]["size"]
        timing.append([f"held-out views {size[0]}x{size[1]}", _fmt(a["ms_mean"], 0),
                       _fmt(float(np.mean([f["samples_per_ray"] for f in a["frames"]])), 1)])
        timing += [[f["frame"], _fmt(f["ms"], 0), _fmt(f["samples_per_ray"], 1)] for f in a["frames"]]
    if tt:
        timing.append([f"turntable {tt['size'][0]}x{tt['size'][1]}", _fmt(tt["ms_mean"], 0),
                       _fmt(tt["samples_per_ray_mean"], 1)])
    parts.append(_table(timing, ["views", "ms/frame", "samples/ray"]))
    parts.append("<h2>Stages</h2>")
    parts.append(_table([[name, s.get("status"), _fmt(s.get("seconds"), 1)] for name, s in report["stages"].items()],
                        ["stage", "status", "seconds"]))
    return "\n".join(parts)
