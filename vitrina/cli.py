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
    "process": ("photos or a video -> a posed, normalised scene/ (COLMAP SfM via pycolmap)", 3),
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


COMMANDS = {"info": cmd_info}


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
