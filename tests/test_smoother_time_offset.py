"""The smoother's online IMU-to-odometry time offset state (smoother/time_offset.py, time_offset.enabled)."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from graphfuse import registry
from graphfuse.faults import apply_faults
from graphfuse.smoother.time_offset import shifted_residual


def _numerical(f, P, i, eps=1e-6):
    N = np.zeros((6, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        Q = list(P)
        Q[i] = P[i].compose(gtsam.Pose3.Expmap(d))
        rp = f(Q)
        Q[i] = P[i].compose(gtsam.Pose3.Expmap(-d))
        N[:, j] = (rp - f(Q)) / (2 * eps)
    return N


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_shifted_factor_jacobians_match_numerical(seed):
    rng = np.random.default_rng(seed)
    P = [gtsam.Pose3.Expmap(rng.normal(size=6) * 0.5) for _ in range(2)]
    z, g = gtsam.Pose3.Expmap(rng.normal(size=6) * 0.3), rng.normal(size=6) * 0.05
    td, dt = float(rng.uniform(-0.2, 0.2)), 0.1
    r, *H = shifted_residual(*P, td, z, g, dt, jacobians=True)
    assert np.allclose(r, shifted_residual(*P, td, z, g, dt))
    for i in range(2):
        assert np.abs(_numerical(lambda Q: shifted_residual(*Q, td, z, g, dt), P, i) - H[i]).max() < 1e-7
    num_d = (shifted_residual(*P, td + 1e-6, z, g, dt) - shifted_residual(*P, td - 1e-6, z, g, dt)) / 2e-6
    assert np.abs(num_d - H[2][:, 0]).max() < 1e-7
    # td = 0: the plain between factor's residual
    assert np.allclose(shifted_residual(*P, 0.0, z, g, dt), gtsam.Pose3.Logmap(z.between(P[0].between(P[1]))))


def test_shifted_data_leave_the_remainder_to_the_model():
    """Wheel data shifted by td0: the factor models d = td - td0 only (td0 = td gives the plain residual)."""
    rng = np.random.default_rng(7)
    P = [gtsam.Pose3.Expmap(rng.normal(size=6) * 0.5) for _ in range(2)]
    z, g, dt = gtsam.Pose3.Expmap(rng.normal(size=6) * 0.3), rng.normal(size=6) * 0.05, 0.1
    assert np.allclose(shifted_residual(*P, 0.13, z, g, dt, td0=0.1), shifted_residual(*P, 0.03, z, g, dt))
    assert np.allclose(shifted_residual(*P, 0.1, z, g, dt, td0=0.1), gtsam.Pose3.Logmap(z.between(P[0].between(P[1]))))
    _, *H = shifted_residual(*P, 0.13, z, g, dt, jacobians=True, td0=0.1)
    num_d = (shifted_residual(*P, 0.13 + 1e-6, z, g, dt, td0=0.1)
             - shifted_residual(*P, 0.13 - 1e-6, z, g, dt, td0=0.1)) / 2e-6
    assert np.abs(num_d - H[2][:, 0]).max() < 1e-7


def test_off_by_default(simulated):
    cfg = registry.get("smoother").load_config(None)
    assert cfg["time_offset"]["enabled"] is False


def test_batch_recovers_a_100ms_imu_offset(simulated):
    """straight_turn_straight, +100 ms on the IMU stamps: the offset comes back within 15 ms and 4 sigma; on the
    nominal bag the estimate is within 3 sigma of 0."""
    rec = simulated("straight_turn_straight")
    bad = apply_faults(rec.copy(), ["time-offset imu=+0.100"])
    cfg = registry.get("smoother-batch").load_config(None, **{"time_offset.enabled": True})
    to = registry.run_estimator("smoother-batch", bad, cfg).meta["time_offset"]
    assert abs(to["final_s"] - 0.1) < 0.015 and abs(to["final_s"] - 0.1) < 4 * to["sigma_s"], to
    nom = registry.run_estimator("smoother-batch", rec, cfg).meta["time_offset"]
    assert abs(nom["final_s"]) < 3 * nom["sigma_s"] and nom["sigma_s"] < 0.01, nom


def test_isam2_restamps_and_moves_by_the_injected_offset(simulated):
    """smoother+td (iSAM2) on straight_turn_straight: the +100 ms bag moves the estimate by 100 ms from the same
    seed's nominal one within 1.5 ms (the same noise; the first-order model alone moved it by 95 ms), the wheel
    data end shifted by the estimate (re-stamped, within restamp_step and 2 sigma), and each re-stamp is a
    diagnostic."""
    rec = simulated("straight_turn_straight")
    bad = apply_faults(rec.copy(), ["time-offset imu=+0.100"])
    cfg = registry.get("smoother+td").load_config(None)
    log = registry.run_estimator("smoother+td", bad, cfg)
    to = log.meta["time_offset"]
    nom = registry.run_estimator("smoother+td", rec, cfg).meta["time_offset"]
    assert abs((to["final_s"] - nom["final_s"]) - 0.1) < 0.0015, (to["final_s"], nom["final_s"])
    assert abs(to["final_s"] - 0.1) < 3 * to["sigma_s"] and to["sigma_s"] < 0.005, to
    assert to["restamps"] and to["remeasured_factors"] > 0
    assert abs(to["data_shift_s"] - to["final_s"]) <= max(cfg["time_offset"]["restamp_step"], 2 * to["sigma_s"])
    said = [m for m in log.diagnostics.message if "re-stamp" in str(m)]
    assert len(said) == len(to["restamps"])


def test_nominal_estimate_stays_within_its_sigma_all_along(simulated):
    """smoother+td on the nominal straight_turn_straight: the estimate never moves more than its own sigma allowed
    (no keyframe fails the consistency check), it settles, and the steps at constant speed or a steady turn carry
    no td (with the twist taken from the poses, even with those steps left out: 14 violations on this bag)."""
    rec = simulated("straight_turn_straight")
    to = registry.run_estimator("smoother+td", rec, registry.get("smoother+td").load_config(None)).meta["time_offset"]
    assert to["inconsistent_keyframes"] == 0 and to["settled_at_s"] is not None, to
    assert abs(to["final_s"]) < 3 * to["sigma_s"], to
    assert 0 < to["shifted_factors"] < to["steady_twist_factors"], to


def test_twist_change_is_what_the_imu_sees_beyond_its_noise():
    """TimeOffset.regressor on one synthetic step: a level rover at constant speed has none; accelerating at
    0.5 m/s^2 gives x its velocity change times dt; a yaw rate change shows in yaw unless the wheels' yaw is not
    fused; below the IMU's noise nothing."""
    from graphfuse.smoother.factors import LOOSE
    from graphfuse.smoother.time_offset import TimeOffset
    to = TimeOffset(registry.get("smoother+td").load_config(None), 0.1, "td", (0.002, 0.02))
    dt, R0, v0 = 0.1, gtsam.Rot3.Yaw(0.7), np.array([0.5 * np.cos(0.7), 0.5 * np.sin(0.7), 0.0])
    fused = gtsam.noiseModel.Gaussian.Covariance(np.diag([LOOSE ** 2] * 2 + [1e-4, 1e-6, 1e-6, LOOSE ** 2]))
    no_yaw = gtsam.noiseModel.Gaussian.Covariance(np.diag([LOOSE ** 2] * 3 + [1e-6, 1e-6, LOOSE ** 2]))
    up = np.array([0.0, 0.0, 9.81 * dt])            # the accelerometer's reaction to gravity over the step
    assert to.regressor((0.0, gtsam.Rot3(), up, dt), R0, v0, fused) is None
    g = to.regressor((0.0, gtsam.Rot3(), up + [0.05, 0.0, 0.0], dt), R0, v0, fused)
    assert np.allclose(g, [0, 0, 0, 0.05 * dt, 0, 0])
    g = to.regressor((0.3, gtsam.Rot3(), up, dt), R0, v0, fused)
    assert np.allclose(g, [0, 0, 0.3 * dt, 0, 0, 0])
    assert to.regressor((0.3, gtsam.Rot3(), up, dt), R0, v0, no_yaw) is None
    assert to.regressor((0.01, gtsam.Rot3(), up + [0.005, 0.0, 0.0], dt), R0, v0, fused) is None
    assert to.regressor(None, R0, v0, fused) is None


def _replay(values, sigmas, dt=0.1):
    """TimeOffset's record() fed an estimate series (as the smoother would after each keyframe)."""
    from graphfuse.smoother.time_offset import TimeOffset
    to = TimeOffset(registry.get("smoother+td").load_config(None), dt, "td")
    said = []
    for k, (v, s) in enumerate(zip(values, sigmas)):
        to.value = float(v)
        to.record(int(k * dt * 1e9), k * dt, float(s), lambda ts, level, src, msg: said.append((ts, level, msg)))
    return to, said


def test_time_offset_consistency_check_settles_an_honest_estimate_and_flags_a_wandering_one():
    """A posterior mean given more data moves with variance sigma_then^2 - sigma_now^2: an estimator whose
    estimates are such means settles and stays clean; one that wanders while claiming 1.5 ms is flagged on most
    keyframes and says why; one that jumps after settling is flagged at the jump."""
    from graphfuse.estimate_log import Level
    rng = np.random.default_rng(3)
    n, truth, sd = 600, 0.05, 0.02
    z = truth + sd * rng.standard_normal(n)                     # one look at td per keyframe
    k = np.arange(1, n + 1)
    honest, sig = np.cumsum(z) / k, sd / np.sqrt(k)              # the running posterior mean and its sigma
    to, said = _replay(honest, sig)
    assert to.settled_at is not None and to.inconsistent == 0 and to.verdict() == ""
    assert not [m for _, level, m in said if level == Level.WARN]
    wander = 0.05 + np.cumsum(0.003 * rng.standard_normal(n))   # a random walk, 3 ms a keyframe; 1.5 ms claimed
    to, said = _replay(wander, np.full(n, 0.0015))
    assert to.inconsistent > n / 2 and to.verdict() != ""
    jump = honest.copy()
    jump[400:] += 0.03                                           # 30 ms at t = 40 s, long after it settled
    to, said = _replay(jump, sig)
    warns = [(ts, m) for ts, level, m in said if level == Level.WARN]
    assert to.settled_at is not None and to.settled_at < 40.0
    assert warns and 40.0 <= warns[0][0] < 40.2 and "after it settled" in warns[0][1]
    assert "after it settled" in to.verdict()
