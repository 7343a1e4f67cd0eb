"""Benchmark vitrina.synth: render time of phone-like captures and clips.

    python bench/synth.py            # 20 views at 400x300 per product, and a 30-frame clip
    python bench/synth.py --quick    # 200x150

Prints a table and writes bench/results/synth.json. The issue's budget: 20 views at 400x300 in
<= 30 s on a 2-core machine. Rendering is single-threaded NumPy, so CPU time is the fair figure on a
shared machine; wall time is printed beside it.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from vitrina.synth import PRODUCTS, SynthConfig, render_dynamic, render_static


def _timed(fn):
    wall, cpu = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - wall, time.process_time() - cpu


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="render at 200x150 instead of 400x300")
    args = parser.parse_args()
    width, height = (200, 150) if args.quick else (400, 300)
    cases = [(p, "ring", "static", 20) for p in PRODUCTS] + [("watch", "hemisphere", "static", 20),
                                                            ("watch", "ring", "dynamic", 30)]
    rows = []
    print(f"{'product':8} {'pattern':11} {'kind':8} {'frames':>6} {'size':>8} {'wall s':>7} {'cpu s':>7}")
    for product, pattern, kind, n in cases:
        cfg = SynthConfig(product=product, pattern=pattern, width=width, height=height, n_views=n)
        if kind == "static":
            scene, wall, cpu = _timed(lambda: render_static(cfg))
        else:
            scene, wall, cpu = _timed(lambda: render_dynamic(cfg, n_frames=n))
        assert len(scene) == n
        rows.append({"product": product, "pattern": pattern, "kind": kind, "frames": n, "width": width,
                     "height": height, "wall_s": round(wall, 3), "cpu_s": round(cpu, 3)})
        print(f"{product:8} {pattern:11} {kind:8} {n:6d} {width:4d}x{height:<3d} {wall:7.2f} {cpu:7.2f}")
    out = Path(__file__).parent / "results" / "synth.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    machine = platform.processor() or platform.machine()
    out.write_text(json.dumps({"machine": machine, "cpus": os.cpu_count(), "results": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
