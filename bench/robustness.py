"""Robustness to bad inputs (the paper's Table 9): blurred and occluded training photos.

    .venv/bin/python bench/robustness.py [--datasets synth,dtu] [--max-steps 300] [--budget-minutes 8]

For each dataset a clean run, then runs with a share of the 20 training inputs corrupted:
Gaussian blur (sigma 1 and 2 px at the images' resolution) on 10/20/30% of them, and an occluder
(an opaque rectangle of one random color covering 20% or 40% of the image) on 10/20% of them.
vitrina's capture checks are on: every training set goes through the same blur / exposure check
as ``vitrina process`` (:func:`vitrina.capture.intake.check_shots`, default thresholds) and the
images it drops are not trained on; then SfM points are triangulated on what is left with the
poses held fixed and the field initialised from them (the Poisson surface prior is off, see main). "success" = held-out PSNR within 2 dB of the
dataset's clean run. Every run has the same fixed budget (``--max-steps``, capped by
``--budget-minutes`` of wall clock), so rows differ only by their inputs.

Protocols: synth = the watch on its stand, 20 ring views at 320x240 plus 6 held-out views between
them; DTU scan65 = 20 of the 49 views spread over the capture, PSNR / SSIM on every 4th of the
rest, inside the object mask (PSNR) and on the whole image (SSIM). Machine: the shared 2-core CPU
(load averages recorded per run). Writes bench/results/robustness.json (``--results``) after every run.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.table import Table

from vitrina import datasets
from vitrina.sfm import triangulate_known_poses
from vitrina.capture.intake import Shot, check_shots, measure
from vitrina.images import to_rgb8
from vitrina.capture.pipeline import CaptureConfig
from vitrina.evaluate import psnr, ssim
from vitrina.synth import SynthConfig, render_static
from vitrina.train import TrainConfig, Trainer

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RESULTS = Path(__file__).resolve().parent / "results"
# (kind, strength, fraction of the training inputs): the rows of Table 9
CONDITIONS = [("clean", 0, 0.0)] + [("blur", s, p) for s in (1, 2) for p in (0.1, 0.2, 0.3)] + \
             [("occlusion", a, p) for a in (0.2, 0.4) for p in (0.1, 0.2)]
SUCCESS_DB = 2.0
DATASET_SEEDS = {"synth": 1, "dtu": 2}


def load_protocol(name: str):
    """(scene with images in memory, train frames (20,), test frames, per-test-frame eval masks or None)."""
    if name == "synth":
        scene = render_static(SynthConfig(product="watch", width=320, height=240, n_views=20, n_test=6))
        return scene, scene.splits["train"], scene.splits["test"], None
    scene = datasets.load(DATA / "dtu_scan65_800")
    n = len(scene)
    train = np.unique(np.round(np.linspace(0, n - 1, 20)).astype(np.int64))
    test = np.setdiff1d(np.arange(n), train)[::4]
    images = np.stack([scene.load_image(i) for i in range(n)])
    masks = [scene.load_mask(int(i)) > 0 for i in test]
    return replace(scene, images=images, image_paths=None), train, test, masks


def corrupt(image: np.ndarray, kind: str, strength: float, rng: np.random.Generator) -> np.ndarray:
    """``image (H, W, 3)`` float -> its blurred (sigma = ``strength`` px) or occluded (``strength`` of the area) copy."""
    if kind == "blur":
        return cv2.GaussianBlur(image, (0, 0), sigmaX=float(strength))
    h, w = image.shape[:2]
    aspect = rng.uniform(0.5, 2.0)
    rh = int(round(min(h, np.sqrt(strength * h * w / aspect))))
    rw = int(round(min(w, strength * h * w / max(rh, 1))))
    y, x = rng.integers(0, h - rh + 1), rng.integers(0, w - rw + 1)
    out = image.copy()
    out[y:y + rh, x:x + rw] = rng.uniform(0.0, 1.0, 3)
    return out


def capture_check(scene, frames) -> tuple[np.ndarray, list[str]]:
    """The frames ``vitrina process``'s blur / exposure checks keep, and the reasons of those it drops."""
    cfg = CaptureConfig()
    shots = []
    for i in frames:
        rgb = to_rgb8(scene.load_image(int(i)))
        sharpness, clipped = measure(rgb, cfg.max_size)
        shots.append(Shot(str(i), str(i), (rgb.shape[1], rgb.shape[0]), Path(), sharpness, clipped))
    check_shots(shots, cfg.blur_threshold, cfg.clipped_threshold, cfg.drop_blurry)
    kept = np.array([int(s.name) for s in shots if s.status == "usable"], np.int64)
    return kept, [f"{s.name}: {s.reason}" for s in shots if s.status == "dropped"]


def run_condition(name: str, scene, train, test, masks, kind: str, strength: float, fraction: float,
                  config: TrainConfig) -> dict:
    rng = np.random.default_rng([DATASET_SEEDS[name], int(strength * 10), int(fraction * 100), len(kind)])
    images = np.array(scene.images, copy=True)
    hit = rng.choice(train, size=int(round(fraction * len(train))), replace=False) if fraction else np.zeros(0, int)
    for i in hit:
        images[i] = corrupt(images[i, ..., :3], kind, strength, rng)
    corrupted = replace(scene, images=images)
    t0 = time.perf_counter()
    kept, dropped = capture_check(corrupted, train)
    sparse = triangulate_known_poses(corrupted.subset(kept))
    corrupted.points, corrupted.point_colors = sparse.points, sparse.point_colors
    trainer = Trainer(corrupted, config, kept, log=lambda r: None)
    fit = trainer.fit()
    scores = []
    for k, i in enumerate(test):
        image, truth = trainer.render_frame(int(i)), scene.load_image(int(i))
        scores.append((psnr(image, truth, None if masks is None else masks[k]), ssim(image, truth)))
    return {"dataset": name, "kind": kind, "strength": strength, "fraction": fraction,
            "corrupted": sorted(int(i) for i in hit), "trained_on": int(len(kept)), "dropped_by_checks": dropped,
            "corrupted_dropped": int(len(set(hit.tolist()) - set(kept.tolist()))),
            "psnr": round(float(np.mean([s[0] for s in scores])), 3),
            "ssim": round(float(np.mean([s[1] for s in scores])), 4),
            "steps": fit["steps"], "train_s": round(fit["seconds"], 1), "wall_s": round(time.perf_counter() - t0, 1),
            "load_avg": [round(v, 2) for v in os.getloadavg()]}


def label(row: dict) -> str:
    if row["kind"] == "clean":
        return "clean"
    what = f"blur sigma={row['strength']:g}" if row["kind"] == "blur" else f"occlusion {row['strength']:.0%}"
    return f"{what} @ {row['fraction']:.0%}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", default="synth,dtu", help="comma list of: synth, dtu")
    parser.add_argument("--max-steps", type=int, default=300, help="training steps per run (default 300)")
    parser.add_argument("--budget-minutes", type=float, default=8.0, help="wall-clock cap per run (default 8)")
    parser.add_argument("--results", default="robustness.json", help="file name in bench/results/ (default robustness.json)")
    args = parser.parse_args()
    # the Poisson geometry prior is off: on corrupted SfM points open3d's normal orientation can fail
    # (qhull topology error), and Table 9 is about the inputs, not the prior; sparse-point init stays on
    config = TrainConfig(max_steps=args.max_steps, budget_minutes=args.budget_minutes, geometry_prior=False)
    out = {"machine": f"{platform.machine()} shared CPU, {os.cpu_count()} cores", "budget":
           {"max_steps": args.max_steps, "budget_minutes": args.budget_minutes}, "success_db": SUCCESS_DB,
           "load_start": [round(v, 2) for v in os.getloadavg()], "rows": []}
    RESULTS.mkdir(exist_ok=True)
    console = Console()
    for name in args.datasets.split(","):
        scene, train, test, masks = load_protocol(name)
        clean = None
        for kind, strength, fraction in CONDITIONS:
            row = run_condition(name, scene, train, test, masks, kind, strength, fraction, config)
            clean = row["psnr"] if kind == "clean" else clean
            row["success"] = bool(row["psnr"] >= clean - SUCCESS_DB)
            out["rows"].append(row)
            console.print(f"{name:5} {label(row):24} PSNR {row['psnr']:6.2f}  SSIM {row['ssim']:.4f}  "
                          f"trained on {row['trained_on']:2} ({row['corrupted_dropped']} corrupted dropped)  "
                          f"{row['steps']} steps {row['train_s']:.0f}s  load {row['load_avg']}")
            out["load_end"] = [round(v, 2) for v in os.getloadavg()]
            (RESULTS / args.results).write_text(json.dumps(out, indent=1))
    table = Table(title=f"Robustness (Table 9), {out['machine']}, {args.max_steps} steps / "
                        f"<= {args.budget_minutes:g} min per run, capture checks on")
    for col in ("dataset", "condition", "PSNR", "SSIM", "success", "trained on", "corrupted dropped"):
        table.add_column(col)
    for row in out["rows"]:
        table.add_row(row["dataset"], label(row), f"{row['psnr']:.2f}", f"{row['ssim']:.4f}",
                      "yes" if row["success"] else "no", str(row["trained_on"]), str(row["corrupted_dropped"]))
    console.print(table)
    for name in args.datasets.split(","):
        rows = [r for r in out["rows"] if r["dataset"] == name and r["kind"] != "clean"]
        console.print(f"{name}: success rate {sum(r['success'] for r in rows)}/{len(rows)}")
    console.print(f"wrote {RESULTS / args.results}")


if __name__ == "__main__":
    main()
