"""The smoother on what real robots do, simulated with truth: ramps (3D ground, IMU orientation through an
upside-down mount), skid steer (a wrong wheel yaw rate the config leaves out), standstills."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path

from graphfuse import registry
from graphfuse.metrics import evaluate_states, truth_from_recording
from graphfuse.sim import load_scenario, simulate

ROOT = scenario_path("loop").parents[1]
SKID_YAML = ROOT / "baselines" / "ekf" / "configs" / "sim_rover_skid_steer.yaml"
FUSES_WHEEL_YAW = ROOT / "baselines" / "ekf" / "configs" / "sim_rover.yaml"


def run(name, rec, config=None, **options):
    return registry.run_estimator(name, rec, registry.get(name).load_config(config, **options))


def relative_z_rms(states, truth) -> float:
    """RMS of the height change since the start, estimate against truth (the odom frame starts at z = 0)."""
    t, tt = states.t / 1e9, truth.t / 1e9
    m = (tt >= t[0]) & (tt <= t[-1])
    z = np.interp(tt[m], t, states.pose[:, 2]) - states.pose[0, 2]
    zt = truth.pose[m, 2] - np.interp(t[0], tt, truth.pose[:, 2])
    return float(np.sqrt(np.mean((z - zt) ** 2)))


@pytest.fixture(scope="module")
def ramps():
    rec = simulate(load_scenario(scenario_path("ramps")))
    return rec, truth_from_recording(rec.split_truth()[1])


def test_ramps_height_and_tilt_followed_through_the_imu_orientation(ramps):
    """9.5 / 7.6 degree ramps and a cross slope: the 3D-ground smoother follows the height change (measured
    0.005 m rms over a 1.05 m climb) and roll/pitch (0.09 deg rms); two_d_mode, which holds the rover level,
    cannot (0.10 m)."""
    rec, truth = ramps
    log = run("smoother", rec)
    assert log.meta["resets"] == 0 and log.meta["orientation_factors"] > 1000
    assert np.all(np.isfinite(log.states.pose)) and np.all(np.isfinite(log.smoothed.pose))
    z3d = relative_z_rms(log.smoothed, truth)
    assert z3d < 0.03, z3d
    m = evaluate_states(log.states, truth)
    tilt = m.series["err"][:, 3:5]
    assert np.degrees(np.sqrt(np.mean(tilt ** 2))) < 0.5
    flat = run("smoother", rec, **{"ground.two_d_mode": True})
    assert relative_z_rms(flat.smoothed, truth) > 3 * z3d


@pytest.fixture(scope="module")
def skid():
    rec = simulate(load_scenario(scenario_path("skid_steer")))
    return rec, truth_from_recording(rec.split_truth()[1])


def test_skid_steer_wheel_yaw_left_out_by_the_config(skid):
    """The wheels report 0.6 x the true yaw rate and claim 0.01 rad/s: fusing it (sim_rover.yaml) turns the
    estimate by tens of degrees; the skid-steer YAML leaves vyaw out, as robot_localization advises, and the
    gyro carries yaw (measured: SE(2)-aligned ATE 0.11 m against 7.3 m, final heading -3.8 deg against 90)."""
    rec, truth = skid
    good = evaluate_states(run("smoother", rec, str(SKID_YAML)).smoothed, truth)
    bad = evaluate_states(run("smoother", rec, str(FUSES_WHEEL_YAW)).smoothed, truth)
    assert good.ate_se2.rmse < 0.3 and abs(np.degrees(good.heading.final)) < 10
    assert bad.ate_se2.rmse > 5 * good.ate_se2.rmse


def test_nothing_drifts_while_the_rover_stands(skid):
    """Two 10 s standstills mid-route, the wheels' yaw not fused: the zero-velocity and no-rotation factors keep
    the smoothed pose still (measured 0.25 mm and 0.06 mrad)."""
    rec, truth = skid
    log = run("smoother", rec, str(SKID_YAML))
    assert log.meta["standstills"] >= 3                       # the start and the two mid-route stops
    tt = truth.t / 1e9
    still = (np.linalg.norm(truth.twist[:, :2], axis=1) < 1e-9) & (np.abs(truth.twist[:, 5]) < 1e-9)
    starts = np.flatnonzero(still & ~np.r_[False, still[:-1]])        # first sample of each still run
    ends = np.flatnonzero(still & ~np.r_[still[1:], False])            # its last sample
    windows = [(tt[a] + 0.5, tt[b] - 0.5) for a, b in zip(starts, ends) if tt[b] - tt[a] > 5 and tt[a] > tt[0] + 1]
    assert len(windows) >= 2
    st = log.smoothed
    t = st.t / 1e9
    for a, b in windows:
        pa, pb = ([np.interp(x, t, st.pose[:, i]) for i in (0, 1, 5)] for x in (a, b))
        assert np.hypot(pb[0] - pa[0], pb[1] - pa[1]) < 0.005 and abs(pb[2] - pa[2]) < 0.001


def test_per_axis_twist_floor_distrusts_an_overconfident_wheel_yaw_rate(skid):
    """Without a YAML the smoother fuses the wheels' yaw rate; a per-axis floor on its sigma
    (`wheel.min_twist_sigmas`) is the smoother's own way to distrust it (measured: final heading -46 deg ->
    -5 deg, SE(2)-aligned smoothed ATE 0.34 -> 0.04 m)."""
    rec, truth = skid
    plain = evaluate_states(run("smoother", rec).smoothed, truth)
    floored = evaluate_states(run("smoother", rec, **{"wheel.min_twist_sigmas": [0.0, 0.0, 0.3]}).smoothed, truth)
    assert abs(floored.heading.final) < 0.25 * abs(plain.heading.final)
    assert floored.ate_se2.rmse < 0.5 * plain.ate_se2.rmse


def test_a_moving_start_on_a_slope_finds_its_tilt_from_gravity():
    """No IMU orientation and no still start (the rover is already driving on the 6.7 deg cross slope): the start
    is taken as level with a loose roll/pitch prior, and gravity in the preintegration corrects it within a second
    (measured: roll error 0.19 deg at 1 s; with a tight 0.01 rad prior it was 2.5 deg, 3.5 deg at 10 s)."""
    rec = simulate(load_scenario(scenario_path("ramps"), overrides={"route": {"initial_hold": 0.0}}))
    truth = truth_from_recording(rec.split_truth()[1])
    assert np.degrees(truth.pose[0, 3]) > 6.0
    log = run("smoother", rec, **{"imu.orientation": "none"})
    assert any("initial roll/pitch level" in m for m in log.diagnostics.message)
    m = evaluate_states(log.states, truth)
    t = (m.series["t"] - m.series["t"][0]) / 1e9
    err = np.degrees(np.abs(m.series["err"][np.searchsorted(t, 1.0), 3:5]))
    assert np.all(err < 1.0), err
