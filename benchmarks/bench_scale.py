"""Scale benchmark: one hour of driving (about 36k keyframes) through the fixed-lag smoother and iSAM2.

The drive is `long_run`'s route repeated to the length asked (`--minutes`, default 60), without the laser (the
smoother does not read it), simulated in memory (no bag). Each solver runs in its own process (its memory is its
own). Per tenth of the run it prints the per-keyframe latency (the update alone, and the whole keyframe: sources,
update, estimates, marginals, logging), the process's resident memory at the tenth's end, and for iSAM2 how many
variables each update re-eliminated and relinearized (what its growth comes from). The reference each figure is
compared with is measured in the same run: the last tenth against the first (fixed-lag must stay flat, ~1.0),
the run's total against the time inside gtsam update().
Run: .venv/bin/python benchmarks/bench_scale.py [--minutes 60] [--solvers fixed_lag,isam2]
"""
from __future__ import annotations

import argparse
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
NAMES = {"isam2": "smoother", "fixed_lag": "smoother-fixed-lag"}


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 1e6


class Sampler:
    """Stands in for the progress bar: the estimator ticks it every 50 keyframes; it notes the memory, and at
    each tenth of the run prints the tenth's wall and CPU time per keyframe (everything the keyframe loop does)."""

    def __init__(self, label: str):
        self.label, self.k, self.mb = label, [], []
        self.mark = (0, time.perf_counter(), time.process_time())

    def __call__(self, done, total=None):
        self.k.append(int(done))
        self.mb.append(rss_mb())
        k0, t0, c0 = self.mark
        if total and total < 10 ** 11 and int(done) >= (len(self.tenths) + 1) * total / 10 - 25:
            n, t, c = int(done) - k0, time.perf_counter(), time.process_time()
            st = np.array(self.stats[k0 + 1:int(done) + 1], float).reshape(-1, 4)
            print(f"  {self.label} tenth {len(self.tenths) + 1:2d}: keyframes {k0}-{int(done)}: "
                  f"{(t - t0) / n * 1e3:6.2f} ms wall, {(c - c0) / n * 1e3:6.2f} ms CPU per keyframe (update() "
                  f"median {np.median(st[:, 3]) * 1e3:.2f} ms CPU); per update {st[:, 0].mean():.0f} variables "
                  f"re-eliminated, {st[:, 1].mean():.1f} relinearized, {int(st[:, 2].sum())} full re-eliminations; "
                  f"RSS {self.mb[-1]:.0f} MB", flush=True)
            self.tenths.append(((t - t0) / n, (c - c0) / n))
            self.mark = (int(done), t, c)

    tenths: list = []


def scenario(minutes: float) -> dict:
    from graphfuse.sim import load_scenario, simulate
    base = ROOT / "scenarios" / "long_run.toml"
    one = simulate(load_scenario(base, {"route": {"repeat": 1}, "sensors": {"laser": {"enabled": False}}}))
    hold = load_scenario(base)["route"]["initial_hold"]
    lap = (one.end_ns - one.start_ns) / 1e9 - hold
    repeat = int(np.ceil((minutes * 60.0 - hold) / lap))
    return load_scenario(base, {"name": f"long_run_x{repeat}", "route": {"repeat": repeat},
                                "sensors": {"laser": {"enabled": False}}})


def child(solver: str, rec_path: str) -> None:
    from graphfuse import progress, registry
    from graphfuse.smoother import backends
    rec = pickle.loads(Path(rec_path).read_bytes())
    stats = []          # per update: variables re-eliminated, relinearized, whether iSAM2 re-eliminated all
    for cls in (backends.Isam2Backend, backends.FixedLagBackend):
        def update(self, *a, _orig=cls.update, **kw):
            c = time.thread_time()
            out = _orig(self, *a, **kw)
            c = time.thread_time() - c
            r = self.last_result
            stats.append((r.getVariablesReeliminated(), r.getVariablesRelinearized(), r.getBatchReorderTriggered(), c))
            return out
        cls.update = update
    name = NAMES[solver]
    cfg = registry.get(name).load_config(None)
    mb0, sampler = rss_mb(), Sampler(solver)
    sampler.tenths, sampler.stats = [], stats
    t0 = time.perf_counter()
    with progress.reporting(sampler):
        log = registry.run_estimator(name, rec, cfg)
    wall = time.perf_counter() - t0
    tm = log.meta["timing"]
    duration = (rec.end_ns - rec.start_ns) / 1e9
    n = log.meta["keyframes"]
    up, kf = tm["update_latency_ms"], tm["keyframe_latency_ms"]
    st = np.array([s[:2] for s in stats[1:]], float)       # the first update is the prior's
    cpu = np.array([s[3] for s in stats[1:]]) * 1e3
    batch = np.array([s[2] for s in stats[1:]], bool)
    ks, mbs = np.array(sampler.k), np.array(sampler.mb)
    print(f"\n{solver}: {n} keyframes, wall {wall:.1f} s, {duration / wall:.1f}x real time; total / update() "
          f"{wall / tm['update_s']:.2f}; final smoothed pass {tm['smoothed_s']:.1f} s; memory {mb0:.0f} MB before "
          f"the run, {mbs.max() if mbs.size else rss_mb():.0f} MB peak sampled")
    print(f"{'tenth':>5} {'keyframes':>13} {'update med':>10} {'update p99':>10} {'upd CPU med':>11} {'kf med':>8} "
          f"{'kf p99':>8} {'reelim mean':>11} {'relin mean':>10} {'batch':>5} {'RSS MB':>7}   (ms; wall unless CPU)")
    parts = np.array_split(np.arange(st.shape[0]), 10)
    for i, idx in enumerate(parts):
        lo, hi = int(idx[0]) + 1, int(idx[-1]) + 1
        mem = mbs[ks <= hi][-1] if (ks <= hi).any() else float("nan")
        print(f"{i + 1:>5} {lo:>6}-{hi:<6} {up['tenths_median'][i]:10.3f} {up['tenths_p99'][i]:10.2f} "
              f"{np.median(cpu[idx]):11.3f} {kf['tenths_median'][i]:8.3f} {kf['tenths_p99'][i]:8.2f} {st[idx, 0].mean():11.1f} "
              f"{st[idx, 1].mean():10.1f} {int(batch[idx].sum()):5d} {mem:7.0f}")
    t = up["tenths_median"]
    print(f"last tenth / first tenth: update median {t[-1] / t[0]:.2f}, p99 {up['tenths_p99'][-1] / up['tenths_p99'][0]:.2f}, "
          f"keyframe median {kf['tenths_median'][-1] / kf['tenths_median'][0]:.2f}, "
          f"memory {(mbs[-1] - mb0) / max(mbs[len(mbs) // 10] - mb0, 1e-9):.2f} (growth over the run / over the first tenth)")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--solvers", default="fixed_lag,isam2")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(*args.child)
        return
    from graphfuse.sim import simulate
    sc = scenario(args.minutes)
    t = time.perf_counter()
    rec = simulate(sc)
    print(f"{sc['name']}: {(rec.end_ns - rec.start_ns) / 60e9:.1f} min of data simulated in memory in "
          f"{time.perf_counter() - t:.1f} s (no bag written)")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rec.pkl"
        path.write_bytes(pickle.dumps(rec))
        del rec
        for solver in args.solvers.split(","):
            subprocess.run([sys.executable, __file__, "--child", solver, str(path)], check=True)


if __name__ == "__main__":
    main()
