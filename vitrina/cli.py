"""The ``vitrina`` command. Thin: parse arguments, call one part, print, exit.

Every failure a user can cause ends in one line on stderr and a non-zero exit, never a traceback.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from vitrina.errors import VitrinaError

# Verb -> one-line description (the order of `vitrina --help`).
VERBS = {
    "process": "photos or a video -> a posed, normalised scene/ (COLMAP SfM via pycolmap)",
    "segment": "product / stand / background label maps for a scene",
    "train": "optimise a radiance field on a scene (static, or --dynamic)",
    "compose": "place a dynamic object in a static scene from 4+ marker points",
    "bake": "bake a trained run into a compact .vitrina asset (LOD, pruning, quantization)",
    "render": "render an asset to images or a video (CPU reference player)",
    "view": "serve the WebGL2 / WebXR viewer for an asset on 127.0.0.1 (--lan: https for a headset on Wi-Fi)",
    "export": "export an asset or run as a GLB mesh, a PLY point cloud or 3D Gaussian splats",
    "publish": "an asset as a static web page for any host: the viewer, a poster, an embed snippet",
    "eval": "PSNR / SSIM / LPIPS and timings of a run or asset on held-out views",
    "run": "the whole chain: process -> segment -> train -> bake -> report",
    "demo": "the whole chain on the built-in synthetic product scene, then the viewer",
    "batch": "a catalogue of products, each the whole chain, as tasks on Ray (local or a cluster)",
    "info": "what a dataset holds: format, splits, resolution, intrinsics, extras",
}

EPILOG = """examples:
  vitrina process photos/ -o scene/
  vitrina info ../shared/data/blender_lego_400
  vitrina info scene/ --json
"""


def build_parser(training: bool = True) -> argparse.ArgumentParser:
    """The ``vitrina`` parser; ``training``: with the training flags of train and run (vitrina/train/flags.py),
    which import the training configs and with them torch, so other verbs leave them out and start fast."""
    parser = argparse.ArgumentParser(
        prog="vitrina", description="A few phone photos of a product -> a real-time 3D scene for VR.",
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG)
    from vitrina import __version__

    parser.add_argument("--version", action="version", version=f"vitrina {__version__}")
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", title="verbs")
    for name, summary in VERBS.items():
        verbs.add_parser(name, help=summary, description=summary, formatter_class=argparse.RawDescriptionHelpFormatter)
    info = verbs.choices["info"]
    info.epilog = "example:\n  vitrina info ../shared/data/dtu_scan65_800 --json"
    info.add_argument("path", type=Path, help="a dataset folder or file (any format vitrina reads)")
    info.add_argument("--format", help="skip detection: nerfstudio, blender, dnerf-npz, llff, neus, colmap")
    info.add_argument("--json", action="store_true", help="print JSON instead of a table")
    info.add_argument("--strict", action="store_true",
                      help="exit non-zero on warnings too (errors, which train refuses, always exit non-zero)")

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
    train.add_argument("--train-views", help="frames of the train split to use: a slice a:b:c or a list 0,5,10")
    train.add_argument("--holdout-views", help="frames of the train split to hold out and render at the end")
    train.add_argument("--checkpoint-every", type=int, default=500, help="steps between checkpoints (default 500)")
    train.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    train.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    if training:
        from vitrina.train.flags import add_flags

        add_flags(train)

    ev = verbs.choices["eval"]
    ev.epilog = "example:\n  vitrina eval run/ --data ../shared/data/blender_lego_400 --split test --every 8 -o eval/"
    ev.add_argument("run", type=Path, help="a run folder written by vitrina train (static or --dynamic), or a composition")
    ev.add_argument("--data", type=Path, help="dataset to evaluate on (default: the run's own)")
    ev.add_argument("--split", default="test", help="split to render (default: test)")
    ev.add_argument("--every", type=int, default=1, help="render every N-th frame of the split (default 1)")
    ev.add_argument("-o", "--out", type=Path, required=True, help="folder for <frame stem>.png and metrics.json")
    ev.add_argument("--overwrite", action="store_true", help="replace a frames folder vitrina wrote")
    _bake_render_parsers(verbs)
    _segment_parser(verbs)
    _compose_parser(verbs)
    _view_parser(verbs)
    _publish_parser(verbs)
    _chain_export_parsers(verbs, training)
    _batch_parser(verbs)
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
    from vitrina.train.flags import training_config
    from vitrina.train.run import train_run

    summary = train_run(args.data, args.out, training_config(args), args.train_views, args.holdout_views, args.resume,
                        args.overwrite, args.checkpoint_every, log=_progress_line)
    print(json.dumps({"run": str(args.out)} | summary))
    return 0


def cmd_eval(args) -> int:
    from vitrina.compose import eval_composition, is_composition
    from vitrina.train.run import eval_run

    _check_output(args.out, args.overwrite, (), [args.run, args.data])
    evaluate = eval_composition if is_composition(args.run) else eval_run
    result = evaluate(args.run, args.data, args.split, args.every, args.out)
    print(json.dumps(result))
    return 0


def _compose_parser(verbs) -> None:
    compose = verbs.choices["compose"]
    compose.epilog = ("examples:\n  vitrina compose room_run/ watch_run/ --markers markers.json -o composition/\n"
                      "  vitrina eval composition/ --data clip/ --split test -o eval/\n"
                      "markers.json: {\"static\": [[x, y, z], ...], \"dynamic\": [[x, y, z], ...]} (>= 4 pairs), or per\n"
                      "capture {\"views\": [frame, frame], \"uv\": [[[u, v], ...], [[u, v], ...]]}: clicks in two views")
    compose.add_argument("static_run", type=Path, help="a static run folder (the scene)")
    compose.add_argument("dynamic_run", type=Path, help="a run folder trained with --dynamic (the product)")
    compose.add_argument("--markers", type=Path, required=True, help="corresponding points of both captures (JSON)")
    compose.add_argument("-o", "--out", type=Path, required=True, help="composition folder to write")
    compose.add_argument("--blend", type=float, help="the paper's fixed color blend (0.95) instead of density weighting")
    compose.add_argument("--threshold", type=float,
                         help="RANSAC inlier distance, static scene units (default: 1%% of the markers' extent)")
    compose.add_argument("--carve", action="store_true",
                         help="remove the static scene's own copy of the product where the dynamic one is placed "
                              "(found by the static scene's label maps)")
    compose.add_argument("--overwrite", action="store_true", help="replace an existing composition folder")
    compose.add_argument("--json", action="store_true", help="print the composition report as JSON")


def cmd_compose(args) -> int:
    from vitrina.compose import compose_runs

    report = compose_runs(args.static_run, args.dynamic_run, args.markers, args.out, args.blend, args.threshold,
                          args.overwrite, args.carve)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    error = report["alignment"]["reprojection"]
    print(f"{args.out}: {sum(report['inliers'])} of {len(report['inliers'])} marker pairs agree; scale "
          f"{report['similarity']['scale']:.4f}, re-projection error {error['mean_px']:.2f} px mean, "
          f"{error['max_px']:.2f} px max")
    return 0


def _bake_render_parsers(verbs) -> None:
    bake = verbs.choices["bake"]
    bake.epilog = ("examples:\n  vitrina bake run/ -o scene.vitrina --preset pico4\n"
                   "  vitrina bake run/ -o scene.vitrina --preset pc --prune-sigma 5 --json\n"
                   "  vitrina bake composition/ -o scene.vitrina   # the scene with its moving product")
    bake.add_argument("run", type=Path, help="a run folder (its checkpoints/field.pt), a field .pt file, a dynamic run "
                                             "or a composition (vitrina compose)")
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
    bake.add_argument("--diffuse-only", action="store_true",
                      help="bake one color per voxel even from a view-dependent field (--sh-degree 1): an asset "
                           "about a quarter the size, without highlights")
    bake.add_argument("--overwrite", action="store_true", help="replace an asset vitrina wrote")
    bake.add_argument("--max-memory", metavar="SIZE", help="refuse a bake needing more (default: half the RAM)")
    bake.add_argument("--json", action="store_true", help="print the bake report as JSON")

    render = verbs.choices["render"]
    render.epilog = ("examples:\n  vitrina render scene.vitrina --orbit 60 -o turntable.mp4\n"
                     "  vitrina render scene.vitrina --data ../shared/data/blender_lego_400 --split test --every 8 -o renders/\n"
                     "  vitrina render scene.vitrina --camera camera.json -o shot/")
    render.add_argument("asset", type=Path, help="a .vitrina asset (or, with --data, a dynamic run or a composition)")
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
    render.add_argument("--overwrite", action="store_true", help="replace a video or frames folder vitrina wrote")
    render.add_argument("--max-memory", metavar="SIZE", help="refuse a render needing more (default: half the RAM)")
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


def _view_parser(verbs) -> None:
    view = verbs.choices["view"]
    view.epilog = ("examples:\n  vitrina view scene.vitrina\n"
                   "  vitrina view scene.vitrina --port 8080 --no-open\n"
                   "  vitrina view scene.vitrina --host 0.0.0.0   # other machines too (WebXR itself needs localhost or https:\n"
                   "                                              # for a USB headset use adb reverse tcp:8000 tcp:8000)\n"
                   "  vitrina view scene.vitrina --lan            # a headset on the same Wi-Fi: https, a URL and a QR code")
    view.add_argument("asset", type=Path, help="a .vitrina asset")
    view.add_argument("--port", type=int, default=8000, help="TCP port (default 8000; 0: any free port)")
    view.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    view.add_argument("--no-open", action="store_true", help="do not open a browser tab")
    view.add_argument("--lan", nargs="?", const="auto", metavar="ADDRESS",
                      help="serve HTTPS on this machine's LAN address (or ADDRESS) with a self-signed certificate "
                           "made here, for a headset on the same Wi-Fi (WebXR needs https); prints a QR code")


def cmd_view(args) -> int:
    from vitrina.viewer import ViewerConfig, serve

    if not 0 <= args.port <= 65535:
        raise VitrinaError(f"--port {args.port}: give 0 to 65535")
    config = ViewerConfig(host=args.host, port=args.port, open_browser=not args.no_open)
    if args.lan is not None:
        config = _lan_config(args, config)
    serve(args.asset, config, log=lambda msg: print(msg, flush=True))
    return 0


def _lan_config(args, config):
    """``view --lan [ADDRESS]``: HTTPS on the LAN address (found, or given as an IP address of this machine)."""
    import ipaddress
    from dataclasses import replace

    from vitrina.viewer.tls import lan_address

    if args.host != "127.0.0.1":
        raise VitrinaError("--lan and --host: give one (--lan listens on the LAN address, over https)")
    address = lan_address() if args.lan == "auto" else args.lan
    try:
        ipaddress.ip_address(address)
    except ValueError:
        raise VitrinaError(f"--lan {address}: give an IP address of this machine (e.g. 192.168.1.20), or none to "
                           "find it") from None
    return replace(config, host=address, tls=True)


def _publish_parser(verbs) -> None:
    publish = verbs.choices["publish"]
    publish.epilog = ("examples:\n  vitrina publish scene.vitrina -o site/ --title \"Steel watch\"\n"
                      "  cd site && python3 -m http.server 8000 --bind 127.0.0.1   # try it, then upload site/ anywhere\n"
                      "site/README.txt lists the page's URL options (?autorotate=0&ui=0&scale=0.5) and its events.")
    publish.add_argument("asset", type=Path, help="a .vitrina asset")
    publish.add_argument("-o", "--out", type=Path, required=True, help="the folder to write (a static site)")
    publish.add_argument("--title", help="the page's title (default: the asset's file name)")
    publish.add_argument("--poster", action="store_true",
                         help="show the poster and load the 3D view only on a click (default: load at once)")
    publish.add_argument("--autorotate", action=argparse.BooleanOptionalAction, default=True,
                         help="turn the product slowly until the visitor touches the page (default: on)")
    publish.add_argument("--background", metavar="COLOR", help="background as #rrggbb or r,g,b in [0, 1] "
                                                                "(default: the asset's)")
    publish.add_argument("--overwrite", action="store_true", help="replace a site folder vitrina wrote")
    publish.add_argument("--max-memory", metavar="SIZE", help="refuse a poster render needing more (default: half the RAM)")
    publish.add_argument("--json", action="store_true", help="print the summary as JSON")


def cmd_publish(args) -> int:
    from vitrina.memory import parse_size
    from vitrina.publish import publish

    summary = publish(args.asset, args.out, args.title, args.poster, args.autorotate, args.background,
                      args.overwrite, parse_size(args.max_memory),
                      log=lambda msg: print(msg, file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{args.out}: {len(summary['files'])} files, {summary['bytes'] / 2 ** 20:.1f} MiB; try it with "
          f"python3 -m http.server --bind 127.0.0.1 --directory {args.out}")
    return 0


def cmd_segment(args) -> int:
    from vitrina import datasets
    from vitrina.outputs import check_folder
    from vitrina.segment import SegmentConfig, save, segment
    from vitrina.segment.output import check_destination

    box = None
    if args.product_box is not None:
        try:
            box = tuple(float(v) for v in args.product_box.split(","))
        except ValueError:
            raise VitrinaError(f"--product-box {args.product_box}: expected six numbers x0,y0,z0,x1,y1,z1") from None
    config = SegmentConfig(product_box=box, use_dataset_masks=not args.auto)
    if args.out is not None:  # before the dataset is read: an impossible -o fails at once
        check_folder(args.out, "scene", args.overwrite, inputs=[args.data])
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
    from vitrina.memory import parse_size
    from vitrina.outputs import check_file

    check_file(args.out, (".vitrina",), args.overwrite, inputs=[args.run])
    lod = LodConfig(distances=tuple(args.lod_distances)) if args.lod_distances else None
    config = preset(args.preset, resolution=args.resolution, samples=args.samples, levels=args.levels,
                    prune_k=args.prune_k, prune_sigma=args.prune_sigma, lod=lod,
                    prune_psnr=None if args.prune_psnr == 0 else args.prune_psnr,
                    max_memory=parse_size(args.max_memory))
    if args.no_prune:
        config.prune_k = None
    config.view_dependent = not args.diffuse_only
    from vitrina.bake.dynamic import bake_composition, bake_dynamic_run
    from vitrina.compose import is_composition
    from vitrina.runs import is_dynamic_run

    # a dynamic run: its static part + the product; a composition: the static run + the placed product
    bake_any = (bake_composition if is_composition(args.run) else bake_dynamic_run if is_dynamic_run(args.run)
                else bake_run)
    report = bake_any(args.run, args.out, config, log=lambda msg: print(msg, file=sys.stderr, flush=True))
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
    from vitrina.memory import parse_size as parse_memory
    from vitrina.player import RenderConfig
    from vitrina.player.output import check_render_options, data_times, parse_size, render_asset, select_cameras

    if args.asset.is_dir():
        return _render_fields(args)
    size = parse_size(args.size)
    check_render_options(args.step_ratio, args.fps)
    max_memory = parse_memory(args.max_memory)
    _check_output(args.out, args.overwrite, (".mp4",), [args.asset, args.data])
    box = read_asset(args.asset).box if args.orbit is not None else None
    cameras, stems, truth, background = select_cameras(args.camera, args.orbit, args.data, args.split,
                                                       args.every, size, box)
    config = RenderConfig(step_ratio=args.step_ratio, early_stop=0.0 if args.no_early_stop else 0.05,
                          skip=not args.no_skip, lod=not args.no_lod)
    summary = render_asset(args.asset, args.out, cameras, stems, truth, background, config, args.fps,
                           log=lambda msg: print(msg, file=sys.stderr, flush=True),
                           times=data_times(args.data, args.split, args.every), max_memory=max_memory)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    psnr = f", PSNR {summary['psnr_mean']:.2f} dB" if "psnr_mean" in summary else ""
    print(f"{args.out}: {summary['frames']} frames, {summary['ms_mean']:.0f} ms/frame, "
          f"{summary['samples_per_ray_mean']:.1f} samples/ray{psnr}")
    return 0


def _check_output(out: Path, overwrite: bool, file_suffixes: tuple[str, ...], inputs) -> None:
    """``-o`` of eval and render: a file with one of ``file_suffixes``, else a folder of frames."""
    from vitrina.outputs import check_file, check_folder

    if out.suffix.lower() in file_suffixes:
        check_file(out, file_suffixes, overwrite, inputs)
    else:
        check_folder(out, "frames", overwrite, inputs)


def _render_fields(args) -> int:
    """``vitrina render RUN|COMPOSITION --data DATA``: the fields themselves, each frame at its time."""
    from vitrina.compose import eval_composition, is_composition
    from vitrina.runs import is_dynamic_run
    from vitrina.train.run import eval_run

    if args.data is None or not (is_composition(args.asset) or is_dynamic_run(args.asset)):
        raise VitrinaError(f"{args.asset}: a folder renders only as a dynamic run or a composition, with --data; "
                           "for an asset give the .vitrina file")
    _check_output(args.out, args.overwrite, (), [args.asset, args.data])
    render = eval_composition if is_composition(args.asset) else eval_run
    result = render(args.asset, args.data, args.split, args.every, args.out)
    print(json.dumps(result) if args.json else f"{args.out}: PSNR {result['psnr']:.2f} dB, SSIM {result['ssim']:.3f}")
    return 0


def cmd_info(args) -> int:
    from vitrina.info import info

    result = info(args.path, format=args.format)
    failed = 0
    if args.strict and result["warnings"]:
        count = len(result["warnings"])
        print(f"vitrina info: error: --strict: {count} warning{'s' * (count > 1)}, the first: {result['warnings'][0]}",
              file=sys.stderr)
        failed = 1
    if args.json:
        print(json.dumps(result, indent=2))
        return failed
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
    return failed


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


def _chain_export_parsers(verbs, training: bool) -> None:
    run = verbs.choices["run"]
    run.epilog = ("examples:\n  vitrina run photos/ -o out/                  # then open out/report.html\n"
                  "  vitrina run clip.mp4 -o out/ --preset quest2 --budget-minutes 5\n"
                  "  vitrina run photos/ -o out/                  # again: finished stages are skipped\n"
                  "  vitrina run photos/ -o out/ --force          # everything again")
    run.add_argument("input", type=Path, help="a folder of 15-20 JPG/PNG photos, or an mp4/mov video")
    run.add_argument("-o", "--out", type=Path, required=True, help="output folder (scene/, run/, asset, report)")
    run.add_argument("--preset", default="pico4", choices=["pc", "pico4", "quest2"],
                     help="the asset to evaluate and view (all three are baked for the size table; default pico4)")
    if training:
        from vitrina.train.flags import add_flags

        add_flags(run, ["--budget-minutes"], overrides=False)
    run.add_argument("--max-size", type=int, default=800, help="long side of the scene's images, px (default 800)")
    run.add_argument("--frames", type=int, default=20, help="frames to take from a video (default 20)")
    run.add_argument("--force", action="store_true", help="redo every stage (default: skip finished ones)")
    run.add_argument("--json", action="store_true", help="print the chain's state as JSON")

    demo = verbs.choices["demo"]
    demo.epilog = ("examples:\n  vitrina demo                     # out: demo/, then the viewer at http://127.0.0.1:8000/\n"
                   "  vitrina demo -o /tmp/demo --no-view")
    demo.add_argument("-o", "--out", type=Path, default=Path("demo"), help="output folder (default: demo)")
    demo.add_argument("--no-view", action="store_true", help="do not start the viewer (for scripts)")
    demo.add_argument("--port", type=int, default=8000, help="viewer port (default 8000)")
    demo.add_argument("--static-only", action="store_true", help="skip the dynamic product clip")
    demo.add_argument("--force", action="store_true", help="redo every stage")
    demo.add_argument("--json", action="store_true", help="print the chain's state as JSON")
    demo.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # test size: seconds, not minutes

    export = verbs.choices["export"]
    export.epilog = ("examples:\n  vitrina export scene.vitrina -o scene.glb --faces 100000\n"
                     "  vitrina export run/ --format ply -o points.ply\n"
                     "  vitrina export scene.vitrina --format splat -o product.ply --max-splats 500000\n"
                     "  vitrina export scene.vitrina -o product.spz\n"
                     "  vitrina export scene.vitrina --format glb-splat -o product.glb   # glTF KHR_gaussian_splatting\n"
                     "GLB and splats are +Y up (glTF, splat viewers), one scene unit = 1 m; a point PLY stays in\n"
                     "vitrina's +Z-up frame.")
    export.add_argument("source", type=Path, help="a .vitrina asset or a run folder")
    export.add_argument("-o", "--out", type=Path, required=True, help="the .glb, .ply or .spz file to write")
    export.add_argument("--format", choices=["glb", "ply", "splat", "spz", "glb-splat"],
                        help="default: from the file name (.glb: the mesh); splat: 3D Gaussian splats as the standard "
                             "3DGS PLY; spz: the same splats in Niantic's compressed .spz; glb-splat: the same splats "
                             "as a glTF binary with KHR_gaussian_splatting")
    export.add_argument("--faces", type=int, default=200_000, help="GLB: triangles after simplification (default 200000)")
    export.add_argument("--surface", type=float, default=0.5,
                        help="iso-level as a share of solid matter's density (default 0.5: half-maximum)")
    export.add_argument("--iso", type=float, help="an explicit iso density per scene unit (overrides --surface)")
    export.add_argument("--level", type=int, default=0, help="asset LOD level to export (default 0, the finest)")
    export.add_argument("--min-opacity", type=float, default=0.02,
                        help="splat: leave out voxels whose opacity 1 - exp(-sigma * voxel) is below this (default 0.02)")
    export.add_argument("--max-splats", type=int,
                        help="splat: at most this many: the asset's coarser LOD levels first, then the faintest dropped")
    export.add_argument("--overwrite", action="store_true", help="replace a file vitrina wrote")
    export.add_argument("--max-memory", metavar="SIZE", help="refuse an export needing more (default: half the RAM)")
    export.add_argument("--json", action="store_true", help="print the export summary as JSON")


def _chain_summary(out: Path, state: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(state, indent=2))
        return
    report = state["stages"]["report"]["result"]
    field, asset = report.get("field_psnr"), report.get("asset_psnr")
    size = (out / "asset.vitrina").stat().st_size / 2 ** 20
    print(f"{out}: asset {out / 'asset.vitrina'} ({size:.1f} MiB); held-out PSNR: field "
          f"{'-' if field is None else f'{field:.2f}'} dB, asset {'-' if asset is None else f'{asset:.2f}'} dB; "
          f"report {out / 'report.html'}")


def cmd_run(args) -> int:
    from vitrina.capture import CaptureConfig
    from vitrina.pipeline import RunConfig, run_chain
    from vitrina.train.flags import training_config

    config = RunConfig(preset=args.preset, capture=CaptureConfig(max_size=args.max_size, frames=args.frames),
                       train=training_config(args))
    _chain_summary(args.out, run_chain(args.input, args.out, config, force=args.force), args.json)
    return 0


def cmd_demo(args) -> int:
    from dataclasses import replace

    from vitrina.pipeline import DemoConfig, demo, tiny_demo_config

    config = tiny_demo_config() if args.tiny else DemoConfig()
    if args.static_only:
        config = replace(config, dynamic=False)
    _chain_summary(args.out, demo(args.out, config, force=args.force), args.json)
    if args.no_view:
        return 0
    return COMMANDS["view"](build_parser(training=False).parse_args(["view", str(args.out / "asset.vitrina"),
                                                                     "--port", str(args.port)]))


def cmd_export(args) -> int:
    from vitrina.export import ExportConfig, export
    from vitrina.memory import parse_size

    fmt = args.format or args.out.suffix.lower().lstrip(".")
    config = ExportConfig(format=fmt, faces=args.faces, surface=args.surface, iso=args.iso, level=args.level,
                          max_memory=parse_size(args.max_memory), min_opacity=args.min_opacity,
                          max_splats=args.max_splats)
    summary = export(args.source, args.out, config, args.overwrite,
                     log=lambda msg: print(msg, file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    if fmt in ("splat", "spz", "glb-splat"):
        reduced = f" ({summary['reduced']})" if summary["reduced"] else ""
        print(f"{args.out}: {summary['splats']} splats{reduced}, SH degree {summary['sh_degree']}, "
              f"{summary['bytes'] / 2 ** 20:.1f} MiB, {summary['seconds']:.0f} s")
        return 0
    count = f"{summary['faces']} triangles" if fmt == "glb" else f"{summary['points']} points"
    print(f"{args.out}: {count}, {summary['bytes'] / 2 ** 20:.1f} MiB, iso density {summary['iso_density']:.3g}, "
          f"{summary['seconds']:.0f} s")
    return 0


def _batch_parser(verbs) -> None:
    batch = verbs.choices["batch"]
    batch.epilog = ("examples:\n  vitrina batch shoots/ -o out/                  # then open out/catalogue.html\n"
                    "  vitrina batch catalogue.csv -o /shared/out --address auto --cpus-per-product 4\n"
                    "catalogue: a folder of product folders (photos, or one video) and videos, or a CSV of\n"
                    "name,source[,preset,budget_minutes]; run it again to continue (finished products are skipped)")
    batch.add_argument("catalogue", type=Path, help="a folder of product folders, or a CSV")
    batch.add_argument("-o", "--out", type=Path, required=True,
                       help="batch folder: catalogue.html, catalogue.json, products/<name>/")
    batch.add_argument("--address", help="a Ray cluster: auto (this node's) or ray://HOST:PORT "
                                         "(default: a local Ray instance on this machine's cores)")
    batch.add_argument("--cpus-per-product", type=int, default=1,
                       help="CPUs (and torch / numba threads) of each product's task (default 1)")
    batch.add_argument("--preset", choices=["pc", "pico4", "quest2"],
                       help="every product's asset preset (a CSV row's own wins; default pico4)")
    batch.add_argument("--budget-minutes", type=float,
                       help="training budget per product (a CSV row's own wins; default 10)")
    batch.add_argument("--max-retries", type=int, default=2, help="reruns of a product whose worker died (default 2)")
    batch.add_argument("--force", action="store_true", help="redo every stage of every product")
    batch.add_argument("--json", action="store_true", help="print catalogue.json")
    batch.add_argument("--tiny", action="store_true", help=argparse.SUPPRESS)  # test size: the tiny demo's chain


def cmd_batch(args) -> int:
    from vitrina.batch import BatchConfig, run_catalogue
    from vitrina.pipeline import tiny_demo_config

    config = BatchConfig(address=args.address, cpus_per_product=args.cpus_per_product, preset=args.preset,
                         budget_minutes=args.budget_minutes, max_retries=args.max_retries, force=args.force,
                         run=tiny_demo_config().run if args.tiny else None)
    summary = run_catalogue(args.catalogue, args.out, config)
    failed = [row for row in summary["products"] if row["status"] != "done"]
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        first = f"; {failed[0]['name']}: {failed[0]['reason']}" if failed else ""
        print(f"{args.out}: {summary['counts']['done']} of {len(summary['products'])} products done, "
              f"{len(failed)} failed{first}; catalogue {args.out / 'catalogue.html'}")
    return 1 if failed else 0


COMMANDS = {"info": cmd_info, "process": cmd_process, "segment": cmd_segment, "train": cmd_train,
            "compose": cmd_compose, "bake": cmd_bake, "render": cmd_render, "view": cmd_view, "export": cmd_export,
            "publish": cmd_publish,
            "eval": cmd_eval, "run": cmd_run, "demo": cmd_demo, "batch": cmd_batch}
assert set(COMMANDS) == set(VERBS)


def main(argv: list[str] | None = None) -> int:
    from vitrina.interrupts import terminate_as_interrupt

    terminate_as_interrupt()  # `kill` ends a verb as Ctrl-C does: its checkpoint, one line
    argv = sys.argv[1:] if argv is None else argv
    verb = next((arg for arg in argv if not arg.startswith("-")), None)  # the top level's options take no value
    parser = build_parser(training=verb in ("train", "run"))
    args = parser.parse_args(argv)
    if args.verb is None:
        parser.print_help()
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
