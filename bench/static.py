"""Static sparse-input reconstruction benchmark: PSNR / SSIM within a wall-clock budget.

    .venv/bin/python bench/static.py [--budget-minutes 10] [--datasets lego,dtu,fern] [--priors both]
    .venv/bin/python bench/static.py --datasets dtu --priors on --semantic-ablation --max-steps 3000 --budget-minutes 600
    .venv/bin/python bench/static.py --datasets lego,dtu --priors on --sh-degree 0   # RGB color (default: per protocol)
    .venv/bin/python bench/static.py --datasets lego,dtu --priors on --appearance-loss mse   # L_app ablation

Protocols (docs/datasets.md):
- lego: Blender lego, train frames 0:100:5 (20 views), every 8th test frame, whole image;
- dtu: DTU scan65 at 400x300, 20 views spread over the 49, evaluated on the other 29 inside the mask;
- fern: LLFF fern at 504x378, every 8th image held out (17 train, 3 test);
- synth: the built-in watch scene, 20 views at 400x300, 6 held-out views, scored inside the product
  and stand masks (``--semantic-ablation`` adds a run with the paper's semantic L_app weights).
Color: view-dependent (``--sh-degree 1``) for the glossy lego and DTU, where it wins at the budget, RGB
for fern and synth (``PROTOCOL_SH_DEGREE``; ``--sh-degree`` sets one for all).
Priors "on" = the trainer's defaults: sparse points triangulated on the training views with the
poses fixed, outlier filter + Poisson surface -> dense initialisation, uniform L_app (the semantic
weights lost on DTU: docs/benchmarks.md); the depth prior L_geo is off by default (likewise). "off" = an empty,
fully occupied start. Every ~``--probe-seconds`` of training, two held-out views are scored (not counted as
training time), which gives the "time to reach the priors-off final PSNR" of the ablation.
Prints a table and writes bench/results/static.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from pathlib import Path

import numpy as np

from vitrina import datasets
from vitrina.errors import VitrinaError
from vitrina.evaluate import psnr, ssim
from vitrina.train import SEMANTIC_WEIGHTS, TrainConfig, Trainer
from vitrina.train.flags import add_flags, training_config

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RESULTS = Path(__file__).resolve().parent / "results"


def lego():
    scene = datasets.load(DATA / "blender_lego_400")
    return scene, scene.splits["train"][0:100:5], scene.splits["test"][::8], False


def dtu():
    scene = datasets.load(DATA / "dtu_scan65_800").downscaled(2)
    train = np.unique(np.linspace(0, len(scene) - 1, 20).round().astype(int))
    return scene, train, np.setdiff1d(np.arange(len(scene)), train), True


def fern():
    scene = datasets.load(DATA / "llff_fern")  # images_8: 504x378
    return scene, scene.splits["train"], scene.splits["test"], False


def synth():
    from vitrina.synth import SynthConfig, render_static

    scene = render_static(SynthConfig(product="watch", width=400, height=300, n_views=20, n_test=6, seed=5))
    return scene, scene.splits["train"], scene.splits["test"], True  # scored on the product and stand


PROTOCOLS = {"lego": lego, "dtu": dtu, "fern": fern, "synth": synth}
# the color each protocol is measured with (README, "view-dependent color"): degree-1 SH wins on the
# glossy lego and DTU at 10 minutes and loses on the diffuse synth product; fern's in NDC is not measured
PROTOCOL_SH_DEGREE = {"lego": 1, "dtu": 1, "fern": 0, "synth": 0}


def score(trainer, scene, frames, in_mask: bool) -> tuple[float, float]:
    ps, ss = [], []
    for i in frames:
        image, truth = trainer.render_frame(int(i)), scene.load_image(int(i))
        mask = scene.load_mask(int(i)) > 0 if in_mask else None
        ps.append(psnr(image, truth, mask))
        ss.append(ssim(image * mask[..., None] if in_mask else image, truth * mask[..., None] if in_mask else truth))
    return float(np.mean(ps)), float(np.mean(ss))


DATASET_DIRS = {"lego": "blender_lego_400", "dtu": "dtu_scan65_800", "fern": "llff_fern"}


def save_run(trainer, name: str, train, out: Path) -> None:
    """The trained field as a run folder (what `vitrina bake` and bench/bake.py read)."""
    from dataclasses import asdict

    from vitrina.outputs import atomic_text, make_folder
    from vitrina.train.run import save_run_checkpoint

    make_folder(out, "run")
    atomic_text(out / "config.json", json.dumps({
        "data": str((DATA / DATASET_DIRS[name]).resolve()), "format": name, "train_views_spec": None,
        "holdout_views_spec": None, "train_frames": [int(i) for i in train], "holdout_frames": [],
        "train": asdict(trainer.config)}, indent=2))
    save_run_checkpoint(out, trainer)


def protocol_config(args, name: str, priors: bool, semantic: bool) -> TrainConfig:
    """One row's training settings: the protocol's, then the flags shared with vitrina train, then --set."""
    base = {"points": "triangulate" if name != "synth" else "auto"} if priors else \
        {"init_from_points": False, "depth_prior": False}
    base |= {"semantic_weights": SEMANTIC_WEIGHTS if semantic else None, "field.sh_degree": PROTOCOL_SH_DEGREE[name]}
    given = {"appearance_loss": args.appearance_loss, "alpha_weight": args.alpha_weight, "distortion": args.distortion}
    return training_config(args, base | {key: value for key, value in given.items() if value is not None})


def run(name: str, priors: bool, config: TrainConfig, probe_seconds: float, save_dir: Path | None = None) -> dict:
    t0 = time.perf_counter()
    scene, train, test, in_mask = PROTOCOLS[name]()
    if not priors:
        scene.points = None  # LLFF ships points of all 20 images: "off" must not use them
    semantic = config.semantic_weights is not None
    trainer = Trainer(scene, config, train, log=lambda r: None)
    load_s = time.perf_counter() - t0
    probes, probe_frames = [], test[:: max(1, len(test) // 2)][:2]
    last = [0.0]

    def probe(record):
        if record["time"] - last[0] >= probe_seconds:
            last[0] = record["time"]
            probes.append((record["time"], score(trainer, scene, probe_frames, in_mask)[0]))

    fit = trainer.fit(on_log=probe)
    if save_dir is not None and name in DATASET_DIRS:
        save_run(trainer, name, train, save_dir / f"{name}-priors-{'on' if priors else 'off'}{'-semantic' if semantic else ''}")
    final_psnr, final_ssim = score(trainer, scene, test, in_mask)
    probes.append((round(fit["seconds"], 1), score(trainer, scene, probe_frames, in_mask)[0]))
    return {"dataset": name, "views": len(train), "test_views": len(test), "priors": "on" if priors else "off",
            "semantic": semantic, "sh_degree": config.field.sh_degree,
            "appearance_loss": config.appearance_loss, "alpha_weight": config.alpha_weight,
            "distortion": trainer.distortion, "ndc": trainer.ndc is not None,
            "notes": trainer.notes, "psnr": final_psnr, "ssim": final_ssim, "train_s": round(fit["seconds"], 1),
            "steps": fit["steps"], "converged_at": fit["converged_at"], "load_s": round(load_s, 1),
            "loss_step0": trainer.initial_loss, "probes": probes,
            "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
            "load_avg_end": os.getloadavg()}


def time_to_reach(probes, target: float) -> float | None:
    """Training seconds at the first probe at or above ``target`` PSNR (probes are on 2 views)."""
    return next((t for t, p in probes if p >= target), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", default="lego,dtu,fern", help="comma list of: " + ", ".join(PROTOCOLS))
    parser.add_argument("--priors", choices=["on", "off", "both"], default="both")
    parser.add_argument("--probe-seconds", type=float, default=30.0)
    parser.add_argument("--semantic-ablation", action="store_true",
                        help="with priors on, also train with the semantic L_app weights 0.1 / 0.2 / 0.7 (the semantic ablation)")
    flags = add_flags(parser, ["--budget-minutes", "--max-steps", "--sh-degree", "--no-ndc"])  # as vitrina train's, and --set
    flags["--max-steps"].help += "; with a large --budget-minutes, comparisons that a loaded machine cannot skew"
    flags["--sh-degree"].default = None
    flags["--sh-degree"].help += "; default: each protocol's (lego, dtu 1; fern, synth 0)"
    parser.add_argument("--appearance-loss", choices=["mse", "l1"], default=None,
                        help="L_app (default: the trainer's, MSE; see TrainConfig.appearance_loss)")
    parser.add_argument("--alpha-weight", type=float, default=None,
                        help="weight of the opacity-vs-alpha term of L_app on RGBA data (default: the trainer's; 0: off)")
    parser.add_argument("--distortion", type=float, default=None,
                        help="weight of the distortion regulariser (default: the trainer's; 0: off)")
    parser.add_argument("--save-runs", type=Path, default=None, metavar="DIR",
                        help="also write each trained field as a run folder DIR/<dataset>-priors-<on|off> (for bench/bake.py)")
    args = parser.parse_args()
    unknown = set(args.datasets.split(",")) - set(PROTOCOLS)
    if unknown:
        parser.error(f"unknown dataset(s) {', '.join(sorted(unknown))}; choose from {', '.join(PROTOCOLS)}")
    plan = []  # every run's settings first: a bad flag is one line before any data loads
    for name in args.datasets.split(","):
        for priors in {"on": [True], "off": [False], "both": [False, True]}[args.priors]:
            semantics = [False, True] if priors and args.semantic_ablation else [False]
            try:
                plan.append((name, priors, [protocol_config(args, name, priors, semantic) for semantic in semantics]))
            except VitrinaError as exc:
                parser.error(str(exc))
    rows = []
    for name, priors, configs in plan:
        new = [run(name, priors, config, args.probe_seconds, args.save_runs) for config in configs]
        rows += new
        off = next((x for x in rows if x["dataset"] == name and x["priors"] == "off"), None)
        for r in new:
            reach = time_to_reach(r["probes"], off["probes"][-1][1]) if off and r is not off else None
            r["time_to_off_final_s"] = reach
            print(f"{r['dataset']:5} views {r['views']:3} priors {r['priors']:3} semantic {r['semantic']!s:5} "
                  f"sh {r['sh_degree']} L_app {r['appearance_loss']} alpha {r['alpha_weight']:g} "
                  f"dist {r['distortion']:g} ndc {r['ndc']!s:5} "
                  f"PSNR {r['psnr']:6.2f}  SSIM {r['ssim']:.4f}  train {r['train_s']:6.1f}s  steps {r['steps']:6}  "
                  f"loss@0 {r['loss_step0']:.4f}  reach-off-final {reach if reach is not None else '-'}s  "
                  f"RSS {r['peak_rss_gb']} GB  load {r['load_avg_end'][0]:.1f}", flush=True)
    RESULTS.mkdir(exist_ok=True)
    out = {"machine": f"{platform.machine()} {os.cpu_count()} cores", "load_avg": os.getloadavg(),
           "budget_minutes": args.budget_minutes, "max_steps": args.max_steps, "rows": rows}
    (RESULTS / "static.json").write_text(json.dumps(out, indent=1))
    print(f"wrote {RESULTS / 'static.json'}")


if __name__ == "__main__":
    main()
