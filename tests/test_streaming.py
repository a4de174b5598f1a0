"""The streaming estimator interface (graphfuse.streaming): messages in receive order, belief(t) at any time.

Each estimator's streaming form, fed one message per push in receive order with a belief asked at every control
step, gives the batch run's EstimateLog bitwise (the batch run is the same loop with every topic pushed whole);
beliefs are the log's states; the push contract refuses truth, static topics and receive times going backwards.
"""
from __future__ import annotations

import numpy as np
import pytest

from graphfuse import registry
from graphfuse.errors import GraphfuseError
from graphfuse.faults import apply_faults
from graphfuse.recording import TRUTH_PREFIX
from graphfuse.streaming import stream_recording

EKF_YAML = "test_ekf_localization_node_bag2.yaml"
STEP = 50_000_000          # a 20 Hz control loop


def assert_same_log(a, b):
    """Every array of the two EstimateLogs equal (NaN where NaN), bitwise; the same meta."""
    for table in ("states", "innovations", "diagnostics", "smoothed"):
        ta, tb = getattr(a, table), getattr(b, table)
        assert (ta is None) == (tb is None), table
        if ta is None:
            continue
        for f in ta.__dataclass_fields__:
            x, y = getattr(ta, f), getattr(tb, f)
            assert (x is None) == (y is None), f"{table}.{f}"
            if x is None:
                continue
            assert x.shape == y.shape and x.dtype == y.dtype, f"{table}.{f}: {x.shape} {x.dtype} vs {y.shape} {y.dtype}"
            assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), f"{table}.{f} differs"
    assert (a.estimator, a.frame, a.base_frame) == (b.estimator, b.frame, b.base_frame)
    ma, mb = ({k: v for k, v in m.items() if k != "timing"} for m in (a.meta, b.meta))
    assert ma == mb


def streamed(name, rec, cfg, step=STEP):
    est = registry.stream_estimator(name, rec, cfg)
    inputs, _ = rec.split_truth()
    return stream_recording(est, inputs, step, started=True)


def bad_inputs(rec):
    """straight_turn_straight with a jumped clock, stamps going backwards, NaN and values beyond the physical
    limits: every per-message check says something."""
    imu, odom = rec.topics["/imu/data"], rec.topics["/wheel/odom"]
    imu.stamp[100:105] += 20 * 10**9
    imu.stamp[300] -= 5 * 10**8
    imu.stamp[400:410] -= 5 * 10**8
    imu.data["angular_velocity"][600:603, 2] = np.nan
    odom.data["linear"][200:210, 1] = np.nan
    odom.data["linear"][500:502, 0] = 1e6
    return rec


CASES = {
    "clean": lambda sim: sim("straight_turn_straight"),
    "loop": lambda sim: sim("loop"),
    "dropout": lambda sim: apply_faults(sim("straight_turn_straight"), ["dropout imu=12:22"]),
    "imu-sign": lambda sim: apply_faults(sim("straight_turn_straight"), ["imu-sign z"]),
    "bad-input": lambda sim: bad_inputs(sim("straight_turn_straight")),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("name", ["ekf", "ekf+bias"])
def test_ekf_streaming_is_the_batch_run(simulated, case, name):
    rec = CASES[case](simulated)
    cfg = registry.get(name).load_config(None)
    batch = registry.run_estimator(name, rec, cfg)
    log, beliefs = streamed(name, rec, cfg)
    assert_same_log(batch, log)
    assert sum(b is not None for _, b in beliefs) > 0.9 * len(beliefs)
    if case == "bad-input":
        assert len(batch.diagnostics) > 10           # the checks spoke, in the same words at the same times


def test_ekf_streaming_is_the_batch_run_on_real_test2(test2_bag):
    from graphfuse.io.bag import read_bag
    rec = read_bag(test2_bag)
    for name in ("ekf", "ekf+bias"):
        cfg = registry.get(name).load_config(str(test2_bag.parent / EKF_YAML))
        batch = registry.run_estimator(name, rec, cfg)
        log, _ = streamed(name, rec, cfg, step=7_000_000)
        assert_same_log(batch, log)


def check_beliefs_are_log_states(beliefs, log, period_ns):
    """Each belief is a state of the log (the newest the cycles up to t gave), stamped at or before t, and the
    beliefs move forward through the log."""
    last = -1
    for t, b in beliefs:
        if b is None:
            assert last == -1, "a belief went missing after the filter had one"
            continue
        i = int(np.searchsorted(log.states.t, b.t_ns))
        assert log.states.t[i] == b.t_ns <= t
        assert np.array_equal(b.pose, log.states.pose[i]) and np.array_equal(b.pose_cov, log.states.pose_cov[i])
        assert b.frame == log.frame
        assert i >= last
        last = i
    assert last == len(log.states) - 1 or log.states.t[-1] > beliefs[-1][0] - period_ns


def test_ekf_belief_between_messages_is_the_logged_state(simulated, test2_bag):
    from graphfuse.io.bag import read_bag
    for rec, cfg in ((simulated("straight_turn_straight"), registry.get("ekf").load_config(None)),
                     (read_bag(test2_bag), registry.get("ekf").load_config(str(test2_bag.parent / EKF_YAML)))):
        batch = registry.run_estimator("ekf", rec, cfg)
        _, beliefs = streamed("ekf", rec, cfg, step=7_000_000)    # 7 ms: between messages and between cycles
        check_beliefs_are_log_states(beliefs, batch, int(1e9 / cfg.params.frequency))


def test_ekf_belief_is_none_before_initialisation(simulated):
    rec = simulated("straight_turn_straight")
    est = registry.stream_estimator("ekf", rec, registry.get("ekf").load_config(None))
    inputs, _ = rec.split_truth()
    t0 = inputs.start_ns
    assert est.belief(t0) is None                                       # nothing pushed
    est.push("/scan", inputs["/scan"].select(np.array([0])))            # a topic the EKF does not fuse
    assert est.belief(int(inputs["/scan"].recv[0])) is None
    odom = inputs["/wheel/odom"]
    k = int(np.flatnonzero(odom.recv > inputs["/scan"].recv[0])[0])   # received after that belief
    est.push("/wheel/odom", odom.select(np.array([k])))
    b = est.belief(int(odom.recv[k]) + 10**9)
    assert b is not None and b.frame == "odom" and b.pose.shape == (6,) and b.pose_cov.shape == (6, 6)


def test_push_receive_time_backwards_is_refused_naming_the_topic(simulated):
    rec = simulated("straight_turn_straight")
    est = registry.stream_estimator("ekf", rec, registry.get("ekf").load_config(None))
    imu = rec.split_truth()[0]["/imu/data"]
    est.push("/imu/data", imu.select(np.array([5])))
    with pytest.raises(GraphfuseError, match="/imu/data.*backwards"):
        est.push("/imu/data", imu.select(np.array([4])))
    est.belief(int(imu.recv[20]))
    with pytest.raises(GraphfuseError, match="/wheel/odom.*already processed"):     # its cycle has run
        est.push("/wheel/odom", rec["/wheel/odom"].select(np.array([0])))
    with pytest.raises(GraphfuseError, match="before the belief"):
        est.belief(int(imu.recv[10]))


def test_truth_and_static_topics_are_never_accepted(simulated):
    rec = simulated("straight_turn_straight")
    truth = [n for n in rec.topics if n.startswith(TRUTH_PREFIX)]
    assert truth
    est = registry.stream_estimator("ekf", rec, registry.get("ekf").load_config(None))
    for name in truth:
        with pytest.raises(GraphfuseError, match="ground truth|evaluation-only"):
            est.push(name, rec[name].select(np.array([0])))
    # a topic marked evaluation-only in the metadata, and the estimator itself without the registry's guard
    rec.mark_truth("/wheel/odom")
    est = registry.stream_estimator("ekf", rec, registry.get("ekf").load_config(None))
    with pytest.raises(GraphfuseError, match="evaluation-only"):
        est.push("/wheel/odom", rec["/wheel/odom"].select(np.array([0])))
    bare = registry.get("ekf").stream(rec.split_truth()[0], registry.get("ekf").load_config(None))
    with pytest.raises(GraphfuseError, match="ground-truth"):
        bare.push(truth[0], rec[truth[0]].select(np.array([0])))
    with pytest.raises(GraphfuseError, match="static"):
        bare.push("/tf_static", rec["/tf_static"])


@pytest.mark.parametrize("case", ["clean", "dropout", "bad-input"])
def test_amcl_streaming_is_the_batch_run(simulated, case):
    rec = CASES[case](simulated)
    cfg = registry.get("amcl").load_config(None)
    batch = registry.run_estimator("amcl", rec, cfg)
    log, beliefs = streamed("amcl", rec, cfg)
    assert_same_log(batch, log)
    got = [b for _, b in beliefs if b is not None]
    assert got and all(b.frame == batch.frame == "map" for b in got)
    # the belief is map -> odom of the last update composed with the newest odometry: near the logged track
    last = got[-1]
    assert np.hypot(*(last.pose[:2] - batch.states.pose[-1, :2])) < 0.5


def test_amcl_belief_is_none_before_the_first_scan(simulated):
    rec = simulated("straight_turn_straight")
    est = registry.stream_estimator("amcl", rec, registry.get("amcl").load_config(None))
    inputs = rec.split_truth()[0]
    odom = inputs["/wheel/odom"]
    est.push("/wheel/odom", odom.select(np.arange(3)))
    assert est.belief(int(odom.recv[2])) is None
