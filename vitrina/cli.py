"""The ``vitrina`` command. Thin: parse arguments, call one part, print, exit.

Every failure a user can cause ends in one line on stderr and a non-zero exit, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vitrina.errors import VitrinaError

# Verb -> (one-line description, issue that builds it, or None once it exists).
VERBS = {
    "process": ("photos or a video -> a posed, normalised scene/ (COLMAP SfM via pycolmap)", None),
    "segment": ("product / stand / background label maps for a scene", None),
    "train": ("optimise a radiance field on a scene (static, or --dynamic)", None),
    "compose": ("place a dynamic object in a static scene from 4+ marker points", 8),
    "bake": ("bake a trained run into a compact .vitrina asset (LOD, pruning, quantization)", None),
    "render": ("render an asset to images or a video (CPU reference player)", None),
    "view": ("serve the WebGL2 / WebXR viewer for an asset on 127.0.0.1", 7),
    "export": ("export an asset or run as a GLB mesh or a PLY point cloud", 9),
    "eval": ("PSNR / SSIM / LPIPS and timings of a run or asset on held-out views", None),
    "run": ("the whole chain: process -> segment -> train -> bake -> report", 9),
    "demo": ("the whole chain on the built-in synthetic product scene, then the viewer", 9),
    "info": ("what a dataset holds: format, splits, resolution, intrinsics, extras", None),
}

EPILOG = """examples:
  vitrina process photos/ -o scene/
  vitrina info ../shared/data/blender_lego_400
  vitrina info scene/ --json
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vitrina", description="A few phone photos of a product -> a real-time 3D scene for VR.",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    from vitrina import __version__

    parser.add_argument("--version", action="version", version=f"vitrina {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", title="verbs")
    for name, (summary, issue) in VERBS.items():
        sub = verbs.add_parser(name, help=summary, description=summary,
                               formatter_class=argparse.RawDescriptionHelpFormatter)
        if issue is not None:
            sub.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    info = verbs.choices["info"]
    info.epilog = "example:\n  vitrina info ../shared/data/dtu_scan65_800 --json"
    info.add_argument("path", type=Path, help="a dataset folder or file (any format vitrina reads)")
    info.add_argument("--format", help="skip detection: nerfstudio, blender, dnerf-npz, llff, neus, colmap")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")

    process = verbs.choices["process"]
    process.epilog = ("examples:\n  vitrina process photos/ -o scene/\n"
                      "  vitrina process clip.mp4 -o scene/ --frames 30 --max-size 1024 --overwrite")
    process.add_argument("input", type=Path, help="a folder of JPG/PNG photos, or an mp4/mov video")
    process.add_argument("-o", "--out", type=Path, default=Path("scene"), help="output scene folder (default: scene)")
    process.add_argument("--frames", type=int, default=20, help="frames to take from a video (default: 20)")
    process.add_argument("--max-size", type=int, default=800, help="long side of the output images, px (default: 800)")
    process.add_argument("--matcher", default="auto", choices=["auto", "exhaustive", "sequential"],
                         help="feature matching (default: exhaustive for photos, sequential for video)")
    process.add_argument("--camera-model", default="SIMPLE_RADIAL",
                         choices=["SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE"],
                         help="COLMAP camera model shared by all images (default: SIMPLE_RADIAL)")
    process.add_argument("--keep-blurry", action="store_true", help="keep blurred photos (flagged) instead of dropping them")
    process.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    process.add_argument("--no-segment", action="store_true", help="skip the product / stand / background masks")
    process.add_argument("--json", action="store_true", help="print the capture report as JSON")

    train = verbs.choices["train"]
    train.epilog = ("examples:\n  vitrina train scene/ -o run/ --budget-minutes 10\n"
                    "  vitrina train ../shared/data/blender_lego_400 -o run/ --train-views 0:100:5\n"
                    "  vitrina train scene/ -o run/ --resume")
    train.add_argument("data", type=Path, help="a scene/ or any dataset vitrina reads")
    train.add_argument("-o", "--out", type=Path, required=True, help="run folder to write")
    train.add_argument("--budget-minutes", type=float, default=10.0, help="wall-clock training budget (default 10)")
    train.add_argument("--max-steps", type=int, default=100_000, help="step budget (default 100000)")
    train.add_argument("--train-views", help="frames of the train split to use: a slice a:b:c or a list 0,5,10")
    train.add_argument("--holdout-views", help="frames of the train split to hold out and render at the end")
    train.add_argument("--sh-degree", type=int, choices=[0, 1], default=0, help="1: view-dependent colour")
    train.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints (default 500)")
    train.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    train.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    train.add_argument("--dynamic", action="store_true", help="train a deformation field (not built yet: issue #8)")

    ev = verbs.choices["eval"]
    ev.epilog = "example:\n  vitrina eval run/ --data ../shared/data/blender_lego_400 --split test --every 8 -o eval/"
    ev.add_argument("run", type=Path, help="a run folder written by vitrina train")
    ev.add_argument("--data", type=Path, help="dataset to evaluate on (default: the run's own)")
    ev.add_argument("--split", default="test", help="split to render (default: test)")
    ev.add_argument("--every", type=int, default=1, help="render every N-th frame of the split (default 1)")
    ev.add_argument("-o", "--out", type=Path, required=True, help="folder for <frame stem>.png and metrics.json")
    _bake_render_parsers(verbs)
    _segment_parser(verbs)
    return parser


def _progress_line(record: dict | str) -> None:
    if isinstance(record, str):
        print(f"  {record}", file=sys.stderr, flush=True)
        return
    done = max(record.get("progress", 0.0), 1e-9)
    eta = record["time"] / done - record["time"]
    print(f"  step {record['step']:>6}  loss {record['loss']:.5f}  psnr {record['psnr']:5.2f}  "
          f"res {record['resolution']}  samples/ray {record['samples_per_ray']:.0f}  "
          f"{record['time']:.0f}s  eta {eta:.0f}s", file=sys.stderr, flush=True)


def cmd_train(args) -> int:
    if args.dynamic:
        print("vitrina train --dynamic: not built yet (issue #8)", file=sys.stderr)
        return 2
    from vitrina.fields.grid import GridFieldConfig
    from vitrina.train import TrainConfig
    from vitrina.train.run import train_run

    config = TrainConfig(budget_minutes=args.budget_minutes, max_steps=args.max_steps,
                         field=GridFieldConfig(sh_degree=args.sh_degree))
    summary = train_run(args.data, args.out, config, args.train_views, args.holdout_views, args.resume,
                        args.overwrite, args.checkpoint_every, log=_progress_line)
    print(json.dumps({"run": str(args.out)} | summary))
    return 0


def cmd_eval(args) -> int:
    from vitrina.train.run import eval_run

    result = eval_run(args.run, args.data, args.split, args.every, args.out)
    print(json.dumps(result))
    return 0


def _bake_render_parsers(verbs) -> None:
    bake = verbs.choices["bake"]
    bake.epilog = ("examples:\n  vitrina bake run/ -o scene.vitrina --preset pico4\n"
                   "  vitrina bake run/ -o scene.vitrina --preset pc --prune-sigma 5 --json")
    bake.add_argument("run", type=Path, help="a run folder (its checkpoints/field.pt) or a field .pt file")
    bake.add_argument("-o", "--out", type=Path, required=True, help="the .vitrina asset to write")
    bake.add_argument("--preset", default="pico4", choices=["pc", "pico4", "quest2"],
                      help="pc: 512^3, Ns=16; pico4: 384^3, Ns=8; quest2: 256^3, Ns=4, RGB 4-5-4 (default: pico4)")
    bake.add_argument("--resolution", type=int, help="level-0 voxels along the longest side (overrides the preset)")
    bake.add_argument("--samples", type=int, help="jittered field samples per voxel, Ns (overrides the preset)")
    bake.add_argument("--levels", type=int, help="LOD levels (default 3)")
    prune = bake.add_mutually_exclusive_group()
    prune.add_argument("--prune-k", type=float, help="sigma_th = mean + K * std of the densities (default 1.5)")
    prune.add_argument("--prune-sigma", type=float, help="an explicit pruning threshold, density per scene unit")
    prune.add_argument("--no-prune", action="store_true", help="keep every sampled voxel")
    bake.add_argument("--prune-psnr", type=float,
                      help="lower sigma_th while pruning costs more than this PSNR, dB (default 35; 0: never)")
    bake.add_argument("--lod-distances", type=float, nargs="+", metavar="D",
                      help="LOD switch distances, scene units (default: from eq. 6 and the voxel size)")
    bake.add_argument("--json", action="store_true", help="print the bake report as JSON")

    render = verbs.choices["render"]
    render.epilog = ("examples:\n  vitrina render scene.vitrina --orbit 60 -o turntable.mp4\n"
                     "  vitrina render scene.vitrina --data ../shared/data/blender_lego_400 --split test --every 8 -o renders/\n"
                     "  vitrina render scene.vitrina --camera camera.json -o shot/")
    render.add_argument("asset", type=Path, help="a .vitrina asset")
    source = render.add_mutually_exclusive_group(required=True)
    source.add_argument("--camera", help="a JSON file (or inline JSON) with a camera or {\"frames\": [...]}, "
                                         "nerfstudio style: transform_matrix, w, h, fl_x or camera_angle_x")
    source.add_argument("--orbit", type=int, metavar="N", help="N views on a circle around the scene")
    source.add_argument("--data", type=Path, help="a dataset: render the cameras of --split (PSNR against its images)")
    render.add_argument("--split", default="test", help="split of --data (default: test)")
    render.add_argument("--every", type=int, default=8, help="every N-th frame of --split (default: 8)")
    render.add_argument("-o", "--out", type=Path, required=True, help="a folder for <frame stem>.png, or a .mp4 file")
    render.add_argument("--size", default="720x860", help="WxH of --orbit views (default: 720x860)")
    render.add_argument("--fps", type=int, default=30, help="frame rate of a .mp4 (default: 30)")
    render.add_argument("--step-ratio", type=float, default=1.0, help="ray step in level-0 voxels (default: 1)")
    render.add_argument("--no-skip", action="store_true", help="no empty-space skipping (same image, slower)")
    render.add_argument("--no-early-stop", action="store_true", help="march rays to the end (no T < 0.05 stop)")
    render.add_argument("--no-lod", action="store_true", help="level 0 at every distance")
    render.add_argument("--json", action="store_true", help="print the render summary as JSON")


def _segment_parser(verbs) -> None:
    segment = verbs.choices["segment"]
    segment.epilog = ("examples:\n  vitrina segment scene/                  # masks/ into the scene, referenced by transforms.json\n"
                      "  vitrina segment ../shared/data/dtu_scan65_800 -o scene/ --views 0:49:3 --auto\n"
                      "  vitrina segment scene/ --masks my_masks/ --product-box=-0.5,-0.5,-0.4,0.5,0.5,0.6")
    segment.add_argument("data", type=Path, help="a scene/ or any dataset vitrina reads")
    segment.add_argument("-o", "--out", type=Path,
                         help="write a new scene/ with the views and their masks here (default: into DATA's own "
                              "transforms.json scene)")
    segment.add_argument("--views", metavar="SPEC",
                         help="which frames: all (default), a split (train), a slice (0:20:2), "
                              "a split's slice (train[::5]) or indices (0,5,10)")
    segment.add_argument("--masks", type=Path, metavar="DIR",
                         help="your masks, named after the images (binary product masks or 0/1/2 label maps); "
                              "they always win")
    segment.add_argument("--product-box", metavar="x0,y0,z0,x1,y1,z1",
                         help="the box the product is in, scene units (instead of the one found from SfM points)")
    segment.add_argument("--auto", action="store_true",
                         help="compute masks even where the dataset has its own (DTU mask/, Blender alpha, ...)")
    segment.add_argument("--overwrite", action="store_true", help="replace an existing -o folder")
    segment.add_argument("--json", action="store_true", help="print the segmentation report as JSON")


def cmd_segment(args) -> int:
    from vitrina import datasets
    from vitrina.segment import SegmentConfig, save, segment
    from vitrina.segment.output import check_destination

    box = None
    if args.product_box is not None:
        try:
            box = tuple(float(v) for v in args.product_box.split(","))
        except ValueError:
            raise VitrinaError(f"--product-box {args.product_box}: expected six numbers x0,y0,z0,x1,y1,z1") from None
    config = SegmentConfig(product_box=box, use_dataset_masks=not args.auto)
    scene = datasets.load(args.data)
    frames = datasets.select_views(scene, args.views)
    check_destination(scene, args.out, args.overwrite)
    seg = segment(scene, config, frames, args.masks, log=lambda msg: print(f"  {msg}", file=sys.stderr, flush=True))
    where = save(scene, seg, args.out, args.overwrite)
    if args.json:
        print(json.dumps(seg.report, indent=2))
        return 0
    sources = ", ".join(f"{n} {s}" for s, n in seg.report["sources"].items() if n)
    shares = ", ".join(f"{k} {v:.0%}" for k, v in seg.report["fractions"].items())
    print(f"{where}: {len(seg.frames)} label maps in masks/ ({sources}); pixels: {shares}; "
          f"{seg.report['timings_s']['total']:.0f} s")
    return 0


def cmd_bake(args) -> int:
    from vitrina.bake import LodConfig, bake_run, preset

    lod = LodConfig(distances=tuple(args.lod_distances)) if args.lod_distances else None
    config = preset(args.preset, resolution=args.resolution, samples=args.samples, levels=args.levels,
                    prune_k=args.prune_k, prune_sigma=args.prune_sigma, lod=lod,
                    prune_psnr=None if args.prune_psnr == 0 else args.prune_psnr)
    if args.no_prune:
        config.prune_k = None
    report = bake_run(args.run, args.out, config, log=lambda msg: print(msg, file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    stored = sum(level["bricks_stored"] for level in report["levels"])
    print(f"{args.out}: {report['bytes'] / 2 ** 20:.1f} MiB, {len(report['levels'])} levels, {stored} bricks, "
          f"{report['levels'][0]['pruned_fraction']:.0%} of level 0's sampled voxels pruned "
          f"(sigma_th {report['pruning']['sigma_th']:.3g}), bake PSNR {report['error_control']['psnr_after']:.1f} dB, "
          f"{report['seconds']:.0f} s")
    return 0


def cmd_render(args) -> int:
    from vitrina.asset import read_asset
    from vitrina.player import RenderConfig
    from vitrina.player.output import render_asset, select_cameras

    try:
        size = tuple(int(v) for v in args.size.lower().split("x"))
        assert len(size) == 2 and min(size) > 0
    except (ValueError, AssertionError):
        raise VitrinaError(f"--size {args.size}: expected WxH, e.g. 720x860") from None
    box = read_asset(args.asset).box if args.orbit is not None else None
    cameras, stems, truth, background = select_cameras(args.camera, args.orbit, args.data, args.split,
                                                       args.every, size, box)
    config = RenderConfig(step_ratio=args.step_ratio, early_stop=0.0 if args.no_early_stop else 0.05,
                          skip=not args.no_skip, lod=not args.no_lod)
    summary = render_asset(args.asset, args.out, cameras, stems, truth, background, config, args.fps,
                           log=lambda msg: print(msg, file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    psnr = f", PSNR {summary['psnr_mean']:.2f} dB" if "psnr_mean" in summary else ""
    print(f"{args.out}: {summary['frames']} frames, {summary['ms_mean']:.0f} ms/frame, "
          f"{summary['samples_per_ray_mean']:.1f} samples/ray{psnr}")
    return 0


def cmd_info(args) -> int:
    from vitrina.info import info

    result = info(args.path, format=args.format)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{args.path}", show_header=False)
    table.add_column(style="bold")
    table.add_column()
    for key, value in result.items():
        if value in (None, [], {}):
            value = "-"
        elif isinstance(value, dict):
            value = ", ".join(f"{k}: {v}" for k, v in value.items())
        table.add_row(key, str(value))
    Console().print(table)
    return 0


def cmd_process(args) -> int:
    from vitrina.capture import REPORT_NAME, CaptureConfig, process

    config = CaptureConfig(frames=args.frames, max_size=args.max_size, matcher=args.matcher,
                           camera_model=args.camera_model, drop_blurry=not args.keep_blurry,
                           overwrite=args.overwrite, segment=not args.no_segment)
    report = process(args.input, args.out, config, log=lambda msg: print(f"  {msg}", file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    counts, sfm = report["counts"], report["sfm"]
    print(f"{args.out}: {counts['registered']} of {counts['images']} images registered "
          f"({counts['dropped']} dropped, {counts['not_registered']} not placed), {sfm['points']} points, "
          f"reprojection error {sfm['mean_reprojection_error_px']:.2f} px, {report['timings_s']['total']:.0f} s; "
          f"details in {args.out / REPORT_NAME}")
    return 0


COMMANDS = {"info": cmd_info, "process": cmd_process, "train": cmd_train, "eval": cmd_eval}
COMMANDS.update(bake=cmd_bake, render=cmd_render)
COMMANDS.update(segment=cmd_segment)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verb is None:
        parser.print_help()
        return 2
    if args.verb not in COMMANDS:
        print(f"vitrina {args.verb}: not built yet (issue #{VERBS[args.verb][1]})", file=sys.stderr)
        return 2
    try:
        return COMMANDS[args.verb](args)
    except VitrinaError as exc:
        print(f"vitrina {args.verb}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"vitrina {args.verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
