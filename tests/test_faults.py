"""Fault injection: every fault is pure, composable, recorded in metadata, and does what it says."""
from __future__ import annotations

import functools

import numpy as np
import pytest

from graphfuse import faults as F
from graphfuse.cli import main
from graphfuse.contracts import tf_owners
from graphfuse.errors import GraphfuseError
from graphfuse.io.bag import read_bag, write_bag
from graphfuse.transforms import quat_to_rpy

from conftest import scenario_path


@functools.lru_cache(maxsize=1)
def _sts():
    from graphfuse.sim import load_scenario, simulate
    return simulate(load_scenario(scenario_path("straight_turn_straight")))


def _snapshot(rec):
    return {n: (t.stamp.copy(), t.recv.copy(), t.frame_id.copy(), {k: v.copy() for k, v in t.data.items()})
            for n, t in rec.topics.items()}


def _same(rec, snap) -> bool:
    if set(rec.topics) != set(snap):
        return False
    for n, t in rec.topics.items():
        s, r, f, d = snap[n]
        if not (np.array_equal(t.stamp, s) and np.array_equal(t.recv, r) and np.array_equal(t.frame_id, f)):
            return False
        if set(d) != set(t.data) or not all(np.array_equal(t.data[k], d[k], equal_nan=d[k].dtype.kind == "f")
                                            for k in d):
            return False
    return True


SPECS = [
    "imu-sign z",
    "time-offset imu=+0.100",
    "dropout imu=20:24",
    "outliers imu=2:1.0:7",
    "competing-tf",
    "wrong-frame imu=imu_lnk",
    "covariance odom=zero",
    "covariance imu=-1:angular_velocity",
    "covariance-scale imu=10",
    "wheel-slip 10:12:1.5:0.2",
]


@pytest.mark.parametrize("spec", SPECS)
def test_each_fault_is_pure_recorded_and_round_trips(spec):
    rec = _sts()
    before = _snapshot(rec)
    n_meta = len(rec.metadata.get("faults", []))
    out = F.parse_fault_spec(spec).apply(rec)
    assert _same(rec, before), "the input Recording was modified"
    assert not _same(out, before), "the fault changed nothing"
    assert len(rec.metadata.get("faults", [])) == n_meta
    entry = out.metadata["faults"][-1]
    assert entry["kind"] == spec.split()[0]
    # The recorded entry is a spec again: applying it reproduces the same data.
    again = F.parse_fault_spec(entry).apply(rec)
    assert _same(again, _snapshot(out))


def test_spec_forms_agree():
    d = F.parse_fault_spec({"kind": "dropout", "topic": "imu", "start": 30, "end": 40})
    kv = F.parse_fault_spec("dropout topic=imu start=30 end=40")
    short = F.parse_fault_spec("dropout imu=30:40")
    cli = F.parse_fault_option("dropout", "imu=30:40")
    assert d == kv == short == cli
    assert F.parse_fault_spec(str(d)) == d
    mixed = F.parse_fault_spec("outliers imu=1:0.3:3 field=linear_acceleration")
    assert mixed.params == {"topic": "imu", "rate": 1.0, "size": 0.3, "seed": 3, "field": "linear_acceleration",
                            "axis": -1}
    assert F.parse_fault_spec("outliers imu=1:0.3", seed=11).params["seed"] == 11
    assert F.parse_fault_spec("outliers imu=1:0.3:4", seed=11).params["seed"] == 4


@pytest.mark.parametrize("spec, words", [
    ("nosuch imu=1", ["unknown fault kind 'nosuch'", "time-offset"]),
    ("time-offset imu=abc", ["offset", "expected a number", "abc"]),
    ("dropout imu=40:30", ["end", "expected > start"]),
    ("imu-sign w", ["axis", "'x'"]),
    ({"kind": "time-offset", "offset": 0.1}, ["topic", "required"]),
    ({"kind": "time-offset", "topic": "imu", "offset": 0.1, "bogus": 1}, ["unknown key 'bogus'"]),
])
def test_bad_specs_name_what_is_wrong(spec, words):
    with pytest.raises(GraphfuseError) as e:
        F.parse_fault_spec(spec)
    for w in words:
        assert w in str(e.value)


def test_unknown_topic_names_the_topics():
    with pytest.raises(GraphfuseError, match=r"topic '/nope' is not in the bag.*/imu/data"):
        F.time_offset(_sts(), "/nope", 0.1)


def test_time_offset_moves_header_stamps_only():
    rec = _sts()
    out = F.time_offset(rec, "imu", 0.1)
    assert np.all(out["/imu/data"].stamp - rec["/imu/data"].stamp == 100_000_000)
    assert np.array_equal(out["/imu/data"].recv, rec["/imu/data"].recv)
    assert np.array_equal(out["/wheel/odom"].stamp, rec["/wheel/odom"].stamp)


def test_imu_sign_flips_one_axis():
    rec = _sts()
    out = F.imu_sign_flip(rec, "z")
    a, b = rec["/imu/data"], out["/imu/data"]
    assert np.array_equal(b["angular_velocity"][:, 2], -a["angular_velocity"][:, 2])
    assert np.array_equal(b["linear_acceleration"][:, 2], -a["linear_acceleration"][:, 2])
    assert np.array_equal(b["angular_velocity"][:, :2], a["angular_velocity"][:, :2])
    # This IMU gives no orientation (REP-145 -1): nothing to mirror there.
    assert out.metadata["faults"][-1]["effect"]["orientation_rows"] == 0


def test_dropout_removes_exactly_the_window():
    rec = _sts()
    out = F.dropout(rec, "imu", 20.0, 24.0)
    t_in = (rec["/imu/data"].recv - rec.start_ns) * 1e-9
    t_out = (out["/imu/data"].recv - rec.start_ns) * 1e-9
    assert not np.any((t_out >= 20.0) & (t_out < 24.0))
    assert len(out["/imu/data"]) == len(rec["/imu/data"]) - np.sum((t_in >= 20.0) & (t_in < 24.0))
    assert out.metadata["faults"][-1]["effect"]["removed"] == 400


def test_outliers_are_seeded_and_near_the_rate():
    rec = _sts()
    a = F.outlier_spikes(rec, "imu", rate=2.0, size=1.0, seed=7)
    b = F.outlier_spikes(rec, "imu", rate=2.0, size=1.0, seed=7)
    c = F.outlier_spikes(rec, "imu", rate=2.0, size=1.0, seed=8)
    wa, wb, wc = (r["/imu/data"]["angular_velocity"] for r in (a, b, c))
    assert np.array_equal(wa, wb) and not np.array_equal(wa, wc)
    diff = np.abs(wa - rec["/imu/data"]["angular_velocity"])
    hits = np.count_nonzero(diff.max(axis=1) > 0)
    duration = (rec.end_ns - rec.start_ns) * 1e-9
    assert abs(hits - 2.0 * duration) < 4 * np.sqrt(2.0 * duration)     # Poisson-ish count
    assert np.allclose(diff[diff > 0], 1.0)


def test_competing_tf_adds_two_distinguishable_owners():
    rec = _sts()
    assert "/tf" not in rec.topics
    out = F.competing_tf(rec, rate=20.0, dx=0.05, dyaw=0.02)
    tf = out["/tf"]
    assert out.metadata["faults"][-1]["effect"]["added_driver_stream"] is True
    m = (tf.frame_id == "odom") & (tf["child_frame_id"] == "base_link")
    yaw = quat_to_rpy(tf["rotation"][m])[:, 2]
    owners = tf_owners(tf.stamp[m] * 1e-9, tf["translation"][m, :2], yaw)
    assert [o.count for o in owners] == [len(rec["/wheel/odom"]), out.metadata["faults"][-1]["effect"]["transforms"]]
    assert owners[0].rate_hz == pytest.approx(50.0, rel=0.01) and owners[1].rate_hz == pytest.approx(20.0, rel=0.01)
    # A second application adds a third owner but no second driver stream.
    again = F.competing_tf(out, rate=30.0, dx=0.0, dy=0.1, dyaw=0.0)
    assert again.metadata["faults"][-1]["effect"]["added_driver_stream"] is False
    # Messages stay in receive order with msg_index renumbered.
    assert np.all(np.diff(again["/tf"].recv) >= 0) and np.all(np.diff(again["/tf"]["msg_index"]) >= 0)


def test_covariance_faults():
    rec = _sts()
    z = F.covariance_fault(rec, "odom", "zero")["/wheel/odom"]
    assert not z["pose_covariance"].any() and not z["twist_covariance"].any()
    u = F.covariance_fault(rec, "imu", "unknown", "angular_velocity")["/imu/data"]
    assert np.all(u["angular_velocity_covariance"][:, 0, 0] == -1)
    assert np.array_equal(u["linear_acceleration_covariance"], rec["/imu/data"]["linear_acceleration_covariance"])
    s = F.covariance_scale(rec, "imu", 10.0)["/imu/data"]
    assert np.allclose(s["angular_velocity_covariance"], 10 * rec["/imu/data"]["angular_velocity_covariance"])
    # REP-145 "not provided" stays -1, not -10.
    assert np.all(s["orientation_covariance"][:, 0, 0] == -1)


def test_wheel_slip_error_persists_after_the_burst():
    rec = _sts()
    out = F.wheel_slip(rec, 10.0, 12.0, factor=1.5)
    a, b = rec["/wheel/odom"], out["/wheel/odom"]
    t = (a.recv - rec.start_ns) * 1e-9
    inside, after, before = (t >= 10) & (t < 12), t >= 12.5, t < 10
    assert np.allclose(b["linear"][inside, 0], 1.5 * a["linear"][inside, 0])
    assert np.array_equal(b["linear"][~inside], a["linear"][~inside])
    assert np.array_equal(b["position"][before], a["position"][before])
    # Driving at ~1 m/s for 2 s with 1.5x reported speed: about 1 m of extra travel, kept afterwards.
    extra = np.linalg.norm(b["position"][after, :2] - a["position"][after, :2], axis=1)
    assert extra.min() > 0.8 and extra.max() < 1.2


def test_faults_compose_in_order():
    rec = _sts()
    out = F.apply_faults(rec, ["time-offset imu=+0.1", {"kind": "dropout", "topic": "imu", "start": 20, "end": 24}])
    assert [f["kind"] for f in out.metadata["faults"]] == ["time-offset", "dropout"]
    assert np.all(out["/imu/data"].stamp - out["/imu/data"].recv == 100_000_000 - 2_000_000)


def test_scenario_faults_use_the_same_specs():
    from graphfuse.sim import load_scenario, simulate
    sc = load_scenario(scenario_path("straight_turn_straight"), {"faults": ["time-offset imu=+0.05"]})
    rec = simulate(sc)
    assert rec.metadata["faults"][-1]["kind"] == "time-offset"
    assert np.all(rec["/imu/data"].stamp - rec["/imu/data"].recv == 50_000_000 - 2_000_000)


def test_cli_fault_writes_a_bag_with_the_faults_in_its_metadata(tmp_path, capsys):
    rec = _sts()
    small = rec.copy()
    for name in ("/scan", "/ground_truth/odom"):
        del small.topics[name]      # keep the test bag small
    src = write_bag(small, tmp_path / "in.mcap")
    rc = main(["fault", str(src), "-o", str(tmp_path / "out.mcap"), "--time-offset", "imu=+0.100",
               "--dropout", "imu=20:24", "--competing-tf", "--outliers", "odom=1:0.5", "--seed", "5"])
    assert rc == 0
    out = read_bag(tmp_path / "out.mcap")
    kinds = [f["kind"] for f in out.metadata["faults"]]
    assert kinds == ["time-offset", "dropout", "competing-tf", "outliers"]
    assert out.metadata["faults"][3]["seed"] == 5 + 3
    assert "/tf" in out.topics
    err = capsys.readouterr().err
    assert "4 fault(s)" in err


def test_cli_fault_bad_input_exits_2(tmp_path, capsys):
    assert main(["fault", str(tmp_path / "missing.bag"), "-o", str(tmp_path / "o.mcap"), "--imu-sign", "z"]) == 2
    assert "no such bag" in capsys.readouterr().err
    assert main(["fault", str(tmp_path / "missing.bag"), "-o", str(tmp_path / "o.mcap")]) == 2
    assert "no fault given" in capsys.readouterr().err
    assert not (tmp_path / "o.mcap").exists()
