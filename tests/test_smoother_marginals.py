"""The smoother computes only what it uses: the newest keyframe's covariances from one joint marginal, the
smoothed ones newest first, the fixed-lag estimates one key at a time. Each route gives what the per-variable
gtsam calls give (to roundoff)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path
from gtsam.symbol_shorthand import B, V, X

from graphfuse import registry
from graphfuse.sim import load_scenario, simulate
from graphfuse.smoother.backends import latency_summary
from graphfuse.smoother.estimator import RoverSmoother

N_KF = 120      # past the still start and into the drive: the window has filled and keyframes have left it


def close(a, b, rtol=1e-9):
    a, b = np.asarray(a), np.asarray(b)
    return np.abs(a - b).max() <= rtol * np.abs(b).max()


@pytest.fixture(scope="module")
def inputs():
    return simulate(load_scenario(scenario_path("straight_turn_straight")), seed=1).split_truth()[0]


def advanced(inputs, name, check):
    sm = RoverSmoother(inputs, registry.get(name).load_config(None), name)
    sm.begin()
    sm.first_keyframe()
    for k in range(1, N_KF):
        sm.advance(k)
        check(sm, k)
    return sm


@pytest.mark.parametrize("name", ["smoother", "smoother-fixed-lag"])
def test_newest_joint_marginal_is_the_three_marginals(inputs, name):
    seen = []

    def check(sm, k):
        if k % 10:
            return
        cx, cv, cb = sm.backend.joint_marginal([X(k), V(k), B(k)], (6, 3, 6))
        for got, key in ((cx, X(k)), (cv, V(k)), (cb, B(k))):
            assert close(got, sm.backend.isam.marginalCovariance(key)), (k, key)
        assert close(sm.states.cx[-1], cx) and close(sm.states.cb[-1], cb)      # what the log holds
        seen.append(k)
    advanced(inputs, name, check)
    assert len(seen) == N_KF // 10 - 1


def test_fixed_lag_single_key_estimates_are_the_window_estimate(inputs):
    def check(sm, k):
        est = sm.backend.smoother.calculateEstimate()
        for j in (k, max(sm.backend.next_out, k - 20)):
            assert sm.backend.pose(j).equals(est.atPose3(X(j)), 0.0)
            assert np.array_equal(sm.backend.velocity(j), est.atVector(V(j)))
            assert sm.backend.bias(j).equals(est.atConstantBias(B(j)), 0.0)
    sm = advanced(inputs, "smoother-fixed-lag", check)
    assert sm.backend.next_out > 0      # keyframes have left the window: the leaving records were exercised


def test_isam2_smoothed_pass_is_the_per_keyframe_marginals(inputs):
    sm = advanced(inputs, "smoother", lambda sm, k: None)
    seg = sm.backend.smoothed(N_KF)
    est = sm.backend.isam.calculateEstimate()
    assert len(seg) == N_KF
    for k, (pose, vel, bias, cx, cb) in enumerate(seg):
        assert pose.equals(est.atPose3(X(k)), 0.0) and bias.equals(est.atConstantBias(B(k)), 0.0)
        assert close(cx, sm.backend.isam.marginalCovariance(X(k))), k
        assert close(cb, sm.backend.isam.marginalCovariance(B(k))), k


def test_latency_summary_tenths_in_run_order():
    a = np.concatenate([np.full(10, 1.0), np.full(80, 2.0), np.full(10, 5.0)]) * 1e-3
    s = latency_summary(list(a))
    assert s["tenths_median"] == [1.0] + [2.0] * 8 + [5.0]
    assert s["first_10pct_median"] == 1.0 and s["last_10pct_median"] == 5.0 and s["n"] == 100
    assert latency_summary([]) == {}
