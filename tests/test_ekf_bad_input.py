"""Bad config and bad messages: clear diagnostics or one-line errors, never a crash."""
from pathlib import Path

import numpy as np
import pytest

from baselines.ekf import EKF
from graphfuse.errors import GraphfuseError
from graphfuse.io.rl_params import load_rl_params
from graphfuse.sim import load_scenario, simulate

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "straight_turn_straight.toml"


@pytest.fixture(scope="module")
def clean():
    return simulate(load_scenario(SCENARIO), seed=5).split_truth()[0]


def _messages(log):
    return "\n".join(log.diagnostics.message)


def test_bad_messages_are_skipped_with_diagnostics(clean):
    rec = clean.copy()
    w, imu = rec["/wheel/odom"], rec["/imu/data"]
    w["linear"][100, 0] = np.nan
    w["twist_covariance"][200, 0, 0] = -1e-3
    imu.stamp[300] = imu.stamp[290]                    # goes backwards
    imu["angular_velocity"][400, 2] = np.inf
    log = EKF.run(rec, EKF.load_config(None))
    text = _messages(log)
    assert "/wheel/odom: message 100 skipped: NaN" in text
    assert "/wheel/odom: message 200 skipped: negative variance" in text
    assert "/imu/data: message 300 skipped: header stamp older" in text
    assert "/imu/data: message 400 skipped: NaN or infinite" in text
    assert np.all(np.isfinite(log.states.pose)) and np.all(np.isfinite(log.states.pose_cov))
    good = EKF.run(clean, EKF.load_config(None))
    assert len(log.innovations) == len(good.innovations) - 4


def test_all_zero_quaternion_is_skipped(tmp_path, clean):
    rec = clean.copy()
    imu = rec["/imu/data"]
    imu["orientation"][:] = [0.0, 0.0, 0.0, 1.0]
    imu["orientation_covariance"][:] = np.eye(3) * 0.01
    imu["orientation"][50] = 0.0
    cfg = Path(__file__).resolve().parents[1] / "baselines" / "ekf" / "configs" / "sim_rover.yaml"
    text = cfg.read_text().replace("""imu0_config: [false, false, false,
                      false, false, false,""", """imu0_config: [false, false, false,
                      false, false, true,""")
    (tmp_path / "c.yaml").write_text(text)
    log = EKF.run(rec, EKF.load_config(str(tmp_path / "c.yaml")))
    assert "message 50 skipped: invalid (all-zero" in _messages(log)
    assert np.all(np.isfinite(log.states.pose))


def test_dropout_gives_timeout_and_growing_covariance(clean):
    rec = clean.copy()
    t0 = rec.start_ns
    for name in ("/wheel/odom", "/imu/data"):
        t = rec[name]
        keep = (t.stamp < t0 + 20_000_000_000) | (t.stamp > t0 + 22_000_000_000)
        rec.topics[name] = t.select(keep)
    log = EKF.run(rec, EKF.load_config(None))
    assert "sensor timeout" in _messages(log) and "resumed" in _messages(log)
    st = log.states
    gap = (st.t > t0 + 20_100_000_000) & (st.t < t0 + 22_000_000_000)
    # robot_localization predicts once every sensor_timeout (0.1 s) while nothing arrives: ~19 in 1.9 s
    assert 15 <= gap.sum() <= 20
    var = st.pose_cov[gap, 0, 0]
    assert np.all(np.diff(var) > 0)


def test_missing_transform_names_the_frame(clean):
    rec = clean.copy()
    del rec.topics["/tf_static"]
    with pytest.raises(GraphfuseError, match="imu_link"):
        EKF.run(rec, EKF.load_config(None))
    log = EKF.run(rec, EKF.load_config(None, static_tf=["0.1 0 0.2 1.5707963267948966 0 0 base_link imu_link"]))
    assert len(log.states) > 1000


def test_missing_topic_is_a_diagnostic(clean):
    rec = clean.copy()
    del rec.topics["/imu/data"]
    log = EKF.run(rec, EKF.load_config(None))
    assert "imu0: the bag has no sensor_msgs/msg/Imu topic: running without it" in _messages(log)
    assert len(log.states) > 1000
    # a config that names the topic: an error, and the sensor is listed as absent (the CLI exits 3)
    from baselines.ekf import DEFAULT_CONFIG
    log = EKF.run(rec, EKF.load_config(str(DEFAULT_CONFIG)))
    assert "topic /imu/data is not in the input" in _messages(log)
    assert log.meta["absent_sensors"] == ["imu0 (/imu/data)"]


@pytest.mark.parametrize("text, match", [
    ("odom0: /o\nodom0_config: [true, false]\n", r"odom0_config: expected a list of 15 booleans, found 2"),
    ("process_noise_covariance: [1, 2, 3]\n", r"process_noise_covariance: expected a list of 225 or 15 numbers"),
    ("process_noise_covariance: [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, -1]\n", "positive semi-definite"),
    ("frequency: fast\n", r"frequency: expected a finite number, found str"),
    ("frequency: 0\n", r"frequency: expected a number > 0"),
    ("odom0: /o\nodom0_queue_size: 2.5\n", r"odom0_queue_size: expected an integer"),
    ("world_frame: earth\n", r"world_frame: expected the map_frame"),
    ("imu0: /i\nimu0_twist_rejection_threshold: -1\n", r"imu0_twist_rejection_threshold: expected a number >= 0"),
    ("[1, 2\n", "not valid YAML"),
])
def test_bad_config_is_one_line_error(tmp_path, text, match):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(GraphfuseError, match=match) as e:
        load_rl_params(f)
    assert "\n" not in str(e.value) and str(f) in str(e.value)


def test_unknown_keys_and_gaps_warn(tmp_path):
    f = tmp_path / "w.yaml"
    f.write_text("n:\n  ros__parameters:\n    odom0: /o\n    odom0_config: [false, false, false, false, false, false,"
                 " true, false, false, false, false, true, false, false, false]\n    odom0_fancy: 1\n"
                 "    frequncy: 30\n    odom2: /x\n    imu0: /i\n    imu0_angular_velocity_rejection_threshold: 3\n"
                 "    use_control: true\n")
    p = load_rl_params(f)
    text = "\n".join(p.warnings)
    assert "unknown key 'odom0_fancy'" in text and "unknown key 'frequncy'" in text
    assert "odom2: not read, because odom1 is missing" in text
    assert "use_control: a robot_localization parameter that graphfuse does not implement" in text
    assert p.sensor("imu0").twist_rejection_threshold == 3.0
    assert [s.name for s in p.sensors] == ["odom0", "imu0"]


def test_duplicated_config_warns_in_log(clean):
    from baselines.ekf import DUPLICATED_CONFIG
    log = EKF.run(clean, EKF.load_config(str(DUPLICATED_CONFIG)))
    assert "duplicated evidence" in _messages(log)


def test_options():
    cfg = EKF.load_config(None, imu_variance_scale=10)
    assert cfg.imu_variance_scale == 10.0
    with pytest.raises(GraphfuseError, match="unknown option 'imu_scale'"):
        EKF.load_config(None, imu_scale=10)
    with pytest.raises(GraphfuseError, match="imu_variance_scale"):
        EKF.load_config(None, imu_variance_scale=-1)
