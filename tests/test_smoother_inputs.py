"""The smoother on any bag: topic detection, REP-145 violations handled (never integrated as if correct)."""
from __future__ import annotations

import numpy as np
import pytest

from graphfuse import registry
from graphfuse.errors import GraphfuseError
from graphfuse.smoother.inputs import detect_topics


def run(rec, **options):
    est = registry.get("smoother")
    return registry.run_estimator("smoother", rec, est.load_config(None, **options))


def messages(log):
    return " | ".join(log.diagnostics.message)


def test_topics_are_detected_and_ambiguity_is_an_error(simulated):
    rec = simulated("straight_turn_straight")
    odom, imu, notes = detect_topics(rec.split_truth()[0], "", "")
    assert (odom, imu) == ("/wheel/odom", "/imu/data") and len(notes) == 2
    inputs = rec.split_truth()[0]
    inputs.topics["/wheel/odom2"] = inputs["/wheel/odom"].copy()
    with pytest.raises(GraphfuseError, match="several nav_msgs/msg/Odometry topics"):
        detect_topics(inputs, "", "")
    assert detect_topics(inputs, "/wheel/odom2", "")[0] == "/wheel/odom2"
    with pytest.raises(GraphfuseError, match="'/nope' is not in the bag"):
        detect_topics(inputs, "/nope", "")


def test_gravity_removed_accelerometer_is_not_trusted(simulated):
    rec = simulated("straight_turn_straight")
    rec["/imu/data"].data["linear_acceleration"][:, 2] -= 9.81
    log = run(rec)
    assert "gravity seems removed" in messages(log)
    assert log.meta["imu_noise_density"][1] == 1e3          # accelerometer effectively switched off
    assert np.all(np.isfinite(log.states.pose))
    assert abs(log.states.pose[-1, 2]) < 1.0                # no 9.81 m/s^2 runaway in z


def test_zero_covariances_use_the_config_density(simulated):
    rec = simulated("straight_turn_straight")
    for k in ("angular_velocity_covariance", "linear_acceleration_covariance"):
        rec["/imu/data"].data[k][:] = 0.0
    log = run(rec, **{"imu.gyro_noise_density_default": 0.003})
    assert "covariance missing or zero" in messages(log)
    assert log.meta["imu_noise_density"][0] == 0.003


def test_orientation_only_imu_is_not_used(simulated):
    rec = simulated("straight_turn_straight")
    imu = rec["/imu/data"]
    imu.data["angular_velocity"][:] = 0.0
    imu.data["angular_velocity_covariance"][:, 0, 0] = -1.0
    imu.data["orientation_covariance"][:] = np.eye(3) * 1e-3
    log = run(rec)
    assert "IMU carries no angular velocity" in messages(log)
    assert log.meta["imu_noise_density"] is None
    assert np.all(np.isfinite(log.states.pose)) and len(log.states) == 347


def test_nan_and_backwards_stamps_are_reported_not_fatal(simulated):
    rec = simulated("straight_turn_straight")
    imu = rec["/imu/data"]
    imu.data["angular_velocity"][100] = np.nan
    imu.stamp[200], imu.stamp[201] = imu.stamp[201], imu.stamp[200]
    log = run(rec)
    text = messages(log)
    assert "1 messages dropped: NaN or infinite value (first: message" in text and "stamps going backwards" in text
    assert np.all(np.isfinite(log.states.pose))


def test_missing_imu_transform_is_an_error_naming_the_frame(simulated):
    rec = simulated("straight_turn_straight")
    del rec.topics["/tf_static"]
    with pytest.raises(GraphfuseError, match="imu_link"):
        run(rec)
    log = run(rec, static_tf=["0.1 0 0.2 1.5707963 0 0 base_link imu_link"])
    assert len(log.states) == 347


def _ate(log, rec):
    from graphfuse.metrics import evaluate_states, truth_from_recording
    return evaluate_states(log.states, truth_from_recording(rec.split_truth()[1])).ate.rmse


@pytest.mark.parametrize("name", ["smoother", "smoother-fixed-lag", "smoother-batch"])
def test_samples_beyond_physical_limits_are_dropped_and_named(simulated, name):
    """Two 1000 m/s^2 accelerometer spikes, one 1e30 gyro sample, one 1e30 m/s odometry speed: each message is
    dropped with a warning naming topic, message, field and value; the run matches the clean one (batch too,
    which has no online estimate to reset from). Before: 3.5e13 m, a gtsam traceback, 1.5e28 m."""
    from graphfuse.faults import outlier_spikes
    rec = simulated("straight_turn_straight")
    clean = _ate(registry.run_estimator(name, rec, registry.get(name).load_config(None)), rec)
    bad = outlier_spikes(rec, "/imu/data", 0.05, 1e3, seed=1, field="linear_acceleration", axis=0)
    imu, odom = bad["/imu/data"], bad["/wheel/odom"]
    imu.data["angular_velocity"] = imu["angular_velocity"].copy()
    imu.data["angular_velocity"][1500, 2] = 1e30
    odom.data["linear"] = odom["linear"].copy()
    odom.data["linear"][800, 0] = 1e30
    log = registry.run_estimator(name, bad, registry.get(name).load_config(None))
    text = messages(log)
    assert "2 messages with linear_acceleration beyond the physical limit 160 m/s^2 dropped" in text
    assert "angular_velocity beyond the physical limit 35 rad/s dropped (first: message 1500" in text
    assert "linear beyond the physical limit 10 m/s dropped (first: message 800" in text
    assert np.all(np.isfinite(log.states.pose)) and log.meta["resets"] == 0
    assert _ate(log, bad) < clean + 0.02


def test_non_psd_twist_covariance_is_set_aside_not_believed(simulated):
    """An off-diagonal vx-vy covariance of 1 (not a covariance: eigenvalue -1): the twist is fused with the
    default sigmas and a warning says which messages and why (before: 1.7 m ATE, silent)."""
    rec = simulated("straight_turn_straight")
    bad = rec.copy()
    c = bad["/wheel/odom"]["twist_covariance"].copy()
    c[:, 0, 1] = c[:, 1, 0] = 1.0
    bad["/wheel/odom"].data["twist_covariance"] = c
    log = run(bad)
    assert "not positive semi-definite (first: message 0" in messages(log)
    assert _ate(log, bad) < 0.1


def test_missing_covariance_takes_the_spread_the_data_show_when_larger(simulated):
    """No accelerometer covariance in the messages and a vibrating vehicle (white noise of 1 m/s^2 per sample at
    100 Hz): the smoother uses the measured spread (density ~0.1), not the optimistic default 0.05."""
    rec = simulated("straight_turn_straight").copy()
    imu = rec["/imu/data"]
    rng = np.random.default_rng(4)
    imu.data["linear_acceleration"] = imu["linear_acceleration"] + rng.normal(0.0, 1.0, imu["linear_acceleration"].shape)
    imu.data["linear_acceleration_covariance"] = np.zeros_like(imu["linear_acceleration_covariance"])
    log = run(rec)
    assert log.meta["imu_noise_density"][1] == pytest.approx(0.1, rel=0.15)
    assert "the spread the data show" in messages(log)
