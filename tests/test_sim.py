"""Physics of the simulator: each test compares a sensor against the truth it was generated from."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path

from graphfuse.sim import load_scenario, simulate
from graphfuse.sim.world import World
from graphfuse.transforms import quat_to_rpy, rpy_to_matrix

QUIET = {"sensors": {"wheel": {"distance_noise": 0.0},
                     "imu": {"gyro_noise_density": 0.0, "accel_noise_density": 0.0},
                     "laser": {"range_noise": 0.0}}}


def quiet(name="straight_turn_straight", **extra):
    over = {"sensors": {k: dict(v) for k, v in QUIET["sensors"].items()}}
    for k, v in extra.get("sensors", {}).items():
        over["sensors"].setdefault(k, {}).update(v)
    over.update({k: v for k, v in extra.items() if k != "sensors"})
    return load_scenario(scenario_path(name), overrides=over)


def segment_bounds(rec):
    """Times (s from start) where the true speed/yaw rate switch between rest and motion."""
    tr = rec["/ground_truth/odom"]
    moving = (np.abs(tr["linear"][:, 0]) > 1e-9) | (np.abs(tr["angular"][:, 2]) > 1e-9)
    t = (tr.stamp - tr.stamp[0]) / 1e9
    edges = np.flatnonzero(np.diff(moving.astype(int)))
    return t, moving, edges


def test_stationary_imu_reads_gravity_plus_bias():
    sc = quiet()
    rec = simulate(sc)
    imu = rec["/imu/data"]
    t = (imu.stamp - imu.stamp[0]) / 1e9
    still = t < 4.9
    R_bi = rpy_to_matrix(*np.radians(sc["sensors"]["imu"]["mount_rpy_deg"]))
    expected_acc = R_bi.T @ [0.0, 0.0, 9.81] + np.asarray(sc["sensors"]["imu"]["accel_bias"])
    np.testing.assert_allclose(imu["linear_acceleration"][still], np.tile(expected_acc, (still.sum(), 1)), atol=1e-12)
    np.testing.assert_allclose(imu["angular_velocity"][still], np.tile([0, 0, 0.01], (still.sum(), 1)), atol=1e-12)
    # With noise on, the stationary mean still estimates gravity + bias within 4 standard errors.
    noisy = simulate(load_scenario(scenario_path("straight_turn_straight")))["/imu/data"]
    sa = 0.02 * np.sqrt(100.0)
    mean = noisy["linear_acceleration"][still].mean(axis=0)
    assert np.all(np.abs(mean - expected_acc) < 4 * sa / np.sqrt(still.sum()))
    assert abs(np.linalg.norm(mean) - 9.81) < 0.01


def test_straight_wheel_distance_matches_truth_within_quantisation():
    sc = quiet()
    rec = simulate(sc)
    wheel, truth = rec["/wheel/odom"], rec["/ground_truth/odom"]
    q = 2 * np.pi * sc["rover"]["wheel_radius"] / sc["rover"]["ticks_per_rev"]
    t, moving, edges = segment_bounds(rec)
    t_end_straight = t[edges[1] + 1] + 0.5               # resting after the first straight
    i_w = np.searchsorted((wheel.stamp - truth.stamp[0]) / 1e9, t_end_straight)
    i_t = np.searchsorted(t, t_end_straight)
    travelled_truth = truth["position"][i_t, 0]
    assert travelled_truth == pytest.approx(10.0, abs=1e-9)
    assert abs(wheel["position"][i_w, 0] - travelled_truth) <= q + 1e-12
    # And with the scenario's travel noise the error is larger than quantisation, as it should be.
    noisy = simulate(load_scenario(scenario_path("straight_turn_straight")))["/wheel/odom"]
    assert abs(noisy["position"][i_w, 0] - travelled_truth) > q


def test_turn_in_place_integrates_to_90_degrees():
    sc = quiet()
    rec = simulate(sc)
    truth, wheel = rec["/ground_truth/odom"], rec["/wheel/odom"]
    t, moving, edges = segment_bounds(rec)
    turn = (t > t[edges[1] + 1]) & (t < t[edges[3] + 1] + 1e-9)       # second moving period: the turn
    dt = np.diff(t)
    w = truth["angular"][:, 2]
    integrated = np.sum(0.5 * (w[1:] + w[:-1]) * dt * turn[1:])
    assert np.degrees(integrated) == pytest.approx(90.0, abs=0.05)
    yaw_after = quat_to_rpy(truth["orientation"][edges[3] + 10])[2]
    assert np.degrees(yaw_after) == pytest.approx(90.0, abs=1e-9)
    b = sc["rover"]["wheel_base"]
    q = 2 * np.pi * sc["rover"]["wheel_radius"] / sc["rover"]["ticks_per_rev"]
    i_w = np.searchsorted(wheel.stamp, truth.stamp[edges[3] + 10])
    assert abs(quat_to_rpy(wheel["orientation"][i_w])[2] - np.pi / 2) <= 2 * q / b + 1e-12


def test_strapdown_integration_of_quiet_imu_reproduces_truth():
    """Gyro + accelerometer (bias removed, noise off, 1 kHz) integrated from the true initial state track the
    true IMU position: checks gravity, centripetal, tangential and lever-arm terms and the mount rotation."""
    sc = quiet(sensors={"imu": {"rate": 1000.0}, "truth": {"rate": 1000.0}}, route={"initial_hold": 1.0})
    rec = simulate(sc)
    imu, truth = rec["/imu/data"], rec["/ground_truth/odom"]
    cfg = sc["sensors"]["imu"]
    R_bi = rpy_to_matrix(*np.radians(cfg["mount_rpy_deg"]))
    p_bi = np.asarray(cfg["mount_xyz"])
    gyro = imu["angular_velocity"] - cfg["gyro_bias"]
    acc = imu["linear_acceleration"] - cfg["accel_bias"]
    dt = 1e-3
    R = R_bi.copy()                       # world <- imu at t0 (rover at the origin, yaw 0)
    p = p_bi.copy()
    v = np.zeros(3)
    g = np.array([0, 0, -9.81])
    positions = [p.copy()]
    for k in range(len(imu) - 1):
        w0, w1 = gyro[k], gyro[k + 1]
        a_w0 = R @ acc[k] + g
        # second-order rotation update with the mean rate over the step
        wm = 0.5 * (w0 + w1) * dt
        th = np.linalg.norm(wm)
        K = np.array([[0, -wm[2], wm[1]], [wm[2], 0, -wm[0]], [-wm[1], wm[0], 0]])
        dR = np.eye(3) + (np.sin(th) / th if th > 0 else 1.0) * K + ((1 - np.cos(th)) / th ** 2 if th > 0 else 0.5) * K @ K
        R = R @ dR
        a_w1 = R @ acc[k + 1] + g
        p = p + v * dt + (a_w0 / 3 + a_w1 / 6) * dt ** 2
        v = v + 0.5 * (a_w0 + a_w1) * dt
        positions.append(p.copy())
    positions = np.array(positions)
    yaw = quat_to_rpy(truth["orientation"])[:, 2]
    true_imu = truth["position"] + np.stack([np.cos(yaw) * p_bi[0] - np.sin(yaw) * p_bi[1],
                                             np.sin(yaw) * p_bi[0] + np.cos(yaw) * p_bi[1],
                                             np.full_like(yaw, p_bi[2])], axis=1)
    assert np.array_equal(truth.stamp, imu.stamp)
    err = np.linalg.norm(positions - true_imu, axis=1)
    assert err.max() < 0.01, f"strapdown drifted {err.max():.4f} m from truth"


def test_raycast_hits_the_nearest_wall_and_reports_no_return_as_inf():
    world = World([[2.0, -1.0, 2.0, 1.0]], [], [[0.0, 3.0]], 0.5)
    r = world.raycast([0.0, 0.0], np.array([0.0, np.pi / 2, np.pi, np.arctan2(1.0, 2.0)]))
    assert r[0] == pytest.approx(2.0)
    assert r[1] == pytest.approx(2.5)                      # pole at distance 3, radius 0.5
    assert np.isinf(r[2])
    assert r[3] == pytest.approx(np.hypot(2.0, 1.0))        # the wall's end point
    rec = simulate(quiet())
    scan = rec["/scan"]
    assert np.all(np.isposinf(scan["ranges"]) | (scan["ranges"] <= scan["range_max"][:, None]))
    assert not np.isneginf(scan["ranges"]).any()            # the route never grazes a wall


def test_receive_time_is_stamp_plus_transport_delay():
    sc = load_scenario(scenario_path("straight_turn_straight"))
    rec = simulate(sc)
    for topic, name in (("/imu/data", "imu"), ("/wheel/odom", "wheel"), ("/scan", "laser")):
        lag = (rec[topic].recv - rec[topic].stamp) / 1e9
        np.testing.assert_allclose(lag, sc["sensors"][name]["delay"], atol=1e-9)


def test_covariances_follow_the_noise_model():
    sc = load_scenario(scenario_path("straight_turn_straight"))
    runs = [simulate(sc, seed=s) for s in range(40)]
    wheel0 = runs[0]["/wheel/odom"]
    k = np.searchsorted(wheel0.stamp, wheel0.stamp[0] + int(16e9))           # well into the first straight
    # Heading error of the wheel odometry across seeds vs its reported variance (yaw is driven by the noise).
    yaw_err = []
    for r in runs:
        w = r["/wheel/odom"]
        yaw_err.append(quat_to_rpy(w["orientation"][k])[2])
    reported = wheel0["pose_covariance"][k, 5, 5]
    sample = np.var(yaw_err)
    assert 0.5 * reported < sample < 2.0 * reported
    imu = runs[0]["/imu/data"]
    sg = sc["sensors"]["imu"]["gyro_noise_density"] * np.sqrt(sc["sensors"]["imu"]["rate"])
    still = (imu.stamp - imu.stamp[0]) < 4.9e9
    assert np.std(imu["angular_velocity"][still, 0]) == pytest.approx(sg, rel=0.15)
    assert imu["angular_velocity_covariance"][0, 0, 0] == pytest.approx(sg ** 2)
    assert imu["orientation_covariance"][0, 0, 0] == -1.0        # REP-145: orientation not provided
