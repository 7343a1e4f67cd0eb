"""Benchmark vitrina.segment (automatic product / stand / background masks): IoU against the datasets' own masks, timings.

    python bench/segment.py                  # every case
    python bench/segment.py dtu lego         # some cases: dtu, lego, synth, variants

Cases (all automatic: the datasets' own masks and alpha are only the reference):
- dtu: 20 of dtu_scan65_800's 49 views (800x600, spread over the capture), SfM points triangulated
  with the known poses inside the timed call; product IoU against the dataset's masks >= 0.85,
  and the whole call <= 60 s (the "20 images at 800x600" budget).
- lego: blender_lego_400 train frames 0, 5, ..., 95 composited on white and given as RGB only (the
  alpha is dropped before segmentation); product IoU against alpha >= 0.5 must be >= 0.90.
- synth: vitrina.synth's watch, bottle and box, 20 views at 400x300 with the sparse points the
  scene ships (exact surface samples); 3-class mean IoU (per view, then averaged) >= 0.85.
- synth-sfm: the same scenes with SfM points triangulated from their images instead (as a real
  capture has them: fewer, and none on plain surfaces); reported, no bound.
- variants: the measurement behind the design, on DTU, LEGO and the synthetic watch and box (SfM
  points): the first GrabCut alone, no stand cut, and the default (first cut, voxel volume,
  second cut, stand cut).
IoU figures are means over views. Timings on a shared 2-core machine vary: the load average before
each case is recorded beside it. Prints a table and writes bench/results/segment.json.
"""
from __future__ import annotations

import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from vitrina import datasets
from vitrina.datasets import PRODUCT, Scene
from vitrina.segment import SegmentConfig, class_ious, segment

DATA = Path(os.environ.get("VITRINA_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
BOUNDS = {"dtu": ("product", 0.85), "lego": ("product", 0.90), "synth": ("mean3", 0.85)}
TIME_BUDGET_S = 60.0
AUTOMATIC = SegmentConfig(use_dataset_masks=False)


def dtu() -> tuple[Scene, list[np.ndarray]]:
    ref = datasets.load(DATA / "dtu_scan65_800")
    scene = ref.subset(np.round(np.linspace(0, len(ref) - 1, 20)).astype(int))
    return scene, [scene.load_mask(i) for i in range(len(scene))]


def lego() -> tuple[Scene, list[np.ndarray]]:
    ref = datasets.load(DATA / "blender_lego_400").split("train").subset(np.arange(0, 100, 5))
    rgb = np.stack([ref.load_image(i) for i in range(len(ref))])  # on white; (N, H, W, 3): no alpha
    truth = [np.where(ref.load_rgba(i)[..., 3] >= 0.5, PRODUCT, 0).astype(np.uint8) for i in range(len(ref))]
    return Scene(cameras=ref.cameras, images=rgb, scene_box=ref.scene_box, background=ref.background), truth


def synth(product: str, sfm: bool = False) -> tuple[Scene, list[np.ndarray]]:
    from vitrina.synth import SynthConfig, render_static

    scene = render_static(SynthConfig(product=product, n_views=20, width=400, height=300))
    truth = list(scene.masks)
    scene = dataclasses.replace(scene, masks=None)
    return (with_points(dataclasses.replace(scene, points=None)) if sfm else scene), truth


def measure(case: str, scene: Scene, truth: list[np.ndarray], config: SegmentConfig, variant: str) -> dict:
    load = os.getloadavg()
    start = time.perf_counter()
    seg = segment(scene, config)
    wall = time.perf_counter() - start
    per_view = [class_ious(pred, gt) for pred, gt in zip(seg.labels, truth)]
    product = float(np.mean([v[PRODUCT] for v in per_view]))
    mean3 = float(np.mean([np.mean(list(v.values())) for v in per_view]))
    h, w = seg.labels[0].shape
    row = {"case": case, "variant": variant, "views": len(scene), "size": f"{w}x{h}",
           "product_iou": round(product, 4), "product_iou_min": round(min(v[PRODUCT] for v in per_view), 4),
           "stand_iou": round(float(np.mean([v[1] for v in per_view])), 4), "mean3_iou": round(mean3, 4),
           "stand_found": seg.report["geometry"]["stand"], "wall_s": round(wall, 2),
           "stages_s": seg.report["timings_s"], "load_before": [round(x, 2) for x in load],
           "date": time.strftime("%Y-%m-%d %H:%M")}
    name = case.split(":")[0]
    if variant == "default" and name in BOUNDS:
        metric, bound = BOUNDS[name]
        row["checks"] = {metric: (product if metric == "product" else mean3) >= bound}
        if name == "dtu":
            row["checks"]["time"] = wall <= TIME_BUDGET_S
        row["pass"] = all(row["checks"].values())
    return row


def with_points(scene: Scene) -> Scene:
    """The scene with SfM points, so that variants compare the cuts and not the triangulation."""
    from vitrina.sfm import triangulate_known_poses

    return scene if scene.points is not None else triangulate_known_poses(scene)


def run(case: str) -> list[dict]:
    if case == "dtu":
        return [measure("dtu", *dtu(), AUTOMATIC, "default")]
    if case == "lego":
        return [measure("lego", *lego(), AUTOMATIC, "default")]
    if case == "synth":
        return [measure(f"synth:{p}", *synth(p), AUTOMATIC, "default") for p in ("watch", "bottle", "box")]
    if case == "synth-sfm":
        return [measure(f"synth-sfm:{p}", *synth(p, sfm=True), AUTOMATIC, "default")
                for p in ("watch", "bottle", "box")]
    if case == "variants":
        rows = []
        scenes = (("dtu", dtu()), ("lego", lego()), ("synth-sfm:watch", synth("watch", sfm=True)),
                  ("synth-sfm:box", synth("box", sfm=True)))
        for name, (scene, truth) in scenes:
            scene = with_points(scene)
            for variant, cfg in (("first cut only", dataclasses.replace(AUTOMATIC, multiview=False)),
                                 ("no stand cut", dataclasses.replace(AUTOMATIC, stand_cut=False)),
                                 ("default", AUTOMATIC)):
                rows.append(measure(name, scene, truth, cfg, variant if variant != "default" else "all (default)"))
        return rows
    raise SystemExit(f"unknown case '{case}'; choose from: dtu, lego, synth, synth-sfm, variants")


def main(cases: list[str]) -> int:
    rows = []
    print(f"{'case':16} {'variant':15} {'views':>5} {'size':>8} {'product':>8} {'min':>6} {'stand':>6} "
          f"{'mean3':>6} {'wall s':>7} {'load':>5}  result")
    for case in cases:
        for row in run(case):
            rows.append(row)
            verdict = "" if "pass" not in row else "pass" if row["pass"] else "FAIL: " + ", ".join(
                k for k, ok in row["checks"].items() if not ok)
            print(f"{row['case']:16} {row['variant']:15} {row['views']:5d} {row['size']:>8} {row['product_iou']:8.4f} "
                  f"{row['product_iou_min']:6.3f} {row['stand_iou']:6.3f} {row['mean3_iou']:6.3f} {row['wall_s']:7.1f} "
                  f"{row['load_before'][0]:5.2f}  {verdict}", flush=True)
    out = Path(__file__).parent / "results" / "segment.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(out.read_text())["results"] if out.exists() else []
    key = lambda r: f"{r['case']}|{r['variant']}"  # noqa: E731
    merged = {key(r): r for r in previous} | {key(r): r for r in rows}  # a partial run keeps the others
    out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                               "date": time.strftime("%Y-%m-%d %H:%M"), "results": list(merged.values())}, indent=2))
    print(f"wrote {out}")
    return 0 if all(r.get("pass", True) for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or ["dtu", "lego", "synth", "synth-sfm", "variants"]))
