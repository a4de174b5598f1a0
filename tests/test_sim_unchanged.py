"""The scenarios that existed before the realism options simulate to the same arrays and the same bag, byte
for byte: every new option is off by default and draws from its own random stream."""
from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
from conftest import scenario_path

from graphfuse.io.bag import write_bag
from graphfuse.sim import load_scenario, simulate

# sha256[:16] of every topic's arrays, of the bag metadata (JSON) and of the written rosbag2 folder, computed
# with topic_digest / bag_digest below from the simulator as it was before the ramps, AHRS orientation and
# skid-steer options (commit 1918dbc on sim-real). Produced by the previous code: a regression reference.
REFERENCE = {
    "straight_turn_straight": {
        "/ground_truth/accel_bias": "0a6521b2170c9856", "/ground_truth/gyro_bias": "431bec4842187d78",
        "/ground_truth/odom": "2f8def6704de51ad", "/imu/data": "f66703a4f03ca42e", "/map": "8eb5adf65defabdb",
        "/scan": "135d288b0c5fdd1d", "/tf_static": "c4907a2757d160db", "/wheel/odom": "cce784d83a700750",
        "metadata": "f96eeca77db0fecf", "bag": "8613c5bd0566d5d3"},
    "loop": {
        "/ground_truth/accel_bias": "ee67ec4edfc6246e", "/ground_truth/gyro_bias": "70ec579e23a55339",
        "/ground_truth/odom": "48829d7b118ec0d1", "/imu/data": "0912791364525866", "/map": "497c1d6263a32e2a",
        "/scan": "a57e7b49108a7c49", "/tf_static": "c4907a2757d160db", "/wheel/odom": "a8b784eabfcb523e",
        "metadata": "7b7fd613efc67a89", "bag": "19874579acb5f4d1"},
    "long_run": {
        "/ground_truth/accel_bias": "4a8cee6db10587c3", "/ground_truth/gyro_bias": "633a914ac34b4bba",
        "/ground_truth/odom": "2544c2265ebecf6a", "/imu/data": "3766cb9a01d07c10", "/map": "44ad9ff41b70fb44",
        "/scan": "3d61787f0ded278a", "/tf_static": "dd49e92dd9c06652", "/wheel/odom": "35030634a694f7c4",
        "metadata": "e3710ad3d8a5e188", "bag": "09fd6a834686f2a2"},
    "kidnapped": {
        "/ground_truth/accel_bias": "ee67ec4edfc6246e", "/ground_truth/gyro_bias": "b80c31989a455be1",
        "/ground_truth/odom": "251a99ee0f99cf4c", "/imu/data": "d96625fdf81b5279", "/map": "8c8f26bcd0d5ed0c",
        "/scan": "d46de5dad5876ca3", "/tf_static": "c4907a2757d160db", "/wheel/odom": "99686b1e8dcbf844",
        "metadata": "b7a90da99e8e33fe", "bag": "78a1db880cbdfd60"},
    "corridor": {
        "/ground_truth/accel_bias": "8b324f30c98fea44", "/ground_truth/gyro_bias": "b5778c7e53a0045a",
        "/ground_truth/odom": "d9a99a71cf489a5b", "/imu/data": "57843b391d73529b", "/map": "ff53bb1b7a399652",
        "/scan": "7459346573ec7e02", "/tf_static": "1dde7f53a2639227", "/wheel/odom": "25d1f39f7059f96d",
        "metadata": "adc7e49b612807f0", "bag": "d49e873229daf608"},
}


def topic_digest(topic) -> str:
    h = hashlib.sha256()
    h.update(topic.msgtype.encode())
    for name, arr in [("stamp", topic.stamp), ("recv", topic.recv), ("frame_id", topic.frame_id)] + sorted(
            topic.data.items()):
        a = np.ascontiguousarray(arr)
        h.update(name.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def bag_digest(folder) -> str:
    """The folder's files as the reference's writer named them (<folder>.mcap; since then ROS 2's <name>_0.mcap):
    the bytes of the MCAP and of metadata.yaml are what is compared."""
    h = hashlib.sha256()
    renamed = {f"{folder.name}_0.mcap": f"{folder.name}.mcap"}
    for f in sorted(folder.rglob("*"), key=lambda f: renamed.get(f.name, f.name)):
        if f.is_file():
            h.update(renamed.get(f.name, f.name).encode())
            data = f.read_bytes()
            for new, old in renamed.items():
                data = data.replace(new.encode(), old.encode()) if f.name == "metadata.yaml" else data
            h.update(data)
    return h.hexdigest()[:16]


@pytest.mark.parametrize("name", sorted(REFERENCE))
def test_existing_scenarios_are_byte_identical(name, tmp_path):
    rec = simulate(load_scenario(scenario_path(name)))
    found = {k: topic_digest(v) for k, v in rec.topics.items()}
    found["metadata"] = hashlib.sha256(json.dumps(rec.metadata, sort_keys=True, default=str).encode()).hexdigest()[:16]
    found["bag"] = bag_digest(write_bag(rec, tmp_path / "bag"))
    assert found == REFERENCE[name]
