"""Benchmark vitrina.capture (`vitrina process`): pose and centre error against reference poses, timings.

    python bench/capture.py                 # every case
    python bench/capture.py fern speed      # some cases: fern, dtu, synth, robust, robust-keep, speed

Cases: fern (llff_fern/images_8, 20 photos) and dtu (20 of dtu_scan65_800's 49 views, spread) against
their published poses after a similarity alignment; synth (20 views at 400x300, exact poses);
robust (fern with 2 photos Gaussian-blurred, sigma 2, and 2 others 30% covered by random
rectangles; robust-keep: the same with --keep-blurry, to measure dropping against keeping); speed
(llff_fern/images_4, 20 photos at 1008x756: wall time per stage). Prints a table and writes
bench/results/capture.json. Timings on a shared 2-core machine vary: the load average before and
after each case is recorded beside it.
"""
from __future__ import annotations

import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from vitrina import datasets
from vitrina.capture import CaptureConfig, process
from vitrina.sfm import pose_errors

DATA = Path(os.environ.get("VITRINA_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
BLURRED, OCCLUDED = (5, 14), (8, 17)  # fern photos damaged in the robustness case


def _write(path: Path, rgb: np.ndarray) -> None:
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _occlude(rgb: np.ndarray, fraction: float, rng: np.random.Generator) -> np.ndarray:
    """Random solid rectangles until ``fraction`` of the image is covered."""
    out, covered = rgb.copy(), np.zeros(rgb.shape[:2], bool)
    h, w = covered.shape
    while covered.mean() < fraction:
        rh, rw = rng.integers(h // 8, h // 3), rng.integers(w // 8, w // 3)
        y, x = rng.integers(0, h - rh), rng.integers(0, w - rw)
        out[y:y + rh, x:x + rw] = rng.integers(0, 256, 3)
        covered[y:y + rh, x:x + rw] = True
    return out


def _photos(tmp: Path, case: str) -> tuple[Path, datasets.Scene, callable]:
    """The input folder of a case, its reference scene and stem -> reference frame index."""
    folder = tmp / f"{case}_photos"
    folder.mkdir()
    if case in ("fern", "speed", "robust", "robust-keep"):
        ref = datasets.load(DATA / "llff_fern", factor=4 if case == "speed" else 8)
        rng = np.random.default_rng(0)
        for k, path in enumerate(ref.image_paths):
            if case.startswith("robust") and k in BLURRED + OCCLUDED:
                rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
                rgb = cv2.GaussianBlur(rgb, (0, 0), 2) if k in BLURRED else _occlude(rgb, 0.3, rng)
                _write(folder / path.name, rgb)
            else:
                (folder / path.name).symlink_to(path)
        return folder, ref, lambda stem: int(stem[-3:])
    if case == "dtu":
        ref = datasets.load(DATA / "dtu_scan65_800")
        for k in np.round(np.linspace(0, len(ref) - 1, 20)).astype(int):
            (folder / ref.image_paths[k].name).symlink_to(ref.image_paths[k])
        return folder, ref, int
    if case == "synth":
        from vitrina.synth import SynthConfig, render_static

        ref = render_static(SynthConfig(n_views=20, width=400, height=300))
        for i in range(len(ref)):
            _write(folder / f"view_{i:02d}.png", np.round(np.clip(ref.load_image(i), 0, 1) * 255).astype(np.uint8))
        return folder, ref, lambda stem: int(stem.split("_")[1])
    raise SystemExit(f"unknown case '{case}'; choose from: {', '.join(CASES)}")


# case -> (config, bounds: min registered, median rotation deg, median centre error / spread)
CASES = {
    "fern": (CaptureConfig(), (20, 1.0, 0.02)),
    "dtu": (CaptureConfig(), (18, 1.0, None)),
    "synth": (CaptureConfig(), (20, 0.5, None)),
    "robust": (CaptureConfig(), (16, 1.0, 0.02)),
    "robust-keep": (CaptureConfig(drop_blurry=False), (16, 1.0, 0.02)),
    "speed": (CaptureConfig(), (20, 1.0, 0.02)),
}
SPEED_BUDGET_S = 90.0


def run_case(case: str, tmp: Path) -> dict:
    config, (min_registered, max_rotation, max_center) = CASES[case]
    folder, ref, index_of = _photos(tmp, case)
    load_before = os.getloadavg()
    start = time.perf_counter()
    report = process(folder, tmp / f"{case}_scene", config)
    wall = time.perf_counter() - start
    scene = datasets.load(tmp / f"{case}_scene")
    err = pose_errors(scene.cameras.c2w, ref.cameras.c2w[[index_of(p.stem) for p in scene.image_paths]]).summary()
    blurred = {ref.image_paths[k].stem for k in BLURRED} if case.startswith("robust") else set()
    flagged = {im["name"] for im in report["images"]
               if any("blurred" in text for text in [im["reason"] or "", *im["notes"]])}
    checks = {"registered": report["counts"]["registered"] >= min_registered,
              "rotation": err["rotation_median_deg"] <= max_rotation}
    if max_center is not None:
        checks["center"] = err["center_median_rel"] <= max_center
    if blurred:
        checks["blur_flagged"] = blurred <= flagged
    if case == "speed":
        checks["time"] = wall <= SPEED_BUDGET_S
    return {"case": case, "images": report["counts"]["images"], "registered": report["counts"]["registered"],
            "dropped": report["counts"]["dropped"], "flagged_blurred": sorted(flagged),
            "size": f"{report['images'][0]['size'][0]}x{report['images'][0]['size'][1]}",
            **{k: round(v, 5) for k, v in err.items()},
            "reprojection_px": round(report["sfm"]["mean_reprojection_error_px"], 3),
            "points": report["sfm"]["points"], "wall_s": round(wall, 2), "stages_s": report["timings_s"],
            "load_before": [round(x, 2) for x in load_before], "load_after": [round(x, 2) for x in os.getloadavg()],
            "date": time.strftime("%Y-%m-%d %H:%M"), "checks": checks, "pass": all(checks.values())}


def main(cases: list[str]) -> int:
    rows = []
    print(f"{'case':12} {'size':>8} {'reg':>6} {'drop':>4} {'rot med':>8} {'rot max':>8} {'ctr med':>8} "
          f"{'reproj':>6} {'wall s':>7} {'load':>5}  result")
    with tempfile.TemporaryDirectory(prefix="vitrina-bench-capture-") as tmp:
        for case in cases:
            row = run_case(case, Path(tmp))
            rows.append(row)
            failed = [k for k, ok in row["checks"].items() if not ok]
            print(f"{case:12} {row['size']:>8} {row['registered']:>3}/{row['images']:<2} {row['dropped']:>4} "
                  f"{row['rotation_median_deg']:7.3f}° {row['rotation_max_deg']:7.3f}° "
                  f"{100 * row['center_median_rel']:7.3f}% {row['reprojection_px']:6.3f} {row['wall_s']:7.1f} "
                  f"{row['load_before'][0]:5.2f}  {'pass' if row['pass'] else 'FAIL: ' + ', '.join(failed)}",
                  flush=True)
    for row in rows:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in row["stages_s"].items() if k != "total")
        print(f"  {row['case']:12} stages (s): {stages}")
    out = Path(__file__).parent / "results" / "capture.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(out.read_text())["results"] if out.exists() else []
    merged = {r["case"]: r for r in previous} | {r["case"]: r for r in rows}  # a partial run keeps the others
    out.write_text(json.dumps({"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                               "pycolmap": pycolmap.__version__, "date": time.strftime("%Y-%m-%d %H:%M"),
                               "results": [merged[c] for c in CASES if c in merged]}, indent=2))
    print(f"wrote {out}")
    return 0 if all(r["pass"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:] or list(CASES)))
