"""Benchmark the web viewer against the CPU player on the same cameras: ms/frame, samples per ray, PSNR;
or (--server) the viewer's HTTP server under load.

    python bench/viewer.py                                 # lego: bakes out/lego-quick (pico4) first
    python bench/viewer.py --asset scene.vitrina --size 720x860 --views 2 --frames 3
    python bench/viewer.py --server [--asset scene.vitrina] [--requests 200]

The viewer runs in headless Chromium with WebGL2 on SwiftShader (a software rasteriser on this
machine's 2 CPU cores: no GPU here; a headset GPU is far faster), the player is the Numba kernel on
the same 2 cores. Per orbit camera: the median ms of --frames marches each (the viewer waits for the
GPU after each), mean samples per ray of both, and the PSNR between the two images. Prints a table and
writes bench/results/viewer.json. The machine is shared: load averages are recorded beside the timings.

--server: --requests clients at once from 127.0.0.1 (one thread and one new connection each, half
of them GET the page, half the asset), on a server in this process: the time until all are answered,
failures (an error, a status other than 200, or a short body), latency percentiles; then how long a
client that connects and sends nothing keeps its connection before the server drops it (the default
read timeout). The asset: --asset, or a synthetic 3-level one of random bricks (no run needed).
Prints a table and writes bench/results/viewer-server.json.
"""
from __future__ import annotations

import argparse
import base64
import http.client
import json
import os
import platform
import socket
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from vitrina.asset import Asset, QuantizedLevel, StaticObject, read_asset, write_asset
from vitrina.bake import bake_run, preset
from vitrina.evaluate import psnr
from vitrina.player import PlayerScene, orbit_cameras
from vitrina.viewer import ASSET_URL, ViewerConfig, make_server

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


def synthetic_asset(path: Path, resolution: int = 128, brick: int = 8, fill: float = 0.3) -> Path:
    """3 LOD levels of random bricks over the box (-1, 1)^3: an asset of about 2 MiB, no training needed."""
    rng = np.random.default_rng(0)
    levels = []
    for k in range(3):
        dims = (resolution >> k,) * 3
        bricks = tuple(-(-d // brick) for d in dims)
        used = rng.random(bricks) < fill
        ind = np.full(bricks, -1, np.int32)
        ind[used] = np.arange(used.sum())
        shape = (int(used.sum()), brick, brick, brick)
        levels.append(QuantizedLevel(2.0 / resolution * 2 ** k, (-1.0,) * 3, dims, brick, ind,
                                     rng.integers(0, 2 ** 16, shape, dtype=np.uint16),
                                     rng.integers(0, 256, shape, dtype=np.uint8), density_max=40.0))
    box = ((-1.0,) * 3, (1.0,) * 3)
    return write_asset(path, Asset(box, (1.0,) * 3, StaticObject(levels, [(1.8, 2.2), (4.8, 5.2)])))


def _get(address, path: str, expected: int) -> tuple[bool, float, str]:
    start = time.perf_counter()
    try:
        conn = http.client.HTTPConnection(*address, timeout=60)
        conn.request("GET", path)
        response = conn.getresponse()
        size = len(response.read())
        conn.close()
        ok, why = response.status == 200 and size == expected, f"HTTP {response.status}, {size} bytes"
    except OSError as exc:
        ok, why = False, f"{type(exc).__name__}: {exc}"
    return ok, time.perf_counter() - start, why


def bench_server(args) -> None:
    with tempfile.TemporaryDirectory() as work:
        asset_path = args.asset or synthetic_asset(Path(work) / "synthetic.vitrina")
        config = ViewerConfig(port=0, open_browser=False)
        server = make_server(asset_path, config)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        address = server.server_address[:2]
        sizes = {"/": len((ROOT / "vitrina/viewer/web/index.html").read_bytes()), ASSET_URL: asset_path.stat().st_size}
        paths = [ASSET_URL if i % 2 else "/" for i in range(args.requests)]
        load_before = load_avg()
        start = time.perf_counter()
        with ThreadPoolExecutor(max_workers=args.requests) as clients:  # every client at once
            results = list(clients.map(lambda p: _get(address, p, sizes[p]), paths))
        wall = time.perf_counter() - start
        load_after = load_avg()
        idle = socket.create_connection(address, timeout=config.read_timeout + 30)
        start = time.perf_counter()
        dropped = idle.recv(1) == b""  # returns when the server closes the idle connection
        idle_s = time.perf_counter() - start
        idle.close()
        server.shutdown()
        server.server_close()
    latencies = np.array([r[1] for r in results])
    failures = [r[2] for r in results if not r[0]]
    result = {"machine": f"{os.cpu_count()}-core CPU ({platform.machine()}), shared; clients and server in one "
                         "process, over loopback",
              "asset": str(args.asset or "synthetic: 3 levels of random bricks"), "asset_bytes": sizes[ASSET_URL],
              "requests": args.requests, "clients_at_once": args.requests, "workers": server.workers,
              "listen_backlog": server.request_queue_size, "served": len(results) - len(failures),
              "failures": len(failures), "failure_examples": sorted(set(failures))[:5],
              "all_served_s": round(wall, 3),
              "latency_ms": {q: round(1000 * float(np.percentile(latencies, int(q[1:]))), 1) for q in ("p50", "p95", "p100")},
              "read_timeout_s": config.read_timeout, "idle_dropped": dropped, "idle_dropped_after_s": round(idle_s, 2),
              "load_avg_before": load_before, "load_avg_after": load_after,
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    table = Table(title=f"viewer server: {args.requests} concurrent requests ({result['machine']})")
    for column in ("requests", "served", "failures", "all served (s)", "p50 / p95 / max (ms)", "idle dropped after (s)",
                   "load avg"):
        table.add_column(column)
    lat = result["latency_ms"]
    table.add_row(str(args.requests), str(result["served"]), str(result["failures"]), f"{wall:.2f}",
                  f"{lat['p50']:.0f} / {lat['p95']:.0f} / {lat['p100']:.0f}",
                  f"{idle_s:.2f}" if dropped else f"not dropped ({idle_s:.1f})", " ".join(f"{v:.1f}" for v in load_before))
    Console().print(table)
    out = ROOT / "bench" / "results" / "viewer-server.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--asset", type=Path, help="a .vitrina asset (default: lego-quick baked with pico4; "
                                                   "with --server a synthetic one)")
    parser.add_argument("--size", default="720x860", help="WxH of the views (default 720x860)")
    parser.add_argument("--views", type=int, default=1, help="orbit cameras (of 8) to measure (default 1)")
    parser.add_argument("--frames", type=int, default=3, help="timed frames per camera and renderer (default 3)")
    parser.add_argument("--server", action="store_true", help="measure the HTTP server under concurrent requests")
    parser.add_argument("--requests", type=int, default=200, help="--server: clients at once (default 200)")
    args = parser.parse_args()
    if args.server:
        return bench_server(args)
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
            page.goto(server.url + "?scale=0.05&autorotate=0&play=0")  # no frames beside the timed ones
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
