"""Realism options of the simulator (ramps in 3D, AHRS orientation, standstills, skid steer, rotated IMU),
each checked against the truth it was generated from; and the guarantee that old scenarios are unchanged."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path

from graphfuse.config import ConfigError
from graphfuse.sim import load_scenario, simulate
from graphfuse.sim.simulate import STREAMS, Truth
from graphfuse.sim.terrain import Terrain
from graphfuse.transforms import matrix_to_rpy, quat_from_rpy, quat_to_matrix, quat_to_rpy, rpy_to_matrix, wrap_angle

G = 9.81
# Noise and bias walks off, so a measurement can be compared with truth exactly.
QUIET = {"sensors": {"wheel": {"distance_noise": 0.0},
                     "imu": {"gyro_noise_density": 0.0, "accel_noise_density": 0.0,
                             "gyro_bias_random_walk": 0.0, "accel_bias_random_walk": 0.0},
                     "laser": {"range_noise": 0.0}}}


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


def scenario(name: str, quiet: bool = False, **over):
    return load_scenario(scenario_path(name), overrides=_merge(QUIET if quiet else {}, over))


def seconds(topic) -> np.ndarray:
    return (topic.stamp - topic.stamp[0]) / 1e9


def still_spans(rec, min_s: float):
    """(start, end) times (s from the first truth stamp) of the standstills lasting >= min_s, end hold excluded."""
    tr = rec["/ground_truth/odom"]
    t = seconds(tr)
    moving = (np.abs(tr["linear"]).max(axis=1) > 0) | (np.abs(tr["angular"]).max(axis=1) > 0)
    edges = np.flatnonzero(np.diff(moving.astype(int))) + 1
    bounds = np.concatenate([[0], edges, [len(t)]])
    return [(t[a], t[b - 1]) for a, b in zip(bounds[:-1], bounds[1:])
            if not moving[a] and t[b - 1] - t[a] >= min_s and b < len(t)]


# --- 0. Old scenarios unchanged (their byte-identity: tests/test_sim_unchanged.py) ----------------------

def test_new_noise_streams_leave_the_old_ones_alone():
    """spawn(n) of a SeedSequence gives the same first children for any n: adding streams cannot move the
    original four (wheel, imu, laser, delay)."""
    assert STREAMS[:4] == ("wheel", "imu", "laser", "delay")
    for seed in (0, 1, 12345):
        old = [np.random.default_rng(s).standard_normal(8) for s in np.random.SeedSequence(seed).spawn(4)]
        new = [np.random.default_rng(s).standard_normal(8) for s in np.random.SeedSequence(seed).spawn(len(STREAMS))]
        assert all(np.array_equal(a, b) for a, b in zip(old, new))


def test_features_off_by_default_and_absent_from_old_metadata():
    sc = load_scenario(scenario_path("loop"))
    assert not sc["sensors"]["imu"]["orientation"]["enabled"] and not sc["rover"]["skid_steer"]["enabled"]
    assert sc["world"]["ground"]["ramp"] == []
    meta = simulate(sc).metadata["scenario"]
    assert "orientation" not in meta["sensors"]["imu"] and "skid_steer" not in meta["rover"]
    assert "ground" not in meta["world"]
    # A scenario that turns a feature on records it (the bag says how it was made).
    meta = simulate(scenario("skid_steer")).metadata["scenario"]
    assert meta["rover"]["skid_steer"]["yaw_rate_scale"] == 0.6


# --- 1. IMU orientation (AHRS) -------------------------------------------------------------------------------

def _true_imu_rpy(rec, sc):
    """rpy of imu_link in the map (R_map_base R_base_imu) at the IMU stamps (truth and IMU share stamps)."""
    imu, gt = rec["/imu/data"], rec["/ground_truth/odom"]
    assert np.array_equal(imu.stamp, gt.stamp)
    R_bi = rpy_to_matrix(*np.radians(sc["sensors"]["imu"]["mount_rpy_deg"]))
    return matrix_to_rpy(quat_to_matrix(gt["orientation"]) @ R_bi)


def test_imu_orientation_noise_offset_and_linear_drift():
    ori = {"enabled": True, "roll_pitch_noise": 0.004, "yaw_noise": 0.012, "yaw_drift_rate": 0.001,
           "yaw_offset_deg": 25.0}
    sc = scenario("straight_turn_straight", sensors={"imu": {"orientation": ori}})
    rec = simulate(sc)
    imu = rec["/imu/data"]
    t = seconds(imu)
    err = wrap_angle(quat_to_rpy(imu["orientation"]) - _true_imu_rpy(rec, sc))
    n = len(t)                                                      # 3001 samples
    for axis, sigma in ((0, 0.004), (1, 0.004)):
        assert abs(err[:, axis].mean()) < 4 * sigma / np.sqrt(n)    # unbiased (4 standard errors)
        assert err[:, axis].std() == pytest.approx(sigma, rel=0.08)  # sample std's rel. s.e. 1/sqrt(2n) = 1.3 %
    # yaw error = offset + rate t + white noise: a line fit recovers both (4 standard errors of the fit).
    slope, icpt = np.polyfit(t, err[:, 2], 1)
    se_slope = 0.012 / (np.sqrt(n) * t.std())
    assert slope == pytest.approx(0.001, abs=4 * se_slope)
    assert icpt == pytest.approx(np.radians(25.0), abs=4 * 0.012 * np.sqrt(4.0 / n))
    resid = err[:, 2] - (np.radians(25.0) + 0.001 * t)
    assert resid.std() == pytest.approx(0.012, rel=0.08)
    np.testing.assert_allclose(imu["orientation_covariance"][0], np.diag([0.004 ** 2, 0.004 ** 2, 0.012 ** 2]))
    np.testing.assert_allclose(np.linalg.norm(imu["orientation"], axis=1), 1.0, atol=1e-12)


def test_imu_orientation_yaw_random_walk_and_rotated_mount_on_ramps():
    """On the ramps with the upside-down IMU and the white noise off, the yaw error is offset + rate t + a
    Wiener process: its 100 Hz increments have std sigma_rw sqrt(dt); roll and pitch are exact."""
    ori = {"roll_pitch_noise": 0.0, "yaw_noise": 0.0, "yaw_drift_random_walk": 0.002}
    sc = scenario("ramps", quiet=True, sensors={"imu": {"orientation": ori}, "laser": {"enabled": False}})
    rec = simulate(sc)
    imu = rec["/imu/data"]
    true_rpy = _true_imu_rpy(rec, sc)
    assert np.abs(np.degrees(true_rpy[:, 0])).min() > 150            # upside down: roll near 180 degrees
    err = wrap_angle(quat_to_rpy(imu["orientation"]) - true_rpy)
    np.testing.assert_allclose(err[:, :2], 0.0, atol=1e-9)
    t = seconds(imu)
    walk = err[:, 2] - np.radians(12.0) - 0.0005 * t
    assert abs(walk[0]) < 1e-9                                       # the walk starts at 0
    steps = np.diff(walk)                                            # 11975 increments
    assert steps.std() == pytest.approx(0.002 * np.sqrt(0.01), rel=0.05)   # rel. s.e. 0.65 %


# --- 2. Ramps: 3D truth and a physically right IMU -----------------------------------------------------------

def test_ramp_truth_follows_the_height_field_and_its_slopes():
    sc = scenario("ramps", quiet=True, sensors={"laser": {"enabled": False}})
    rec = simulate(sc)
    gt = rec["/ground_truth/odom"]
    terrain = Terrain(sc["world"]["ground"]["ramp"])
    h, (hx, hy), _ = terrain.evaluate(gt["position"][:, 0], gt["position"][:, 1])
    np.testing.assert_allclose(gt["position"][:, 2], h, atol=1e-12)
    R = quat_to_matrix(gt["orientation"])
    # body z is the surface normal, body x lies in the surface (so the wheels do)
    normal = np.stack([-hx, -hy, np.ones_like(hx)], axis=1) / np.sqrt(1 + hx ** 2 + hy ** 2)[:, None]
    np.testing.assert_allclose(R[:, :, 2], normal, atol=1e-12)
    rpy = quat_to_rpy(gt["orientation"])
    # the designed slopes: 9.5 and 7.6 degrees along the first leg, 6.7 degrees across it
    assert np.degrees(-rpy[:, 1]).max() == pytest.approx(np.degrees(np.arctan(15 / 8 * 0.8 / 9)), abs=0.01)
    assert np.degrees(rpy[:, 1]).max() == pytest.approx(np.degrees(np.arctan(15 / 8 * 0.8 / 9)), abs=0.01)
    assert np.degrees(np.abs(rpy[:, 0])).max() == pytest.approx(np.degrees(np.arctan(15 / 8 * 0.5 / 8)), abs=0.01)
    # Heading +x on the first leg: R = Ry(pitch) Rx(roll) has the normal (cos r sin p, -sin r, cos r cos p)
    # ∝ (-h_x, -h_y, 1), so pitch = -atan(h_x) and tan(roll) = h_y cos(pitch), whatever the other slope.
    leg1 = (seconds(gt) > 6.0) & (seconds(gt) < 34.0)
    np.testing.assert_allclose(rpy[leg1, 1], -np.arctan(hx[leg1]), atol=1e-12)
    np.testing.assert_allclose(np.tan(rpy[leg1, 0]), hy[leg1] * np.cos(rpy[leg1, 1]), atol=1e-12)
    assert np.degrees(rpy[leg1, 0]).min() > 6.5                      # across the cross slope's middle all along


def test_body_rate_is_the_derivative_of_the_attitude():
    """Truth's analytic body rate against vee(R_k^T R_k+1) * rate on the 1 kHz grid. The route's angular
    acceleration jumps (by at most max_angular_accel = 1 rad/s^2) make the rate kinked; the mean of a kinked
    function over a step differs from its endpoint average by at most jump * dt / 8 = 1.25e-4 rad/s."""
    tr = Truth(scenario("ramps"))
    M = np.einsum("nji,njk->nik", tr.R[:-1], tr.R[1:])
    vee = 0.5 * np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], axis=1)
    s = np.linalg.norm(vee, axis=1, keepdims=True)
    angle = np.arcsin(np.minimum(s, 1.0))
    rate = np.where(s > 0, vee * angle / np.where(s > 0, s, 1.0), 0.0) * tr.rate     # log map of the step
    err = np.abs(rate - 0.5 * (tr.omega_b[1:] + tr.omega_b[:-1])).max(axis=1)
    assert err.max() < 1.0 * 1e-3 / 8 * 1.01
    assert np.quantile(err, 0.99) < 1e-7
    assert np.abs(tr.omega_b[:, 0]).max() > 0.0005 and np.abs(tr.omega_b[:, 1]).max() > 0.05  # roll/pitch rates


def _strapdown(gyro, acc, R0, p0, v0, dt):
    """Second-order strapdown in the map frame: rotation by the mean rate of each step (Rodrigues), velocity
    by the trapezoid of a_world = R f + g, position with the matching (a0/3 + a1/6) dt^2 term."""
    g = np.array([0.0, 0.0, -G])
    R, p, v = R0.copy(), p0.copy(), v0.copy()
    Rs, ps = [R.copy()], [p.copy()]
    for k in range(len(gyro) - 1):
        a0 = R @ acc[k] + g
        wm = 0.5 * (gyro[k] + gyro[k + 1]) * dt
        th = np.linalg.norm(wm)
        K = np.array([[0, -wm[2], wm[1]], [wm[2], 0, -wm[0]], [-wm[1], wm[0], 0]])
        R = R @ (np.eye(3) + (np.sin(th) / th if th > 0 else 1.0) * K
                 + ((1 - np.cos(th)) / th ** 2 if th > 0 else 0.5) * K @ K)
        a1 = R @ acc[k + 1] + g
        p = p + v * dt + (a0 / 3 + a1 / 6) * dt ** 2
        v = v + 0.5 * (a0 + a1) * dt
        Rs.append(R.copy())
        ps.append(p.copy())
    return np.array(Rs), np.array(ps)


@pytest.mark.parametrize("rate, t_a, t_b, tol_z, tol_deg", [
    # Up the 9.5 degree ramp at a steady 1 m/s (smooth: no profile jumps). A correct second-order integrator
    # at 100 Hz errs by ~T^2 dt^2 max|z''''| / 12 = 36 * 1e-4 * 0.044 / 12 = 1.3e-5 m in z here; a wrong
    # physics term is orders larger (the lever arm's alpha x p alone is 0.087 * 0.2 = 0.017 m/s^2, i.e.
    # ~0.3 m over 6 s; a gravity axis error of the 9.5 degree slope is 1.6 m/s^2).
    (100.0, 8.0, 14.0, 1e-4, 1e-3),
    # The standstill on the cross slope, the turn in place on it (roll turning into pitch) and the drive up
    # it: the route's acceleration steps need the 1 kHz IMU (at 100 Hz a step in the middle of a sample
    # interval costs ~ 0.5 m/s^2 * 5 ms * T = mm), as in test_sim's planar strapdown.
    (1000.0, 36.0, 60.0, 1e-3, 1e-3),
])
def test_strapdown_of_the_imu_follows_truth_over_a_ramp(rate, t_a, t_b, tol_z, tol_deg):
    sc = scenario("ramps", quiet=True, sensors={"imu": {"rate": rate}, "truth": {"rate": rate},
                                                 "laser": {"enabled": False}})
    rec = simulate(sc)
    imu, gt = rec["/imu/data"], rec["/ground_truth/odom"]
    assert np.array_equal(imu.stamp, gt.stamp)
    cfg = sc["sensors"]["imu"]
    R_bi, p_bi = rpy_to_matrix(*np.radians(cfg["mount_rpy_deg"])), np.asarray(cfg["mount_xyz"])
    t = seconds(imu)
    k = (t >= t_a - 1e-9) & (t <= t_b + 1e-9)
    Rb, P, vb, wb = quat_to_matrix(gt["orientation"][k]), gt["position"][k], gt["linear"][k], gt["angular"][k]
    p_imu = P + Rb @ p_bi                                               # true IMU position and velocity
    v_imu = np.einsum("nij,nj->ni", Rb, vb + np.cross(wb, p_bi))
    gyro = imu["angular_velocity"][k] - cfg["gyro_bias"]                # the true (constant) biases removed
    acc = imu["linear_acceleration"][k] - cfg["accel_bias"]
    Rs, ps = _strapdown(gyro, acc, Rb[0] @ R_bi, p_imu[0], v_imu[0], 1.0 / rate)
    assert np.ptp(P[:, 2]) > 0.15                                       # the stretch does climb
    assert np.abs(ps[:, 2] - p_imu[:, 2]).max() < tol_z
    assert np.linalg.norm(ps - p_imu, axis=1).max() < 10 * tol_z
    att = np.degrees(wrap_angle(matrix_to_rpy(Rs @ R_bi.T) - matrix_to_rpy(Rb)))   # base roll, pitch, yaw
    assert np.abs(att).max() < tol_deg


def test_accelerometer_reads_tilted_gravity_when_still_on_a_slope():
    sc = scenario("ramps", quiet=True, sensors={"laser": {"enabled": False}})
    rec = simulate(sc)
    imu, gt = rec["/imu/data"], rec["/ground_truth/odom"]
    cfg = sc["sensors"]["imu"]
    R_bi = rpy_to_matrix(*np.radians(cfg["mount_rpy_deg"]))
    spans = still_spans(rec, 4.0)
    assert len(spans) == 2 and spans[1][1] - spans[1][0] >= 9.9         # the start and the 10 s mid-route hold
    t = seconds(imu)
    for a, b in spans:
        k = (t >= a) & (t < b)             # b: the last still sample, where the next segment's push begins
        f_imu = imu["linear_acceleration"][k] - cfg["accel_bias"]
        Rb = quat_to_matrix(gt["orientation"][k])
        expected = G * Rb[:, 2, :] @ R_bi                                # R_bi^T R^T (0, 0, g), as rows
        np.testing.assert_allclose(f_imu, expected, atol=1e-9)
        np.testing.assert_allclose(imu["angular_velocity"][k], np.tile(cfg["gyro_bias"], (k.sum(), 1)), atol=1e-12)
        f = f_imu @ R_bi.T                                               # in base_link
        np.testing.assert_allclose(np.linalg.norm(f, axis=1), G, atol=1e-9)
        roll, pitch = np.arctan2(f[:, 1], f[:, 2]), np.arctan2(-f[:, 0], np.hypot(f[:, 1], f[:, 2]))
        rpy = quat_to_rpy(gt["orientation"][k])
        np.testing.assert_allclose(roll, rpy[:, 0], atol=1e-9)
        np.testing.assert_allclose(pitch, rpy[:, 1], atol=1e-9)
        assert np.all(np.degrees(np.arccos(f[:, 2] / G)) > 6.0)          # +g is off the body z: tilted


def test_wheels_measure_surface_distance_and_the_driver_stays_planar():
    sc = scenario("ramps", quiet=True, sensors={"laser": {"enabled": False}})
    rec = simulate(sc)
    wheel, gt = rec["/wheel/odom"], rec["/ground_truth/odom"]
    rover = sc["rover"]
    q = 2 * np.pi * rover["wheel_radius"] / rover["ticks_per_rev"]
    (a, b), = [s for s in still_spans(rec, 9.0) if s[0] > 1.0]          # resting after the 28 m first leg
    k = np.searchsorted(seconds(wheel), 0.5 * (a + b))
    # the 3D length of the first leg: int sqrt(1 + h_x^2) dx along y = 0 from 0 to 28 m
    x = np.linspace(0.0, 28.0, 280_001)
    _, (hx, _), _ = Terrain(sc["world"]["ground"]["ramp"]).evaluate(x, np.zeros_like(x))
    f = np.sqrt(1 + hx ** 2)
    arc = float(np.sum(0.5 * (f[1:] + f[:-1]) * np.diff(x)))
    assert arc - 28.0 > 0.05                                             # the slopes add 7 cm
    dt = 1.0 / sc["sensors"]["wheel"]["rate"]
    travelled = np.sum(wheel["linear"][:k + 1, 0]) * dt                  # the driver's (ticks are cumulative)
    assert abs(travelled - arc) <= q
    # On the cross slope the straight horizontal path bends about the surface normal (its geodesic curvature)
    # while crossing the ramps: the wheels see a turn that comes back, so the driver's x falls short of the
    # travel and it ends a few cm to the side; the body yaw rate integrates back to zero in truth.
    leg1 = seconds(gt) <= a
    assert 1e-3 < np.abs(gt["angular"][leg1, 2]).max() < 0.01
    assert wheel["position"][k, 0] < travelled and 0.01 < abs(wheel["position"][k, 1]) < 0.1
    assert np.all(wheel["position"][:, 2] == 0.0)
    rpy = quat_to_rpy(wheel["orientation"])
    assert np.all(rpy[:, :2] == 0.0) and np.all(wheel["linear"][:, 1:] == 0.0)
    assert np.all(wheel["angular"][:, :2] == 0.0)
    np.testing.assert_allclose(wheel["pose_covariance"][:, 2, 2], 1e6)   # z is not observed by the wheels


def test_tilted_laser_sees_vertical_walls_further_away():
    """Still at the start on the 6.7 degree cross slope: the beams along body +-y are tilted by the roll and
    hit the walls y = 16 and y = -6 at their horizontal distance / cos(roll); the backward beam stays level."""
    sc = scenario("ramps", quiet=True)
    rec = simulate(sc)
    scan, gt = rec["/scan"], rec["/ground_truth/odom"]
    beams = scan["ranges"].shape[1]
    angles = scan["angle_min"][0] + scan["angle_increment"][0] * np.arange(beams)
    left, right, back = (int(np.argmin(np.abs(angles - a))) for a in (np.pi / 2, -np.pi / 2, -np.pi))
    assert np.allclose(angles[[left, right, back]], [np.pi / 2, -np.pi / 2, -np.pi], atol=1e-6)
    R = quat_to_matrix(gt["orientation"][0])
    roll = quat_to_rpy(gt["orientation"][0])[0]
    origin = gt["position"][0] + R @ np.asarray(sc["sensors"]["laser"]["mount_xyz"])
    assert roll > np.radians(6.5)
    # float32 on the wire: 16 m to ~1e-6 relative
    assert float(scan["ranges"][0, left]) == pytest.approx((16.0 - origin[1]) / np.cos(roll), abs=1e-5)
    assert float(scan["ranges"][0, right]) == pytest.approx((origin[1] + 6.0) / np.cos(roll), abs=1e-5)
    assert float(scan["ranges"][0, back]) == pytest.approx(origin[0] + 6.0, abs=1e-5)


# --- 3. Standstills ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["ramps", "skid_steer"])
def test_mid_route_standstill_zero_twist_and_imu_noise_plus_bias(name):
    sc = scenario(name)
    rec = simulate(sc)
    wheel, imu = rec["/wheel/odom"], rec["/imu/data"]
    spans = [s for s in still_spans(rec, 9.5) if s[0] > 1.0]           # mid-route (not the initial hold)
    assert spans
    cfg = sc["sensors"]["imu"]
    R_bi = rpy_to_matrix(*np.radians(cfg["mount_rpy_deg"]))
    sg, sa = (cfg[k] * np.sqrt(cfg["rate"]) for k in ("gyro_noise_density", "accel_noise_density"))
    gb, ab = rec["/ground_truth/gyro_bias"], rec["/ground_truth/accel_bias"]
    gt = rec["/ground_truth/odom"]
    for a, b in spans:
        # the wheel driver: no tick, so exactly zero twist and a frozen pose (first interval after the stop
        # skipped: it still holds the last tick)
        w = (seconds(wheel) > a + 0.05) & (seconds(wheel) <= b)
        assert w.sum() >= 0.95 * (b - a) * sc["sensors"]["wheel"]["rate"]
        assert np.all(wheel["linear"][w] == 0.0) and np.all(wheel["angular"][w] == 0.0)
        assert np.all(wheel["position"][w] == wheel["position"][w][0])
        # the IMU: true bias + gravity + white noise only (bias at the nearest 10 Hz truth sample)
        k = (seconds(imu) >= a) & (seconds(imu) < b)
        j = np.clip(np.searchsorted(gb.stamp, imu.stamp[k]), 0, len(gb) - 1)
        grav = G * quat_to_matrix(gt["orientation"][k])[:, 2, :] @ R_bi    # R_bi^T R^T (0, 0, g)
        for resid, sigma in ((imu["angular_velocity"][k] - gb["vector"][j], sg),
                             (imu["linear_acceleration"][k] - ab["vector"][j] - grav, sa)):
            n = len(resid)
            # mean within 4 standard errors; the bias walk over 0.1 s (<= 1e-4 * 0.3 rad/s) is far below them
            assert np.all(np.abs(resid.mean(axis=0)) < 4 * sigma / np.sqrt(n))
            np.testing.assert_allclose(resid.std(axis=0), sigma, rtol=0.12)   # 1000 samples: rel. s.e. 2.2 %


# --- 4. Skid steer -------------------------------------------------------------------------------------------

def _interval_rates(rec):
    """Reported wheel yaw rate and the true mean body yaw rate over each 50 Hz interval."""
    wheel, gt = rec["/wheel/odom"], rec["/ground_truth/odom"]
    yaw = np.unwrap(quat_to_rpy(gt["orientation"])[:, 2])
    k = np.searchsorted(gt.stamp, wheel.stamp)
    assert np.array_equal(gt.stamp[k], wheel.stamp)
    dt = np.diff(wheel.stamp) / 1e9
    return wheel["angular"][1:, 2], np.diff(yaw[k]) / dt


def test_skid_steer_yaw_rate_is_scaled_noisy_and_overconfident():
    sc = scenario("skid_steer")
    rec = simulate(sc)
    skid = sc["rover"]["skid_steer"]
    w_rep, w_true = _interval_rates(rec)
    turning = np.abs(w_true) > 0.05
    slope, icpt = np.polyfit(w_true[turning], w_rep[turning], 1)
    resid = w_rep[turning] - (slope * w_true[turning] + icpt)
    se = resid.std() / (np.sqrt(turning.sum()) * w_true[turning].std())
    assert slope == pytest.approx(skid["yaw_rate_scale"], abs=4 * se)
    assert resid.std() > skid["yaw_rate_noise"]                 # the scrub noise on top of the encoders' own
    wheel = rec["/wheel/odom"]
    np.testing.assert_allclose(wheel["twist_covariance"][:, 5, 5], skid["reported_yaw_rate_sigma"] ** 2)
    # the driver integrates the wrong yaw rate into its heading
    dt = 1.0 / sc["sensors"]["wheel"]["rate"]
    yaw_odom = np.unwrap(quat_to_rpy(wheel["orientation"])[:, 2])
    np.testing.assert_allclose(yaw_odom[1:] - yaw_odom[0], np.cumsum(w_rep * dt), atol=1e-9)
    yaw_true = np.unwrap(quat_to_rpy(rec["/ground_truth/odom"]["orientation"])[:, 2])
    assert yaw_odom[-1] == pytest.approx(0.6 * yaw_true[-1], abs=0.3)       # 4 pi of turning seen as 2.4 pi
    # the same rover without skid steer: slope 1 (the encoders are honest)
    plain = simulate(scenario("skid_steer", rover={"skid_steer": {"enabled": False}}))
    w_rep, w_true = _interval_rates(plain)
    assert np.polyfit(w_true[turning], w_rep[turning], 1)[0] == pytest.approx(1.0, abs=0.01)
    # With exact encoders the residual is the scrub noise (+ tick quantisation, 2 q^2/12 per wheel:
    # sqrt(2/12) 1.5e-4 m / 0.55 m / 0.02 s = 0.006 rad/s) while a wheel turns.
    quiet = simulate(scenario("skid_steer", sensors={"wheel": {"distance_noise": 0.0}}))
    w_rep, w_true = _interval_rates(quiet)
    resid = w_rep[turning] - skid["yaw_rate_scale"] * w_true[turning]
    q = 2 * np.pi * sc["rover"]["wheel_radius"] / sc["rover"]["ticks_per_rev"]
    expected = np.hypot(skid["yaw_rate_noise"], np.sqrt(2 * q ** 2 / 12) / sc["rover"]["wheel_base"] / dt)
    assert resid.std() == pytest.approx(expected, rel=4 / np.sqrt(2 * turning.sum()))


# --- 5. Rotated IMU mount ------------------------------------------------------------------------------------

def test_rotated_imu_mount_in_static_tf_and_in_the_measurements():
    sc = scenario("ramps", quiet=True, sensors={"laser": {"enabled": False}})
    assert sc["sensors"]["imu"]["mount_rpy_deg"] == [180.0, 0.0, 90.0]
    rec = simulate(sc)
    tf = rec["/tf_static"]
    i = list(tf["child_frame_id"]).index("imu_link")
    np.testing.assert_allclose(tf["rotation"][i], quat_from_rpy(np.pi, 0.0, np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(tf["translation"][i], sc["sensors"]["imu"]["mount_xyz"])
    assert tf.frame_id[i] == "base_link"
    # R_bi = Rz(90) Rx(180): imu x = base +y, imu y = base +x, imu z = base -z; so a left turn (+z in base)
    # reads -z on the gyro and the accelerometer's +g (up) reads about -g on imu z
    imu, gt = rec["/imu/data"], rec["/ground_truth/odom"]
    R_bi = rpy_to_matrix(np.pi, 0.0, np.pi / 2)
    np.testing.assert_allclose(imu["angular_velocity"] - sc["sensors"]["imu"]["gyro_bias"], gt["angular"] @ R_bi,
                               atol=1e-12)
    assert (imu["linear_acceleration"][0, 2] - sc["sensors"]["imu"]["accel_bias"][2]) < -9.7


# --- 6. Scenario keys are validated --------------------------------------------------------------------------

BASE = 'name = "t"\n[[route.segment]]\nkind = "straight"\ndistance = 1.0\n'
RAMP = '[[world.ground.ramp]]\nstart = 0.0\nend = {end}\nrise = {rise}\n'


@pytest.mark.parametrize("text, key, expected, found", [
    (BASE + RAMP.format(end=-1.0, rise=0.5), "world.ground.ramp[0].end", "expected > start (0.0)", "found -1.0"),
    (BASE + RAMP.format(end=1.0, rise=0.8), "world.ground.ramp[0].rise", "<= 1 (45 degrees)", "found 1.5"),
    (BASE + '[[world.ground.ramp]]\nstart = 0.0\nend = 5.0\n', "world.ground.ramp[0].rise", "required key", ""),
    (BASE + RAMP.format(end=9.0, rise=0.5) + "[[kidnap]]\ntime = 3.0\n", "kidnap",
     "no [[kidnap]] with world.ground ramps", "found 1"),
    (BASE + "[sensors.imu.orientation]\nenabled = 1\n", "sensors.imu.orientation.enabled", "true or false",
     "found int 1"),
    (BASE + "[sensors.imu.orientation]\nyaw_noise = -0.1\n", "sensors.imu.orientation.yaw_noise",
     "expected a value >= 0.0", "found float -0.1"),
    (BASE + "[rover.skid_steer]\nyaw_scale = 0.5\n", "rover.skid_steer: unknown key 'yaw_scale'", "known keys",
     "yaw_rate_scale"),
    (BASE + "[rover.skid_steer]\nyaw_rate_scale = 0.0\n", "rover.skid_steer.yaw_rate_scale",
     "expected a value >= 0.05", "found float 0.0"),
])
def test_realism_keys_are_validated(tmp_path, text, key, expected, found):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    msg = str(e.value)
    assert "bad.toml" in msg and key in msg and expected in msg and found in msg, msg


def test_new_scenarios_are_as_described_and_quick():
    import time

    for name, lo, hi in (("ramps", 60.0, 125.0), ("skid_steer", 60.0, 140.0)):
        sc = load_scenario(scenario_path(name))
        assert sc["description"]
        t0 = time.perf_counter()
        rec = simulate(sc)
        assert time.perf_counter() - t0 < 3.0
        gt = rec["/ground_truth/odom"]
        assert lo <= seconds(gt)[-1] <= hi
        assert sc["sensors"]["imu"]["orientation"]["enabled"]
        assert rec["/imu/data"]["orientation_covariance"][0, 0, 0] > 0      # provided, not -1
        assert "/scan" in rec and np.isfinite(rec["/scan"]["ranges"]).mean() > 0.5
        assert [s for s in still_spans(rec, 9.5) if s[0] > 1.0]              # a mid-route standstill
    assert load_scenario(scenario_path("skid_steer"))["world"]["ground"]["ramp"] == []
    assert load_scenario(scenario_path("ramps"))["rover"]["skid_steer"]["enabled"] is False
