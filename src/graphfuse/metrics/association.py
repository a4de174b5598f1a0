"""Time association of an estimate with truth stamps, and the pose error.

The estimate is interpolated at each truth stamp tau with its bracketing states t_i <= tau <= t_{i+1}:
w = (tau - t_i)/(t_{i+1} - t_i); positions, twist, bias and covariances blend linearly
(x = (1-w) x_i + w x_{i+1}; a convex blend of covariances stays PSD); angles blend on the circle
(a = a_i + w * wrap(a_{i+1} - a_i)). A truth stamp before the first or after the last state, or inside a gap
t_{i+1} - t_i > max_gap_s, is dropped and counted: the estimate is never extrapolated.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from graphfuse.estimate_log import StateTable
from graphfuse.metrics.records import NS, _Record, _series
from graphfuse.metrics.truth import _sorted_unique
from graphfuse.transforms import wrap_angle


@dataclass
class Association(_Record):
    n_truth: int = 0          # truth stamps offered
    n_used: int = 0           # interpolated
    n_outside: int = 0        # before the first / after the last estimate: dropped, never extrapolated
    n_gap: int = 0            # inside an estimate gap longer than max_gap_s: dropped
    n_duplicate_states: int = 0
    max_gap_s: float = math.nan
    truth_index: np.ndarray = field(default_factory=lambda: np.zeros(0, int), metadata={"series": True})
    t: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64), metadata={"series": True})
    est: dict = _series()                 # interpolated state columns (pose, pose_cov, twist, bias, bias_cov)


def _bracket(te: np.ndarray, tq: np.ndarray, max_gap_ns: float):
    """For stamps tq: left index i, weight w in [0,1], and masks (ok, outside, in_gap). te strictly increasing."""
    n = len(te)
    if n == 0:
        z = np.zeros(len(tq), bool)
        return np.zeros(len(tq), int), np.zeros(len(tq)), z, ~z, z
    outside = (tq < te[0]) | (tq > te[-1])
    if n == 1:
        ok = tq == te[0]
        return np.zeros(len(tq), int), np.zeros(len(tq)), ok, ~ok, np.zeros(len(tq), bool)
    i = np.clip(np.searchsorted(te, tq, side="right") - 1, 0, n - 2)
    gap = (te[i + 1] - te[i]).astype(float)
    w = np.clip((tq - te[i]).astype(float) / gap, 0.0, 1.0)
    exact = (tq == te[i]) | (tq == te[i + 1])       # hitting a state exactly needs no interpolation
    in_gap = ~outside & (gap > max_gap_ns) & ~exact
    ok = ~outside & ~in_gap
    return i, w, ok, outside, in_gap


def _lerp(a: np.ndarray, i: np.ndarray, w: np.ndarray) -> np.ndarray:
    wb = w.reshape((-1,) + (1,) * (a.ndim - 1))
    return (1.0 - wb) * a[i] + wb * a[np.minimum(i + 1, len(a) - 1)]


def _lerp_pose(pose: np.ndarray, i: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Linear in x y z; on the circle for roll pitch yaw."""
    j = np.minimum(i + 1, len(pose) - 1)
    out = _lerp(pose, i, w)
    d = wrap_angle(pose[j, 3:] - pose[i, 3:])
    out[:, 3:] = wrap_angle(pose[i, 3:] + w[:, None] * d)
    return out


def associate(states: StateTable, truth_t: np.ndarray, max_gap_s: float = 0.5) -> Association:
    """Interpolate the estimate at the truth stamps (see module docstring); never extrapolates."""
    idx, dup = _sorted_unique(np.asarray(states.t, np.int64))
    te = states.t[idx]
    tq = np.asarray(truth_t, np.int64)
    i, w, ok, outside, in_gap = _bracket(te, tq, max_gap_s * NS)
    i, w = i[ok], w[ok]
    est = {}
    if len(te):
        est["pose"] = _lerp_pose(states.pose[idx], i, w)
        for name in ("pose_cov", "twist", "twist_cov", "bias", "bias_cov"):
            est[name] = _lerp(getattr(states, name)[idx], i, w)
    return Association(len(tq), int(ok.sum()), int(outside.sum()), int(in_gap.sum()), dup, max_gap_s,
                       np.flatnonzero(ok), tq[ok], est)


def pose_error(est_pose: np.ndarray, true_pose: np.ndarray) -> np.ndarray:
    """e = x_hat - x over (x y z roll pitch yaw), angles wrapped."""
    e = np.asarray(est_pose, float) - np.asarray(true_pose, float)
    e[:, 3:] = wrap_angle(e[:, 3:])
    return e
