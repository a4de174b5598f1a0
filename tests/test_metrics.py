"""Evaluation maths on synthetic trajectories whose answers are known analytically."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from graphfuse import metrics as M
from graphfuse.estimate_log import (DiagnosticRecorder, EstimateLog, InnovationRecorder, StateTable)
from graphfuse.io.tum import read_tum, write_odometry_tum, write_states_tum
from graphfuse.recording import Recording, Topic
from graphfuse.transforms import quat_from_rpy, wrap_angle

NS = 1_000_000_000
DT = 0.02


# ------------------------------------------------------------------ synthetic drive
def drive(duration=60.0, dt=DT, v=1.0, lag=0.0):
    """A planar drive at speed v with a smooth, non-periodic yaw-rate profile; integrated exactly enough on a
    fine grid. `lag` delays the whole motion (pose and rates at t are those of t - lag)."""
    t = np.arange(0.0, duration + 1e-9, dt)
    fine = np.arange(-2.0, duration + 2.0, 1e-3)

    def rate(s):
        return 0.35 * np.sin(0.31 * s) + 0.2 * np.sin(0.83 * s + 1.0) + 0.1 * np.sin(1.7 * s + 0.3)

    yaw_f = np.cumsum(rate(fine)) * 1e-3
    x_f = np.cumsum(v * np.cos(yaw_f)) * 1e-3
    y_f = np.cumsum(v * np.sin(yaw_f)) * 1e-3
    s = t - lag
    pose = np.zeros((len(t), 6))
    pose[:, 0], pose[:, 1] = np.interp(s, fine, x_f), np.interp(s, fine, y_f)
    pose[:, 5] = wrap_angle(np.interp(s, fine, yaw_f))
    twist = np.zeros((len(t), 6))
    twist[:, 0], twist[:, 5] = v, rate(s)
    return (np.round(t * NS).astype(np.int64)), pose, twist


def truth_recording(t, pose, twist, gyro_bias=None):
    q = quat_from_rpy(pose[:, 3], pose[:, 4], pose[:, 5])
    n = len(t)
    odom = Topic("/ground_truth/odom", "nav_msgs/msg/Odometry", t, t, np.array(["map"] * n),
                 {"child_frame_id": np.array(["base_link"] * n), "position": pose[:, :3].copy(), "orientation": q,
                  "pose_covariance": np.zeros((n, 6, 6)), "linear": twist[:, :3].copy(),
                  "angular": twist[:, 3:].copy(), "twist_covariance": np.zeros((n, 6, 6))})
    topics = {odom.name: odom}
    if gyro_bias is not None:
        tb, vb = gyro_bias
        topics["/ground_truth/gyro_bias"] = Topic("/ground_truth/gyro_bias", "geometry_msgs/msg/Vector3Stamped",
                                                  tb, tb, np.array(["imu_link"] * len(tb)), {"vector": vb})
    return Recording(topics)


def states(t, pose, cov, twist=None, bias=None, bias_cov=None):
    n = len(t)
    nan6, nan66 = np.full((n, 6), np.nan), np.full((n, 6, 6), np.nan)
    return StateTable(np.asarray(t, np.int64), np.asarray(pose, float), np.asarray(cov, float),
                      nan6 if twist is None else twist, nan66, nan6 if bias is None else bias,
                      nan66 if bias_cov is None else bias_cov)


def log_of(st, innovations=None, smoothed=None):
    inn = innovations or InnovationRecorder()
    return EstimateLog("test", "map", "base_link", st, inn.build(), DiagnosticRecorder().build(), smoothed)


def diag_cov(n, sig=(0.1, 0.1, 0.01, 0.01, 0.01, 0.05)):
    return np.repeat(np.diag(np.square(sig))[None], n, axis=0)


def random_xyyaw_covs(rng, n):
    """Time-varying full 6x6 covariances with a correlated (x, y, yaw) block."""
    cov = diag_cov(n, (0.1, 0.1, 0.01, 0.01, 0.01, 0.05))
    A = rng.normal(size=(n, 3, 3)) * np.array([0.2, 0.2, 0.05])[:, None]
    block = A @ np.transpose(A, (0, 2, 1)) + np.diag([0.01, 0.01, 0.001])
    idx = np.ix_(range(n), [0, 1, 5], [0, 1, 5])
    cov[idx] = block
    return cov


def draw_errors(rng, cov):
    L = np.linalg.cholesky(cov)
    return np.einsum("nab,nb->na", L, rng.normal(size=(len(cov), 6)))


# ------------------------------------------------------------------ association
def test_interpolation_never_extrapolates_and_counts_drops():
    te = np.array([1, 2, 3, 4, 5, 8, 9, 10]) * NS          # 3 s gap between 5 and 8
    pose = np.zeros((len(te), 6))
    pose[:, 0] = te / NS * 2.0                               # x = 2 t: linear, exactly interpolable
    pose[:, 5] = [3.0, 3.1, -3.1, -3.0, 0, 0, 0, 0]          # crosses +-pi between 2 s and 3 s
    st = states(te, pose, diag_cov(len(te)))
    tq = np.arange(0, 12.01, 0.25)
    a = M.associate(st, np.round(tq * NS).astype(np.int64), max_gap_s=1.5)
    used = a.t / NS
    assert used.min() >= 1.0 and used.max() <= 10.0           # never outside the estimate span
    assert not np.any((used > 5.0) & (used < 8.0))            # never across the long gap
    assert a.n_outside == 4 + 8                               # 0..0.75 and 10.25..12
    assert a.n_gap == 11                                      # 5.25 .. 7.75
    assert a.n_used + a.n_outside + a.n_gap == a.n_truth
    np.testing.assert_allclose(a.est["pose"][:, 0], 2.0 * used, atol=1e-12)
    mid = np.flatnonzero(np.isclose(used, 2.5))[0]
    assert abs(abs(a.est["pose"][mid, 5]) - math.pi) < 1e-9   # on the circle: near pi, not the linear 0


def test_single_state_is_used_only_at_its_own_stamp():
    st = states([5 * NS], np.zeros((1, 6)), diag_cov(1))
    a = M.associate(st, np.array([4, 5, 6]) * NS)
    assert a.n_used == 1 and a.t[0] == 5 * NS and a.n_outside == 2


# ------------------------------------------------------------------ ATE / alignment / RPE
def test_constant_offset_gives_that_ate_and_zero_rpe():
    t, pose, tw = drive(30.0)
    est = pose.copy()
    est[:, 0] += 0.3
    est[:, 1] += 0.4
    m = M.evaluate(log_of(states(t, est, diag_cov(len(t)))), truth_recording(t, pose, tw))
    assert m.online.ate.rmse == pytest.approx(0.5, abs=1e-12)
    assert m.online.ate.max == pytest.approx(0.5, abs=1e-12)
    assert m.online.ate_se2.rmse < 1e-9                       # a pure translation is aligned away
    assert m.online.rpe.n_pairs >= 25 and m.online.rpe.trans_rmse < 1e-9


def test_se2_alignment_removes_a_known_rigid_transform_exactly():
    t, pose, _ = drive(40.0)
    theta, tx, ty = 0.7, 3.0, -2.0
    # estimate = T^-1 * truth, so the alignment estimate -> truth must be T = (theta, tx, ty)
    c, s = math.cos(-theta), math.sin(-theta)
    px, py = pose[:, 0] - tx, pose[:, 1] - ty
    est = pose.copy()
    est[:, 0], est[:, 1] = c * px - s * py, s * px + c * py
    est[:, 5] = wrap_angle(pose[:, 5] - theta)
    al = M.align_se2(est, pose)
    assert (al.theta, al.tx, al.ty) == pytest.approx((theta, tx, ty), abs=1e-9)
    aligned = al.apply(est)
    assert M.ate(est, pose).rmse > 1.0
    assert M.ate(est, pose, al).rmse < 1e-9
    np.testing.assert_allclose(wrap_angle(aligned[:, 5] - pose[:, 5]), 0.0, atol=1e-9)


def test_alignment_cannot_mirror():
    t, pose, _ = drive(40.0)
    mirrored = pose.copy()
    mirrored[:, 1] *= -1.0                                    # reflection y -> -y: no rotation maps it back
    mirrored[:, 5] *= -1.0
    al = M.align_se2(mirrored, pose)
    c, s = math.cos(al.theta), math.sin(al.theta)
    assert np.linalg.det(np.array([[c, -s], [s, c]])) == pytest.approx(1.0)
    spread = np.sqrt(np.mean(np.sum((pose[:, :2] - pose[:, :2].mean(0)) ** 2, axis=1)))
    assert M.ate(mirrored, pose, al).rmse > 0.2 * spread


def test_rpe_of_a_scaled_trajectory_is_the_scale_error_per_segment():
    t, pose, _ = drive(30.0)
    est = pose.copy()
    est[:, :2] *= 1.05                                        # 5 % odometry scale error
    r = M.rpe(est, pose, delta_m=1.0)
    seg = np.array([np.linalg.norm(pose[j, :2] - pose[i, :2]) for i, j in M.distance_pairs(pose[:, :3], 1.0)])
    assert r.trans_rmse == pytest.approx(0.05 * np.sqrt(np.mean(seg ** 2)), rel=1e-9)
    assert r.rot_rmse < 1e-12


# ------------------------------------------------------------------ NEES / coverage
def _filter_run(rng, shrink=1.0, duration=40.0):
    t, pose, tw = drive(duration)
    cov = random_xyyaw_covs(rng, len(t))
    est = pose + draw_errors(rng, cov)
    return t, pose, tw, est, cov / shrink


def test_honest_filter_is_consistent_and_covers_68_95_997():
    rng = np.random.default_rng(6)
    t, pose, tw, est, cov = _filter_run(rng)
    m = M.evaluate(log_of(states(t, est, cov)), truth_recording(t, pose, tw)).online
    assert m.nees.n == len(t) and m.nees.mean_in_band
    assert m.nees.band_mean[0] < 3.0 < m.nees.band_mean[1]
    assert m.nees.fraction_in_band == pytest.approx(0.95, abs=0.02)
    for comp in (m.coverage.x, m.coverage.y, m.coverage.yaw, m.coverage.mahalanobis):
        assert comp[1] == pytest.approx(0.6827, abs=0.035)
        assert comp[2] == pytest.approx(0.9545, abs=0.015)
        assert comp[3] == pytest.approx(0.9973, abs=0.006)


def test_overconfident_filter_falls_outside_the_band():
    rng = np.random.default_rng(6)
    t, pose, tw, est, cov = _filter_run(rng, shrink=10.0)
    m = M.evaluate(log_of(states(t, est, cov)), truth_recording(t, pose, tw)).online
    assert not m.nees.mean_in_band and m.nees.mean > m.nees.band_mean[1]
    assert m.nees.mean == pytest.approx(30.0, rel=0.1)
    assert m.nees.fraction_in_band < 0.5 and m.nees.fraction_above > 0.5
    assert m.coverage.x[1] < 0.35 and m.coverage.mahalanobis[2] < 0.6


def test_nees_over_runs_band():
    rng = np.random.default_rng(61)
    n_runs, n = 25, 300
    honest, over = [], []
    for _ in range(n_runs):
        cov = random_xyyaw_covs(rng, n)[:, [0, 1, 5]][:, :, [0, 1, 5]]
        e = np.einsum("nab,nb->na", np.linalg.cholesky(cov), rng.normal(size=(n, 3)))
        honest.append(M.nees_values(e, cov))
        over.append(M.nees_values(e, cov / 10))
    h = M.nees_over_runs(honest, 3)
    assert h.band == pytest.approx(M.chi2_band(3, n_runs))
    assert h.fraction_in_band == pytest.approx(0.95, abs=0.03)
    assert M.nees_over_runs(over, 3).fraction_in_band < 0.01


def test_chi2_band_values():
    lo, hi = M.chi2_band(3, 1)
    assert (lo, hi) == pytest.approx((0.2158, 9.3484), abs=1e-4)
    lo, hi = M.chi2_band(3, 100)
    assert lo < 3.0 < hi and hi - lo < 1.0


# ------------------------------------------------------------------ heading, turn lag
def test_heading_error_final_and_over_time():
    t, pose, tw = drive(20.0)
    est = pose.copy()
    drift = 0.01 * t / NS                                     # 0.01 rad/s heading drift
    est[:, 5] = wrap_angle(pose[:, 5] + drift)
    m = M.evaluate(log_of(states(t, est, diag_cov(len(t)))), truth_recording(t, pose, tw)).online
    assert m.heading.final == pytest.approx(0.2, abs=1e-9)
    assert m.heading.max_abs == pytest.approx(0.2, abs=1e-9)
    assert m.heading.final_sigma == pytest.approx(0.05)


@pytest.mark.parametrize("lag", [0.137, -0.05])
def test_turn_lag_of_a_delayed_yaw_signal(lag):
    t, pose, tw = drive(60.0)
    te, pe, twe = drive(60.0, lag=lag)
    st = states(te, pe, diag_cov(len(te)), twist=twe)
    res = M.turn_lag(st, M.truth_from_recording(truth_recording(t, pose, tw)), M.EvaluationOptions())
    assert res.dt_s == pytest.approx(DT)
    assert res.lag_s == pytest.approx(lag, abs=0.2 * DT)     # within a fifth of a sample
    assert res.peak_correlation > 0.99 and not res.at_boundary


def test_turn_lag_from_yaw_when_no_twist_is_estimated():
    t, pose, tw = drive(60.0)
    te, pe, _ = drive(60.0, lag=0.3)
    st = states(te, pe, diag_cov(len(te)))                    # twist NaN: differentiate the yaw
    res = M.turn_lag(st, M.truth_from_recording(truth_recording(t, pose, tw)), M.EvaluationOptions())
    assert res.lag_s == pytest.approx(0.3, abs=0.2 * DT)


# ------------------------------------------------------------------ NIS / innovations
def _innovations(rng, n=1500, bias=0.0, phi=0.0):
    rec = InnovationRecorder()
    S2 = np.array([[0.04, 0.01], [0.01, 0.09]])
    L2 = np.linalg.cholesky(S2)
    ar = 0.0
    for k in range(n):
        ar = phi * ar + math.sqrt(1 - phi ** 2) * rng.normal()
        rec.add(k * NS // 50, "/imu", ["wz"], [0.1 * ar + bias], [[0.01]], True)
        rec.add(k * NS // 50 + 1, "/wheel/odom", ["vx", "wz"], L2 @ rng.normal(size=2), S2, True)
    return rec


def test_nis_per_sensor_in_band_for_honest_innovations():
    rng = np.random.default_rng(7)
    st = states(np.array([0, 30 * NS]), np.zeros((2, 6)), diag_cov(2))
    t, pose, tw = drive(30.0)
    m = M.evaluate(log_of(st, _innovations(rng)), truth_recording(t, pose, tw))
    for sensor, dim in (("/imu", 1), ("/wheel/odom", 2)):
        nis = m.nis[sensor]
        assert set(nis.by_dim) == {dim}
        assert nis.by_dim[dim].mean_in_band
        assert nis.fraction_in_band == pytest.approx(0.95, abs=0.02)
    wz = m.innovations["/imu"]["wz"]
    assert wz.mean_in_band and abs(wz.std_normalized - 1.0) < 0.05
    assert wz.fraction_lags_outside <= 0.2
    assert set(m.innovations["/wheel/odom"]) == {"vx", "wz"}


def test_biased_and_correlated_innovations_are_flagged():
    rng = np.random.default_rng(8)
    st = states(np.array([0, 30 * NS]), np.zeros((2, 6)), diag_cov(2))
    t, pose, tw = drive(30.0)
    m = M.evaluate(log_of(st, _innovations(rng, bias=0.3, phi=0.8)), truth_recording(t, pose, tw))
    imu = m.nis["/imu"]
    assert not imu.by_dim[1].mean_in_band and imu.fraction_in_band < 0.5
    wz = m.innovations["/imu"]["wz"]
    assert not wz.mean_in_band and wz.mean == pytest.approx(0.3, abs=0.02)
    assert wz.autocorrelation[0] == pytest.approx(0.8, abs=0.05) and wz.fraction_lags_outside == 1.0


# ------------------------------------------------------------------ dropout, bias, transform age
def test_dropout_recovery_time():
    rng = np.random.default_rng(9)
    t, pose, tw = drive(60.0)
    ts = t / NS
    cov = diag_cov(len(t))
    err = draw_errors(rng, cov)
    # during the dropout [20, 30] s the error grows 10x and the filter does not know; it stays off 2.5 s more
    bad = (ts >= 20.0) & (ts < 32.5)
    err[bad] *= 10.0
    err[:, 2:5] = 0.0
    est = pose + err
    opts = M.EvaluationOptions(dropouts=[(20 * NS, 30 * NS)], recovery_hold_s=1.0)
    d = M.evaluate(log_of(states(t, est, cov)), truth_recording(t, pose, tw), opts).online.dropouts[0]
    assert d.recovered
    # the first sample at 32.5 s is nominal again; the band is the pre-dropout maximum
    assert 2.5 - 1e-9 <= d.recovery_s <= 2.5 + 0.25
    assert d.nees.peak > d.nees.threshold and d.position.peak > d.position.threshold


def test_dropout_that_never_recovers():
    t = np.arange(0, 40 * NS, NS // 10)
    v = np.where(t < 10 * NS, 1.0 + 0.01 * np.sin(t / NS), 5.0)
    r = M.recovery_time(t, v, 10 * NS, 20 * NS)
    assert r.recovered is False and math.isnan(r.recovery_s)


def test_bias_error_with_sigma():
    t, pose, tw = drive(20.0)
    n = len(t)
    true_b = np.tile([0.0, 0.0, 0.01], (n, 1))
    bias = np.zeros((n, 6))
    bias[:, 3:] = true_b + [0.0, 0.0, 0.001]
    bias_cov = np.repeat(np.diag([1e-4] * 3 + [0.002 ** 2] * 3)[None], n, axis=0)
    st = states(t, pose, diag_cov(n), bias=bias, bias_cov=bias_cov)
    m = M.evaluate(log_of(st), truth_recording(t, pose, tw, gyro_bias=(t[::10], true_b[::10]))).online
    g = m.gyro_bias
    assert g.final_error == pytest.approx([0, 0, 0.001], abs=1e-12)
    assert g.final_sigma == pytest.approx([0.002] * 3)
    assert g.final_z[2] == pytest.approx(0.5)
    assert g.nees.mean == pytest.approx(0.25)
    assert m.accel_bias is None and "accel_bias" in m.skipped


def test_transform_age():
    stamps = np.arange(0, 10 * NS, NS // 10)
    imu = Topic("/imu", "sensor_msgs/msg/Imu", stamps, stamps + NS // 100, np.array(["imu_link"] * len(stamps)), {})
    inputs = Recording({"/imu": imu})
    st_t = stamps + 3 * NS // 100                             # each estimate 30 ms after its newest input stamp
    age = M.transform_age(st_t, inputs)
    assert age.median == pytest.approx(0.03) and age.max == pytest.approx(0.03)
    assert age.per_topic["/imu"]["n"] == len(stamps)


# ------------------------------------------------------------------ record, smoothed, JSON
def test_metrics_record_is_strict_json_with_smoothed_keyed_separately():
    rng = np.random.default_rng(10)
    t, pose, tw, est, cov = _filter_run(rng, duration=10.0)
    sm = states(t, pose + 0.1 * (est - pose), cov)
    m = M.evaluate(log_of(states(t, est, cov), smoothed=sm), truth_recording(t, pose, tw))
    d = json.loads(m.to_json())
    assert d["smoothed"]["ate"]["rmse"] == pytest.approx(0.1 * d["online"]["ate"]["rmse"])
    assert d["online"]["gyro_bias"] is None                   # no bias state: null, with the reason
    assert "gyro_bias" in d["online"]["skipped"]
    assert d["online"]["turn_lag"]["dt_s"] == pytest.approx(DT)
    assert "series" not in d["online"]
    assert set(d) >= {"estimator", "online", "smoothed", "nis", "innovations", "transform_age", "options"}
    nan_rec = M.Rpe()
    assert json.loads(M.to_json(nan_rec))["trans_rmse"] is None
    with_series = json.loads(m.to_json(series=True))
    assert len(with_series["online"]["series"]["nees"]) == len(t)


# ------------------------------------------------------------------ TUM and the evo cross-check
def _se3_case(rng):
    t, pose, tw = drive(40.0, dt=0.05)
    pose[:, 2] = 0.2 * np.sin(t / NS * 0.5)                   # not flat: a real SE(3) case
    pose[:, 3] = 0.05 * np.sin(t / NS * 0.7)
    pose[:, 4] = 0.04 * np.cos(t / NS * 0.4)
    est = pose.copy()
    est[:, :3] += np.cumsum(rng.normal(0, 0.01, (len(t), 3)), axis=0)
    est[:, 3:] = wrap_angle(est[:, 3:] + np.cumsum(rng.normal(0, 0.002, (len(t), 3)), axis=0))
    return t, pose, tw, est


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(11)
    t, pose, tw, est = _se3_case(rng)
    t = t + 1_700_000_000 * NS + 123                          # large stamps stay exact to the nanosecond
    write_states_tum(tmp_path / "est.tum", states(t, est, diag_cov(len(t))))
    back = read_tum(tmp_path / "est.tum")
    assert np.array_equal(back.t, t)
    np.testing.assert_allclose(back.pose[:, :3], est[:, :3], atol=0)
    np.testing.assert_allclose(wrap_angle(back.pose[:, 3:] - est[:, 3:]), 0, atol=1e-12)
    rec = truth_recording(t, pose, tw)
    write_odometry_tum(tmp_path / "truth.tum", rec["/ground_truth/odom"])
    assert len(read_tum(tmp_path / "truth.tum")) == len(t)


@pytest.mark.parametrize("all_pairs", [False, True])
def test_ate_and_rpe_equal_evo(tmp_path, all_pairs):
    evo_metrics = pytest.importorskip("evo.core.metrics", reason="evo (test-only cross-check) not installed")
    from evo.tools import file_interface

    rng = np.random.default_rng(12)
    t, pose, tw, est = _se3_case(rng)
    write_states_tum(tmp_path / "est.tum", states(t, est, diag_cov(len(t))))
    write_odometry_tum(tmp_path / "truth.tum", truth_recording(t, pose, tw)["/ground_truth/odom"])
    ref = file_interface.read_tum_trajectory_file(str(tmp_path / "truth.tum"))
    tra = file_interface.read_tum_trajectory_file(str(tmp_path / "est.tum"))

    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    ape.process_data((ref, tra))
    kw = dict(delta=1.0, delta_unit=evo_metrics.Unit.meters, all_pairs=all_pairs, pairs_from_reference=True)
    rpe_t = evo_metrics.RPE(evo_metrics.PoseRelation.translation_part, **kw)
    rpe_t.process_data((ref, tra))
    rpe_r = evo_metrics.RPE(evo_metrics.PoseRelation.rotation_angle_rad, **kw)
    rpe_r.process_data((ref, tra))

    # ours, from the same files, through the full pipeline
    ours_est, ours_ref = read_tum(tmp_path / "est.tum"), read_tum(tmp_path / "truth.tum")
    m = M.evaluate(log_of(states(ours_est.t, ours_est.pose, diag_cov(len(ours_est)))),
                   truth_recording(ours_ref.t, ours_ref.pose, tw),
                   M.EvaluationOptions(rpe_delta_m=1.0, rpe_all_pairs=all_pairs)).online
    assert m.association.n_used == len(t)
    assert m.ate.rmse == pytest.approx(ape.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)
    assert m.rpe.n_pairs == len(rpe_t.error)
    assert m.rpe.trans_rmse == pytest.approx(rpe_t.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-9)
    assert m.rpe.rot_rmse == pytest.approx(rpe_r.get_statistic(evo_metrics.StatisticsType.rmse), rel=1e-6)


def test_smoothness_is_the_step_to_step_change_of_the_error():
    """Known by construction: a constant offset is perfectly smooth; white jitter of sigma per axis gives an RMS
    step of 2 sigma in the plane (each axis' step has variance 2 sigma^2) and sqrt(2) sigma in yaw; a steady drift
    of v m/s gives v * dt per state."""
    rng = np.random.default_rng(21)
    t, pose, _ = drive(60.0, dt=0.02)
    offset = pose.copy()
    offset[:, 0] += 0.3
    assert M.smoothness(t, offset, t, pose).step_rms_m == pytest.approx(0.0, abs=1e-12)
    jitter = pose.copy()
    jitter[:, :2] += rng.normal(0, 0.01, (len(t), 2))
    jitter[:, 5] = wrap_angle(jitter[:, 5] + rng.normal(0, 0.002, len(t)))
    s = M.smoothness(t, jitter, t, pose)
    assert s.step_rms_m == pytest.approx(2 * 0.01, rel=0.03)
    assert s.step_rms_yaw_rad == pytest.approx(math.sqrt(2) * 0.002, rel=0.03)
    assert s.rate_hz == pytest.approx(50.0) and s.n_steps == len(t) - 1
    drift = pose.copy()
    drift[:, 1] += 0.05 * (t - t[0]) / NS
    assert M.smoothness(t[::5], drift[::5], t, pose).step_rms_m == pytest.approx(0.05 * 0.1, rel=1e-6)


def test_nees_values_leave_only_unusable_covariances_nan():
    """e' P^-1 e for every finite, positive-definite P, however many unusable ones sit among them in the stack."""
    rng = np.random.default_rng(4)
    A = rng.normal(size=(257, 3, 3))
    P = A @ A.transpose(0, 2, 1) + 1e-3 * np.eye(3)
    e = rng.normal(size=(257, 3))
    bad = [0, 7, 8, 128, 200, 256]
    P[0] = np.diag([1.0, -1.0, 1.0])             # indefinite
    P[7] = 0.0                                    # singular
    P[8, 1, 1] = np.nan
    P[128] = -np.eye(3)
    P[200] = np.diag([1.0, 1.0, 0.0])
    e[256, 2] = np.inf
    eps = M.nees_values(e, P)
    assert list(np.flatnonzero(np.isnan(eps))) == bad
    good = np.setdiff1d(np.arange(257), bad)
    direct = np.array([e[k] @ np.linalg.inv(P[k]) @ e[k] for k in good])
    assert eps[good] == pytest.approx(direct, rel=1e-9)
