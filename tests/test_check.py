"""The input-contract checker: the issue's acceptance cases on straight_turn_straight, the real test2.bag,
bad input through the CLI, the maths on synthetic signals, and 'inject then check never crashes'."""
from __future__ import annotations

import functools
import json
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from graphfuse import faults as F
from graphfuse.cli import main
from graphfuse.contracts import (check_recording, covariance_stats, estimate_time_offset, find_gaps,
                                 mean_with_sigma, stamp_stats)
from graphfuse.io.bag import write_bag
from graphfuse.recording import Recording, Topic
from graphfuse.io.rl_params import load_rl_params

from conftest import scenario_path


@functools.lru_cache(maxsize=1)
def _sts() -> Recording:
    from graphfuse.sim import load_scenario, simulate
    return simulate(load_scenario(scenario_path("straight_turn_straight")))


@functools.lru_cache(maxsize=1)
def _nominal_report():
    return check_recording(_sts())


def _one(report, code, topic=None):
    found = report.find(code, topic)
    assert len(found) == 1, f"expected one '{code}' finding, got {[(f.level, f.message) for f in report.findings]}"
    return found[0]


# ---- acceptance on straight_turn_straight ----------------------------------------------------------------
def test_nominal_has_no_errors():
    r = _nominal_report()
    assert r.errors == [], [f.message for f in r.errors]
    assert r.exit_code() == 0
    off = _one(r, "time-offset", "/imu/data")
    assert off.level == "ok" and abs(off.values["offset_s"]) < 0.005
    assert off.values["correlation"] > 0.95
    assert _one(r, "frames", "/imu/data").level == "ok"
    # Truth topics are listed, not checked.
    assert {f.topic for f in r.find("truth")} == {"/ground_truth/odom", "/ground_truth/gyro_bias",
                                                 "/ground_truth/accel_bias"}
    json.dumps(r.to_dict())


def test_stationary_gyro_bias_within_3_sigma_of_truth():
    rec = _sts()
    f = _one(_nominal_report(), "gyro-bias", "/imu/data")
    truth = rec["/ground_truth/gyro_bias"]["vector"][0]
    assert truth[2] == pytest.approx(0.01)
    for k in range(3):
        assert abs(f.values["bias"][k] - truth[k]) < 3 * f.values["sigma"][k]
    assert 0.0003 < f.values["sigma"][2] < 0.003     # 500 samples of 0.02 rad/s white noise: ~0.0009
    assert f.level == "warn" and "deg/min" in f.message


def test_time_offset_of_100_ms_is_estimated_within_5_ms():
    r = check_recording(F.time_offset(_sts(), "imu", 0.100))
    f = _one(r, "time-offset", "/imu/data")
    assert f.level == "error"
    assert f.values["offset_s"] == pytest.approx(0.100, abs=0.005)
    assert "+9" in f.message or "+10" in f.message
    assert r.exit_code() == 2
    # The same fault is visible in the header-vs-receive lag.
    assert _one(r, "stamp-ahead", "/imu/data").values["lag_ms_median"] == pytest.approx(-98.0, abs=0.5)


def test_sign_flip_is_reported_with_its_correlation():
    r = check_recording(F.imu_sign_flip(_sts(), "z"))
    f = _one(r, "yaw-rate-sign", "/imu/data")
    assert f.level == "error" and f.values["correlation"] < -0.9
    assert f"{f.values['correlation']:+.2f}" in f.message
    # z down at rest violates REP-103 as well.
    assert _one(r, "rep103-gravity", "/imu/data").level == "error"


@pytest.mark.parametrize("start, end", [(20.0, 24.0), (30.0, 40.0)])
def test_dropout_is_reported_with_its_interval(start, end):
    rec = _sts()
    r = check_recording(F.dropout(rec, "imu", start, end))
    f = _one(r, "gap", "/imu/data")
    (a, b), = f.values["intervals"]
    bag_end = (rec.end_ns - rec.start_ns) * 1e-9
    assert a == pytest.approx(start, abs=0.02)
    assert b == pytest.approx(min(end, bag_end), abs=0.02)
    assert f"{a:.2f}-{b:.2f} s" in f.message
    assert not _nominal_report().find("gap")


def test_competing_tf_names_both_owners():
    r = check_recording(F.competing_tf(_sts(), rate=20.0, dx=0.05, dyaw=0.02))
    f = _one(r, "tf-owners", "/tf")
    assert f.level == "error"
    one, two = f.values["owners"]
    assert one["rate_hz"] == pytest.approx(50.0, rel=0.02) and one["matches"] == "/wheel/odom"
    assert two["rate_hz"] == pytest.approx(20.0, rel=0.02) and "matches" not in two
    assert two["offset_m"] == pytest.approx(0.05, abs=0.005)
    assert two["offset_yaw_rad"] == pytest.approx(0.02, abs=0.002)
    assert "owner 1" in f.message and "owner 2" in f.message and "matches /wheel/odom" in f.message


def test_a_single_odom_tf_owner_in_the_bag_is_a_warning():
    rec = F.competing_tf(_sts())
    tf = rec["/tf"]
    rec.topics["/tf"] = tf.select(np.flatnonzero(np.isin(tf.recv, rec["/wheel/odom"].recv)))   # driver only
    r = check_recording(rec)
    assert not r.find("tf-owners")
    assert _one(r, "tf-owner-in-bag", "/tf").level == "warn"


def _yaml(tmp_path, body: str):
    p = tmp_path / "ekf.yaml"
    p.write_text(textwrap.dedent(body))
    return load_rl_params(p)


def test_duplicated_config_names_the_variables(tmp_path):
    rl = _yaml(tmp_path, """
        ekf_filter_node:
          ros__parameters:
            frequency: 50.0
            odom0: /wheel/odom
            odom0_config: [true,  true,  false,  false, false, true,
                           true,  false, false,  false, false, true,
                           false, false, false]
            imu0: /imu/data
            imu0_config: [false, false, false,  false, false, true,
                          false, false, false,  false, false, true,
                          false, false, false]
            imu1: /imu/data
            imu1_config: [false, false, false,  false, false, false,
                          false, false, false,  false, false, true,
                          true, false, false]
        """)
    r = check_recording(_sts(), rl_params=rl)
    dup = {f.values.get("sensor", ",".join(f.values.get("sensors", []))): f for f in r.find("config-duplicated")}
    odom = dup["odom0"]
    assert odom.values["variables"] == ["x", "y", "yaw", "vx", "vyaw"]
    assert "x, y, yaw, vx, vyaw" in odom.message
    both = dup["imu0,imu1"]
    assert both.values["variables"] == ["vyaw"]
    # imu0 fuses yaw, but the IMU says its orientation is not provided (REP-145).
    unknown = _one(r, "config-fuses-unknown", "/imu/data")
    assert unknown.level == "error" and unknown.values["variables"] == ["yaw"]
    # imu1 fuses ax without removing gravity.
    assert _one(r, "config-gravity", "/imu/data").values["sensor"] == "imu1"


def test_all_false_and_unmeasurable_configs(tmp_path):
    rl = _yaml(tmp_path, """
        frequency: 30.0
        odom0: /wheel/odom
        odom0_config: [false, false, false, false, false, false, true, false, false, false, false, true,
                       true, false, false]
        imu0: /imu/data
        imu0_config: [false, false, false, false, false, false, false, false, false, false, false, false,
                      false, false, false]
        twist0: /no/such/topic
        twist0_config: [false, false, false, false, false, false, true, false, false, false, false, false,
                        false, false, false]
        """)
    r = check_recording(_sts(), rl_params=rl)
    assert _one(r, "config-all-false", "/imu/data").values["sensor"] == "imu0"
    assert _one(r, "config-unmeasurable", "/wheel/odom").values["variables"] == ["ax"]
    assert _one(r, "config-topic-missing", "/no/such/topic").level == "error"
    assert not r.find("config-duplicated")


@pytest.mark.parametrize("fault, code, level", [
    ("wrong-frame imu=imu_lnk", "frame-missing", "error"),
    ("covariance odom=zero", "cov-zero", "warn"),
    ("covariance odom=-1:twist", "cov-not-provided", "warn"),
    ("outliers imu=2:1.0:3", "outliers", "warn"),
])
def test_other_faults_are_detected(fault, code, level):
    r = check_recording(F.parse_fault_spec(fault).apply(_sts()))
    found = [f for f in r.find(code) if f.level == level]
    assert found, [(f.level, f.code, f.message) for f in r.findings if f.level != "ok"]
    if code == "outliers":
        spikes = r.find("faults")[0].values["faults"][0]["effect"]["spikes"]
        assert abs(found[0].values["count"] - spikes) <= 0.1 * spikes     # a few land where they cannot be seen
    if code == "frame-missing":
        assert "imu_lnk" in found[0].message and "imu_link" in found[0].message


def test_nan_and_empty_topic_are_errors():
    rec = _sts().copy()
    rec["/imu/data"]["angular_velocity"][100, 1] = np.nan
    r = check_recording(rec)
    f = _one(r, "nonfinite", "/imu/data")
    assert f.values == {"field": "angular_velocity", "count": 1}
    rec.topics["/imu/data"] = rec["/imu/data"].select(np.zeros(len(rec["/imu/data"]), bool))
    r = check_recording(rec)
    assert _one(r, "empty", "/imu/data").level == "error"
    assert _one(r, "no-imu").level == "error"


# ---- the real bag --------------------------------------------------------------------------------------
def test_real_test2_bag_report_runs(test2_bag, shared_data, capsys):
    cfg = shared_data / "robot_localization" / "test_ekf_localization_node_bag2.yaml"
    rc = main(["check", str(test2_bag), "--config", str(cfg)])
    out = capsys.readouterr().out
    assert rc in (0, 2)
    assert "/jackal_velocity_controller/odom" in out and "/imu/data" in out
    rc = main(["check", str(test2_bag), "--json"])
    doc = json.loads(capsys.readouterr().out)
    codes = {(f["topic"], f["code"]) for f in doc["findings"]}
    # No /tf_static: said so; the IMU is in base_link itself, so it needs no transform.
    assert ("/tf_static", "tf-static-missing") in codes
    assert ("/imu/data", "frames") in codes
    assert doc["topics"]["/imu/data"]["rate_hz"] == pytest.approx(50.0, rel=0.01)


# ---- bad input through the CLI -------------------------------------------------------------------------
def _small_bag(tmp_path, rec, name="b.mcap"):
    rec = rec.copy()
    for t in ("/scan", "/ground_truth/odom"):
        rec.topics.pop(t, None)
    return write_bag(rec, tmp_path / name)


def test_cli_exit_codes_and_json(tmp_path, capsys):
    bag = _small_bag(tmp_path, _sts())
    assert main(["check", str(bag)]) == 0
    out = capsys.readouterr().out
    assert "0 error(s)" in out and "gyro-bias" in out
    assert main(["check", str(bag), "--strict", "--quiet"]) == 1
    capsys.readouterr()
    assert main(["check", str(bag), "--json", "-o", str(tmp_path / "r.json")]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc == json.loads((tmp_path / "r.json").read_text())
    assert doc["summary"]["error"] == 0


def test_cli_bad_bags_exit_2_with_a_message(tmp_path, capsys):
    bag = _small_bag(tmp_path, _sts())
    mcap = next(bag.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])          # truncated
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 50)     # corrupt ROS 1 bag
    for path in (bag, tmp_path / "junk.bag", tmp_path / "missing.bag"):
        assert main(["check", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("graphfuse check: error: ") and str(path) in err and "Traceback" not in err


def test_cli_bag_without_imu_or_with_empty_topic_exits_2(tmp_path, capsys):
    rec = _sts().copy()
    del rec.topics["/imu/data"]
    assert main(["check", str(_small_bag(tmp_path, rec, "noimu.mcap"))]) == 2
    assert "no-imu" in capsys.readouterr().out
    rec = _sts().copy()
    rec.topics["/imu/data"] = rec["/imu/data"].select(np.zeros(len(rec["/imu/data"]), bool))
    assert main(["check", str(_small_bag(tmp_path, rec, "empty.mcap"))]) == 2
    out = capsys.readouterr().out
    assert "/imu/data" in out and "has no messages" in out


def test_cli_missing_config_exits_2(tmp_path, capsys):
    bag = _small_bag(tmp_path, _sts())
    assert main(["check", str(bag), "--config", str(tmp_path / "none.yaml")]) == 2
    assert "none.yaml: no such parameter file" in capsys.readouterr().err


# ---- the maths -----------------------------------------------------------------------------------------
def test_stamp_stats_and_gaps():
    stamp = np.array([0, 10, 20, 20, 15, 40], np.int64) * 1_000_000
    s = stamp_stats(stamp, stamp + 2_000_000)
    assert s["count"] == 6 and s["non_monotonic"] == 1 and s["duplicates"] == 1
    assert s["rate_hz"] == pytest.approx(100.0) and s["lag_ms_median"] == pytest.approx(2.0)
    assert find_gaps(np.array([0.0, 0.1, 0.2, 1.5, 1.6]), 0.5) == [(0.2, 1.5)]


def test_covariance_stats():
    good = np.tile(np.diag([1e-3, 1e-3, 1e-2]), (4, 1, 1))
    bad = good.copy()
    bad[0] = 0
    bad[1, 0, 0] = -1
    bad[2, 1, 1] = -0.5
    bad[3, 0, 1] = 5.0
    s = covariance_stats(bad)
    assert (s["zero"], s["not_provided"], s["negative"], s["asymmetric"]) == (1, 1, 1, 1)
    assert s["not_psd"] == 2        # the negative variance and the asymmetric one's symmetric part
    assert covariance_stats(good)["not_psd"] == 0


@settings(max_examples=25, deadline=None)
@given(offset=st.floats(-0.3, 0.3), seed=st.integers(0, 2**31 - 1))
def test_estimate_time_offset_recovers_a_known_shift(offset, seed):
    rng = np.random.default_rng(seed)
    t_ref = np.arange(0, 30, 0.02)
    t_sig = np.arange(0, 30, 0.01) + rng.uniform(0, 0.01)
    rate = lambda t: 0.5 * np.sin(0.7 * t) + 0.3 * np.sin(2.1 * t + 1.0)   # noqa: E731
    est = estimate_time_offset(t_ref, rate(t_ref) + rng.normal(0, 0.01, t_ref.size),
                               t_sig + offset, rate(t_sig) + rng.normal(0, 0.01, t_sig.size))
    assert est.offset_s == pytest.approx(offset, abs=0.003)
    assert est.correlation > 0.95 and est.scale == pytest.approx(1.0, abs=0.05)


def test_mean_with_sigma_accounts_for_correlation():
    rng = np.random.default_rng(3)
    white = rng.normal(0.01, 0.02, 5000)
    m, s, n = mean_with_sigma(white)
    assert abs(m - 0.01) < 3 * s and s == pytest.approx(0.02 / np.sqrt(5000), rel=0.1)
    ar = np.empty(5000)
    ar[0] = 0
    for i in range(1, 5000):
        ar[i] = 0.9 * ar[i - 1] + rng.normal(0, 0.02)
    _, s_ar, n_ar = mean_with_sigma(ar)
    assert n_ar < 5000 / 10 and s_ar > 3 * np.std(ar) / np.sqrt(5000)


# ---- inject then check never crashes -------------------------------------------------------------------
_topics = st.sampled_from(["imu", "odom", "/scan", "/tf_static"])
_fault = st.one_of(
    st.builds(lambda a, t: {"kind": "imu-sign", "axis": a, "topic": "imu"}, st.sampled_from("xyz"), _topics),
    st.builds(lambda t, o: {"kind": "time-offset", "topic": t, "offset": o}, _topics, st.floats(-5, 5)),
    st.builds(lambda t, a, d: {"kind": "dropout", "topic": t, "start": a, "end": a + d}, _topics,
              st.floats(0, 40), st.floats(0.01, 40)),
    st.builds(lambda t, r, s, seed: {"kind": "outliers", "topic": t, "rate": r, "size": s, "seed": seed},
              st.sampled_from(["imu", "odom"]), st.floats(0.01, 100), st.floats(1e-6, 100), st.integers(0, 99)),
    st.builds(lambda r, dx, dyaw: {"kind": "competing-tf", "rate": r, "dx": dx, "dyaw": dyaw},
              st.floats(0.2, 200), st.floats(-1, 1), st.floats(-1, 1)),
    st.builds(lambda t, f: {"kind": "wrong-frame", "topic": t, "frame": f}, _topics,
              st.sampled_from(["base_link", "odom", "x", "imu_link"])),
    st.builds(lambda t, m: {"kind": "covariance", "topic": t, "mode": m}, st.sampled_from(["imu", "odom"]),
              st.sampled_from(["zero", "unknown"])),
    st.builds(lambda f: {"kind": "covariance-scale", "topic": "imu", "factor": f}, st.floats(1e-6, 1e6)),
    st.builds(lambda a, d, f, w: {"kind": "wheel-slip", "start": a, "end": a + d, "factor": f, "yaw_rate": w},
              st.floats(0, 40), st.floats(0.01, 10), st.floats(0, 5), st.floats(-2, 2)),
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_fault, min_size=1, max_size=3))
def test_inject_then_check_never_crashes(specs):
    rec = _sts()
    for spec in specs:
        try:
            rec = F.parse_fault_spec(spec).apply(rec)
        except Exception as e:       # only a user-facing error may refuse a fault (e.g. sign flip of a scan)
            from graphfuse.errors import GraphfuseError
            assert isinstance(e, GraphfuseError), repr(e)
    report = check_recording(rec)
    json.dumps(report.to_dict())
    assert report.exit_code() in (0, 2) and report.exit_code(strict=True) in (0, 1, 2)


@settings(max_examples=15, deadline=None)
@given(n=st.integers(0, 30), nan_at=st.integers(0, 29), seed=st.integers(0, 1000))
def test_tiny_synthetic_recordings_never_crash(n, nan_at, seed):
    rng = np.random.default_rng(seed)
    stamp = np.sort(rng.integers(0, 10**10, n)).astype(np.int64)
    imu = Topic("/imu", "sensor_msgs/msg/Imu", stamp, stamp + 1000, np.full(n, "imu"), {
        "orientation": rng.normal(size=(n, 4)), "orientation_covariance": rng.normal(size=(n, 3, 3)),
        "angular_velocity": rng.normal(size=(n, 3)), "angular_velocity_covariance": rng.normal(size=(n, 3, 3)),
        "linear_acceleration": rng.normal(size=(n, 3)),
        "linear_acceleration_covariance": rng.normal(size=(n, 3, 3))})
    if n:
        imu.data["angular_velocity"][nan_at % n] = np.nan
    odom = Topic("/odom", "nav_msgs/msg/Odometry", stamp, stamp, np.full(n, "odom"), {
        "child_frame_id": np.full(n, "base_link"), "position": rng.normal(size=(n, 3)),
        "orientation": rng.normal(size=(n, 4)), "pose_covariance": np.zeros((n, 6, 6)),
        "linear": rng.normal(size=(n, 3)), "angular": rng.normal(size=(n, 3)), "twist_covariance": np.zeros((n, 6, 6))})
    report = check_recording(Recording({"/imu": imu, "/odom": odom}))
    json.dumps(report.to_dict(), allow_nan=False)          # strict JSON, whatever the input
    assert report.exit_code() in (0, 2)
    if n == 0:
        assert report.exit_code() == 2                      # empty topics are errors, named


def test_wheel_slip_burst_is_seen_against_the_imu():
    r = check_recording(F.wheel_slip(_sts(), 10.0, 12.0, factor=1.5))
    f = _one(r, "wheel-vs-imu", "/wheel/odom")
    (a0, _), (_, b1) = f.values["intervals"]
    assert a0 == pytest.approx(10.0, abs=0.2) and b1 == pytest.approx(12.0, abs=0.2)
    assert not _nominal_report().find("wheel-vs-imu")


def test_wrong_imu_mount_yaw_is_found_with_the_rotation_that_fits():
    """The static TF says imu_link is not rotated, but the IMU is mounted turned 90 deg (scenario `loop`): gravity
    and the turn axis cannot see it; the forward acceleration against the wheel speed does (before: nothing)."""
    import math

    from graphfuse.contracts import check_recording
    from graphfuse.sim import load_scenario, simulate
    rec = simulate(load_scenario(scenario_path("loop")))
    right = [f for f in check_recording(rec).findings if f.code == "imu-mount"]
    assert right and right[0].level == "ok"
    tf = rec["/tf_static"]
    i = list(tf.data["child_frame_id"]).index("imu_link")
    rot = tf.data["rotation"].copy()
    rot[i] = [0.0, 0.0, 0.0, 1.0]
    tf.data["rotation"] = rot
    wrong = [f for f in check_recording(rec).findings if f.code == "imu-mount"]
    assert wrong and wrong[0].level == "warn"
    assert abs(wrong[0].values["yaw_fit_deg"] + 90.0) < 10.0
    assert "turning its rotation by +" in wrong[0].message and math.isfinite(wrong[0].values["correlation"])
