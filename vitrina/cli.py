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
    "segment": ("product / stand / background label maps for a scene", 5),
    "train": ("optimise a radiance field on a scene (static, or --dynamic)", 4),
    "compose": ("place a dynamic object in a static scene from 4+ marker points", 8),
    "bake": ("bake a trained run into a compact .vitrina asset (LOD, pruning, quantization)", 6),
    "render": ("render an asset or run to images or a video (CPU reference player)", 6),
    "view": ("serve the WebGL2 / WebXR viewer for an asset on 127.0.0.1", 7),
    "export": ("export an asset or run as a GLB mesh or a PLY point cloud", 9),
    "eval": ("PSNR / SSIM / LPIPS and timings of a run or asset on held-out views", 4),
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
    process.add_argument("--json", action="store_true", help="print the capture report as JSON")
    return parser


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
                           overwrite=args.overwrite)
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


COMMANDS = {"info": cmd_info, "process": cmd_process}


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
