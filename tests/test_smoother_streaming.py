"""The smoother's streaming form (graphfuse.smoother.streaming): keyframes made as the messages arrive.

The batch run is the streaming loop with every topic pushed whole: the keyframe loop over the whole recording,
bitwise. Streamed one message at a time in receive order it is the batch run bitwise when the IMU noise densities
are configured; with densities from the data, the IMU rate is the median message period over the messages
received at initialisation rather than over the whole recording, which differs in the last bits (to rounding).
"""
from __future__ import annotations

import numpy as np
import pytest

from graphfuse import registry
from graphfuse.errors import GraphfuseError
from graphfuse.faults import apply_faults
from graphfuse.smoother import RoverSmoother
from graphfuse.streaming import stream_recording

from test_streaming import assert_same_log

STEP = 50_000_000          # a 20 Hz control loop
DENSITIES = {"imu.gyro_noise_density": 0.002, "imu.accel_noise_density": 0.02}   # the sim's IMU, per sqrt(Hz)

CASES = {
    "clean": lambda sim: sim("straight_turn_straight"),
    "dropout": lambda sim: apply_faults(sim("straight_turn_straight"), ["dropout imu=12:22"]),
    "imu-sign": lambda sim: apply_faults(sim("straight_turn_straight"), ["imu-sign z"]),
}


def streamed(name, rec, cfg, step=STEP):
    est = registry.stream_estimator(name, rec, cfg)
    inputs, _ = rec.split_truth()
    return stream_recording(est, inputs, step, started=True)


@pytest.mark.parametrize("case", sorted(CASES))
def test_batch_run_is_the_keyframe_loop_over_the_whole_recording(simulated, case):
    rec = CASES[case](simulated)
    for name in ("smoother", "smoother-fixed-lag"):
        cfg = registry.get(name).load_config(None)
        batch = registry.run_estimator(name, rec, cfg)          # push_recording over the streaming form
        inputs, _ = rec.split_truth()
        assert_same_log(RoverSmoother(inputs.copy(), cfg, name).run(), batch)


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("name", ["smoother", "smoother-fixed-lag"])
def test_streamed_per_message_is_the_batch_run(simulated, case, name):
    rec = CASES[case](simulated)
    cfg = registry.get(name).load_config(None, **DENSITIES)
    batch = registry.run_estimator(name, rec, cfg)
    log, beliefs = streamed(name, rec, cfg)
    assert_same_log(batch, log)
    assert sum(b is not None for _, b in beliefs) > 0.9 * len(beliefs)


def test_streamed_loop_is_the_batch_run(simulated):
    rec = simulated("loop")
    cfg = registry.get("smoother").load_config(None, **DENSITIES)
    log, _ = streamed("smoother", rec, cfg)
    assert_same_log(registry.run_estimator("smoother", rec, cfg), log)


def test_streamed_real_test2_is_the_batch_run_with_configured_densities(test2_bag):
    """robot_localization's test2.bag and YAML, streamed at 7 ms: bitwise the batch run once the IMU densities
    are configured (from the data, a still start shows less noise than the whole drive: streaming.py)."""
    from graphfuse.io.bag import read_bag
    rec = read_bag(test2_bag)
    cfg = registry.get("smoother").load_config(str(test2_bag.parent / "test_ekf_localization_node_bag2.yaml"),
                                               **{"imu.gyro_noise_density": 0.0025, "imu.accel_noise_density": 0.039})
    log, _ = streamed("smoother", rec, cfg, step=7_000_000)
    assert_same_log(registry.run_estimator("smoother", rec, cfg), log)


def test_densities_from_data_differ_only_in_rounding(simulated):
    """The one whole-recording choice that differs on steady data: the IMU rate from the median period."""
    rec = simulated("straight_turn_straight")
    cfg = registry.get("smoother").load_config(None)
    batch = registry.run_estimator("smoother", rec, cfg)
    log, _ = streamed("smoother", rec, cfg)
    np.testing.assert_allclose(log.meta["imu_noise_density"], batch.meta["imu_noise_density"], rtol=1e-12)
    assert np.array_equal(log.states.t, batch.states.t) and np.array_equal(log.smoothed.t, batch.smoothed.t)
    assert np.abs(log.states.pose - batch.states.pose).max() < 1e-9
    assert np.abs(log.smoothed.pose - batch.smoothed.pose).max() < 1e-9
    assert list(log.diagnostics.message) == list(batch.diagnostics.message)


def test_belief_is_the_keyframe_and_moves_forward_between_keyframes(simulated):
    rec = simulated("straight_turn_straight")
    cfg = registry.get("smoother").load_config(None, **DENSITIES)
    log, beliefs = streamed("smoother", rec, cfg, step=7_000_000)     # 7 ms: between IMU samples and keyframes
    last_t, at_keyframe, between = None, 0, 0
    for t, b in beliefs:
        if b is None:
            assert last_t is None, "a belief went missing after the smoother had one"
            continue
        assert b.t_ns <= t and b.frame == log.frame == "odom"
        assert b.pose.shape == (6,) and b.pose_cov.shape == (6, 6) and np.all(np.isfinite(b.pose_cov))
        assert last_t is None or b.t_ns >= last_t, "the belief went back in time"
        last_t = b.t_ns
        i = int(np.searchsorted(log.states.t, b.t_ns, side="right")) - 1
        assert i >= 0
        if np.array_equal(b.pose, log.states.pose[i]) and np.array_equal(b.pose_cov, log.states.pose_cov[i]):
            at_keyframe += 1                 # the keyframe itself (no IMU sample since): its logged online state
        else:     # between: propagated from that keyframe or the one before (a keyframe waits for the wheel message
            between += 1      # after it), its covariance grown
            assert b.t_ns - log.states.t[i] < 200_000_000 and (b.t_ns > log.states.t[i] or i > 0)
            assert np.hypot(*(b.pose[:2] - log.states.pose[i, :2])) < 0.2
            assert np.trace(b.pose_cov[:3, :3]) >= min(np.trace(log.states.pose_cov[j, :3, :3]) for j in (i - 1, i))
    assert at_keyframe > 0 and between > 100


def test_belief_is_none_before_initialisation(simulated):
    rec = simulated("straight_turn_straight")
    est = registry.stream_estimator("smoother", rec, registry.get("smoother").load_config(None))
    inputs, _ = rec.split_truth()
    assert est.belief(inputs.start_ns) is None
    odom = inputs["/wheel/odom"]
    est.push("/wheel/odom", odom.select(np.arange(2)))
    assert est.belief(int(odom.recv[1])) is None          # one sensor, 2 messages: not initialised yet


def test_batch_and_scan_smoothers_have_no_streaming_form(simulated):
    rec = simulated("straight_turn_straight")
    with pytest.raises(GraphfuseError, match="smoother-batch solves once over the whole recording: no streaming form"):
        registry.stream_estimator("smoother-batch", rec, registry.get("smoother-batch").load_config(None))
    with pytest.raises(GraphfuseError, match="smoother-scan: scan matching .* no streaming form"):
        registry.stream_estimator("smoother-scan", rec, registry.get("smoother-scan").load_config(None))


def test_push_contract(simulated):
    rec = simulated("straight_turn_straight")
    est = registry.stream_estimator("smoother", rec, registry.get("smoother").load_config(None))
    imu = rec.split_truth()[0]["/imu/data"]
    est.push("/imu/data", imu.select(np.array([5])))
    with pytest.raises(GraphfuseError, match="/imu/data.*backwards"):
        est.push("/imu/data", imu.select(np.array([4])))
    est.belief(int(imu.recv[20]))
    with pytest.raises(GraphfuseError, match="already processed"):
        est.push("/imu/data", imu.select(np.array([6])))
    with pytest.raises(GraphfuseError, match="before the belief"):
        est.belief(int(imu.recv[10]))
    with pytest.raises(GraphfuseError, match="ground truth|evaluation-only"):
        truth = next(n for n in rec.topics if n.startswith("/ground_truth/"))
        est.push(truth, rec[truth].select(np.array([0])))


def test_streamed_time_offset_waits_for_the_shifted_wheel_data(simulated):
    """smoother+td with the IMU stamps 60 ms early: the wheel data are shifted by a negative td0, so a keyframe
    waits for the odometry 60 ms past it; streamed per message it is still the batch run."""
    rec = apply_faults(simulated("straight_turn_straight"), ["time-offset imu=-0.060"])
    cfg = registry.get("smoother+td").load_config(None, **DENSITIES)
    batch = registry.run_estimator("smoother+td", rec, cfg)
    assert batch.meta["time_offset"]["data_shift_s"] < -0.03, batch.meta["time_offset"]["data_shift_s"]
    log, _ = streamed("smoother+td", rec, cfg)
    assert_same_log(batch, log)
