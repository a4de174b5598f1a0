"""The smoother with scan-match factors and loop closures (`smoother-scan`) on the loop and corridor scenarios:
ATE against wheel + IMU alone, consistency, closures in the diagnostics, injected false closures, and the
degenerate corridor."""
from __future__ import annotations

import numpy as np
import pytest

from graphfuse import registry
from graphfuse.metrics import evaluate_states, truth_from_recording
from graphfuse.scanmatch.evaluation import closure_ate
from graphfuse.smoother import RoverSmoother
from graphfuse.smoother.scan import InjectedClosures


def run(name, rec, injected=None, **options):
    est = registry.get(name)
    cfg = est.load_config(None, **options)
    if injected is None:
        return registry.run_estimator(name, rec, cfg)
    # wrong closures enter through a factor source, on the inputs only (truth split off as the registry does)
    inputs, _ = rec.split_truth()
    smoother = RoverSmoother(inputs, cfg, name)
    smoother.post.append(InjectedClosures(injected, smoother.loop))
    return smoother.run()


@pytest.fixture(scope="module")
def loop_runs():
    from conftest import _simulated
    rec = _simulated("loop", None)
    truth = truth_from_recording(rec.split_truth()[1])
    logs = {"plain": run("smoother", rec),
            "scan": run("smoother-scan", rec, **{"loop_closure.record_trajectories": True})}
    # Wrong closures injected as if verification had passed: pairs of keyframes >= 5 m apart on the truth,
    # claimed to be 0.3 m apart (a plausible-looking but false match), drawn from a seeded generator.
    rng = np.random.default_rng(77)
    t_kf = logs["plain"].states.t
    pos = np.stack([np.interp(t_kf, truth.t, truth.pose[:, i]) for i in (0, 1)], axis=1)
    injected = []
    while len(injected) < 5:
        j, k = sorted(rng.integers(100, len(t_kf), 2))
        if k - j > 100 and np.hypot(*(pos[k] - pos[j])) > 5.0:
            injected.append((int(j), int(k), (0.3 * rng.standard_normal(), 0.3 * rng.standard_normal(),
                                              0.2 * rng.standard_normal())))
    logs["false"] = run("smoother-scan", rec, injected=injected)
    return rec, truth, logs, injected


def test_scan_matching_and_closures_cut_ate_at_least_3x(loop_runs):
    _, truth, logs, _ = loop_runs
    ate = {k: evaluate_states(logs[k].states, truth).ate.rmse for k in ("plain", "scan")}
    assert ate["scan"] * 3 < ate["plain"], ate
    smoothed = evaluate_states(logs["scan"].smoothed, truth).ate.rmse
    assert smoothed <= ate["scan"] * 1.05, (smoothed, ate["scan"])


def test_online_nees_not_overconfident(loop_runs):
    _, truth, logs, _ = loop_runs
    m = evaluate_states(logs["scan"].states, truth)
    t = (m.series["t"] - m.series["t"][0]) / 1e9
    nees = m.series["nees"][t > 5.5]           # parked at the prior for 5 s: error identically zero
    lo, hi = m.nees.band_sample                # 95% band of one chi-square(3) sample
    frac_in, frac_above = np.mean((nees > lo) & (nees < hi)), np.mean(nees > hi)
    assert frac_in > 0.85, f"only {frac_in:.2f} of NEES samples in [{lo:.2f}, {hi:.2f}]"
    assert frac_above < 0.05, f"{frac_above:.3f} of samples above the band: overconfident"
    # measured: mean 0.94, i.e. conservative (the added scan-factor floor, min_sigma_yaw 1 mrad, covers
    # ICP's small bias); not more than 3x conservative
    assert 1.0 < 3 * np.mean(nees) and np.mean(nees) < 4.5, f"mean NEES {np.mean(nees):.2f} (3 dof)"


def test_closures_are_accepted_logged_and_reduce_error(loop_runs):
    _, truth, logs, _ = loop_runs
    log = logs["scan"]
    closures = log.meta["closures"]
    accepted = [c for c in closures if c["accepted"] and not c["removed"]]
    assert len(accepted) >= 2, closures
    msgs = list(log.diagnostics.message)
    assert any("loop closure accepted" in m for m in msgs)
    assert sum("loop closure" in m for m in msgs) >= len(closures)
    rows = closure_ate(closures, truth)
    assert rows and all(np.isfinite(r["ate_before"]) and np.isfinite(r["ate_after"]) for r in rows)
    # closures pull the trajectory towards the truth more often than not, and never make it much worse
    gain = np.array([r["ate_before"] - r["ate_after"] for r in rows])
    assert np.sum(gain >= 0) >= len(rows) / 2 and gain.min() > -0.01, gain
    # the online position sigma collapses at a closure: compare just before with just after
    t_ns = log.states.t
    sig = np.sqrt(log.states.pose_cov[:, 0, 0] + log.states.pose_cov[:, 1, 1])
    drops = []
    for c in accepted:
        i = int(np.searchsorted(t_ns, c["t"]))
        if 0 < i < len(sig) - 1:
            drops.append(sig[i + 1] / sig[i - 1])
    assert min(drops) < 0.9, drops


def test_injected_false_closures_change_ate_by_less_than_10_percent(loop_runs):
    _, truth, logs, injected = loop_runs
    a = evaluate_states(logs["scan"].states, truth).ate.rmse
    b = evaluate_states(logs["false"].states, truth).ate.rmse
    assert abs(b - a) < 0.1 * a, (a, b)
    sa = evaluate_states(logs["scan"].smoothed, truth).ate.rmse
    sb = evaluate_states(logs["false"].smoothed, truth).ate.rmse
    assert abs(sb - sa) < 0.1 * sa, (sa, sb)
    inj = [c for c in logs["false"].meta["closures"] if c["kind"] == "injected"]
    assert len(inj) == len(injected)
    assert all(c["removed"] for c in inj), inj           # removed from iSAM2 after the update
    msgs = list(logs["false"].diagnostics.message)
    assert sum("removed" in m for m in msgs) >= len(injected)


@pytest.fixture(scope="module")
def corridor_runs():
    from conftest import _simulated
    rec = _simulated("corridor", None)
    return rec, truth_from_recording(rec.split_truth()[1]), {"plain": run("smoother", rec),
                                                               "scan": run("smoother-scan", rec)}


def test_corridor_scans_inflate_covariance_along_the_corridor_and_say_so(corridor_runs):
    _, truth, logs = corridor_runs
    log = logs["scan"]
    warns = [m for lv, m in zip(log.diagnostics.level, log.diagnostics.message) if lv == 1 and "degenerate" in m]
    assert warns, "no degenerate-scan diagnostic"
    assert "translation along" in warns[0]
    plain = logs["plain"].states
    i = np.searchsorted(log.states.t, log.states.t[0] + int(30e9))    # mid-way down the corridor
    sx_scan, sx_plain = np.sqrt(log.states.pose_cov[i, 0, 0]), np.sqrt(plain.pose_cov[i, 0, 0])
    sy_scan, sy_plain = np.sqrt(log.states.pose_cov[i, 1, 1]), np.sqrt(plain.pose_cov[i, 1, 1])
    # along the corridor the scans add nothing: x stays as uncertain as with wheels and IMU alone
    assert sx_scan > 0.9 * sx_plain, (sx_scan, sx_plain)
    # across it and in heading they help
    syaw_scan, syaw_plain = np.sqrt(log.states.pose_cov[i, 5, 5]), np.sqrt(plain.pose_cov[i, 5, 5])
    # (measured: y 0.18 vs 0.30 m, yaw 0.014 vs 0.023 rad at 30 s; the 1 mrad per-match yaw floor limits it)
    assert sy_scan < 0.8 * sy_plain and syaw_scan < 0.8 * syaw_plain, (sy_scan, sy_plain, syaw_scan, syaw_plain)
    m = evaluate_states(log.states, truth)
    mp = evaluate_states(plain, truth)
    # no worse than wheels + IMU alone (whose own corridor NEES is 6.2: the turn-around is hard for both)
    assert np.nanmean(m.series["nees"]) < np.nanmean(mp.series["nees"]), "scan factors made it overconfident"
    assert m.ate.rmse < mp.ate.rmse


def test_corridor_smoothed_not_worse_than_online(corridor_runs):
    """Regression (branch corridor-fix): with a 1 mrad yaw floor on every degenerate corridor match the scan
    chain was weaker in heading than the gyro, so the final smoothed trajectory took the gyro's noise
    (+0.6 deg of heading in the first 20 s) and came out a rigidly rotated copy of the truth: smoothed ATE
    0.258 m against 0.206 m online. Measured after the fix: online 0.048 m, smoothed 0.045 m."""
    _, truth, logs = corridor_runs
    log = logs["scan"]
    online, smoothed = evaluate_states(log.states, truth), evaluate_states(log.smoothed, truth)
    assert smoothed.ate.rmse <= online.ate.rmse, (smoothed.ate.rmse, online.ate.rmse)
    assert smoothed.ate.rmse < 0.1, smoothed.ate.rmse
