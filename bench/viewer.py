"""Benchmark the web viewer against the CPU player on the same cameras: ms/frame, samples per ray, PSNR.

    python bench/viewer.py                                 # lego: bakes out/lego-quick (pico4) first
    python bench/viewer.py --asset scene.vitrina --size 720x860 --views 2 --frames 3

The viewer runs in headless Chromium with WebGL2 on SwiftShader (a software rasteriser on this
machine's 2 CPU cores: no GPU here; a headset GPU is far faster), the player is the Numba kernel on
the same 2 cores. Per orbit camera: the median ms of --frames marches each (the viewer waits for the
GPU after each), mean samples per ray of both, and the PSNR between the two images. Prints a table and
writes bench/results/viewer.json. The machine is shared: load averages are recorded beside the timings.
"""
from __future__ import annotations

import argparse
import base64
import json
import os
import platform
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from vitrina.asset import read_asset
from vitrina.bake import bake_run, preset
from vitrina.evaluate import psnr
from vitrina.player import PlayerScene, orbit_cameras
from vitrina.viewer import ViewerConfig, make_server

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def load_avg() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def default_asset(work: Path) -> Path:
    run = ROOT / "out" / "lego-quick"
    if not (run / "checkpoints").exists():
        raise SystemExit(f"no {run}: train one (vitrina train ../shared/data/blender_lego_400 -o out/lego-quick "
                         "--train-views 0:100:5) or pass --asset")
    asset = work / "lego-pico4.vitrina"
    bake_run(run, asset, preset("pico4"), log=lambda *_: None)
    return asset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--asset", type=Path, help="a .vitrina asset (default: lego-quick baked with pico4)")
    parser.add_argument("--size", default="720x860", help="WxH of the views (default 720x860)")
    parser.add_argument("--views", type=int, default=1, help="orbit cameras (of 8) to measure (default 1)")
    parser.add_argument("--frames", type=int, default=3, help="timed frames per camera and renderer (default 3)")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as work:
        asset_path = args.asset or default_asset(Path(work))
        asset = read_asset(asset_path)
        player = PlayerScene.from_asset(asset)
        cams = orbit_cameras(asset.box, 8, width, height)
        server = make_server(asset_path, ViewerConfig(port=0, open_browser=False))
        threading.Thread(target=server.serve_forever, daemon=True).start()
        rows = []
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 64, "height": 64})  # the on-screen view stays tiny
            page.goto(server.url + "?scale=0.05")
            page.evaluate("() => window.vitrina.ready")
            renderer = page.evaluate("() => document.getElementById('hud-levels').textContent")
            for i in range(args.views):
                camera = {"transform_matrix": cams.c2w[i].tolist(), "fl_x": float(cams.fx[i]), "fl_y": float(cams.fy[i]),
                          "cx": float(cams.cx[i]), "cy": float(cams.cy[i]), "w": width, "h": height}
                load_before = load_avg()
                shot = page.evaluate("camera => window.vitrina.renderCamera(camera)", camera)
                browser_ms = page.evaluate("([camera, n]) => window.vitrina.timeCamera(camera, n)", [camera, args.frames])
                player.render(cams, i)  # compiled and warm
                runs = [player.render(cams, i) for _ in range(args.frames)]
                image = np.frombuffer(base64.b64decode(shot["rgba"]), np.uint8).reshape(height, width, 4)[..., :3] / 255.0
                rows.append({"camera": f"orbit_{i:03d}", "size": [width, height],
                             "browser_ms": round(browser_ms, 1),
                             "player_ms": round(1000 * float(np.median([r["seconds"] for r in runs])), 1),
                             "browser_samples_per_ray": round(shot["samplesPerRay"], 3),
                             "player_samples_per_ray": round(float(runs[0]["samples"].mean()), 3),
                             "psnr_browser_vs_player": round(psnr(image, runs[0]["rgb"]), 2),
                             "load_avg_before": load_before, "load_avg_after": load_avg()})
            version = browser.version
            browser.close()
        server.shutdown()
    result = {"machine": f"{os.cpu_count()}-core CPU ({platform.machine()}), no GPU: WebGL2 on SwiftShader "
                         f"in headless Chromium {version}; player: Numba on the same cores",
              "asset": str(args.asset or "out/lego-quick baked with preset pico4"), "levels": renderer,
              "frames_per_timing": args.frames, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
              "views": rows}
    table = Table(title=f"viewer vs player, {width}x{height} ({result['machine']})")
    for column in ("camera", "browser ms", "player ms", "browser samples/ray", "player samples/ray", "PSNR dB", "load avg"):
        table.add_column(column)
    for r in rows:
        table.add_row(r["camera"], f"{r['browser_ms']:.0f}", f"{r['player_ms']:.0f}", f"{r['browser_samples_per_ray']:.2f}",
                      f"{r['player_samples_per_ray']:.2f}", f"{r['psnr_browser_vs_player']:.1f}",
                      " ".join(f"{v:.1f}" for v in r["load_avg_before"]))
    Console().print(table)
    out = ROOT / "bench" / "results" / "viewer.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
