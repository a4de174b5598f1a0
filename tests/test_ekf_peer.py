"""robot_localization's own regression case: test2.bag with its own parameter file."""
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "robot_localization"
BAG, YAML = DATA / "test2.bag", DATA / "test_ekf_localization_node_bag2.yaml"
TARGET, TOLERANCE = np.array([1.0206, 3.4292, 0.7419]), 0.1383


@pytest.fixture(scope="module")
def peer_log():
    if not BAG.exists():
        pytest.skip(f"{DATA} is absent (../shared/data is laid beside the project on developer machines and CI)")
    from baselines.ekf import EKF
    from graphfuse.io.bag import read_bag
    from graphfuse.registry import run_estimator
    rec = read_bag(BAG)
    return run_estimator("ekf", rec, EKF.load_config(str(YAML)))


def test_last_position_within_peer_tolerance(peer_log):
    last = peer_log.states.pose[-1, :3]
    err = float(np.linalg.norm(last - TARGET))
    assert err < TOLERANCE, f"last filtered position {last} is {err:.4f} m from {TARGET}"


def test_every_measurement_logged_with_gain(peer_log):
    inn = peer_log.innovations
    assert len(inn) > 10000 and inn.accepted.all()          # no thresholds configured: nothing gated
    assert np.all(np.isfinite(inn.nis)) and np.all(inn.nis >= 0)
    assert inn.K is not None and inn.K.shape[:2] == (len(inn), 15)
    assert set(np.unique(inn.sensor)) == {"/imu/data", "/jackal_velocity_controller/odom"}
    P = peer_log.states.pose_cov
    assert np.all(np.linalg.eigvalsh(P) > -1e-12)
