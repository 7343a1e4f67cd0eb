"""Benchmark the Gaussian-splat exports: Spark's picture of the splat PLY against the player's, and sizes.

    .venv/bin/python bench/splat.py                     # the runs of bench/bake.py: out/lego-quick, out/dtu-quick
    .venv/bin/python bench/splat.py --runs lego=/tmp/splatbench/lego-run dtu=/tmp/splatbench/dtu-run \\
        --work /tmp/splatbench/work [--presets pc,pico4,quest2] [--max-splats none,1000000,400000]
    .venv/bin/python bench/splat.py --assets demo=/tmp/demo/asset.vitrina --max-splats none,400000 --views 2

Issue 31's acceptance: the splat PLY of the lego and DTU assets drawn by Spark against the player at
>= 25 dB PSNR (or the measured figure and why), splat count and file size per preset, .spz size.

Per case (a trained run baked with each --presets preset into --work, reused there on a rerun unless
--rebake; or an already-baked asset, as it is) and per --max-splats count ("none": level 0 in full) it
exports `vitrina export --format splat` (the 3DGS PLY), `--format spz` and `--format glb-splat`, and
records the splat count, the asset level the export chose, each file's size and export seconds. Then
Spark (tests/splat's lockfile, the tests' page: tests/_spark.py) in headless Chromium on SwiftShader
(software WebGL on this machine's CPU cores) draws the PLY (--draw: and/or the .spz) from --views of the
player's orbit cameras at --size, and its PSNR against the CPU player's image of the same asset
(PlayerScene, default RenderConfig: what the product page draws) is recorded per view and on average,
with Spark's load seconds (fetch, parse, upload: once per file) and drawing seconds per view.

The page fetches the file from a local HTTP server on 127.0.0.1, not through Playwright's route bodies:
a route body goes to Chromium as one base64 DevTools command, and Chromium takes none over 100 MiB, so
a PLY over ~75 MiB (level 0 of lego: ~2.3 M splats, ~230 MiB) cannot reach the tests' page. A view
that gives no picture within --view-timeout is recorded as a failure (with Spark's last progress
report), the browser is restarted, and the bench goes on. Chromium runs without its GPU watchdog, so a
long SwiftShader draw is waited for rather than killed. Prints a table and writes
bench/results/splat.json (after every row: a stopped run keeps what it measured). Run by hand, not in CI.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the tests' Spark page: tests/_spark.py

from _spark import NPM_DIR, SPARK, FileServer, SparkPage, npm_install  # noqa: E402

from vitrina.asset import read_asset  # noqa: E402
from vitrina.bake import PRESETS, bake_run, preset  # noqa: E402
from vitrina.errors import VitrinaError  # noqa: E402
from vitrina.evaluate import psnr  # noqa: E402
from vitrina.export import ExportConfig, export  # noqa: E402
from vitrina.player import PlayerScene, orbit_cameras  # noqa: E402

CHROMIUM = Path("/usr/bin/chromium")
# WebGL2 in software (as the tests' browser), and no GPU watchdog: a SwiftShader draw of millions of
# splats may take longer than the watchdog allows a GPU command, and a killed GPU process is a lost context
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--disable-gpu-watchdog"]
DEFAULT_RUNS = ["lego=out/lego-quick", "dtu=out/dtu-quick"]  # bench/bake.py's cases
FORMATS = {"splat": ".ply", "spz": ".spz", "glb-splat": ".glb"}
DRAWN = {"ply": "splat", "spz": "spz"}  # --draw names -> export formats
RESULTS = Path(__file__).parent / "results" / "splat.json"


def fail(message: str) -> None:
    """Bad input: one line, exit status 1."""
    print(f"bench/splat.py: error: {message}", file=sys.stderr)
    raise SystemExit(1)


def pairs(items: list[str], what: str) -> list[tuple[str, Path]]:
    out = []
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            fail(f"{what} {item!r}: give NAME=PATH")
        if name in {n for n, _ in out}:
            fail(f"{what} {item!r}: the name {name!r} is given twice")
        out.append((name, Path(path).expanduser()))
    return out


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="\n".join(__doc__.splitlines()[1:7]))
    parser.add_argument("--runs", nargs="+", metavar="NAME=RUN_FOLDER", default=[],
                        help="trained run folders to bake with each preset (default, without --assets: "
                             + " ".join(DEFAULT_RUNS) + ")")
    parser.add_argument("--assets", nargs="+", metavar="NAME=ASSET", default=[],
                        help="already-baked .vitrina assets, exported as they are (--presets does not apply)")
    parser.add_argument("--presets", default="pc,pico4,quest2",
                        help=f"comma list of bake presets for --runs, of: {', '.join(PRESETS)} (default all)")
    parser.add_argument("--max-splats", default="none,1000000,400000",
                        help="comma list of `vitrina export --max-splats` counts, 'none' for level 0 in full "
                             "(default none,1000000,400000)")
    parser.add_argument("--size", default="200x240",
                        help="WxH of the compared pictures (default 200x240, the player's 720x860 aspect; Spark's "
                             "time goes mostly by the splat count, not the pixels)")
    parser.add_argument("--views", type=int, default=3, help="orbit views of the player's orbit_cameras (default 3)")
    parser.add_argument("--draw", default="ply", help="comma list of the files Spark draws: ply, spz; or none "
                                                      "(sizes only) (default ply)")
    parser.add_argument("--work", type=Path, default=ROOT / "out" / "bench-splat",
                        help="folder for the bakes and exports (default out/bench-splat)")
    parser.add_argument("--rebake", action="store_true", help="bake again even where --work has the preset's asset")
    parser.add_argument("--keep-exports", action="store_true",
                        help="keep the exported files in --work (default: deleted once measured; level 0 is ~0.5 GB)")
    parser.add_argument("--view-timeout", type=float, default=600.0,
                        help="seconds a view may take (the first view of a file includes its load) before it is "
                             "recorded as a failure (default 600)")
    parser.add_argument("--max-frames", type=int, default=50,
                        help="frames Spark draws a view at most, waiting for two alike (default 50; the tests' 200)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON results (default bench/results/splat.json)")
    args = parser.parse_args()

    if not args.runs and not args.assets:
        args.runs = DEFAULT_RUNS
    args.runs = pairs(args.runs, "--runs")
    args.assets = pairs(args.assets, "--assets")
    names = [n for n, _ in args.runs + args.assets]
    if len(set(names)) < len(names):
        fail(f"a case name is given twice: {', '.join(names)}")
    for name, run in args.runs:
        if not run.exists():
            fail(f"--runs {name}={run}: no such folder (train one: vitrina train, or bench/static.py --save-runs)")
        if not (run.is_file() and run.suffix == ".pt" or (run / "checkpoints" / "field.pt").is_file()):
            fail(f"--runs {name}={run}: not a run folder (no checkpoints/field.pt); a baked asset goes in --assets")
    for name, asset in args.assets:
        if asset.suffix != ".vitrina":
            fail(f"--assets {name}={asset}: not a .vitrina asset")
        try:
            read_asset(asset)
        except VitrinaError as exc:
            fail(f"--assets {name}={asset}: {exc}")
    args.presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    for name in args.presets:
        if name not in PRESETS:
            fail(f"--presets: unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    if args.runs and not args.presets:
        fail("--presets: give at least one preset for --runs")
    counts = []
    for item in args.max_splats.split(","):
        item = item.strip().lower()
        if item in ("none", "full"):
            counts.append(None)
        elif item.isdigit() and int(item) > 0:
            counts.append(int(item))
        else:
            fail(f"--max-splats {item!r}: give positive counts or 'none'")
    args.max_splats = list(dict.fromkeys(counts))
    try:
        args.width, args.height = (int(v) for v in args.size.lower().split("x"))
        assert args.width > 0 and args.height > 0
    except (ValueError, AssertionError):
        fail(f"--size {args.size!r}: give WxH, e.g. 200x240")
    if args.views < 1:
        fail(f"--views {args.views}: give at least 1")
    if args.view_timeout <= 0 or args.max_frames < 2:
        fail("--view-timeout must be positive and --max-frames at least 2")
    args.draw = [d.strip() for d in args.draw.split(",") if d.strip() and d.strip() != "none"]
    for d in args.draw:
        if d not in DRAWN:
            fail(f"--draw {d!r}: choose from {', '.join(DRAWN)} or none")
    if args.draw:
        if not CHROMIUM.exists():
            fail(f"no {CHROMIUM}: run scripts/system-deps.sh test (make test does), or --draw none")
        problem = npm_install(NPM_DIR, SPARK.exists)
        if problem:
            fail(problem)
    return args


def git_commit() -> str:
    done = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                           text=True).stdout.strip()
    return done.stdout.strip() + (" (modified tree)" if dirty else "")


def load_avg() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def coverage(image: np.ndarray, background) -> float:
    """Share of the pixels off the background (the viewer tests' object_fraction)."""
    return float((np.abs(image - np.asarray(background)).sum(-1) > 0.1).mean())


def say(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


class Browser:
    """One headless Chromium, started on first use and again after a view that timed out."""

    def __init__(self, playwright):
        self.playwright, self.browser = playwright, None

    def get(self):
        if self.browser is None:
            self.browser = self.playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        return self.browser

    def restart(self) -> None:
        if self.browser is not None:
            try:
                self.browser.close()
            except Exception:  # a browser past saving: its processes go with the driver
                pass
        self.browser = None


def progress_printer(label: str):
    def show(p: dict) -> None:
        if p.get("phase") == "loading" and p["total"] >= 2 ** 24:
            say(f"  {label}: loading {p['loaded'] / 2 ** 20:.0f} / {p['total'] / 2 ** 20:.0f} MiB "
                f"({p['ms'] / 1000:.0f} s)")
        elif p.get("phase") == "loaded":
            say(f"  {label}: {p['numSplats']} splats loaded in {p['ms'] / 1000:.1f} s")
        elif p.get("phase") == "drawing" and (p["ms"] >= 2000 or p["frame"] % 10 == 0):
            say(f"  {label}: frame {p['frame']} {p['ms'] / 1000:.1f} s")
    return show


def draw(browser: Browser, server: FileServer, path: Path, cams, background, references, args, label: str) -> dict:
    """Spark's pictures of ``path`` from every view, against the player's: per view and the mean."""
    views, load_s, drawn = [], None, None
    page = SparkPage(browser.get(), path, args.width, args.height, server, progress_printer(label))
    try:
        for i, reference in enumerate(references):
            shot = page.shot(cams, i, background, timeout_s=args.view_timeout, frames=args.max_frames)
            view = {"view": i, "seconds": shot["seconds"]}
            if shot["errors"]:
                view["errors"] = "; ".join(shot["errors"])[:500]
                say(f"  {label}: view {i}: the page's errors: {view['errors']}")
            if "image" not in shot:  # no picture: this browser (its GPU process) may still be busy with it
                view.update(error=shot["error"], last_progress=shot.get("last_progress"))
                say(f"  {label}: view {i}: {view['error']}, last progress {view['last_progress']}")
                views.append(view)
                views += [{"view": j, "error": "not drawn: an earlier view failed"}
                          for j in range(i + 1, len(references))]
                page = None
                browser.restart()
                break
            if shot["loadMs"]:
                load_s, drawn = round(shot["loadMs"] / 1000, 2), shot["numSplats"]
            times = shot["times"]
            view.update(psnr_db=round(psnr(shot["image"], reference), 2), stable=shot["stable"], frames=shot["frames"],
                        draw_s=round(sum(times) / 1000, 2), first_frame_ms=round(times[0]),
                        frame_ms_median=round(float(np.median(times))),
                        coverage=round(coverage(shot["image"], background), 3),
                        player_coverage=round(coverage(reference, background), 3))
            views.append(view)
            say(f"  {label}: view {i}: {view['psnr_db']:.2f} dB, {view['frames']} frames in {view['draw_s']:.1f} s"
                f"{'' if view['stable'] else ' (not settled)'}")
    finally:
        if page is not None:
            page.close()
    scores = [v["psnr_db"] for v in views if "psnr_db" in v]
    return {"load_s": load_s, "splats_drawn": drawn, "views": views,
            "psnr_db_mean": round(float(np.mean(scores)), 2) if len(scores) == len(views) else None,
            "psnr_db_min": round(min(scores), 2) if scores else None,
            "draw_s_mean": round(float(np.mean([v["draw_s"] for v in views if "draw_s" in v])), 2) if scores else None,
            "failed": len(views) - len(scores)}


def bench_case(name: str, preset_name: str, asset_path: Path, bake_info: dict | None, args, browser, server,
               write_row) -> None:
    asset = read_asset(asset_path)
    player = PlayerScene.from_asset(asset)
    cams = orbit_cameras(asset.box, args.views, args.width, args.height)
    references, player_ms = [], []
    if args.draw:
        player.render(orbit_cameras(asset.box, 1, 8, 8), 0)  # the JIT's first call is not the player's time
        for i in range(args.views):
            result = player.render(cams, i)
            references.append(result["rgb"])
            player_ms.append(round(result["seconds"] * 1000))
    background = asset.background
    for count in args.max_splats:
        tag = "full" if count is None else str(count)
        label = f"{name}/{preset_name}/{tag}"
        row = {"case": name, "preset": preset_name, "asset": str(asset_path), "asset_bytes": asset_path.stat().st_size,
               "levels": len(asset.static.levels), "bake": bake_info, "max_splats": count, "files": {},
               "player_ms": player_ms, "load_avg": load_avg()}
        paths = {}
        try:
            for fmt, suffix in FORMATS.items():
                out = args.work / f"{name}-{preset_name}-{tag}{suffix}"
                try:
                    report = export(asset_path, out, ExportConfig(format=fmt, max_splats=count), overwrite=True,
                                    log=lambda *_: None)
                except VitrinaError as exc:  # e.g. over the memory budget: the other formats still measured
                    row["files"][fmt] = {"error": str(exc)}
                    say(f"{label}: {fmt}: {exc}")
                    continue
                paths[fmt] = out
                row["files"][fmt] = {"bytes": report["bytes"], "export_s": report["seconds"],
                                     "splats": report["splats"], "level": report["level"]}
                if fmt == "splat":
                    row.update(splats=report["splats"], level=report["level"], sh_degree=report["sh_degree"],
                               reduced=report["reduced"])
            say(f"{label}: {row.get('splats', '-')} splats (level {row.get('level', '-')}), "
                f"PLY {mib(row, 'splat').strip()} MiB, SPZ {mib(row, 'spz').strip()} MiB, "
                f"GLB {mib(row, 'glb-splat').strip()} MiB")
            row["spark"] = {}
            for d in (d for d in args.draw if DRAWN[d] in paths):
                try:
                    row["spark"][d] = draw(browser, server, paths[DRAWN[d]], cams, background, references, args,
                                           f"{label} {d}")
                except Exception as exc:  # the browser itself failed (crashed, out of memory): noted, then on
                    row["spark"][d] = {"error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:300]}",
                                       "views": []}
                    say(f"{label} {d}: {row['spark'][d]['error']}")
                    browser.restart()
        finally:
            if not args.keep_exports:
                for out in paths.values():
                    out.unlink(missing_ok=True)
        row["load_avg_end"] = load_avg()
        write_row(row)


def mib(row: dict, fmt: str) -> str:
    f = row["files"].get(fmt, {})
    return f"{f['bytes'] / 2 ** 20:7.1f}" if "bytes" in f else f"{'-':>7}"


def print_table(rows: list[dict], drawn: list[str]) -> None:
    head = (f"{'case':8} {'preset':7} {'max':>8} {'lvl':>3} {'splats':>9} {'PLY MiB':>7} {'SPZ MiB':>7} "
            f"{'GLB MiB':>7} {'export s ply/spz/glb':>21}")
    for d in drawn:
        head += f" | {d}: {'load s':>6} {'draw s/view':>11} {'PSNR per view':>20} {'mean':>6}"
    print("\n" + head)
    for r in rows:
        line = (f"{r['case']:8} {r['preset']:7} {r['max_splats'] or 'none':>8} {r.get('level', '-'):>3} "
                f"{r.get('splats', '-'):>9} {mib(r, 'splat')} {mib(r, 'spz')} {mib(r, 'glb-splat')} "
                f"{'/'.join(str(r['files'].get(f, {}).get('export_s', '-')) for f in FORMATS):>21}")
        for d in drawn:
            s = r.get("spark", {}).get(d)
            if s is None or "error" in s:
                line += f" | {d}: {'-':>6} {'-':>11} {'-':>20} {'-':>6}"
                continue
            per_view = " ".join(f"{v['psnr_db']:.2f}" if "psnr_db" in v else "fail" for v in s["views"])
            line += (f" | {d}: {s['load_s'] if s['load_s'] is not None else '-':>6} "
                     f"{s['draw_s_mean'] if s['draw_s_mean'] is not None else '-':>11} {per_view:>20} "
                     f"{s['psnr_db_mean'] if s['psnr_db_mean'] is not None else '-':>6}")
        errors = [f"{f}: {v['error']}" for f, v in r["files"].items() if "error" in v]
        errors += [f"Spark {d}: {v['error']}" for d, v in r.get("spark", {}).items() if "error" in v]
        if errors:
            line += "  " + "; ".join(errors)
        print(line)


def main() -> None:
    args = parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    spark_version = json.loads((NPM_DIR / "node_modules" / "@sparkjsdev" / "spark" / "package.json").read_text()
                               )["version"] if args.draw else None
    result = {"commit": git_commit(), "date": time.strftime("%Y-%m-%d"),
              "machine": f"{platform.machine()} {os.cpu_count()} cores", "spark": spark_version,
              "chromium": None, "size": f"{args.width}x{args.height}", "views": args.views, "draw": args.draw,
              "view_timeout_s": args.view_timeout, "max_frames": args.max_frames, "load_avg_start": load_avg(),
              "runs": {n: str(p) for n, p in args.runs}, "assets": {n: str(p) for n, p in args.assets}, "rows": []}
    print(f"bench/splat.py at {result['commit']} on {result['machine']}", flush=True)

    def write_row(row: dict) -> None:
        result["rows"].append(row)
        result["load_avg_end"] = load_avg()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")

    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright, FileServer(NPM_DIR) as server:
        browser = Browser(playwright)
        if args.draw:
            result["chromium"] = browser.get().version
        try:
            for name, run in args.runs:
                for preset_name in args.presets:
                    asset_path = args.work / f"{name}-{preset_name}.vitrina"
                    if asset_path.exists() and not args.rebake:
                        say(f"{name}/{preset_name}: the bake in {asset_path} (--rebake to bake again)")
                        bake_info = {"reused": True}
                    else:
                        say(f"{name}/{preset_name}: baking {run} -> {asset_path}")
                        try:
                            report = bake_run(run, asset_path, preset(preset_name), log=lambda m: say("  " + m))
                        except VitrinaError as exc:
                            fail(f"baking {run} with {preset_name}: {exc}")
                        bake_info = {"reused": False, "seconds": report["seconds"], "bytes": report["bytes"]}
                    bench_case(name, preset_name, asset_path, bake_info, args, browser, server, write_row)
            for name, asset_path in args.assets:
                bench_case(name, "asset", asset_path, None, args, browser, server, write_row)
        finally:
            browser.restart()
    print_table(result["rows"], args.draw)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
