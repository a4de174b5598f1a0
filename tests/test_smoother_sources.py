"""Each factor source of the smoother on a short synthetic stream, without a bag: what it adds, what it measures,
and what it says. Plus the failure tests and the robot_localization sensor selection."""
from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from graphfuse.io.rl_params import parse_rl_params
from graphfuse.smoother import factors, health
from graphfuse.smoother.config import load_smoother_config
from graphfuse.smoother.inputs import ImuStream, WheelStream, imu_samples, measured_spread
from graphfuse.smoother.selection import ImuSelection, WheelSelection, selection_from_rl
from graphfuse.smoother.sources import Ground, ImuOrientation, ImuPreintegration, Standstill, Step, WheelOdometry

CFG = load_smoother_config(None)
DT = 0.1


def wheel_stream(vx=0.5, wz=0.2, rate=50.0, T=2.0, vz=0.0):
    t = np.arange(0.0, T + 1e-9, 1.0 / rate)
    n = t.size
    twist = np.tile([vx, 0.0, wz], (n, 1))
    cov = np.tile(np.diag([1e-4, 1e-4, 1e-4]), (n, 1, 1))
    yaw = wz * t
    x = np.cumsum(np.r_[0.0, vx * np.cos(yaw[:-1]) / rate])
    y = np.cumsum(np.r_[0.0, vx * np.sin(yaw[:-1]) / rate])
    pose_cov = np.tile(np.eye(3) * 1e-3, (n, 1, 1))
    return WheelStream(t, twist, cov, "odom", "base_link", np.full(n, vz), np.full(n, 1e-4),
                       np.stack([x, y, yaw], axis=1), pose_cov)


def imu_stream(gyro=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 9.81), rate=100.0, T=2.0, R_bi=np.eye(3), orientation=None,
               noise=0.0, seed=0):
    t = np.arange(0.0, T + 1e-9, 1.0 / rate)
    rng = np.random.default_rng(seed)
    g = np.tile(gyro, (t.size, 1)) + noise * rng.standard_normal((t.size, 3))
    a = np.tile(acc, (t.size, 1)) + noise * rng.standard_normal((t.size, 3))
    T4 = np.eye(4)
    T4[:3, :3] = R_bi
    s = ImuStream(t, g, a, 0.005, 0.05, "imu_link", T4)
    if orientation is not None:
        s.orientation = np.tile(orientation, (t.size, 1))
        s.orientation_ok = np.ones(t.size, bool)
        s.orientation_var = np.tile([1e-4, 1e-4, 4e-4], (t.size, 1))
    return s


def step(k=1, pose=None, vel=np.zeros(3)):
    pose = pose or gtsam.Pose3()
    return Step(k, (k - 1) * DT, k * DT, gtsam.NavState(pose, vel), gtsam.imuBias.ConstantBias(),
                np.eye(6) * 1e-6, np.eye(3) * 1e-6)


def test_wheel_source_measures_the_twist_increment_and_leaves_unfused_yaw_free():
    s = step()
    WheelOdometry(wheel_stream(vx=0.5, wz=0.2), WheelSelection("/odom"), CFG, "/odom", 0.0).step(s)
    f = s.graph.at(0)
    d = f.measured()
    assert d.x() == pytest.approx(0.5 * DT, rel=1e-3) and d.rotation().yaw() == pytest.approx(0.2 * DT, rel=1e-6)
    # skid steer: vyaw not fused -> the factor carries no yaw information
    s2 = step()
    WheelOdometry(wheel_stream(vx=0.5, wz=0.2), WheelSelection("/odom", frozenset({"vx", "vy"})), CFG, "/odom",
                  0.0).step(s2)
    cov = s2.wheel[2]
    assert cov[2, 2] == factors.LOOSE ** 2 and np.all(cov[2, 3:5] == 0.0)
    assert s.wheel[2][2, 2] < 1e-4


def test_wheel_pose_increment_is_a_second_factor_when_the_pose_is_selected():
    s = step()
    sel = WheelSelection("/odom", frozenset({"vx", "vyaw"}), frozenset({"x", "y", "yaw"}))
    WheelOdometry(wheel_stream(), sel, CFG, "/odom", 0.0).step(s)
    assert s.graph.size() == 2                     # twist increment and pose increment: the same wheels twice
    a, b = s.graph.at(0).measured(), s.graph.at(1).measured()
    assert np.allclose(a.translation()[:2], b.translation()[:2], atol=2e-3)


def test_imu_preintegration_predicts_rest_and_the_step_gate_rejects_an_impossible_burst():
    imu = imu_stream()
    params = factors.imu_params(imu, CFG)
    src = ImuPreintegration(imu, params, CFG, "/imu")
    s = step()
    src.step(s)
    assert np.linalg.norm(s.pred.velocity()) < 1e-3 and np.linalg.norm(s.pred.pose().translation()) < 1e-4
    src.commit(s)
    assert isinstance(s.graph.at(0), gtsam.CombinedImuFactor)
    # a 1000 rad/s gyro sample inside the interval while the wheels say "straight at 0.5 m/s"
    burst = imu_stream()
    burst.gyro[(burst.t > 0.12) & (burst.t < 0.14)] = [0.0, 0.0, 1000.0]
    src = ImuPreintegration(burst, params, CFG, "/imu")
    s = step(k=2)
    src.step(s)
    WheelOdometry(wheel_stream(vx=0.0, wz=0.0), WheelSelection("/odom"), CFG, "/odom",
                  CFG["failure"]["step_gate"]).step(s, src)
    src.commit(s)
    assert s.imu_rejected and src.rejections == 1
    assert not any(isinstance(s.graph.at(i), gtsam.CombinedImuFactor) for i in range(s.graph.size()))
    assert any("failure test 'step'" in m for _, lvl, _, m in s.diagnostics if lvl == 2)


def test_midpoint_integration_is_exact_on_a_ramp_where_the_forward_hold_lags_half_a_sample():
    """A yaw rate ramping at 1 rad/s^2, sampled instantly at 100 Hz, integrated over keyframe steps that cut the
    sample intervals: midpoint gives the true angle; forward is behind by the ramp over half a sample period."""
    imu = imu_stream(rate=100.0, T=2.0)
    imu.gyro[:, 2] = imu.t * 1.0
    a, b = 0.333, 1.517
    exact = 0.5 * (b * b - a * a)
    for hold, lag in (("midpoint", 0.0), ("forward", 0.005)):
        samples, covered = imu_samples(imu, a, b, 0.1, hold)
        angle = sum(g[2] * h for g, _, h in samples)
        assert covered == pytest.approx(b - a, abs=1e-12)
        assert angle == pytest.approx(exact - lag * (b - a), abs=1e-9), hold


def test_standstill_needs_both_still_wheels_and_a_quiet_imu():
    quiet = imu_stream(noise=0.002)
    src = Standstill(wheel_stream(vx=0.0, wz=0.0), quiet, CFG, "smoother")
    s = step()
    src.step(s)
    assert s.still and isinstance(s.graph.at(0), gtsam.PriorFactorVector)
    assert not Standstill(wheel_stream(vx=0.3, wz=0.0), quiet, CFG, "x").is_still(0.0, DT)
    shaking = imu_stream(noise=2.0)           # wheels still, but the robot is being carried or slides
    assert not Standstill(wheel_stream(vx=0.0, wz=0.0), shaking, CFG, "x").is_still(0.0, DT)


def test_orientation_factors_are_zero_at_the_truth_through_a_rotated_mount():
    # IMU mounted upside down and turned 90 deg; it reports its own orientation in the world
    R_bi = gtsam.Rot3.RzRyRx(np.pi, 0.0, np.pi / 2).matrix()
    R_wb = gtsam.Rot3.RzRyRx(0.05, -0.08, 0.7).matrix()           # the base's true orientation
    q = gtsam.Rot3(R_wb @ R_bi).toQuaternion()
    imu = imu_stream(R_bi=R_bi, orientation=[q.x(), q.y(), q.z(), q.w()])
    sel = ImuSelection("/imu", frozenset({"roll", "pitch", "yaw"}), orientation_auto=False)
    src = ImuOrientation(imu, sel, CFG, "/imu")
    s = step()
    src.step(s)
    assert s.graph.size() == 2
    at_truth = gtsam.Values()
    at_truth.insert(X(1), gtsam.Pose3(gtsam.Rot3(R_wb), np.array([3.0, -2.0, 0.5])))
    for i in range(2):
        assert np.linalg.norm(s.graph.at(i).unwhitenedError(at_truth)) < 1e-9
    off = gtsam.Values()
    off.insert(X(1), gtsam.Pose3(gtsam.Rot3.Yaw(0.1) * gtsam.Rot3(R_wb), np.zeros(3)))   # 0.1 rad about world z
    assert abs(s.graph.at(1).unwhitenedError(off)[2]) == pytest.approx(0.1, abs=1e-3)   # the yaw factor sees yaw
    assert np.linalg.norm(s.graph.at(0).unwhitenedError(off)) < 1e-9                 # attitude does not


def test_ground_is_tight_in_two_d_mode_and_a_random_walk_on_3d_ground():
    flat, ramp = step(), step()
    Ground(CFG, two_d_mode=True).step(flat)
    Ground(CFG, two_d_mode=False).step(ramp)
    assert flat.graph.size() == 2 and ramp.graph.size() == 1      # two_d_mode adds the level factor
    s_flat = flat.graph.at(0).noiseModel().sigmas()
    s_ramp = ramp.graph.at(0).noiseModel().sigmas()
    assert s_flat[0] == CFG["ground"]["roll_pitch_sigma"]
    assert s_ramp[0] == pytest.approx(CFG["ground"]["tilt_random_walk"] * np.sqrt(DT))
    assert s_ramp[5] == CFG["ground"]["vertical_sigma"]        # a rover never moves along its own z


def test_failure_tests_name_what_tripped():
    f = CFG["failure"]
    good = (gtsam.Pose3(), np.array([0.5, 0.0, 0.0]), gtsam.imuBias.ConstantBias())
    assert health.check(*good, f) is None
    assert health.check(gtsam.Pose3(), np.array([50.0, 0, 0]), good[2], f)[0] == "speed"
    assert health.check(gtsam.Pose3(), np.array([np.nan, 0, 0]), good[2], f)[0] == "finite"
    big_bg = gtsam.imuBias.ConstantBias(np.zeros(3), np.array([0.0, 0.0, 2.0]))
    test, message = health.check(gtsam.Pose3(), good[1], big_bg, f)
    assert test == "gyro-bias" and "2" in message


def test_measured_spread_recovers_white_noise_under_slow_motion():
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 20.0, 0.01)
    x = np.stack([np.sin(0.5 * t), 0.1 * t, np.zeros_like(t)], axis=1) + 0.3 * rng.standard_normal((t.size, 3))
    assert measured_spread(t, x, 0.1) == pytest.approx(0.3, rel=0.1)


RL_YAML = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "robot_localization" / \
    "test_ekf_localization_node_bag2.yaml"


def test_selection_from_robot_localization_parameters():
    doc = {"two_d_mode": True, "sensor_timeout": 0.2, "odom0": "/wheels", "imu0": "/imu",
           "odom0_config": [False, False, False, False, False, False, True, False, False,
                            False, False, False, False, False, False],
           "imu0_config": [False, False, False, True, True, True, False, False, False,
                           False, False, True, False, False, False],
           "imu0_differential": True, "twist0": "/other",
           "twist0_config": [False] * 6 + [True] + [False] * 8}
    sel = selection_from_rl(parse_rl_params(doc, "ekf.yaml"))
    assert sel.two_d_mode and sel.sensor_timeout == 0.2
    assert sel.wheel.topic == "/wheels" and sel.wheel.twist == {"vx"} and not sel.wheel.pose
    assert sel.imu.orientation == {"roll", "pitch", "yaw"} and sel.imu.differential
    assert sel.imu.gyro and not sel.imu.accel
    text = " ".join(sel.notes)
    assert "twist0" in text and "not fused" in text                     # what it cannot honour, it says
    assert "vyaw only" in text                                          # one gyro axis: all three integrated
