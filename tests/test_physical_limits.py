"""Every estimator guards its own state: a measurement beyond a declared physical limit, or without a usable
field, is set aside with a diagnostic naming topic, message and field; the rest is fused; nothing absurd or
non-finite is ever logged. The examples are the audit's (issue 12)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import scenario_path

from baselines.amcl import AMCL
from baselines.ekf import EKF
from graphfuse import registry
from graphfuse.metrics import evaluate_states, truth_from_recording
from graphfuse.sim import load_scenario, simulate

CONFIGS = Path(__file__).resolve().parents[1] / "baselines" / "ekf" / "configs"


@pytest.fixture(scope="module")
def sts():
    return simulate(load_scenario(scenario_path("straight_turn_straight")))


def _with(rec, topic, field, index, column, value):
    out = rec.copy()
    arr = out[topic][field].copy()
    arr[index, column] = value
    out[topic].data[field] = arr
    return out


def _ate(log, rec):
    return evaluate_states(log.states, truth_from_recording(rec.split_truth()[1])).ate.rmse


def _text(log):
    return "\n".join(log.diagnostics.message)


@pytest.mark.parametrize("name", ["ekf", "ekf+bias"])
def test_ekf_skips_a_1e30_gyro_sample_and_a_1e30_speed(sts, name):
    """Before: one gyro sample of 1e30 wrote 2e51 m (or NaN) with exit 0."""
    clean = registry.run_estimator(name, sts, registry.get(name).load_config(None))
    bad = _with(_with(sts, "/imu/data", "angular_velocity", 1500, 2, 1e30), "/wheel/odom", "linear", 800, 0, 1e30)
    log = registry.run_estimator(name, bad, registry.get(name).load_config(None))
    text = _text(log)
    assert "/imu/data: message 1500 skipped: angular rate beyond the physical limit 35 rad/s" in text
    assert "/wheel/odom: message 800 skipped: velocity beyond the physical limit 10 m/s" in text
    assert np.all(np.isfinite(log.states.pose)) and np.abs(log.states.pose[:, :3]).max() < 100
    assert abs(_ate(log, bad) - _ate(clean, sts)) < 0.05


def test_ekf_all_zero_odometry_quaternion_keeps_the_position(sts, tmp_path):
    """Odometry whose quaternion is all zero (no orientation from the driver), the config fusing x and y only:
    the position is still fused, as robot_localization substitutes the identity; no warning per message. With
    the yaw fused, those messages are skipped, named once or a few times, not once each."""
    bad = sts.copy()
    q = bad["/wheel/odom"]["orientation"].copy()
    q[:] = 0.0
    bad["/wheel/odom"].data["orientation"] = q
    text = (CONFIGS / "sim_rover.yaml").read_text()
    xy = text.replace("odom0_config: [false, false, false,", "odom0_config: [true,  true,  false,")
    (tmp_path / "xy.yaml").write_text(xy)
    log = EKF.run(bad.split_truth()[0], EKF.load_config(str(tmp_path / "xy.yaml")))
    assert "orientation quaternion" not in _text(log)
    fused = log.innovations.variables[log.innovations.sensor == "/wheel/odom"]
    assert sum("x" in str(v).split(",") for v in fused) > 1000                        # the position is fused
    xyyaw = xy.replace("""odom0_config: [true,  true,  false,
                      false, false, false,""", """odom0_config: [true,  true,  false,
                      false, false, true,""")
    assert xyyaw != xy
    (tmp_path / "xyyaw.yaml").write_text(xyyaw)
    log = EKF.run(bad.split_truth()[0], EKF.load_config(str(tmp_path / "xyyaw.yaml")))
    lines = [m for m in log.diagnostics.message if "orientation quaternion" in m]
    assert 1 <= len(lines) <= 4 and "more messages skipped" in lines[-1]


def test_amcl_odometry_spike_nan_and_reset(sts):
    """Odometry x = 1e30 in one message (before: states at 8.9e28 m), a NaN position (before: a NaN state), and a
    lasting 50 m jump (a driver reset): held, dropped, taken as no motion; each said; the estimate stays sane."""
    clean_log = AMCL.run(sts.split_truth()[0], AMCL.load_config(None))
    spike = _with(sts, "/wheel/odom", "position", 800, 0, 1e30)
    spike = _with(spike, "/wheel/odom", "position", 900, 1, np.nan)
    odom = spike["/wheel/odom"]
    pos = odom["position"].copy()
    pos[1200:, 0] += 50.0
    odom.data["position"] = pos
    log = AMCL.run(spike.split_truth()[0], AMCL.load_config(None))
    text = _text(log)
    assert "1 odometry spikes faster than max_odom_speed 10 m/s" in text
    assert "odometry messages dropped: NaN or infinite value in the position" in text and "(first: message 900)" in text
    assert "odometry jumps 50 m at one message and stays there" in text
    assert np.all(np.isfinite(log.states.pose))
    assert abs(_ate(log, spike) - _ate(clean_log, sts)) < 0.1


def test_ekf_state_check_never_logs_an_absurd_state(sts):
    """With the input limits lifted (an option), a 1e30 gyro sample reaches the filter: the per-cycle state check
    restores the last good state with an ERROR instead of logging 1e51 m."""
    bad = _with(sts, "/imu/data", "angular_velocity", 1500, 2, 1e30)
    log = EKF.run(bad.split_truth()[0], EKF.load_config(None, max_angular_rate=1e40))
    assert any("restored the last good state" in m for lvl, m in zip(log.diagnostics.level, log.diagnostics.message)
               if lvl == 2)
    assert np.all(np.isfinite(log.states.pose)) and np.abs(log.states.pose[:, :3]).max() < 1e6


def test_checker_reports_what_the_estimators_would_set_aside(sts):
    """`graphfuse check` names the same messages and limits the estimators do, in the same words."""
    from graphfuse.contracts import check_recording
    bad = _with(_with(sts, "/imu/data", "angular_velocity", 1500, 2, 1e30), "/wheel/odom", "linear", 800, 0, 1e30)
    found = [f for f in check_recording(bad).findings if f.code == "physical-limits"]
    text = " | ".join(f.message for f in found)
    assert all(f.level == "warn" for f in found)
    assert "angular_velocity beyond the physical limit 35 rad/s" in text and "message 1500" in text
    assert "linear beyond the physical limit 10 m/s" in text and "message 800" in text
    assert not [f for f in check_recording(sts).findings if f.code == "physical-limits" and f.level != "ok"]


def test_amcl_state_check_never_logs_an_absurd_state(sts):
    """With max_odom_speed lifted (an option), an odometry x of 1e30 reaches the particles: the per-step state
    check restores the last good particle set with an ERROR instead of logging a state at 1e30 m."""
    bad = _with(sts, "/wheel/odom", "position", 800, 0, 1e30)
    log = AMCL.run(bad.split_truth()[0], AMCL.load_config(None, max_odom_speed=1e40))
    errors = [m for lvl, m in zip(log.diagnostics.level, log.diagnostics.message) if lvl == 2]
    assert any("restored the last good particle set" in m for m in errors), errors
    assert np.all(np.isfinite(log.states.pose)) and np.abs(log.states.pose[:, :3]).max() < 1e3


def test_a_broken_static_transform_stops_every_estimator_in_the_words_the_checker_uses(sts):
    """Before: a NaN in /tf_static went into the smoother as a NaN lever arm and died in a RuntimeError. Now each
    estimator stops with one line naming the message and frames, and `check` reports the same line as an error."""
    from graphfuse.contracts import check_recording
    from graphfuse.errors import GraphfuseError
    bad = sts.copy()
    tr = bad["/tf_static"]["translation"].copy()
    tr[0, 1] = np.nan
    bad["/tf_static"].data["translation"] = tr
    found = [f for f in check_recording(bad).findings if f.code == "tf-static-broken"]
    assert len(found) == 1 and found[0].level == "error"
    assert "/tf_static message 0 (base_link -> imu_link): translation not finite" in found[0].message
    for name in ("ekf", "smoother", "amcl"):
        with pytest.raises(GraphfuseError) as e:
            registry.run_estimator(name, bad, registry.get(name).load_config(None))
        assert "/tf_static message 0 (base_link -> imu_link): translation not finite" in str(e.value)


@pytest.mark.parametrize("kind", ["nonfinite", "negative-variance", "zero-quaternion", "stamps-backwards"])
def test_check_and_the_estimators_name_a_set_aside_message_in_the_same_words(sts, tmp_path, kind):
    """One phrase per reason (graphfuse.reasons): what `check` predicts is what the EKF, the smoother and AMCL say
    when they set the message aside, each naming the message."""
    from graphfuse import reasons
    from graphfuse.contracts import check_recording
    bad, ekf_cfg, expect = sts.copy(), None, ["ekf", "smoother"]
    if kind == "nonfinite":
        bad, phrase, i = _with(sts, "/wheel/odom", "linear", 800, 0, np.nan), reasons.NONFINITE, 800
    elif kind == "negative-variance":
        cov = bad["/imu/data"]["angular_velocity_covariance"].copy()
        cov[1500, 2, 2] = -1.0
        bad["/imu/data"].data["angular_velocity_covariance"] = cov
        phrase, i = reasons.NEGATIVE_VARIANCE, 1500
        expect = ["ekf"]               # the smoother fuses the gyro with the noise measured from the data
    elif kind == "zero-quaternion":
        q = bad["/wheel/odom"]["orientation"].copy()
        q[700] = 0.0
        bad["/wheel/odom"].data["orientation"] = q
        phrase, i, expect = reasons.BAD_QUATERNION, 700, ["ekf", "amcl"]
        text = (CONFIGS / "sim_rover.yaml").read_text().replace("""                      false, false, false,
                      true,  true,  false,
                      false, false, true,""", """                      false, false, true,
                      true,  true,  false,
                      false, false, true,""", 1)
        (tmp_path / "yaw.yaml").write_text(text)
        ekf_cfg = str(tmp_path / "yaw.yaml")          # the EKF fuses the odometry's yaw here
    else:
        t = bad["/wheel/odom"]
        stamp = t.stamp.copy()
        stamp[800] = stamp[799] - 10**6
        t.stamp = stamp
        phrase, i = reasons.STAMP_BACKWARDS, 800
    said = [f.message for f in check_recording(bad).findings if f.level != "ok" and phrase in f.message]
    assert said and f"first: message {i}" in said[0], said
    for name in expect:
        cfg = registry.get(name).load_config(ekf_cfg if name == "ekf" else None)
        text = _text(registry.run_estimator(name, bad, cfg))
        assert phrase in text and f"message {i}" in text, f"{name}: {text[:2000]}"


def test_ekf_bias_says_when_its_gyro_bias_estimate_passes_any_real_gyros(shared_data):
    """On the Jackal's test2.bag with the default sensor set, the wheels' yaw rate disagrees with the gyro and the
    bias state absorbs it (before: -0.5 rad/s and 85 m, with 0 errors). Now an ERROR names the bias; with the
    limit raised (an option) the same run says nothing, so the message comes from the limit."""
    from graphfuse.io.bag import read_bag
    rec = read_bag(shared_data / "robot_localization" / "test2.bag")
    est = registry.get("ekf+bias")
    log = registry.run_estimator("ekf+bias", rec, est.load_config(None))
    errors = [m for lvl, m in zip(log.diagnostics.level, log.diagnostics.message) if lvl == 2]
    assert any("gyro bias estimate" in m and "beyond the physical limit 0.1 rad/s" in m for m in errors), errors
    quiet = registry.run_estimator("ekf+bias", rec, est.load_config(None, max_gyro_bias=10.0))
    assert not any("gyro bias estimate" in m for m in quiet.diagnostics.message)
