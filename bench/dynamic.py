"""Dynamic product benchmark: D-NeRF scenes, ablations and the synth composition.

    .venv/bin/python bench/dynamic.py --case deformation --budget-minutes 20   # one case -> results/dynamic/<case>.json
    .venv/bin/python bench/dynamic.py --report                                 # the table of every case run so far

Cases: ``deformation``, ``collision`` (D-NeRF at 400x400: images and per-frame intrinsics halved),
``lego_tiny`` (100x100 npz), the ablations ``deformation_no_time`` (L_time off) and
``deformation_everywhere`` (Δ over the whole scene box instead of the dynamic region), and
``compose`` (synth room + separately captured turning watch, 4 stand markers + 2 outliers), ``turntable``
and ``turntable_free`` (the demo's turning watch with ``--motion turntable`` and with the deformation alone).
Test PSNR / SSIM are on every ``--every``-th test frame. Dynamic SSIM: SSIM between consecutive renders
of a fixed camera (the first test camera, half size) over ``--dynamic-frames`` consecutive frame
times from t = 0.4 (D-NeRF has one camera per time, so there is no ground-truth sequence to compare
with). Each case records the machine's load average; the machine is a shared 2-core CPU.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from vitrina.datasets import PRODUCT, load
from vitrina.evaluate import psnr, ssim
from vitrina.train.clips import resize_scene
from vitrina.train.dynamic import DynamicTrainConfig, DynamicTrainer

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RESULTS = Path(__file__).resolve().parent / "results"
SCENES = {"deformation": ("dnerf_deformation", 0.5), "collision": ("dnerf_collision", 0.5),
          "lego_tiny": ("dnerf_lego_tiny", 1.0)}
ABLATIONS = {"deformation_no_time": ("deformation", {"time_weight": 0.0}),
             "deformation_everywhere": ("deformation", {"region": "scene"})}
CASES = list(SCENES) + list(ABLATIONS) + ["compose", "cost", "turntable", "turntable_free"]


def machine() -> dict:
    return {"machine": f"{platform.machine()} {os.cpu_count()}-core CPU (shared)", "load_avg": os.getloadavg()}


def dynamic_ssim(trainer: DynamicTrainer, camera: int, frames: int) -> float:
    """Mean SSIM between consecutive renders of one (half-size) camera over consecutive frame times."""
    cams = trainer.scene.cameras[[camera]].scaled(0.5)
    from vitrina.render.deformed import render_image_deformed

    bg = trainer.envmap if trainer.envmap is not None else trainer.background
    renders = [render_image_deformed(trainer.dynamic_field, cams, 0, 0.4 + k * trainer.frame_dt, trainer.sample_step,
                                     trainer.occupancy, bg, trainer.config.early_stop)["rgb"] for k in range(frames)]
    return float(np.mean([ssim(a, b) for a, b in zip(renders[:-1], renders[1:])]))


def run_scene(case: str, budget: float, every: int, dynamic_frames: int, max_steps: int | None = None) -> dict:
    base, overrides = ABLATIONS.get(case, (case, {}))
    overrides = overrides | ({"max_steps": max_steps} if max_steps else {})
    folder, scale = SCENES[base]
    scene = resize_scene(load(DATA / folder), scale)
    train, test = scene.splits["train"], scene.splits["test"][::every]
    config = DynamicTrainConfig(budget_minutes=budget, **overrides)
    start_load = os.getloadavg()
    trainer = DynamicTrainer(scene, config, train, log=lambda r: None)
    fit = trainer.fit()
    scores = []
    render_start = time.perf_counter()
    for i in test:
        image = trainer.render_frame(int(i))
        scores.append((psnr(image, scene.load_image(int(i))), ssim(image, scene.load_image(int(i)))))
    render_s = (time.perf_counter() - render_start) / max(len(test), 1)
    params = trainer.dynamic_field.parameter_count
    return {"case": case, "scene": folder, "size": f"{int(scene.cameras.width[0])}x{int(scene.cameras.height[0])}",
            "budget_min": budget, "train_s": round(fit["seconds"], 1), "steps": fit["steps"],
            "s_per_step": round(fit["seconds"] / max(fit["steps"], 1), 3),
            "samples_per_ray": trainer.history[-1]["samples_per_ray"] if trainer.history else None,
            "psnr": float(np.mean([s[0] for s in scores])), "ssim": float(np.mean([s[1] for s in scores])),
            "test_frames": len(test), "render_s_per_frame": round(render_s, 1),
            "dynamic_ssim": dynamic_ssim(trainer, int(test[0]), dynamic_frames),
            "region_fraction": trainer.region.mask.fraction, "params": params,
            "load_avg_start": start_load, **machine()}


def run_compose(budget: float) -> dict:
    """Static room and dynamic watch trained for ``budget`` minutes each, composed, scored on the clip."""
    from vitrina.compose import compose_runs, eval_composition
    from vitrina.compose.synth import make_synth_composition
    from vitrina.synth import SynthConfig
    from vitrina.train.run import train_run
    from vitrina.train.trainer import TrainConfig

    with tempfile.TemporaryDirectory(prefix="vitrina-compose-") as tmp:
        tmp = Path(tmp)
        inputs = make_synth_composition(tmp / "data", SynthConfig(product="watch", width=200, height=150), n_frames=30)
        train_run(inputs.static, tmp / "room_run", TrainConfig(budget_minutes=budget, box="points"), log=lambda r: None)
        train_run(inputs.dynamic, tmp / "product_run", DynamicTrainConfig(budget_minutes=budget, matte=True),
                          holdout_views="::5", log=lambda r: None)
        report = compose_runs(tmp / "room_run", tmp / "product_run", inputs.markers, tmp / "composition")
        held = eval_composition(tmp / "composition", inputs.truth, "train", 5, tmp / "eval")
        regions = composite_by_region(tmp / "eval", inputs.truth)
        fixed = eval_composition_blend(tmp / "composition", inputs.truth, tmp / "eval_blend")
        truth_sim = inputs.similarity
    return {"case": "compose", "budget_min_each": budget,
            "reprojection_mean_px": report["alignment"]["reprojection"]["mean_px"],
            "reprojection_max_px": report["alignment"]["reprojection"]["max_px"],
            "inliers": int(sum(report["inliers"])), "markers": len(report["inliers"]),
            "scale_error": abs(report["similarity"]["scale"] - 1 / truth_sim.scale),
            "composite_psnr": held["psnr"], "composite_ssim": held["ssim"], **regions,
            "composite_psnr_blend_0.95": fixed["psnr"], **machine()}


def run_turntable(case: str, budget: float, max_steps: int | None = None) -> dict:
    """The demo's clip (the watch turning once in the studio, a handheld camera sweeping 180 degrees against
    it, 30 frames at 320x240, steady light), every 5th frame held out, the product matted: ``turntable``
    (``--motion turntable``) or ``turntable_free`` (the deformation field alone). Held-out PSNR over the
    frame (against the matted frames) and inside the product's label maps less their edge pixels (which
    the matted render mixes with the matte and the frame with the set)."""
    import cv2

    from vitrina import runs
    from vitrina.datasets import write_scene
    from vitrina.synth import SynthConfig, product_yaw, render_dynamic
    from vitrina.train.clips import matte_scene
    from vitrina.train.run import train_run

    synth = SynthConfig(product="watch", set="studio", width=320, height=240, elevation_deg=40.0, pulse_amount=0.0)
    motion = "free" if case == "turntable_free" else "turntable"
    with tempfile.TemporaryDirectory(prefix="vitrina-turntable-") as tmp:
        tmp = Path(tmp)
        write_scene(render_dynamic(synth, 30), tmp / "clip")
        config = DynamicTrainConfig(budget_minutes=budget, matte=True, motion=motion,
                                    **({"max_steps": max_steps} if max_steps else {}))
        start_load = os.getloadavg()
        summary = train_run(tmp / "clip", tmp / "run", config, holdout_views="::5", log=lambda r: None)
        saved = json.loads((tmp / "run" / "config.json").read_text())
        clip = load(tmp / "clip")
        matted = matte_scene(clip, [PRODUCT], saved["train"]["matte_color"], tmp / "clip")
        render = runs.open(tmp / "run").renderer()
        whole, inside = [], []
        for i in saved["holdout_frames"]:
            image = render(clip.cameras, i, float(clip.times[i]))
            mask = cv2.erode((clip.load_mask(i) == PRODUCT).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            whole.append(psnr(image, matted.load_image(i)))
            inside.append(psnr(image, clip.load_image(i), mask))
    turn = saved["resolved"].get("turntable", {}).get("value")
    return {"case": case, "scene": "synth studio watch clip", "size": "320x240", "budget_min": budget,
            "train_s": summary["seconds"], "steps": summary["steps"], "psnr_matted": float(np.mean(whole)),
            "psnr_in_mask": float(np.mean(inside)), "test_frames": len(whole),
            "turns": None if turn is None else turn["turns"], "turns_truth": float(product_yaw(synth, 1.0) / (2 * np.pi)),
            "load_avg_start": start_load, **machine()}


def run_cost(points: int = 200_000, repeats: int = 3) -> dict:
    """The player's choice (docs/asset-format.md): Δ per sample from the MLP vs from keyframe grids."""
    import torch

    from vitrina.asset import Deformation
    from vitrina.fields.deformation import DeformationField, DeformationFieldConfig
    from vitrina.player.dynamic import displacement_at

    box = torch.tensor([[-1.0] * 3, [1.0] * 3])
    mlp = DeformationField(DeformationFieldConfig(), box)
    x, t = torch.rand(points, 3) * 2 - 1, torch.rand(points)
    grids = Deformation(((-1.0,) * 3, (1.0,) * 3), np.random.default_rng(0).integers(0, 256, (16, 32, 32, 32, 3), np.uint8),
                        (-0.1,) * 3, (0.1,) * 3, ((-1.0,) * 3, (1.0,) * 3), np.ones((1, 1, 1), np.uint8))
    from vitrina.fields.grid import trilinear

    pair = torch.rand(32 ** 3, 6)  # two keyframes' displacement vertices side by side: one gather reads both

    def grids_torch():
        both = trilinear(pair, 32, (x + 1) / 2)
        return 0.63 * both[:, :3] + 0.37 * both[:, 3:]

    timings = {}
    for name, fn in {"mlp": lambda: mlp(x, t), "grids": lambda: displacement_at(grids, 0.37, x.numpy()),
                     "grids_torch": grids_torch}.items():
        with torch.no_grad():
            fn()
            start = time.perf_counter()
            for _ in range(repeats):
                fn()
        timings[name] = (time.perf_counter() - start) / repeats / points * 1e9  # ns per sample
    return {"case": "cost", "ns_per_sample_mlp": timings["mlp"], "ns_per_sample_grids_numpy": timings["grids"],
            "ns_per_sample_grids_torch": timings["grids_torch"],
            "mlp_macs_per_sample": sum(p.numel() for p in mlp.parameters() if p.dim() == 2),
            "grid_reads_per_sample": 16, **machine()}


def composite_by_region(renders: Path, truth: Path) -> dict:
    """Mean PSNR of the composite's held-out renders inside the product's mask and outside it."""
    import imageio.v3 as iio

    scene = load(truth)
    names = scene.frame_names()
    inside, outside = [], []
    for i in scene.splits["train"][::5]:
        image, gt, mask = iio.imread(renders / f"{names[i]}.png")[..., :3] / 255.0, scene.load_image(i), scene.load_mask(i)
        inside.append(psnr(image, gt, mask == PRODUCT))
        outside.append(psnr(image, gt, mask != PRODUCT))
    return {"composite_psnr_product": float(np.mean(inside)), "composite_psnr_rest": float(np.mean(outside))}


def eval_composition_blend(path: Path, truth: Path, out: Path) -> dict:
    """The same frames with the paper's fixed 0.95 blend instead of density weighting."""
    from vitrina.compose import composition_renderer
    from vitrina.train.run import evaluate_frames

    scene = load(truth)
    render = composition_renderer(path, blend=0.95)
    frames = scene.splits["train"][::5]
    return evaluate_frames(lambda cameras, i: render(cameras, i, float(scene.times[i])), scene, frames, out)


def report() -> None:
    from rich.console import Console
    from rich.table import Table

    rows = {p.stem: json.loads(p.read_text()) for p in sorted((RESULTS / "dynamic").glob("*.json"))}
    table = Table(title=f"dynamic product — {machine()['machine']}")
    for col in ("case", "size", "train", "steps", "s/step", "samples/ray", "PSNR", "SSIM", "dyn. SSIM", "render s/frame",
                "Δ params", "object params", "load"):
        table.add_column(col)
    for name, r in rows.items():
        if name in ("compose", "cost") or name.startswith("turntable"):
            continue
        spr = r.get("samples_per_ray")
        table.add_row(name, r["size"], f"{r['train_s'] / 60:.1f} min", str(r["steps"]), f"{r['train_s'] / max(r['steps'], 1):.2f}",
                      "-" if spr is None else f"{spr:.1f}", f"{r['psnr']:.2f}", f"{r['ssim']:.3f}", f"{r['dynamic_ssim']:.3f}",
                      f"{r['render_s_per_frame']:.1f}", f"{r['params']['deformation']:,}", f"{r['params']['total']:,}",
                      " ".join(f"{v:.1f}" for v in r["load_avg_start"]))
    console = Console()
    console.print(table)
    if "compose" in rows:
        c = rows["compose"]
        console.print(f"compose (synth, {c['budget_min_each']} min per run): markers {c['inliers']}/{c['markers']} inliers, "
                      f"re-projection {c['reprojection_mean_px']:.3f} px mean / {c['reprojection_max_px']:.3f} max; "
                      f"composite PSNR {c['composite_psnr']:.2f} dB / SSIM {c['composite_ssim']:.3f} (product "
                      f"{c.get('composite_psnr_product', float('nan')):.2f}, rest {c.get('composite_psnr_rest', float('nan')):.2f}; "
                      f"fixed 0.95 blend: {c['composite_psnr_blend_0.95']:.2f})")
    for name, c in rows.items():
        if name.startswith("turntable"):
            console.print(f"{name} ({c['size']}, {c['budget_min']} min, {c['steps']} steps): held-out PSNR "
                          f"{c['psnr_matted']:.2f} dB matted, {c['psnr_in_mask']:.2f} inside the product; turns "
                          f"{c['turns'] if c['turns'] is None else round(c['turns'], 3)} (truth {c['turns_truth']:g})")
    if "cost" in rows:
        c = rows["cost"]
        console.print(f"Δ per sample: MLP {c['ns_per_sample_mlp']:.0f} ns ({c['mlp_macs_per_sample']:,} multiply-adds), "
                      f"keyframe grids {c['ns_per_sample_grids_torch']:.0f} ns (one PyTorch gather; {c['grid_reads_per_sample']} reads), "
                      f"{c['ns_per_sample_grids_numpy']:.0f} ns (the player's NumPy path)")
    (RESULTS / "dynamic.json").write_text(json.dumps({**machine(), "cases": rows}, indent=2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", choices=CASES)
    parser.add_argument("--budget-minutes", type=float, default=20.0)
    parser.add_argument("--every", type=int, default=3, help="score every N-th test frame (default 3)")
    parser.add_argument("--dynamic-frames", type=int, default=8)
    parser.add_argument("--max-steps", type=int, help="a step budget too (with a large --budget-minutes: a comparison "
                                                       "that a loaded machine cannot skew)")
    parser.add_argument("--tag", help="store the result as <case>_<tag> (e.g. the same case at another budget)")
    parser.add_argument("--report", action="store_true")
    args = parser.parse_args()
    if args.case:
        result = (run_compose(args.budget_minutes) if args.case == "compose" else run_cost() if args.case == "cost"
                  else run_turntable(args.case, args.budget_minutes, args.max_steps) if args.case.startswith("turntable")
                  else run_scene(args.case, args.budget_minutes, args.every, args.dynamic_frames, args.max_steps))
        (RESULTS / "dynamic").mkdir(parents=True, exist_ok=True)
        name = f"{args.case}_{args.tag}" if args.tag else args.case
        result["case"] = name
        (RESULTS / "dynamic" / f"{name}.json").write_text(json.dumps(result, indent=2))
        print(json.dumps({k: v for k, v in result.items() if k != "params"}))
    if args.report or not args.case:
        report()


if __name__ == "__main__":
    main()
