"""Scan-matching benchmark: matches per second (Intel Research Lab scans and simulated 360-beam scans), the
per-closure update latency and the real-time factor of the full smoother-scan on `loop`, ATE with and
without scan matching (and of the EKF fed the same increments), ATE before/after each closure, and a plot
of the online position sigma collapsing at the closures. Prints numbers and ratios (not part of the tests).

    .venv/bin/python benchmarks/bench_scanmatch.py [--plot closure_sigma.png] [--small-gicp] [--repeat N] [--intel-only]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from graphfuse import registry
from graphfuse.io.carmen import read_carmen
from graphfuse.metrics import evaluate_states, truth_from_recording
from graphfuse.scanmatch.evaluation import closure_ate, sigma_xy
from graphfuse.scanmatch.icp import IcpParams, between, icp, prepare, scan_points
from graphfuse.scanmatch.topic import match_consecutive
from graphfuse.sim import load_scenario, simulate

ROOT = Path(__file__).resolve().parents[1]
INTEL = ROOT.parent / "shared" / "data" / "carmen" / "intel-corrected.log.gz"


def _pose_of(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def _T3(p) -> np.ndarray:
    c, s = np.cos(p[2]), np.sin(p[2])
    T = np.eye(4)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:2, 3] = p[:2]
    return T


def _extrude(p) -> np.ndarray:     # a flat scan has no 3D normals: stack it at three heights (vertical walls)
    return np.vstack([np.column_stack([p, np.full(len(p), z)]) for z in (-0.3, 0.0, 0.3)])


def _errors(ref: np.ndarray, poses: np.ndarray) -> np.ndarray:
    return np.array([np.hypot(*between(r, q)[:2]) for r, q in zip(ref, poses)])


def _accuracy(err: np.ndarray) -> str:
    return (f"median {np.median(err) * 100:.2f} cm, p90 {np.percentile(err, 90) * 100:.1f} cm, "
            f"{np.mean(err < 0.05) * 100:.0f}% < 5 cm")


def intel(small_gicp: bool, repeat: int):
    """Scan i+1 against scan i, all 909 pairs. CPU time (process_time) per match, best of `repeat` passes; with
    --small-gicp each pair is matched by ours and by small_gicp in turn (interleaved, so that both see the same
    machine load) and the ratio of the two rates is printed."""
    if not INTEL.exists():
        print(f"intel: {INTEL} absent, skipped")
        return
    log = read_carmen(INTEL)
    pts = [scan_points(r, log.angle_min, log.angle_increment, 0.01, 50.0) for r in log.ranges]
    ref = np.array([between(log.pose[i], log.pose[i + 1]) for i in range(len(log) - 1)])
    rng = np.random.default_rng(2024)
    noise = rng.standard_normal(ref.shape) * [0.10, 0.10, np.radians(3.0)]
    params = IcpParams(coarse_correspondence=1.5)
    n = len(ref)
    sg = None
    if small_gicp:
        import small_gicp as sg
    for label, guess in (("odometry guess (10 cm, 3 deg noise)", ref + noise), ("identity guess", np.zeros_like(ref))):
        ours_s, theirs_s = np.inf, np.inf
        poses, sg_poses, deg = np.empty((n, 3)), np.empty((n, 3)), 0
        interleave = sg is not None and label.startswith("odometry")
        for _ in range(repeat):
            t_ours = t_theirs = 0.0
            for i in range(n):
                t = time.process_time()
                res = icp(pts[i + 1], prepare(pts[i]), guess[i], params)     # KD-tree + normals included
                t_ours += time.process_time() - t
                poses[i] = res.pose
                deg += res.degenerate
                if interleave:
                    t = time.process_time()     # the conversion to its 3D clouds included, like our prepare
                    r = sg.align(_extrude(pts[i]), _extrude(pts[i + 1]), _T3(guess[i]), registration_type="GICP",
                                 downsampling_resolution=0.05, max_correspondence_distance=0.5, num_threads=1,
                                 max_iterations=40)
                    t_theirs += time.process_time() - t
                    sg_poses[i] = _pose_of(r.T_target_source)
            ours_s, theirs_s = min(ours_s, t_ours), min(theirs_s, t_theirs)
        dt = ours_s / n
        print(f"intel ICP, {label}: {_accuracy(_errors(ref, poses))}, {dt * 1e3:.2f} ms/match CPU "
              f"({1 / dt:.0f} matches/s, KD-tree + normals included, best of {repeat}), {deg // repeat} degenerate of {n}")
        if interleave:
            ds = theirs_s / n
            print(f"intel small_gicp GICP (extruded), {label}: {_accuracy(_errors(ref, sg_poses))}, "
                  f"{ds * 1e3:.2f} ms/match CPU ({1 / ds:.0f} matches/s, same run, interleaved)")
            print(f"intel matching rate, ours / small_gicp: {ds / dt:.2f}x ({'faster' if dt < ds else 'slower'})")


def sim_matches(rec):
    inputs, _ = rec.split_truth()
    t = time.process_time()
    _, _, res = match_consecutive(inputs)
    dt = (time.process_time() - t) / len(res)
    print(f"loop, 360-beam consecutive scans: {dt * 1e3:.2f} ms/match CPU ({1 / dt:.0f} matches/s), "
          f"mean {np.mean([r.iterations for r in res]):.1f} iterations")


def smoother(rec, plot: str | None):
    inputs, truth_rec = rec.split_truth()
    truth = truth_from_recording(truth_rec)
    duration = (inputs.end_ns - inputs.start_ns) * 1e-9
    rows = {}
    for name, opts in (("smoother", {}), ("smoother-scan", {"loop_closure.record_trajectories": False}),
                       ("ekf", None), ("ekf+bias", None), ("ekf-scan", None), ("ekf+bias-scan", None)):
        est = registry.get(name)
        cfg = est.load_config(None, **(opts or {}))
        t = time.perf_counter()
        log = est.run(inputs, cfg)
        wall = time.perf_counter() - t
        m = evaluate_states(log.states, truth)
        rows[name] = (log, m, wall)
        extra = ""
        if log.smoothed is not None and name.startswith("smoother"):
            extra = f", smoothed ATE {evaluate_states(log.smoothed, truth).ate.rmse:.3f} m"
        print(f"loop {name:14s}: online ATE {m.ate.rmse:.3f} m{extra}, mean NEES {m.nees.mean:.2f} (3 dof), "
              f"wall {wall:.1f} s, real-time factor {duration / wall:.1f}x")
    log, m, wall = rows["smoother-scan"]
    sm, tm = log.meta["scan"], log.meta["timing"]
    kf = log.meta["keyframes"]
    print(f"smoother-scan: {kf} keyframes, {wall / kf * 1e3:.2f} ms/keyframe in all, of which ICP "
          f"{tm['scan_match_s'] / kf * 1e3:.2f} ms ({sm['matches']} matches, "
          f"{tm['scan_match_s'] / max(sm['matches'], 1) * 1e3:.2f} ms each); gtsam {tm['gtsam_s'] / kf * 1e3:.2f} ms/keyframe")
    lat = tm["closure_update_s"]
    if lat:
        print(f"per-closure update latency (update + {log.meta['scan']['extra_iterations']} refinements + check): "
              f"median {np.median(lat) * 1e3:.1f} ms, max {np.max(lat) * 1e3:.1f} ms over {len(lat)} closures")
    base = rows["smoother"][1].ate.rmse
    print(f"ATE ratio smoother / smoother-scan: {base / m.ate.rmse:.1f}x; "
          f"ekf+bias-scan / smoother-scan: {rows['ekf+bias-scan'][1].ate.rmse / m.ate.rmse:.1f}x")
    est = registry.get("smoother-scan")
    cfg = est.load_config(None, **{"loop_closure.record_trajectories": True})
    log = est.run(inputs, cfg)
    for r in closure_ate(log.meta["closures"], truth):
        print(f"  closure X({r['j']})-X({r['k']}) at t={(r['t'] - inputs.start_ns) * 1e-9:.1f} s "
              f"[{r['kind']}{'' if r['accepted'] else ', rejected'}]: ATE {r['ate_before']:.4f} -> {r['ate_after']:.4f} m")
    if plot:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for name in ("smoother", "smoother-scan", "ekf+bias-scan"):
            lg = log if name == "smoother-scan" else rows[name][0]
            t, s = sigma_xy(lg.states)
            ax.plot((t - t[0]) * 1e-9, s, label=name)
        for c in log.meta["closures"]:
            if c["accepted"] and not c["removed"]:
                ax.axvline((c["t"] - log.states.t[0]) * 1e-9, color="k", lw=0.5, alpha=0.4)
        ax.set_yscale("log")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("online sqrt(var x + var y) [m]")
        ax.set_title("loop: position sigma; vertical lines = accepted loop closures")
        ax.legend()
        fig.tight_layout()
        fig.savefig(plot, dpi=120)
        print(f"plot written to {plot}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--plot", default=None, help="PNG path for the covariance-collapse plot")
    ap.add_argument("--small-gicp", action="store_true", help="also time small_gicp's own GICP, interleaved with ours")
    ap.add_argument("--repeat", type=int, default=3, help="Intel timing passes (best of)")
    ap.add_argument("--intel-only", action="store_true", help="only the Intel matching figures")
    a = ap.parse_args()
    intel(a.small_gicp, a.repeat)
    if a.intel_only:
        return
    rec = simulate(load_scenario(ROOT / "scenarios" / "loop.toml"))
    sim_matches(rec)
    smoother(rec, a.plot)


if __name__ == "__main__":
    main()
