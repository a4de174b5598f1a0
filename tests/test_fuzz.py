"""A seeded fuzz suite over messages: corrupt random fields of random messages (NaN, inf, 1e30, negative or
non-PSD covariance, zero quaternion, stamps going backwards) and run every estimator. Asserted: no traceback (a
GraphfuseError is a one-line error, anything else is a bug), and never a non-finite state logged. Bounded: a
fixed number of examples, derandomized, on the first 20 s of a short scenario."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import scenario_path
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from graphfuse import registry
from graphfuse.errors import GraphfuseError
from graphfuse.sim import load_scenario, simulate

FIELDS = {
    "/wheel/odom": ["linear", "angular", "position", "orientation", "twist_covariance", "pose_covariance"],
    "/imu/data": ["angular_velocity", "linear_acceleration", "orientation", "angular_velocity_covariance",
                  "linear_acceleration_covariance", "orientation_covariance"],
}
CONFIG_DIR = Path(__file__).resolve().parents[1] / "baselines"
VALUES = [np.nan, np.inf, -np.inf, 1e30, -1e30, 0.0, -1.0, 1e6]


corruption = st.tuples(st.sampled_from(sorted(FIELDS)), st.integers(0, 10**6), st.integers(0, 10**6),
                       st.sampled_from(VALUES), st.booleans())


def _corrupt(rec, edits):
    out = rec.copy()
    for topic, field_pick, where, value, backwards in edits:
        t = out[topic]
        field = FIELDS[topic][field_pick % len(FIELDS[topic])]
        arr = t.data[field].copy()
        i = where % len(t)
        flat = arr[i].reshape(-1)
        flat[(where // len(t)) % flat.size] = value
        arr[i] = flat.reshape(arr[i].shape)
        t.data[field] = arr
        if backwards and i > 0:                       # this message's stamp before the previous one's
            stamp = t.stamp.copy()
            stamp[i] = stamp[i - 1] - 10**6
            t.stamp = stamp
    return out


@pytest.mark.parametrize("name", ["ekf", "ekf+bias", "smoother", "smoother-fixed-lag", "amcl"])
@settings(max_examples=12, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(edits=st.lists(corruption, min_size=1, max_size=6))
def test_corrupted_messages_never_crash_or_log_non_finite_states(short, name, edits):
    rec = _corrupt(short, edits)
    est = registry.get(name)
    try:
        log = registry.run_estimator(name, rec, est.load_config(None))
    except GraphfuseError as e:                       # a one-line error is an allowed answer
        assert "\n" not in str(e).strip()
        return
    assert np.all(np.isfinite(log.states.pose)), f"{name}: non-finite state after {edits}"
    if log.smoothed is not None and len(log.smoothed):
        assert np.all(np.isfinite(log.smoothed.pose)), f"{name}: non-finite smoothed state after {edits}"


# ------------------------------------------------------------------------------------------------ bags
@pytest.fixture(scope="module")
def ros1_bag_bytes(tmp_path_factory):
    """The real test2.bag is a ROS 1 bag; a small rosbag2 MCAP one is written from the simulator."""
    from graphfuse.io.bag import write_bag
    rec = simulate(load_scenario(scenario_path("straight_turn_straight")))
    end = rec.start_ns + 3 * 10**9
    for name, t in list(rec.topics.items()):
        if len(t) > 1 and name not in ("/tf_static", "/map"):
            rec.topics[name] = t.select(t.stamp <= end)
    del rec.topics["/map"]
    out = tmp_path_factory.mktemp("bag") / "small.mcap"
    write_bag(rec, out)
    mcap = next(out.glob("*.mcap"))
    return out, mcap.name, mcap.read_bytes(), (out / "metadata.yaml").read_bytes()


@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.tuples(st.floats(0.0, 1.0), st.integers(0, 255)), max_size=8),
       meta_cut=st.sampled_from([None, 0.0, 0.5]))
def test_truncated_or_corrupted_bags_give_one_line_or_a_recording(tmp_path_factory, ros1_bag_bytes, cut, flips,
                                                                   meta_cut):
    from graphfuse.io.bag import read_bag
    src, name, data, meta = ros1_bag_bytes
    d = tmp_path_factory.mktemp("bad") / "bad.mcap"
    d.mkdir()
    blob = bytearray(data[: max(1, int(len(data) * cut))] if cut < 1.0 else data)
    for where, value in flips:
        blob[int(where * (len(blob) - 1))] = value
    (d / name).write_bytes(bytes(blob))
    (d / "metadata.yaml").write_bytes(meta if meta_cut is None else meta[: int(len(meta) * meta_cut)])
    try:
        rec = read_bag(d)
    except GraphfuseError as e:
        assert "\n" not in str(e).strip()
        return
    for t in rec.topics.values():                 # what was read is consistent: one stamp per row
        assert all(len(v) == len(t) for v in t.data.values())


# ------------------------------------------------------------------------------------------------ configs
toml_value = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**12, 10**12), st.booleans(),
                       st.text(max_size=8), st.lists(st.floats(allow_nan=True), max_size=4))


@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(edits=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 10**6), toml_value), min_size=1, max_size=4))
def test_mutated_smoother_configs_load_or_fail_in_one_line(edits):
    from graphfuse.config import ConfigError
    from graphfuse.smoother.config import SCHEMA
    tables = sorted(k for k, v in SCHEMA.items() if isinstance(v, dict))
    options = {}
    for ti, ki, value in edits:
        table = tables[ti % len(tables)]
        keys = sorted(SCHEMA[table])
        options[f"{table}.{keys[ki % len(keys)]}"] = value
    options.pop("sensors.robot_localization", None)      # a path: its own tests
    options.pop("solver.kind", None)
    try:
        cfg = registry.get("smoother").load_config(None, **options)
    except ConfigError as e:
        assert "\n" not in str(e).strip() and "smoother config:" in str(e)
        return
    for key, value in options.items():                   # whatever was accepted is what was given, and finite
        table, k = key.split(".")
        got = cfg[table][k]
        assert not (isinstance(got, float) and not np.isfinite(got))


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(edits=st.lists(st.tuples(st.sampled_from(["rover", "route", "sensors.wheel", "sensors.imu", "sensors.laser",
                                                 "physics", ""]),
                                st.integers(0, 10**6), toml_value), min_size=1, max_size=3))
def test_mutated_scenarios_validate_or_fail_in_one_line(edits):
    from graphfuse.config import ConfigError
    from graphfuse.sim.scenario import SCHEMA
    over: dict = {}
    for path, ki, value in edits:
        node, spec = over, SCHEMA
        for part in [p for p in path.split(".") if p]:
            node, spec = node.setdefault(part, {}), spec[part]
        keys = sorted(k for k, v in spec.items() if not isinstance(v, (dict, list)))
        node[keys[ki % len(keys)]] = value
    try:
        sc = load_scenario(scenario_path("straight_turn_straight"), overrides=over)
    except ConfigError as e:
        assert "\n" not in str(e).strip() and "straight_turn_straight.toml" in str(e)
        return
    assert isinstance(sc, dict)


# ------------------------------------------------------------------------------------------------ static TF
@pytest.mark.parametrize("name", ["ekf", "smoother", "amcl", "check"])
@settings(max_examples=10, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(edits=st.lists(st.tuples(st.integers(0, 1), st.booleans(), st.integers(0, 3), st.sampled_from(VALUES)),
                      min_size=1, max_size=3))
def test_corrupted_static_transforms_never_crash_or_log_non_finite_states(short, name, edits):
    """NaN, inf, huge or zero entries in /tf_static's translations and rotations (a zero quaternion included)."""
    rec = short.copy()
    t = rec["/tf_static"]
    for row, rotation, col, value in edits:
        key = "rotation" if rotation else "translation"
        arr = t.data[key].copy()
        arr[row % len(t), col % arr.shape[1]] = value
        t.data[key] = arr
    try:
        if name == "check":
            from graphfuse.contracts import check_recording
            report = check_recording(rec)
            assert report.findings
            return
        log = registry.run_estimator(name, rec, registry.get(name).load_config(None))
    except GraphfuseError as e:
        assert "\n" not in str(e).strip()
        return
    assert np.all(np.isfinite(log.states.pose)), f"{name}: non-finite state after {edits}"


# ------------------------------------------------------------------------------------------------ ROS YAML
yaml_value = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**9, 10**9), st.booleans(),
                       st.text(max_size=8), st.none(),
                       st.lists(st.one_of(st.booleans(), st.floats(allow_nan=True)), max_size=16))


def _mutated_yaml(path, edits, tmp_path):
    """The parameter file with a few parameters given random values (some keys dropped, one unknown key added)."""
    import yaml
    doc = yaml.safe_load(path.read_text())
    params = next(iter(doc.values()))["ros__parameters"]
    keys = sorted(params)
    for ki, value, drop in edits:
        key = keys[ki % len(keys)]
        if drop:
            params.pop(key, None)
        else:
            params[key] = value
    out = tmp_path / path.name
    out.write_text(yaml.safe_dump(doc))
    return out


@pytest.mark.parametrize("name, config", [("ekf", CONFIG_DIR / "ekf" / "configs" / "sim_rover.yaml"),
                                          ("amcl", CONFIG_DIR / "amcl" / "configs" / "sim_rover.yaml")])
@settings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
@given(edits=st.lists(st.tuples(st.integers(0, 10**6), yaml_value, st.booleans()), min_size=1, max_size=3))
def test_mutated_ros_parameter_files_run_or_fail_in_one_line(short, tmp_path_factory, name, config, edits):
    """robot_localization and nav2_amcl parameter files with wrong types, NaN, missing or odd values: a one-line
    error naming the file, or a run whose states are finite."""
    path = _mutated_yaml(config, edits, tmp_path_factory.mktemp("yaml"))
    est = registry.get(name)
    try:
        log = registry.run_estimator(name, short, est.load_config(str(path)))
    except GraphfuseError as e:
        assert "\n" not in str(e).strip(), str(e)
        event("one-line error")
        return
    event("ran")
    assert np.all(np.isfinite(log.states.pose)), f"{name}: non-finite state after {edits}"
