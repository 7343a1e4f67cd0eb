"""Benchmark vitrina batch: a catalogue on Ray against the same products one after another.

    python bench/batch.py                       # 4 demo-sized products, 2.0 min of training each
    python bench/batch.py --budget-minutes 2.5  # the demo's own budget

Renders 4 synthetic products at the demo's size (320x240, 20 photos: watch, bottle, box, and the
watch from a hemisphere), then times ``vitrina run`` on each in turn (every thread of the machine per
product) and ``vitrina batch --cpus-per-product 1`` on all four (as many at once as there are cores),
in one session. Both are wall-clock budgeted with the same ``--budget-minutes``, so a product of the
batch trains for as long on fewer threads: its steps and held-out PSNR are printed beside the wall
times. Ray's own cost per task comes from the task's timestamps in ``catalogue.json``: submit -> start
for the first wave (worker start and imports), a freed slot -> the next task's start (dispatch on a
warm worker), finish -> the driver has the result; and the batch's wall time outside its tasks (Ray's
start and shutdown). Prints a table and writes bench/results/batch.json. The machine is shared: load
averages are recorded.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image

from vitrina.synth import SynthConfig, render_static

PRODUCTS = {"watch": dict(product="watch"), "bottle": dict(product="bottle"), "box": dict(product="box"),
            "watch-high": dict(product="watch", pattern="hemisphere")}
VITRINA = [sys.executable, "-m", "vitrina"]


def write_photos(folder: Path, synth: SynthConfig) -> None:
    folder.mkdir(parents=True)
    for k, image in enumerate(render_static(synth).images):
        Image.fromarray(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)).save(folder / f"photo_{k:02d}.png")


def timed(command: list[str]) -> float:
    start = time.perf_counter()
    done = subprocess.run(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        sys.exit(f"{' '.join(command)} failed: {done.stderr.strip().splitlines()[-1:]}")
    return time.perf_counter() - start


def chain_numbers(folder: Path) -> dict:
    report = json.loads((folder / "report.json").read_text())
    state = json.loads((folder / "pipeline.json").read_text())
    return {"steps": report["training"]["steps"], "field_psnr": report["held_out"]["field"]["psnr"],
            "asset_psnr": report["held_out"]["asset"]["psnr"],
            "chain_s": round(sum(s["seconds"] for s in state["stages"].values()), 1)}


def ray_overheads(summary: dict, wall: float) -> dict:
    # times from the moment of submission: the driver queues every task at once
    spans = sorted((t["queued_s"], t["queued_s"] + t["chain_s"], t["returned_s"])
                   for t in (row["task"] for row in summary["products"] if row.get("task")))
    finishes = sorted(end for _, end, _ in spans)
    cold, warm = [], []
    for start, _, _ in spans:
        freed = [f for f in finishes if f <= start]
        (warm if freed else cold).append(start - freed[-1] if freed else start)
    busy = max(end for _, end, _ in spans) - min(start for start, _, _ in spans)
    return {"first_wave_start_s": round(float(np.mean(cold)), 2), "warm_dispatch_s": round(float(np.mean(warm)), 2)
            if warm else None, "result_return_s": round(float(np.mean([r for _, _, r in spans])), 3),
            "outside_tasks_s": round(wall - busy, 1), "tasks": len(spans)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget-minutes", type=float, default=2.0, help="training budget per product (default 2.0)")
    parser.add_argument("--work", type=Path, help="folder for the photos and outputs (default: a new temporary one)")
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="vitrina-bench-batch-", dir=args.work))
    catalogue = work / "catalogue"
    for name, synth in PRODUCTS.items():
        write_photos(catalogue / name, SynthConfig(width=320, height=240, n_views=20, **synth))
    budget = str(args.budget_minutes)
    print(f"4 products at 320x240, 20 photos each, --budget-minutes {budget}, {os.cpu_count()} cores; work in {work}")

    load = {"start": list(os.getloadavg())}
    sequential = {}
    start = time.perf_counter()
    for name in PRODUCTS:
        out = work / "sequential" / name
        seconds = timed([*VITRINA, "run", str(catalogue / name), "-o", str(out), "--budget-minutes", budget])
        sequential[name] = chain_numbers(out) | {"wall_s": round(seconds, 1)}
        print(f"  vitrina run {name}: {seconds:.0f} s", flush=True)
    sequential_wall = time.perf_counter() - start
    load["after_sequential"] = list(os.getloadavg())

    batch_out = work / "batch"
    batch_wall = timed([*VITRINA, "batch", str(catalogue), "-o", str(batch_out), "--cpus-per-product", "1",
                        "--budget-minutes", budget])
    load["after_batch"] = list(os.getloadavg())
    summary = json.loads((batch_out / "catalogue.json").read_text())
    batch = {row["name"]: chain_numbers(batch_out / row["folder"]) | {"task": row["task"]}
             for row in summary["products"]}
    overheads = ray_overheads(summary, batch_wall)

    print(f"\n{'product':11} {'run: s':>7} {'steps':>6} {'PSNR':>6} | {'batch: chain s':>14} {'steps':>6} {'PSNR':>6}")
    for name in PRODUCTS:
        s, b = sequential[name], batch[name]
        print(f"{name:11} {s['wall_s']:7.0f} {s['steps']:6d} {s['field_psnr']:6.2f} | {b['chain_s']:14.0f} "
              f"{b['steps']:6d} {b['field_psnr']:6.2f}")
    ratio = sequential_wall / batch_wall
    print(f"\nwall: 4 x vitrina run {sequential_wall:.0f} s, vitrina batch --cpus-per-product 1 {batch_wall:.0f} s: "
          f"{ratio:.2f}x")
    print(f"Ray per task: first wave submit -> start {overheads['first_wave_start_s']:.1f} s (worker start, imports), "
          f"warm dispatch {overheads['warm_dispatch_s'] if overheads['warm_dispatch_s'] is not None else '-'} s, "
          f"result back {overheads['result_return_s'] * 1000:.0f} ms; batch wall outside its tasks "
          f"{overheads['outside_tasks_s']:.0f} s (Ray start, shutdown)")
    print(f"load averages: {load}")
    result = {"budget_minutes": args.budget_minutes, "cpus": os.cpu_count(), "size": [320, 240], "photos": 20,
              "sequential_wall_s": round(sequential_wall, 1), "batch_wall_s": round(batch_wall, 1),
              "ratio": round(ratio, 3), "ray_overheads": overheads, "sequential": sequential, "batch": batch,
              "load_average": load}
    path = Path(__file__).parent / "results" / "batch.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
