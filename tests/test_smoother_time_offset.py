"""The smoother's online IMU-to-odometry time offset state (smoother/time_offset.py, time_offset.enabled)."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from graphfuse import registry
from graphfuse.faults import apply_faults
from graphfuse.smoother.time_offset import shifted_residual, twist_residual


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
    P = [gtsam.Pose3.Expmap(rng.normal(size=6) * 0.5) for _ in range(3)]
    z = gtsam.Pose3.Expmap(rng.normal(size=6) * 0.3)
    td, dt = float(rng.uniform(-0.2, 0.2)), 0.1
    r, *H = shifted_residual(*P, td, z, dt, jacobians=True)
    assert np.allclose(r, shifted_residual(*P, td, z, dt))
    for i in range(3):
        assert np.abs(_numerical(lambda Q: shifted_residual(*Q, td, z, dt), P, i) - H[i]).max() < 1e-7
    num_d = (shifted_residual(*P, td + 1e-6, z, dt) - shifted_residual(*P, td - 1e-6, z, dt)) / 2e-6
    assert np.abs(num_d - H[3][:, 0]).max() < 1e-7
    # td = 0: the plain between factor's residual
    assert np.allclose(shifted_residual(*P, 0.0, z, dt), gtsam.Pose3.Logmap(z.between(P[1].between(P[2]))))


def test_twist_data_factor_jacobians_match_numerical():
    rng = np.random.default_rng(5)
    P = [gtsam.Pose3.Expmap(rng.normal(size=6) * 0.5) for _ in range(2)]
    z = gtsam.Pose3.Expmap(rng.normal(size=6) * 0.3)
    xa, xb, td, dt = rng.normal(size=6) * 0.2, rng.normal(size=6) * 0.2, 0.07, 0.1
    r, *H = twist_residual(*P, td, z, dt, xa, xb, jacobians=True)
    for i in range(2):
        assert np.abs(_numerical(lambda Q: twist_residual(*Q, td, z, dt, xa, xb), P, i) - H[i]).max() < 1e-7
    num_d = (twist_residual(*P, td + 1e-6, z, dt, xa, xb) - twist_residual(*P, td - 1e-6, z, dt, xa, xb)) / 2e-6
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
