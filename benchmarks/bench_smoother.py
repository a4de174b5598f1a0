"""Benchmark the smoother on `long_run` (315 s) or a real bag: iSAM2, fixed-lag (5 s) and batch LM.

Prints per-keyframe update latency (median, p99; first vs last 10% medians to show whether it stays flat),
real-time factor, and the ratio of our total time to the time spent inside gtsam update() (targets, issue 18:
>= 50x real time, total / update() <= 1.5, fixed-lag p99 flat), and to the time in all gtsam calls. The same
ratios are printed in CPU time (the process's CPU against the update calls' thread CPU; gtsam runs in the
calling thread): on a shared machine wall time counts the waits for a core, CPU time does not. Then what each
gtsam call costs per run (`--calls`): update, the typed single-key estimates (iSAM2's first one after an
update back-substitutes), the newest keyframe's joint marginal, the per-key marginals of old keyframes. `--marginals-every N` computes the online marginal every N keyframes.
Run: .venv/bin/python benchmarks/bench_smoother.py [--scenario scenarios/long_run.toml] [--solvers isam2,fixed_lag,batch]
     .venv/bin/python benchmarks/bench_smoother.py --bag ../shared/data/robot_localization/test2.bag \\
         --config ../shared/data/robot_localization/test_ekf_localization_node_bag2.yaml
(OPENBLAS_NUM_THREADS=1 in front keeps numpy's small solves off a second thread on a busy 2-core machine.)
"""
from __future__ import annotations

import argparse
import collections
import time
from pathlib import Path

from graphfuse import registry
from graphfuse.sim import load_scenario, simulate
from graphfuse.smoother import backends

ROOT = Path(__file__).resolve().parents[1]
NAMES = {"isam2": "smoother", "fixed_lag": "smoother-fixed-lag", "batch": "smoother-batch"}
CALLS: dict = collections.defaultdict(lambda: [0, 0.0, 0.0])      # gtsam call -> count, wall s, CPU s


def _timed(self, fn, *args):
    """Backends' gtsam timer, also noting each call's wall and thread CPU time by the gtsam method's name."""
    t, c = time.perf_counter(), time.thread_time()
    out = fn(*args)
    dt, dc = time.perf_counter() - t, time.thread_time() - c
    self.gtsam_s += dt
    row = CALLS[getattr(fn, "__name__", "?")]
    row[0] += 1
    row[1] += dt
    row[2] += dc
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "long_run.toml"))
    ap.add_argument("--solvers", default="isam2,fixed_lag,batch")
    ap.add_argument("--marginals-every", type=int, default=1)
    ap.add_argument("--bag", help="a recorded bag instead of the scenario")
    ap.add_argument("--config", help="smoother TOML or robot_localization YAML")
    ap.add_argument("--calls", action="store_true", help="print what each gtsam call costs")
    args = ap.parse_args()
    backends.Isam2Backend._timed = _timed
    if args.bag:
        from graphfuse.io.bag import read_bag
        rec, label = read_bag(args.bag), Path(args.bag).name
    else:
        rec, label = simulate(load_scenario(args.scenario)), Path(args.scenario).stem
    duration = (rec.end_ns - rec.start_ns) / 1e9
    print(f"{label}: {duration:.1f} s of data")
    print(f"{'solver':<10} {'wall s':>8} {'RTF':>7} {'update s':>8} {'gtsam s':>8} {'total/update':>12} "
          f"{'total/gtsam':>11} {'CPU s':>7} {'CPU RTF':>7} {'CPU total/update':>16} {'median ms':>10} {'p99 ms':>8} "
          f"{'first10% ms':>11} {'last10% ms':>10}")
    per_solver = {}
    for solver in args.solvers.split(","):
        name = NAMES[solver]
        cfg = registry.get(name).load_config(args.config, **{"solver.marginals_every": args.marginals_every})
        CALLS.clear()
        t0, c0 = time.perf_counter(), time.process_time()
        log = registry.run_estimator(name, rec, cfg)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        timing = log.meta["timing"]
        lat = timing["update_latency_ms"] or {}
        g, u = timing["gtsam_s"], timing["update_s"]
        u_ratio = wall / u if u > 0 else float("nan")        # batch: one LM solve, no per-keyframe update
        u_cpu = CALLS["update"][2]
        print(f"{solver:<10} {wall:8.2f} {duration / wall:6.1f}x {u:8.2f} {g:8.2f} {u_ratio:12.2f} {wall / g:11.2f} "
              f"{cpu:7.2f} {duration / cpu:6.1f}x {cpu / u_cpu if u_cpu else float('nan'):16.2f} "
              f"{lat.get('median', float('nan')):10.2f} {lat.get('p99', float('nan')):8.2f} "
              f"{lat.get('first_10pct_median', float('nan')):11.2f} {lat.get('last_10pct_median', float('nan')):10.2f}",
              flush=True)
        per_solver[solver] = (dict(CALLS), wall, cpu, u_cpu, timing.get("smoothed_s", float("nan")),
                              log.meta["keyframes"])
    if args.calls:
        for solver, (calls, wall, cpu, u_cpu, smoothed_s, n) in per_solver.items():
            print(f"\n{solver}: gtsam calls ({n} keyframes; the final smoothed pass took {smoothed_s:.2f} s wall)")
            print(f"  {'call':<34} {'count':>7} {'wall s':>8} {'CPU s':>7} {'CPU us/call':>11} {'x update CPU':>12}")
            for fn, (count, w, c) in sorted(calls.items(), key=lambda kv: -kv[1][2]):
                print(f"  {fn:<34} {count:7d} {w:8.2f} {c:7.2f} {c / count * 1e6:11.1f} "
                      f"{c / u_cpu if u_cpu else float('nan'):12.3f}")
            rest = cpu - sum(c for _, _, c in calls.values())
            print(f"  {'(outside gtsam: Python, numpy)':<34} {'':>7} {'':>8} {rest:7.2f} {'':>11} "
                  f"{rest / u_cpu if u_cpu else float('nan'):12.3f}")


if __name__ == "__main__":
    main()
