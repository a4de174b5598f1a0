"""A seeded fuzz suite over messages: corrupt random fields of random messages (NaN, inf, 1e30, negative or
non-PSD covariance, zero quaternion, stamps going backwards) and run every estimator. Asserted: no traceback (a
GraphfuseError is a one-line error, anything else is a bug), and never a non-finite state logged. Bounded: a
fixed number of examples, derandomized, on the first 20 s of a short scenario."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from graphfuse import registry
from graphfuse.errors import GraphfuseError
from graphfuse.sim import load_scenario, simulate

FIELDS = {
    "/wheel/odom": ["linear", "angular", "position", "orientation", "twist_covariance", "pose_covariance"],
    "/imu/data": ["angular_velocity", "linear_acceleration", "orientation", "angular_velocity_covariance",
                  "linear_acceleration_covariance", "orientation_covariance"],
}
VALUES = [np.nan, np.inf, -np.inf, 1e30, -1e30, 0.0, -1.0, 1e6]


@pytest.fixture(scope="module")
def short():
    rec = simulate(load_scenario(scenario_path("straight_turn_straight")))
    end = rec.start_ns + 20 * 10**9
    for name, t in list(rec.topics.items()):
        if len(t) > 1 and name not in ("/tf_static", "/map"):
            rec.topics[name] = t.select(t.stamp <= end)
    return rec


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
