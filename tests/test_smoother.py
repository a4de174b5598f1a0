"""The GTSAM smoother on fixed scenarios: bias recovery, consistency, solver agreement, dropout, real data."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path

from graphfuse import registry
from graphfuse.faults import apply_faults
from graphfuse.io.bag import read_bag
from graphfuse.metrics import (chi2_band, evaluate_states, nees_over_runs, truth_from_recording)
from graphfuse.sim import load_scenario, simulate

BIAS_FREE = {"sensors": {"imu": {"gyro_bias": [0.0, 0.0, 0.0]}}}


def run(name, rec, **options):
    est = registry.get(name)
    return registry.run_estimator(name, rec, est.load_config(None, **options))


@pytest.fixture(scope="module")
def sts():
    return simulate(load_scenario(scenario_path("straight_turn_straight")))


@pytest.fixture(scope="module")
def sts_logs(sts):
    return {name: run(name, sts) for name in ("smoother", "smoother-fixed-lag", "smoother-batch", "ekf")}


def test_gyro_bias_recovered_within_3_sigma(sts_logs):
    s = sts_logs["smoother"].states
    bz, sz = s.bias[-1, 5], np.sqrt(s.bias_cov[-1, 5, 5])
    assert sz < 0.003, f"gyro-z bias sigma {sz:.4f} rad/s"
    assert abs(bz - 0.01) < 3 * sz, f"gyro-z bias {bz:.4f} +- {sz:.4f}, truth 0.01"
    # during the first, stationary seconds the bias is not yet known: its sigma must shrink over the run
    assert np.sqrt(s.bias_cov[0, 5, 5]) > 5 * sz


def test_heading_after_turn_beats_the_plain_ekf(sts, sts_logs):
    truth = truth_from_recording(sts.split_truth()[1])
    err = {}
    for name in ("smoother", "ekf"):
        m = evaluate_states(sts_logs[name].states, truth)
        err[name] = abs(m.heading.final)
    assert err["smoother"] < err["ekf"], err
    assert err["smoother"] < 0.05


def test_online_nees_in_band_over_20_seeds():
    """Bias-free nominal data, 20 seeds. While the rover is parked at the origin (first 5 s) estimate and truth
    both sit exactly on the prior, so the error is identically zero: those steps carry no consistency
    information and are left out. Over the drive the 20-run average NEES must lie in its 95% band on average
    and on most steps, and must never be above it (overconfidence is the failure that matters)."""
    sc = load_scenario(scenario_path("straight_turn_straight"), overrides=BIAS_FREE)
    series, t = [], None
    for seed in range(20):
        rec = simulate(sc, seed=seed)
        log = run("smoother", rec)
        m = evaluate_states(log.states, truth_from_recording(rec.split_truth()[1]))
        series.append(m.series["nees"])
        t = (m.series["t"] - m.series["t"][0]) / 1e9
    n = min(len(s) for s in series)
    driving = t[:n] > 5.5
    runs = nees_over_runs([s[:n][driving] for s in series], dof=3)
    lo, hi = runs.band
    assert (lo, hi) == pytest.approx(chi2_band(3, 20))
    assert lo < runs.mean < hi, f"mean NEES {runs.mean:.2f} outside the 20-run band [{lo:.2f}, {hi:.2f}]"
    assert runs.fraction_in_band > 0.7, f"only {runs.fraction_in_band:.2f} of steps in band"
    assert np.nanmax(runs.mean_nees) < hi, "the smoother is overconfident somewhere on the drive"


def test_fixed_lag_and_isam2_agree_on_the_last_keyframe(sts_logs):
    a, b = sts_logs["smoother"].states, sts_logs["smoother-fixed-lag"].states
    assert np.array_equal(a.t, b.t)
    sig = np.sqrt(np.diag(a.pose_cov[-1]))
    diff = np.abs(a.pose[-1] - b.pose[-1])
    for i in (0, 1, 5):
        assert diff[i] < sig[i], f"component {i}: |diff| {diff[i]:.4f} vs sigma {sig[i]:.4f}"


def test_batch_and_isam2_agree_on_the_smoothed_trajectory(sts_logs):
    a, b = sts_logs["smoother"].smoothed, sts_logs["smoother-batch"].smoothed
    assert np.array_equal(a.t, b.t)
    sig = np.sqrt(np.diagonal(b.pose_cov, axis1=1, axis2=2))
    d = np.abs(a.pose - b.pose)
    for i in (0, 1, 5):
        assert np.max(d[:, i] / sig[:, i]) < 0.5, f"component {i}: max |diff|/sigma {np.max(d[:, i] / sig[:, i]):.2f}"
    np.testing.assert_allclose(a.bias[-1, 5], b.bias[-1, 5], atol=0.5 * np.sqrt(b.bias_cov[-1, 5, 5]))


def test_imu_dropout_grows_sigma_and_recovers(sts):
    rec = apply_faults(sts, [{"kind": "dropout", "topic": "/imu/data", "start": 12.0, "end": 22.0}])
    log = run("smoother", rec)
    s = log.states
    t = (s.t - s.t[0]) / 1e9
    sig_yaw = np.sqrt(s.pose_cov[:, 5, 5])
    before, end_gap = (np.searchsorted(t, x) for x in (11.9, 21.9))
    assert sig_yaw[end_gap] > 1.5 * sig_yaw[before], (sig_yaw[before], sig_yaw[end_gap])
    msgs = " | ".join(log.diagnostics.message)
    assert "imu data missing" in msgs and "imu data back" in msgs, msgs
    # after the IMU returns the bias state is informed again: its sigma, grown over the gap, shrinks by the end
    # of the run (the straight after the gap carries little yaw-rate information; the final stop, with its
    # no-rotation factor, a lot: measured 0.837 mrad/s before the gap, 0.895 at its end, 0.858 at the end)
    sb = np.sqrt(s.bias_cov[:, 5, 5])
    assert sb[end_gap] > sb[before]
    assert sb[-1] < sb[end_gap]
    m = evaluate_states(s, truth_from_recording(rec.split_truth()[1]))
    assert abs(m.heading.final) < 0.1


@pytest.mark.parametrize("fault", [
    {"kind": "imu-sign", "axis": "z"},
    {"kind": "time-offset", "topic": "/imu/data", "offset": 0.1},
    {"kind": "dropout", "topic": "/wheel/odom", "start": 10.0, "end": 15.0},
    {"kind": "covariance", "topic": "/imu/data", "mode": "zero"},
    {"kind": "wheel-slip", "start": 8.0, "end": 10.0},
])
def test_faults_never_break_the_solver(sts, fault):
    rec = apply_faults(sts, [fault], seed=1)
    log = run("smoother", rec)
    assert len(log.states) == 347
    assert np.all(np.isfinite(log.states.pose))


def test_time_offset_shows_up_in_the_wheel_innovations(sts, sts_logs):
    """A +100 ms IMU clock error is not absorbed: the wheel-vs-IMU yaw innovations during the turn grow."""
    off = run("smoother", apply_faults(sts, [{"kind": "time-offset", "topic": "/imu/data", "offset": 0.1}]))
    nominal = sts_logs["smoother"].innovations
    assert np.mean(off.innovations.nis) > 1.5 * np.mean(nominal.nis)


def test_runs_on_the_real_test2_bag(test2_bag, shared_data):
    """Real Jackal data: odometry and IMU topics are detected, the graph solves to the end, the online and
    smoothed trajectories are finite, and every keyframe has a positive-definite pose marginal."""
    rec = read_bag(test2_bag)
    log = run("smoother", rec)
    assert log.meta["odom_topic"] == "/jackal_velocity_controller/odom" and log.meta["imu_topic"] == "/imu/data"
    duration = (rec.end_ns - rec.start_ns) / 1e9
    assert len(log.states) == pytest.approx(duration * 10, abs=15)
    assert np.all(np.isfinite(log.states.pose)) and np.all(np.isfinite(log.smoothed.pose))
    assert np.all(np.linalg.eigvalsh(log.states.pose_cov[1:, :3, :3]) > 0)
    assert not any(lvl >= 2 for lvl in log.diagnostics.level)
    assert np.linalg.norm(log.states.pose[-1, :3] - PEER_TARGET) < PEER_TOLERANCE   # defaults: orientation fused


PEER_TARGET, PEER_TOLERANCE = np.array([1.0206, 3.4292, 0.7419]), 0.1383


def _deviation_from_peer(states, peer) -> float:
    """Largest 3D distance from robot_localization's own trajectory, the estimate interpolated at its stamps."""
    t, tp = states.t / 1e9, peer.t / 1e9
    m = (tp >= t[0]) & (tp <= t[-1])
    est = np.stack([np.interp(tp[m], t, states.pose[:, i]) for i in range(3)], axis=1)
    return float(np.max(np.linalg.norm(est - peer.position[m], axis=1)))


@pytest.mark.parametrize("name", ["smoother", "smoother-fixed-lag", "smoother-batch"])
def test_peer_yaml_on_test2_ends_within_the_peer_tolerance(test2_bag, shared_data, name):
    """The same measurements the EKF takes from robot_localization's own YAML (IMU roll/pitch/yaw, gyro,
    accelerometer; wheel vx vy vz vyaw): the last position is within the peer's 4-sigma tolerance of its target,
    and the whole trajectory stays near the real robot_localization's (measured: 0.075 m online, 0.100 m smoothed
    for iSAM2; the EKF's is 0.014 m)."""
    from graphfuse.io.tum import read_tum
    rl = shared_data / "robot_localization"
    rec = read_bag(test2_bag)
    log = registry.run_estimator(name, rec, registry.get(name).load_config(str(rl / "test_ekf_localization_node_bag2.yaml")))
    assert log.meta["resets"] == 0 and log.meta["orientation_factors"] > 500
    end = log.states.pose[-1, :3]
    assert np.linalg.norm(end - PEER_TARGET) < PEER_TOLERANCE, end
    peer = read_tum(rl / "test2_robot_localization_noetic.tum")
    assert _deviation_from_peer(log.states, peer) < 0.15
    assert _deviation_from_peer(log.smoothed, peer) < 0.15
    # the IMU driver's covariances (sigma 0.005 m/s^2) are far below what the data show: said, and not believed
    msgs = [m for lvl, m in zip(log.diagnostics.level, log.diagnostics.message) if lvl == 1]
    assert any("linear acceleration covariance in the messages" in m for m in msgs)


def _gyro_burst(rec, rate):
    bad = rec.copy()
    imu = bad["/imu/data"]
    t = (imu.stamp - imu.stamp[0]) / 1e9
    burst = (t > 12.0) & (t < 12.05)                       # during the first straight
    imu.data["angular_velocity"] = imu["angular_velocity"].copy()
    imu.data["angular_velocity"][burst] = [0.0, 0.0, rate]
    return bad


def test_impossible_gyro_burst_ends_finite_with_a_failure_diagnostic(sts):
    """A 30 rad/s gyro burst for 50 ms while the wheels drive straight (1.5 rad that never happened; below the
    35 rad/s full scale, so the input check lets it through): the step gate keeps it out of the graph (ERROR
    'step'); with the gate off the graph takes it in, a failure test trips and the smoother resets from the last
    good keyframe. Either way the run ends finite and near the nominal answer. At 1000 rad/s the samples do not
    even reach the graph: beyond the physical limit, dropped and named."""
    nominal = run("smoother", sts).states.pose[-1, :2]
    beyond = run("smoother", _gyro_burst(sts, 1000.0))
    assert any("angular_velocity beyond the physical limit" in m for m in beyond.diagnostics.message)
    bad = _gyro_burst(sts, 30.0)
    gated = run("smoother", bad)
    errs = [m for lvl, m in zip(gated.diagnostics.level, gated.diagnostics.message) if lvl == 2]
    assert any("failure test 'step'" in m for m in errs), errs
    assert gated.meta["imu_steps_rejected"] >= 1
    assert np.all(np.isfinite(gated.states.pose)) and np.all(np.isfinite(gated.smoothed.pose))
    assert np.linalg.norm(gated.states.pose[-1, :2] - nominal) < 0.5
    ungated = run("smoother", bad, **{"failure.step_gate": 0.0})
    assert ungated.meta["resets"] >= 1, ungated.meta["failures"]
    errs = [m for lvl, m in zip(ungated.diagnostics.level, ungated.diagnostics.message) if lvl == 2]
    assert any("failure test" in m and "reset 1" in m for m in errs), errs
    assert np.all(np.isfinite(ungated.states.pose)) and np.all(np.isfinite(ungated.smoothed.pose))
    assert np.linalg.norm(ungated.states.pose[-1, :2] - nominal) < 2.0


def test_impossible_gyro_burst_is_kept_out_of_the_batch_and_out_of_the_time_offset(sts):
    """The same 30 rad/s burst: the batch smoother's step gate keeps it out too (on the rotation: batch predicts
    from dead reckoning; it ended 34.6 m off without a word before), and smoother+td takes no time offset from
    that interval (its twist change made td +80.0 +- 0.1 ms on the +100 ms bag before)."""
    bad = _gyro_burst(sts, 30.0)
    clean = run("smoother-batch", sts)
    assert not [m for lvl, m in zip(clean.diagnostics.level, clean.diagnostics.message) if lvl == 2]
    batch = run("smoother-batch", bad)
    errs = [m for lvl, m in zip(batch.diagnostics.level, batch.diagnostics.message) if lvl == 2]
    assert any("failure test 'step'" in m for m in errs), errs
    assert np.linalg.norm(batch.states.pose[-1, :2] - clean.states.pose[-1, :2]) < 0.5
    late = apply_faults(bad, ["time-offset imu=+0.100"])
    for name in ("smoother+td", "smoother-batch"):
        to = run(name, late, **({"time_offset.enabled": True} if name == "smoother-batch" else {})).meta["time_offset"]
        assert abs(to["final_s"] - 0.1) < 4 * to["sigma_s"] and to["sigma_s"] > 1e-3, (name, to)


def test_wrong_imu_mount_is_reset_not_silent(sts):
    """An IMU mount rotated 90 degrees about x that the static TF does not say: gravity appears horizontal. The
    accelerometer-bias or speed test trips (ERROR, reset counted); nothing non-finite is logged."""
    bad = sts.copy()
    imu = bad["/imu/data"]
    for key in ("angular_velocity", "linear_acceleration"):     # rotate the readings by 90 deg about x
        v = imu[key].copy()
        imu.data[key] = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)
    log = run("smoother", bad)
    assert log.meta["resets"] >= 1 or log.meta["imu_steps_rejected"] >= 1
    errs = [m for lvl, m in zip(log.diagnostics.level, log.diagnostics.message) if lvl == 2]
    assert any("failure test" in m for m in errs)
    assert np.all(np.isfinite(log.states.pose)) and np.all(np.isfinite(log.smoothed.pose))


def test_imu_sign_flip_is_caught_and_the_imu_dropped(sts):
    """The IMU z axis negated (gyro z, accel z): gravity at rest points down in the base frame (ERROR), the graph
    cannot explain the accelerometer (accel-bias resets), and after `failure.max_consecutive_resets` on
    consecutive keyframes the IMU is no longer fused: the wheels carry a finite, sane estimate."""
    bad = apply_faults(sts, [{"kind": "imu-sign", "axis": "z"}])
    log = run("smoother", bad)
    errs = [m for lvl, m in zip(log.diagnostics.level, log.diagnostics.message) if lvl == 2]
    assert any("gravity at rest points 180 deg" in m for m in errs), errs[:3]
    assert any("the IMU is not fused from" in m for m in errs)
    assert log.meta["resets"] == 5 and log.meta["imu_disabled_at"] is not None
    assert np.all(np.isfinite(log.states.pose)) and np.all(np.isfinite(log.smoothed.pose))
    truth = truth_from_recording(sts.split_truth()[1])
    assert evaluate_states(log.states, truth).ate.rmse < 0.5
    # batch solves once at the end: it cannot reset, but it must not be silent either
    batch = run("smoother-batch", bad)
    errs = [m for lvl, m in zip(batch.diagnostics.level, batch.diagnostics.message) if lvl == 2]
    assert any("the batch solution fails test" in m for m in errs), errs
    assert batch.meta["batch_keyframes_failing"] > 0


def test_same_input_same_estimate_bytes(sts, tmp_path):
    """Run timings live in meta["timing"], which the saved log leaves out: two runs save identical files."""
    a, b = run("smoother", sts), run("smoother", sts)
    assert a.meta["timing"]["gtsam_s"] > 0
    a.save(tmp_path / "a.npz")
    b.save(tmp_path / "b.npz")
    assert (tmp_path / "a.npz").read_bytes() == (tmp_path / "b.npz").read_bytes()


def test_test2_with_10hz_odometry_still_ends_within_the_peer_tolerance(test2_bag, shared_data):
    """The peer YAML's sensor_timeout (0.1 s) is one filter period, not a gap: with the odometry decimated to
    10 Hz a per-message gap of 0.1 s would drop half the wheel intervals (measured 0.156 m from the target);
    gaps count from 2.5 message periods instead, and the end stays within 0.1383 m (measured 0.041 m)."""
    rec = read_bag(test2_bag)
    odom = rec["/jackal_velocity_controller/odom"]
    rec.topics[odom.name] = odom.select(np.arange(len(odom)) % 5 == 0)
    cfg = registry.get("smoother").load_config(str(shared_data / "robot_localization" /
                                                   "test_ekf_localization_node_bag2.yaml"))
    log = registry.run_estimator("smoother", rec, cfg)
    assert any("gaps are counted from 0.250 s" in n for n in log.meta["notes"])
    assert np.linalg.norm(log.states.pose[-1, :3] - PEER_TARGET) < PEER_TOLERANCE
