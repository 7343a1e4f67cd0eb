"""Static sparse-input reconstruction benchmark (issue 4): PSNR / SSIM within a wall-clock budget.

    .venv/bin/python bench/static.py [--budget-minutes 10] [--datasets lego] [--priors both]

Protocols (shared/data/README.md): Blender lego trains on train frames 0:100:5 (20 views) and is
evaluated on every 8th test frame. Priors "on" triangulates SfM points on the training views with
the poses held fixed (vitrina.capture.triangulate_known_poses) and initialises the field from them;
"off" starts from an empty, fully occupied grid. Prints a table and writes bench/results/static.json.
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import time
from pathlib import Path

import numpy as np

from vitrina import datasets
from vitrina.evaluate import psnr, ssim
from vitrina.train import TrainConfig, Trainer

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RESULTS = Path(__file__).resolve().parent / "results"
PROTOCOLS = {"lego": ("blender_lego_400", "0:100:5", 8)}


def run(name: str, priors: bool, budget: float) -> dict:
    folder, views, every = PROTOCOLS[name]
    t0 = time.perf_counter()
    scene = datasets.load(DATA / folder)
    train = scene.splits["train"][np.arange(len(scene.splits["train"]))[slice(*[int(x) for x in views.split(":")])]]
    test = scene.splits["test"][::every]
    n_points = 0
    if priors:
        from vitrina.capture import triangulate_known_poses

        sparse = triangulate_known_poses(scene.subset(train))
        scene.points, scene.point_colors, n_points = sparse.points, sparse.point_colors, len(sparse.points)
    trainer = Trainer(scene, TrainConfig(budget_minutes=budget, init_from_points=priors), train, log=lambda r: None)
    load_s = time.perf_counter() - t0
    fit = trainer.fit()
    scores = [(psnr(trainer.render_frame(i), scene.load_image(i)), ssim(trainer.render_frame(i), scene.load_image(i)))
              for i in test]
    return {"dataset": name, "views": len(train), "priors": "on" if priors else "off", "points": n_points,
            "psnr": float(np.mean([s[0] for s in scores])), "ssim": float(np.mean([s[1] for s in scores])),
            "train_s": round(fit["seconds"], 1), "steps": fit["steps"], "load_s": round(load_s, 1),
            "loss_step0": trainer.initial_loss, "initialised": trainer.initialised_from_points,
            "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
            "history": trainer.history}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget-minutes", type=float, default=10.0)
    parser.add_argument("--datasets", default="lego", help="comma list of: " + ", ".join(PROTOCOLS))
    parser.add_argument("--priors", choices=["on", "off", "both"], default="both")
    args = parser.parse_args()
    rows = []
    for name in args.datasets.split(","):
        for priors in {"on": [True], "off": [False], "both": [False, True]}[args.priors]:
            rows.append(run(name, priors, args.budget_minutes))
            r = rows[-1]
            print(f"{r['dataset']:6} views {r['views']:3} priors {r['priors']:3} points {r['points']:5}  "
                  f"PSNR {r['psnr']:6.2f}  SSIM {r['ssim']:.4f}  train {r['train_s']:6.1f}s  steps {r['steps']:6}  "
                  f"loss@0 {r['loss_step0']:.4f}  RSS {r['peak_rss_gb']} GB", flush=True)
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": platform.processor() or platform.machine(), "cores": __import__("os").cpu_count(),
           "load_avg": __import__("os").getloadavg(), "rows": rows}
    (RESULTS / "static.json").write_text(json.dumps(out, indent=1))
    print(f"wrote {RESULTS / 'static.json'}")


if __name__ == "__main__":
    main()
