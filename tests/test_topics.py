"""The one topic resolver: the checker, the faults and every estimator pick a sensor's topic the same way."""
from __future__ import annotations

import pytest
from conftest import scenario_path

from graphfuse.contracts import check_recording
from graphfuse.errors import GraphfuseError
from graphfuse.sim import load_scenario, simulate
from graphfuse.topics import candidates, resolve_topic


@pytest.fixture(scope="module")
def rec():
    return simulate(load_scenario(scenario_path("straight_turn_straight")))


def _resolve(rec, role, want=""):
    return resolve_topic(rec, role, want, where="test", option="--topic")


def test_the_only_input_of_a_type_is_picked_and_truth_and_static_tf_are_not_candidates(rec):
    assert _resolve(rec, "odom") == "/wheel/odom"                      # not /ground_truth/odom
    assert _resolve(rec, "imu") == "/imu/data" and _resolve(rec, "scan") == "/scan"
    assert resolve_topic(rec, "tf", where="test", option="x", required=False) is None   # /tf_static is not /tf
    assert candidates(rec, "odom") == ["/wheel/odom"]


def test_a_named_topic_without_its_slash_or_a_role_name_resolve(rec):
    assert _resolve(rec, "odom", "wheel/odom") == "/wheel/odom"
    assert _resolve(rec, None, "imu") == "/imu/data"                    # a role where a topic is expected
    with pytest.raises(GraphfuseError, match=r"test: --topic: topic /imu/data is sensor_msgs/msg/Imu, not "
                                             r"nav_msgs/msg/Odometry"):
        _resolve(rec, "odom", "/imu/data")
    with pytest.raises(GraphfuseError, match=r"test: --topic: topic '/nope' is not in the bag \(topics: .*/scan"):
        _resolve(rec, "odom", "/nope")


def test_several_candidates_stop_with_the_list_and_the_option_that_picks_one(rec):
    two = rec.copy()
    two.topics["/odom2"] = two["/wheel/odom"].copy()
    two.topics["/odom2"].name = "/odom2"
    with pytest.raises(GraphfuseError, match=r"test: several nav_msgs/msg/Odometry topics \(/odom2, /wheel/odom\): "
                                             r"name one with --topic"):
        _resolve(two, "odom")
    assert _resolve(two, "odom", "/odom2") == "/odom2"


def test_none_is_an_error_or_none_when_the_role_is_optional(rec):
    bare = rec.copy()
    del bare.topics["/scan"]
    with pytest.raises(GraphfuseError, match="test: the bag has no sensor_msgs/msg/LaserScan input topic"):
        _resolve(bare, "scan")
    assert resolve_topic(bare, "scan", where="test", option="x", required=False) is None


def test_the_checker_reports_the_topics_the_estimators_will_use(rec):
    found = [f for f in check_recording(rec).findings if f.code == "topics"]
    assert len(found) == 1
    assert "odom /wheel/odom; imu /imu/data; scan /scan" in found[0].message
