"""Bag I/O: round trips, byte-identical determinism, the vectorised CDR path, real ROS 1 data."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path

from graphfuse.io.bag import read_bag, write_bag
from graphfuse.io.cdr import encode_topic
from graphfuse.sim import load_scenario, simulate


def assert_same_recording(a, b):
    assert set(a.topics) == set(b.topics)
    for name in a.topics:
        ta, tb = a[name], b[name]
        assert ta.msgtype == tb.msgtype, name
        np.testing.assert_array_equal(ta.stamp, tb.stamp, err_msg=name)
        np.testing.assert_array_equal(ta.recv, tb.recv, err_msg=name)
        np.testing.assert_array_equal(ta.frame_id, tb.frame_id, err_msg=name)
        assert set(ta.data) == set(tb.data), name
        for col in ta.data:
            np.testing.assert_array_equal(ta.data[col], tb.data[col], err_msg=f"{name}.{col}")


def test_round_trip_gives_the_same_arrays(tmp_path, simulated):
    rec = simulated("straight_turn_straight")
    rec.metadata["faults"] = [{"kind": "example", "size": 1.5}]
    write_bag(rec, tmp_path / "a.mcap")
    back = read_bag(tmp_path / "a.mcap")
    assert_same_recording(rec, back)
    assert back.metadata["faults"] == rec.metadata["faults"]
    assert back.metadata["scenario_name"] == "straight_turn_straight"
    assert back.unused == []


def test_same_scenario_and_seed_give_identical_bytes(tmp_path):
    sc = load_scenario(scenario_path("straight_turn_straight"))
    write_bag(simulate(sc), tmp_path / "one" / "bag")
    write_bag(simulate(sc), tmp_path / "two" / "bag")
    write_bag(simulate(sc, seed=99), tmp_path / "three" / "bag")
    files = sorted(p.name for p in (tmp_path / "one" / "bag").iterdir())
    assert files == ["bag_0.mcap", "metadata.yaml"]
    for f in files:
        assert (tmp_path / "one" / "bag" / f).read_bytes() == (tmp_path / "two" / "bag" / f).read_bytes()
    assert (tmp_path / "one" / "bag" / "bag_0.mcap").read_bytes() != (tmp_path / "three" / "bag" / "bag_0.mcap").read_bytes()


def test_vectorised_cdr_matches_rosbags_serializer(simulated):
    from rosbags.typesys import Stores, get_typestore

    from graphfuse.io.messages import MessageBuilder
    ts = get_typestore(Stores.ROS2_HUMBLE)
    builder = MessageBuilder(ts)
    rec = simulated("straight_turn_straight")
    checked = 0
    for name in ("/wheel/odom", "/imu/data", "/ground_truth/odom", "/ground_truth/gyro_bias"):
        topic = rec[name].select(np.arange(0, len(rec[name]), 97))
        fast = encode_topic(topic)
        assert fast is not None
        slow = [ts.serialize_cdr(m, topic.msgtype) for _, m in builder.messages(topic)]
        assert fast == slow, name
        checked += len(fast)
    assert checked > 50


def test_overwriting_a_bag_is_atomic(tmp_path, simulated):
    rec = simulated("straight_turn_straight")
    target = tmp_path / "out.mcap"
    write_bag(rec, target)
    bad = rec.copy()
    bad.topics["/imu/data"].msgtype = "not_a/msg/Type"
    with pytest.raises(Exception):
        write_bag(bad, target)
    assert_same_recording(rec, read_bag(target))           # the previous bag is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.mcap"]   # no staging folder left behind


def test_reads_the_real_ros1_test2_bag(test2_bag):
    rec = read_bag(test2_bag)
    assert {n: len(t) for n, t in rec.topics.items()} == {"/imu/data": 3061, "/jackal_velocity_controller/odom": 3060}
    assert rec["/imu/data"].msgtype == "sensor_msgs/msg/Imu"
    odom = rec["/jackal_velocity_controller/odom"]
    assert set(odom.frame_id) == {"odom"} and set(odom["child_frame_id"]) == {"base_link"}
    assert np.all(np.diff(rec["/imu/data"].recv) >= 0)
    g = np.linalg.norm(rec["/imu/data"]["linear_acceleration"][:50].mean(axis=0))
    assert 9.0 < g < 10.5                                   # the Jackal's accelerometer includes gravity
    assert rec.unused == []


def test_a_ros1_bag_converts_to_mcap_and_back(tmp_path, test2_bag):
    rec = read_bag(test2_bag)
    write_bag(rec, tmp_path / "t2")
    assert_same_recording(rec, read_bag(tmp_path / "t2"))


def test_non_finite_states_are_never_written(tmp_path):
    """A state with a NaN pose reaches neither the output bag's /odometry/filtered and /tf nor a TUM file."""
    from graphfuse.estimate_log import DiagnosticRecorder, EstimateLog, InnovationRecorder, StateTable
    from graphfuse.io.estimate_bag import estimate_log_to_recording
    from graphfuse.io.tum import read_tum, write_states_tum
    n = 3
    pose = np.array([[0.0] * 6, [np.nan] * 6, [1.0, 0, 0, 0, 0, 0]])
    st = StateTable(np.arange(n, dtype=np.int64) * 10**8, pose, np.tile(np.eye(6), (n, 1, 1)), np.zeros((n, 6)),
                    np.full((n, 6, 6), np.nan), np.full((n, 6), np.nan), np.full((n, 6, 6), np.nan))
    log = EstimateLog("x", "odom", "base_link", st, InnovationRecorder().build(), DiagnosticRecorder().build())
    rec = estimate_log_to_recording(log)
    assert len(rec["/odometry/filtered"]) == 2 and np.isfinite(rec["/odometry/filtered"]["position"]).all()
    assert len(rec["/tf"]) == 2
    write_states_tum(tmp_path / "t.tum", st)
    assert len(read_tum(tmp_path / "t.tum")) == 2
