"""Benchmark: simulate `long_run` and write it as a rosbag2 MCAP bag.

Prints wall time, real-time factor (simulated seconds / wall seconds) and bag size, plus the split between
simulation and bag writing. Target (issue 2): at least 200x real time on a 2-core machine.
Run: .venv/bin/python benchmarks/bench_simulate.py [--repeat 3]
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from graphfuse.io.bag import write_bag
from graphfuse.sim import load_scenario, simulate

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "long_run.toml"))
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    sc = load_scenario(args.scenario)
    best = None
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            rec = simulate(sc)
            t1 = time.perf_counter()
            out = write_bag(rec, Path(tmp) / "bench.mcap")
            t2 = time.perf_counter()
            size = sum(p.stat().st_size for p in out.iterdir())
        run = (t2 - t0, t1 - t0, t2 - t1, size, (rec.end_ns - rec.start_ns) / 1e9)
        best = run if best is None or run[0] < best[0] else best
    wall, t_sim, t_write, size, duration = best
    print(f"scenario:         {sc['name']} ({duration:.1f} s simulated)")
    print(f"wall time (best of {args.repeat}): {wall:.3f} s  (simulate {t_sim:.3f} s, write bag {t_write:.3f} s)")
    print(f"real-time factor: {duration / wall:.0f}x   (target >= 200x)")
    print(f"bag size:         {size / 1e6:.1f} MB")


if __name__ == "__main__":
    main()
