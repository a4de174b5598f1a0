"""Benchmark the smoother on `long_run` (315 s) or a real bag: iSAM2, fixed-lag (5 s) and batch LM.

Prints per-keyframe update latency (median, p99; first vs last 10% medians to show whether it stays flat),
real-time factor, and the ratio of our total time to the time spent inside gtsam: in update() calls alone,
and in all gtsam calls that give results (update, estimate, marginals: iSAM2 back-substitutes lazily, so
the estimate calls carry part of the update's cost). `--marginals-every N` computes the online marginal
every N keyframes. Targets (issue 5): ratio <= 1.3; fixed-lag >= 50x real time with flat latency.
Issue 11's target: at least 20x real time on test2.bag and on long_run.
Run: .venv/bin/python benchmarks/bench_smoother.py [--scenario scenarios/long_run.toml] [--solvers isam2,fixed_lag,batch]
     .venv/bin/python benchmarks/bench_smoother.py --bag ../shared/data/robot_localization/test2.bag \
         --config ../shared/data/robot_localization/test_ekf_localization_node_bag2.yaml
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from graphfuse import registry
from graphfuse.sim import load_scenario, simulate

ROOT = Path(__file__).resolve().parents[1]
NAMES = {"isam2": "smoother", "fixed_lag": "smoother-fixed-lag", "batch": "smoother-batch"}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "long_run.toml"))
    ap.add_argument("--solvers", default="isam2,fixed_lag,batch")
    ap.add_argument("--marginals-every", type=int, default=1)
    ap.add_argument("--bag", help="a recorded bag instead of the scenario")
    ap.add_argument("--config", help="smoother TOML or robot_localization YAML")
    args = ap.parse_args()
    if args.bag:
        from graphfuse.io.bag import read_bag
        rec, label = read_bag(args.bag), Path(args.bag).name
    else:
        rec, label = simulate(load_scenario(args.scenario)), Path(args.scenario).stem
    duration = (rec.end_ns - rec.start_ns) / 1e9
    print(f"{label}: {duration:.1f} s of data")
    print(f"{'solver':<10} {'wall s':>8} {'RTF':>7} {'update s':>8} {'gtsam s':>8} {'total/update':>12} "
          f"{'total/gtsam':>11} {'median ms':>10} {'p99 ms':>8} {'first10% ms':>11} {'last10% ms':>10}")
    for solver in args.solvers.split(","):
        name = NAMES[solver]
        cfg = registry.get(name).load_config(args.config, **{"solver.marginals_every": args.marginals_every})
        t0 = time.perf_counter()
        log = registry.run_estimator(name, rec, cfg)
        wall = time.perf_counter() - t0
        timing = log.meta["timing"]
        lat = timing["update_latency_ms"] or {}
        g, u = timing["gtsam_s"], timing["update_s"]
        u_ratio = wall / u if u > 0 else float("nan")        # batch: one LM solve, no per-keyframe update
        print(f"{solver:<10} {wall:8.2f} {duration / wall:6.1f}x {u:8.2f} {g:8.2f} {u_ratio:12.2f} {wall / g:11.2f} "
              f"{lat.get('median', float('nan')):10.2f} {lat.get('p99', float('nan')):8.2f} "
              f"{lat.get('first_10pct_median', float('nan')):11.2f} {lat.get('last_10pct_median', float('nan')):10.2f}")


if __name__ == "__main__":
    main()
