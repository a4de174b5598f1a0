"""Guarded estimators (the sensor-health monitor on) against the plain ones, on simulated faults.

The monitor's decisions appear as diagnostics and in meta["health"]; a quarantined sensor is not fused; the
guarded estimator on nominal data is the plain one, number for number; streaming gives the batch log."""
from __future__ import annotations

import numpy as np
import pytest

from baselines.ekf import EKF_BIAS, EKF_BIAS_GUARDED
from graphfuse import registry
from graphfuse.faults import apply_faults
from graphfuse.metrics.evaluation import evaluate
from graphfuse.streaming import stream_recording


def ate(log, rec):
    return evaluate(log, rec.split_truth()[1]).online.ate.rmse


def run(est, rec, **options):
    return registry.run_estimator(est, rec, est.load_config(None, **options))


def health_events(log):
    h = log.meta["health"]
    return [((e["t_ns"] - h["t_start_ns"]) * 1e-9, e["action"], e["sensor"], e["test"]) for e in h["events"]]


@pytest.fixture(scope="module")
def sts():
    from tests.conftest import _simulated
    return _simulated("straight_turn_straight", None)


def test_guarded_ekf_on_nominal_data_is_the_plain_ekf(sts):
    plain, guarded = run(EKF_BIAS, sts.copy()), run(EKF_BIAS_GUARDED, sts.copy())
    assert health_events(guarded) == []
    assert np.array_equal(plain.states.pose, guarded.states.pose)
    assert np.array_equal(plain.states.pose_cov, guarded.states.pose_cov)
    assert "health" not in plain.meta


def test_guarded_ekf_quarantines_a_sign_flipped_imu_and_keeps_its_accuracy(sts):
    rec = apply_faults(sts.copy(), ["imu-sign z"])
    nominal = ate(run(EKF_BIAS, sts.copy()), sts)
    plain, guarded = run(EKF_BIAS, rec.copy()), run(EKF_BIAS_GUARDED, rec.copy())
    assert ate(plain, rec) > 10 * nominal                  # the fault is real: the plain filter is metres off
    assert ate(guarded, rec) < 2 * nominal
    ev = health_events(guarded)
    assert ev[0][1:] == ("quarantine", "/imu/data", "gravity") and ev[0][0] <= 2.0
    assert all(e[2] == "/imu/data" for e in ev)            # the wheels are never blamed
    said = [m for m in guarded.diagnostics.message if m.startswith("health:")]
    assert said and "quarantined" in said[0] and "not fused" in said[0]
    # not one IMU innovation was fused after the quarantine
    inn = guarded.innovations
    imu = np.array([s == "/imu/data" for s in inn.sensor])
    after = inn.t >= guarded.meta["health"]["events"][0]["t_ns"]
    assert imu[after].any() and not inn.accepted[imu & after].any()


def test_dropout_quarantine_and_readmission_at_the_right_times(sts):
    rec = apply_faults(sts.copy(), ["dropout imu=12:22"])
    log = run(EKF_BIAS_GUARDED, rec)
    cfg = log.meta["health"]["config"]
    t0 = (log.meta["health"]["t_start_ns"] - rec.start_ns) * 1e-9      # the monitor's clock: its first message
    ev = [(t + t0, a, s, k) for t, a, s, k in health_events(log)]
    assert [e[1:] for e in ev] == [("quarantine", "/imu/data", "stale"), ("readmit", "/imu/data", "all")]
    assert 12.0 + cfg["stale_s"] <= ev[0][0] <= 12.0 + cfg["stale_s"] + 0.5
    assert 22.0 + cfg["readmit_s"] <= ev[1][0] <= 22.0 + cfg["readmit_s"] + 0.6


def test_streaming_guarded_ekf_gives_the_batch_log(sts):
    from tests.test_streaming import assert_same_log
    rec = apply_faults(sts.copy(), ["imu-sign z"])
    cfg = EKF_BIAS_GUARDED.load_config(None)
    batch = registry.run_estimator(EKF_BIAS_GUARDED, rec.copy(), cfg)
    est = registry.stream_estimator(EKF_BIAS_GUARDED, rec.copy(), cfg)
    inputs, _ = rec.split_truth()
    assert_same_log(batch, stream_recording(est, inputs, 50_000_000, started=True)[0])


def test_guard_options_are_validated_and_switch_the_monitor_on():
    cfg = EKF_BIAS.load_config(None, **{"guard.enabled": "true", "guard.window_s": "3"})
    assert cfg.guard.enabled and cfg.guard.window_s == 3.0
    assert not EKF_BIAS.load_config(None).guard.enabled and EKF_BIAS_GUARDED.load_config(None).guard.enabled
    from graphfuse.errors import GraphfuseError
    with pytest.raises(GraphfuseError, match="guard.window"):
        EKF_BIAS.load_config(None, **{"guard.window": 3})


def test_guarded_smoother_drops_the_quarantined_imu_and_says_so(sts):
    from graphfuse.smoother import GUARDED, SMOOTHER
    nominal = run(GUARDED, sts.copy())
    assert health_events(nominal) == []
    assert np.array_equal(nominal.states.pose, run(SMOOTHER, sts.copy()).states.pose)
    rec = apply_faults(sts.copy(), ["imu-sign z"])
    log = run(GUARDED, rec)
    ev = health_events(log)
    assert ev[0][1:] == ("quarantine", "/imu/data", "gravity") and ev[0][0] <= 2.0
    assert ate(log, rec) < 2 * ate(nominal, sts)
    msgs = list(log.diagnostics.message)
    assert any(m.startswith("imu data quarantined by the health monitor") for m in msgs)
    assert not any(m.startswith("failure test") for m in msgs)      # no reset: the bad IMU never entered


def test_guarded_smoother_dropout_readmission_and_streaming(sts):
    from graphfuse.smoother import GUARDED
    from tests.test_streaming import assert_same_log
    rec = apply_faults(sts.copy(), ["dropout imu=12:22"])
    # the IMU densities configured: the streamed smoother is then the batch one bitwise (smoother/streaming.py)
    cfg = GUARDED.load_config(None, **{"imu.gyro_noise_density": 0.002, "imu.accel_noise_density": 0.02})
    batch = registry.run_estimator(GUARDED, rec.copy(), cfg)
    t0 = (batch.meta["health"]["t_start_ns"] - rec.start_ns) * 1e-9
    imu = [(t + t0, a, k) for t, a, s, k in health_events(batch) if s == "/imu/data"]
    assert [e[1:] for e in imu] == [("quarantine", "stale"), ("readmit", "all")]
    assert 12.5 <= imu[0][0] <= 13.1 and 24.0 <= imu[1][0] <= 24.7
    est = registry.stream_estimator(GUARDED, rec.copy(), cfg)
    inputs, _ = rec.split_truth()
    assert_same_log(batch, stream_recording(est, inputs, 50_000_000, started=True)[0])


def test_guarded_scan_smoother_feeds_the_scan_as_a_third_yaw_rate_and_raises_nothing_on_nominal_loop():
    """smoother-scan with the monitor on, nominal loop: the laser is a monitored sensor (its scan-match yaw
    rates are the sign test's third witness), and nothing is quarantined or alarmed; the estimate is the
    unguarded one, number for number."""
    from tests.conftest import _simulated
    rec = _simulated("loop", None)
    est = registry.get("smoother-scan")
    plain, guarded = run(est, rec.copy()), run(est, rec.copy(), **{"guard.enabled": True})
    roles = {n: s["role"] for n, s in guarded.meta["health"]["sensors"].items()}
    assert "scan" in roles.values(), roles
    assert health_events(guarded) == []
    assert np.array_equal(plain.states.pose, guarded.states.pose)
