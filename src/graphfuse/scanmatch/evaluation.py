"""Evaluation of loop closures against ground truth: ATE of the whole trajectory estimate just before and
just after each closure (from the trajectories the smoother records when `loop_closure.record_trajectories`
is on), and the online position sigma around each closure (the covariance collapse)."""
from __future__ import annotations

import numpy as np

from graphfuse.metrics import Truth


def _truth_xy(truth: Truth, t_ns: np.ndarray) -> np.ndarray:
    t = truth.t.astype(np.float64)
    q = np.asarray(t_ns, np.float64)
    return np.stack([np.interp(q, t, truth.pose[:, 0]), np.interp(q, t, truth.pose[:, 1])], axis=1)


def closure_ate(closures: list[dict], truth: Truth) -> list[dict]:
    """One row per recorded closure: t, keyframes (j, k), accepted, kind, ATE (RMSE, m) of keyframes 0..k
    before and after the closure's update."""
    rows = []
    for c in closures:
        if "before" not in c:
            continue
        row = {key: c[key] for key in ("t", "j", "k", "accepted", "kind") if key in c}
        for when in ("before", "after"):
            tr = np.asarray(c[when], float)            # (k+1, 4): t_ns, x, y, yaw
            err = tr[:, 1:3] - _truth_xy(truth, tr[:, 0])
            row[f"ate_{when}"] = float(np.sqrt(np.mean(np.sum(err ** 2, axis=1))))
        rows.append(row)
    return rows


def sigma_xy(states) -> tuple[np.ndarray, np.ndarray]:
    """(t ns, sqrt(var x + var y)) of a StateTable: the number whose collapse a closure shows."""
    return states.t, np.sqrt(states.pose_cov[:, 0, 0] + states.pose_cov[:, 1, 1])
