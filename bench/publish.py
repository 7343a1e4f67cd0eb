"""Benchmark `vitrina publish`: the site folder's size, and the page's time to its first frame when
served by `python -m http.server` from a parent folder at a sub-path.

    python bench/publish.py --asset demo/asset.vitrina [--size 1280x720] [--loads 3]

Time to first frame is the page's own figure (the `vitrina-load` event's firstFrameMs: from the start
of navigation to the first frame drawn, the GPU waited for), in headless Chromium with WebGL2 on
SwiftShader (software rendering on this machine's CPU cores; a real GPU is far faster), over
loopback (no network latency: add the download time of the asset over the visitor's link). The median
of --loads fresh pages, each with an empty cache. Prints a table and writes bench/results/publish.json.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from rich.console import Console
from rich.table import Table

from vitrina.publish import publish

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_ARGS = ["--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
LOAD_SCRIPT = "window.loaded = new Promise((r) => window.addEventListener('vitrina-load', (e) => r(e.detail)));"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--asset", type=Path, required=True, help="the asset to publish (e.g. vitrina demo's)")
    parser.add_argument("--size", default="1280x720", help="browser viewport WxH (default 1280x720)")
    parser.add_argument("--loads", type=int, default=3, help="page loads to take the median of (default 3)")
    args = parser.parse_args()
    width, height = (int(v) for v in args.size.split("x"))
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    with tempfile.TemporaryDirectory() as tmp:
        site = Path(tmp) / "products" / "item"
        start = time.perf_counter()
        report = publish(args.asset, site, title="bench", log=lambda *_: None)
        publish_s = time.perf_counter() - start
        server = subprocess.Popen([sys.executable, "-u", "-m", "http.server", "0", "--bind", "127.0.0.1"], cwd=tmp,
                                  stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        try:
            port = re.search(r"port (\d+)", server.stdout.readline()).group(1)
            url = f"http://127.0.0.1:{port}/products/item/"
            from playwright.sync_api import sync_playwright

            loads = []
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
                for _ in range(args.loads):
                    context = browser.new_context(viewport={"width": width, "height": height})  # an empty cache
                    page = context.new_page()
                    page.add_init_script(LOAD_SCRIPT)
                    page.goto(url)
                    loads.append(page.evaluate("() => window.loaded"))
                    context.close()
                browser.close()
        finally:
            server.kill()
            server.wait(timeout=10)
    times = sorted(d["firstFrameMs"] for d in loads)
    result = {"commit": commit, "date": time.strftime("%Y-%m-%d"), "asset": str(args.asset),
              "asset_bytes": report["asset_bytes"], "folder_bytes": report["bytes"], "files": len(report["files"]),
              "publish_s": round(publish_s, 1), "viewport": args.size, "first_frame_ms": [round(t) for t in times],
              "first_frame_ms_median": round(times[len(times) // 2]), "first_frame_px": [loads[0]["width"],
                                                                                         loads[0]["height"]],
              "load_avg": [round(v, 2) for v in os.getloadavg()], "machine": platform.machine()}
    table = Table(title=f"vitrina publish ({commit})")
    for column in ("asset", "folder", "files", "publish", "first frame (median)", "loads"):
        table.add_column(column)
    table.add_row(f"{result['asset_bytes'] / 2 ** 20:.1f} MiB", f"{result['folder_bytes'] / 2 ** 20:.1f} MiB",
                  str(result["files"]), f"{publish_s:.1f} s", f"{result['first_frame_ms_median'] / 1000:.2f} s",
                  ", ".join(f"{t / 1000:.2f}" for t in times))
    Console().print(table)
    out = ROOT / "bench" / "results" / "publish.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
