"""Benchmark the bake and the player: bake error, pruning and quantization cost, size, speed.

    python bench/bake.py                                   # lego (out/lego-quick) and DTU (out/dtu-quick)
    python bench/bake.py --case lego run/ ../shared/data/blender_lego_400 --presets pico4

Per case (a run and its dataset) and preset it bakes the run's field and measures, on held-out views:
eps_b = PSNR(player on unquantized, unpruned level 0, field render) with the same rays, step and
termination (target >= 35 dB); the PSNR cost of pruning; eps_q = PSNR(quantized, unquantized)
(target >= 34 dB); PSNR against the ground truth of the field and of the final asset (drop <= 1 dB;
DTU inside its object masks); file size; pruned fraction; bake time; and player ms/frame and samples
per ray at 720x860 and 1440x1720 for dense marching, + skipping, + early termination, + LOD.
Prints a table and writes bench/results/bake.json. The machine is shared: load averages are
recorded, and CPU seconds are given beside wall seconds.
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from vitrina import datasets
from vitrina.asset import asset_bytes
from vitrina.bake import bake, preset, render_field
from vitrina.cameras import Cameras
from vitrina.evaluate import psnr
from vitrina.player import PlayerScene, RenderConfig
from vitrina.checkpoint import load_field

EXACT = RenderConfig(early_stop=1e-3, lod=False)  # the field renderer's termination, level 0 only
VARIANTS = {"dense": RenderConfig(skip=False, early_stop=0.0, lod=False),
            "+skip": RenderConfig(early_stop=0.0, lod=False),
            "+early stop": RenderConfig(lod=False),
            "+LOD": RenderConfig()}


def load_avg() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def masked_psnr(image, truth, mask) -> float:
    if mask is None:
        return psnr(image, truth)
    keep = mask > 0
    mse = float(np.mean((np.clip(image[keep], 0, 1) - truth[keep]) ** 2))
    return 10 * np.log10(1 / max(mse, 1e-12))


def eval_frames(scene, run: Path, count: int) -> np.ndarray:
    """Held-out frames: the test split, or the frames the run did not train on."""
    if "test" in scene.splits:
        frames = scene.splits["test"]
    else:
        config = json.loads((run / "config.json").read_text())
        frames = np.setdiff1d(scene.splits["train"], config["train_frames"])
    return frames[np.linspace(0, len(frames) - 1, count).round().astype(int)]


def resized(cams: Cameras, i: int, width: int, height: int, distance_scale: float = 1.0) -> Cameras:
    """Camera i with its horizontal field of view kept at a new size (and optionally moved back)."""
    c2w = cams.c2w[i].copy()
    c2w[:3, 3] *= distance_scale
    f = cams.fx[i] * width / cams.width[i]
    return Cameras(c2w[None], f, f, width / 2, height / 2, width, height)


def speed(scene: PlayerScene, cams: Cameras, variants: dict) -> dict:
    out = {}
    scene.render(resized(cams, 0, 8, 8), 0, RenderConfig())  # the JIT's first call is not the renderer's time
    for name, cfg in variants.items():
        cpu = time.process_time()
        result = scene.render(cams, 0, cfg)
        out[name] = {"ms": round(result["seconds"] * 1000, 1), "cpu_ms": round((time.process_time() - cpu) * 1000, 1),
                     "samples_per_ray": round(float(result["samples"].mean()), 2)}
    return out


def bench_case(name: str, run: Path, data: Path, presets: list[str], views: int, hires: list[str]) -> list[dict]:
    field, occupancy, extra = load_field(run)
    background = tuple(np.asarray(extra.get("background", (1.0, 1.0, 1.0)), np.float64).reshape(3).tolist())
    scene = datasets.load(data)
    frames = eval_frames(scene, run, views)
    truths = [scene.load_image(int(i)) for i in frames]
    masks = [scene.load_mask(int(i)) if scene.has_masks else None for i in frames]
    field_step = field.voxel_size * extra.get("step_ratio", 0.5)
    before = [masked_psnr(render_field(field, scene.cameras, int(i), field_step, occupancy, background, 1e-3), t, m)
              for i, t, m in zip(frames, truths, masks)]
    rows = []
    for name_preset in presets:
        start = time.perf_counter()
        result = bake(field, preset(name_preset), occupancy, background, log=lambda msg: print(msg, flush=True))
        bake_s = time.perf_counter() - start
        size = len(asset_bytes(result.asset))
        box = field.box.numpy()
        raw = PlayerScene(result.raw[:1], [], box, background)
        pruned = PlayerScene(result.pruned, result.asset.static.lod_bands, box, background)
        final = PlayerScene.from_asset(result.asset)
        step = result.raw[0].voxel_size * EXACT.step_ratio
        eps_b, prune_cost, eps_q, after = [], [], [], []
        for i, truth, mask in zip(frames, truths, masks):
            i = int(i)
            ref = render_field(field, scene.cameras, i, step, occupancy, background, 1e-3)
            r = raw.render(scene.cameras, i, EXACT)["rgb"]
            eps_b.append(psnr(r, ref))
            prune_cost.append(psnr(pruned.render(scene.cameras, i, EXACT)["rgb"], r))
            q = final.render(scene.cameras, i, RenderConfig())["rgb"]
            eps_q.append(psnr(q, pruned.render(scene.cameras, i, RenderConfig())["rgb"]))
            after.append(masked_psnr(q, truth, mask))
        i0 = int(frames[0])
        timing = {"720x860": speed(final, resized(scene.cameras, i0, 720, 860), VARIANTS)}
        if name_preset in hires:
            timing["1440x1720"] = speed(final, resized(scene.cameras, i0, 1440, 1720), VARIANTS)
        # far enough back that the LOD bands take over: what "+LOD" buys
        far_scale = 1.15 * result.asset.static.lod_bands[0][1] / np.linalg.norm(scene.cameras.c2w[i0, :3, 3])
        timing["720x860 far"] = speed(final, resized(scene.cameras, i0, 720, 860, far_scale),
                                      {k: VARIANTS[k] for k in ("+early stop", "+LOD")})
        rows.append({
            "case": name, "preset": name_preset, "views": len(frames), "masked": masks[0] is not None,
            "eps_b_db": round(float(np.mean(eps_b)), 2), "prune_cost_db": round(float(np.mean(prune_cost)), 2),
            "eps_q_db": round(float(np.mean(eps_q)), 2), "psnr_field_db": round(float(np.mean(before)), 2),
            "psnr_asset_db": round(float(np.mean(after)), 2), "mb": round(size / 2 ** 20, 2),
            "pruned_fraction": result.report["levels"][0]["pruned_fraction"],
            "sigma_th": result.report["pruning"]["sigma_th"], "sigma_rule": result.report["pruning"]["sigma_rule"],
            "bricks_resampled": result.report["error_control"]["bricks_resampled"],
            "bake_s": round(bake_s, 1), "far_distance": round(float(far_scale * np.linalg.norm(
                scene.cameras.c2w[i0, :3, 3])), 2), "timing": timing, "load": load_avg()})
        print_row(rows[-1])
    return rows


def print_row(r: dict) -> None:
    print(f"\n{r['case']} / {r['preset']}: eps_b {r['eps_b_db']:.2f} dB, pruning cost {r['prune_cost_db']:.2f} dB "
          f"(sigma_th {r['sigma_th']:.3g}, rule {r['sigma_rule']:.3g}, {r['pruned_fraction']:.0%} pruned), "
          f"eps_q {r['eps_q_db']:.2f} dB, GT PSNR {r['psnr_field_db']:.2f} -> {r['psnr_asset_db']:.2f} dB"
          f"{' (in masks)' if r['masked'] else ''}, {r['mb']:.1f} MiB, bake {r['bake_s']:.0f} s, load {r['load']}")
    print(f"  {'view':18} {'variant':12} {'ms':>8} {'cpu ms':>8} {'samples/ray':>12}")
    for view, variants in r["timing"].items():
        for variant, t in variants.items():
            print(f"  {view:18} {variant:12} {t['ms']:8.0f} {t['cpu_ms']:8.0f} {t['samples_per_ray']:12.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--case", nargs=3, action="append", metavar=("NAME", "RUN", "DATA"),
                        help="a run folder and its dataset (repeatable)")
    parser.add_argument("--presets", nargs="+", default=["pc", "pico4", "quest2"])
    parser.add_argument("--views", type=int, default=8, help="held-out views per case (default 8)")
    parser.add_argument("--hires", nargs="*", default=["pico4"], help="presets timed at 1440x1720 too (default pico4)")
    args = parser.parse_args()
    cases = args.case or [["lego", "out/lego-quick", "../shared/data/blender_lego_400"],
                          ["dtu", "out/dtu-quick", "../shared/data/dtu_scan65_800"]]
    started, rows = load_avg(), []
    for name, run, data in cases:
        rows += bench_case(name, Path(run), Path(data), args.presets, args.views, args.hires)
    print(f"\n{'case':6} {'preset':7} {'eps_b':>6} {'prune':>6} {'eps_q':>6} {'GT field':>9} {'GT asset':>9} "
          f"{'MiB':>6} {'pruned':>7} {'bake s':>7} {'ms 720':>7} {'spr dense':>9} {'spr fast':>9}")
    for r in rows:
        t = r["timing"]["720x860"]
        print(f"{r['case']:6} {r['preset']:7} {r['eps_b_db']:6.2f} {r['prune_cost_db']:6.2f} {r['eps_q_db']:6.2f} "
              f"{r['psnr_field_db']:9.2f} {r['psnr_asset_db']:9.2f} {r['mb']:6.1f} {r['pruned_fraction']:7.1%} "
              f"{r['bake_s']:7.0f} {t['+LOD']['ms']:7.0f} {t['dense']['samples_per_ray']:9.1f} "
              f"{t['+early stop']['samples_per_ray']:9.1f}")
    out = Path(__file__).parent / "results" / "bake.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"cpus": os.cpu_count(), "load_start": started, "load_end": load_avg(),
                               "cases": [dict(zip(("name", "run", "data"), c)) for c in cases], "results": rows},
                              indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
