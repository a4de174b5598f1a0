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
    assert "1 messages with NaN/inf dropped" in text and "go backwards" in text
    assert np.all(np.isfinite(log.states.pose))


def test_missing_imu_transform_is_an_error_naming_the_frame(simulated):
    rec = simulated("straight_turn_straight")
    del rec.topics["/tf_static"]
    with pytest.raises(GraphfuseError, match="imu_link"):
        run(rec)
    log = run(rec, static_tf=["0.1 0 0.2 1.5707963 0 0 base_link imu_link"])
    assert len(log.states) == 347
