"""Consistency on the simulated straight_turn_straight drive (wheel velocity + gyro config)."""
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from baselines.ekf import EKF, EKF_BIAS
from graphfuse.registry import run_estimator
from graphfuse.sim import load_scenario, simulate
from graphfuse.transforms import quat_to_rpy, wrap_angle

SCENARIO = Path(__file__).resolve().parents[1] / "scenarios" / "straight_turn_straight.toml"
SEEDS = range(20)


def _errors(rec, log, times_s):
    """(x, y, yaw) error and its covariance at the logged states nearest to t0 + times_s."""
    g = rec["/ground_truth/odom"]
    st = log.states
    out = []
    for t in times_s:
        i = int(np.searchsorted(st.t, g.stamp[0] + int(t * 1e9)))
        j = int(np.argmin(np.abs(g.stamp - st.t[i])))
        assert abs(int(g.stamp[j]) - int(st.t[i])) < 6_000_000
        yaw = quat_to_rpy(g["orientation"][j])[2]
        e = np.array([st.pose[i, 0] - g["position"][j, 0], st.pose[i, 1] - g["position"][j, 1],
                      wrap_angle(st.pose[i, 5] - yaw)])
        out.append((e, st.pose_cov[i][np.ix_([0, 1, 5], [0, 1, 5])]))
    return out


def test_mean_nees_in_95_band_without_bias():
    sc = load_scenario(SCENARIO, overrides={"sensors": {"imu": {"gyro_bias": [0.0, 0.0, 0.0]}}})
    cfg = EKF.load_config(None)
    # While moving: early in the first straight, after the turn, at the end. (Standing still the wheel driver
    # reports quantisation variance for a velocity that is exactly zero, so NEES there measures the driver.)
    times = (12.0, 25.0, 34.0)
    nees = np.zeros((len(SEEDS), len(times)))
    for k, seed in enumerate(SEEDS):
        rec = simulate(sc, seed=seed)
        log = run_estimator("ekf", rec, cfg)
        for m, (e, P) in enumerate(_errors(rec, log, times)):
            nees[k, m] = e @ np.linalg.solve(P, e)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * len(SEEDS)) / len(SEEDS)
    mean = nees.mean(axis=0)
    print("mean NEES", mean, "band", lo, hi)
    assert np.all((mean > lo) & (mean < hi)), f"mean NEES {mean} outside the 95% band [{lo:.2f}, {hi:.2f}]"


@pytest.fixture(scope="module")
def biased_runs():
    sc = load_scenario(SCENARIO)          # gyro-z bias 0.01 rad/s
    runs = []
    for seed in (1, 2, 3):
        rec = simulate(sc, seed=seed)
        runs.append((rec, run_estimator("ekf", rec, EKF.load_config(None)),
                     run_estimator("ekf+bias", rec, EKF_BIAS.load_config(None))))
    return runs


def test_plain_ekf_heading_error_grows_linearly_with_bias(biased_runs):
    for rec, plain, _ in biased_runs:
        times = np.arange(2.0, 34.0, 2.0)
        e = np.array([err[0][2] for err in _errors(rec, plain, times)])
        slope, icpt = np.polyfit(times, e, 1)
        resid = e - (slope * times + icpt)
        r2 = 1 - resid.var() / e.var()
        assert 0.004 < slope < 0.011, f"heading drift {slope:.4f} rad/s, bias is 0.01"
        assert r2 > 0.97, f"heading error not linear in time (r^2 = {r2:.3f})"
        assert abs(e[-1]) > 5 * np.sqrt(plain.states.pose_cov[-1, 5, 5])   # and the EKF does not know it


def test_ekf_bias_recovers_gyro_bias_within_3_sigma(biased_runs):
    for rec, _, log in biased_runs:
        truth = rec["/ground_truth/gyro_bias"]["vector"][-1]           # IMU frame, as the log's bias
        b, C = log.states.bias[-1, 3:], log.states.bias_cov[-1, 3:, 3:]
        sd = np.sqrt(np.diag(C))
        assert abs(b[2] - truth[2]) < 3 * sd[2], f"bias z {b[2]:.5f} +- {sd[2]:.5f}, truth {truth[2]}"
        assert sd[2] < 0.003                           # and it is actually observed, not just the prior
        assert np.all(np.abs(b - truth) < 3 * sd)
        e = _errors(rec, log, [34.0])[0][0][2]
        assert abs(e) < 0.1                            # plain EKF is ~0.28 rad off here
