"""Behaviour over time: turn lag, recovery after a dropout, IMU bias error, transform age."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from graphfuse.estimate_log import StateTable
from graphfuse.metrics.association import _bracket, _lerp, associate
from graphfuse.metrics.consistency import Consistency, consistency, nees_values
from graphfuse.metrics.options import EvaluationOptions
from graphfuse.metrics.records import NS, _Record
from graphfuse.metrics.truth import Truth, _sorted_unique
from graphfuse.recording import Recording


# --------------------------------------------------------------------------------------------- turn lag
def yaw_rate(pose: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """World yaw rate from the body rates by Euler kinematics: psi_dot = (sin(r) wy + cos(r) wz) / cos(p)."""
    r, p = pose[:, 3], pose[:, 4]
    return (np.sin(r) * twist[:, 4] + np.cos(r) * twist[:, 5]) / np.cos(p)


def _rate_from_yaw(t_ns: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    if len(t_ns) < 2:
        return np.full(len(t_ns), np.nan)
    return np.gradient(np.unwrap(yaw), t_ns.astype(float) / NS)


@dataclass
class TurnLag(_Record):
    """Delay L (s) of the estimated yaw rate behind the true one: r(l) = corr(true(t), est(t + l dt)) on a common
    grid of step dt, peak l* over |l dt| <= max_lag_s, refined by a parabola through r(l*-1), r(l*), r(l*+1):
    L = (l* + (r- - r+) / (2 (r- - 2 r0 + r+))) dt. Positive: the estimate turns later than the robot."""
    lag_s: float = math.nan
    peak_correlation: float = math.nan
    dt_s: float = math.nan
    max_lag_s: float = math.nan
    at_boundary: bool | None = None
    n: int = 0


def turn_lag_signals(true_rate: np.ndarray, est_rate: np.ndarray, dt_s: float, max_lag_s: float = 1.0) -> TurnLag:
    """Lag between two equally sampled signals (NaN marks a missing sample in either)."""
    a, b = np.asarray(true_rate, float), np.asarray(est_rate, float)
    L = max(1, int(round(max_lag_s / dt_s)))
    lags = np.arange(-L, L + 1)
    r = np.full(len(lags), np.nan)
    n = len(a)
    for k, l in enumerate(lags):
        x = a[max(0, -l): n - max(0, l)]
        y = b[max(0, l): n - max(0, -l)]
        m = np.isfinite(x) & np.isfinite(y)
        if m.sum() < 3:
            continue
        xs, ys = x[m] - x[m].mean(), y[m] - y[m].mean()
        den = math.sqrt(float(xs @ xs) * float(ys @ ys))
        r[k] = float(xs @ ys) / den if den > 0 else np.nan
    if not np.isfinite(r).any():
        return TurnLag(dt_s=dt_s, max_lag_s=max_lag_s, n=n)
    k = int(np.nanargmax(r))
    frac = 0.0
    boundary = k == 0 or k == len(lags) - 1
    if not boundary and np.isfinite(r[k - 1]) and np.isfinite(r[k + 1]):
        den = r[k - 1] - 2 * r[k] + r[k + 1]
        frac = 0.5 * (r[k - 1] - r[k + 1]) / den if den < 0 else 0.0
    return TurnLag(float((lags[k] + frac) * dt_s), float(r[k]), dt_s, max_lag_s, bool(boundary), n)


def turn_lag(states: StateTable, truth: Truth, options: EvaluationOptions) -> TurnLag | None:
    """Resample the true yaw rate (truth twist, or the derivative of truth yaw) and the estimated one (twist, or
    the derivative of estimated yaw) on a common grid, without extrapolating the estimate; None if the robot
    never turns (no yaw-rate variance)."""
    if len(truth.t) < 3 or len(states) < 3:
        return None
    t_true = truth.t
    tr = yaw_rate(truth.pose, truth.twist)
    if not np.all(np.isfinite(tr)):
        tr = _rate_from_yaw(t_true, truth.pose[:, 5])
    idx, _ = _sorted_unique(states.t)
    te, pe, tw = states.t[idx], states.pose[idx], states.twist[idx]
    er = yaw_rate(pe, tw)
    if not np.all(np.isfinite(er)):
        er = _rate_from_yaw(te, pe[:, 5])
    dt = options.lag_dt_s or float(np.median(np.diff(t_true))) / NS
    t0, t1 = max(t_true[0], te[0]), min(t_true[-1], te[-1])
    if t1 <= t0 or dt <= 0:
        return None
    grid = t0 + np.round(np.arange(0.0, (t1 - t0) / NS + 1e-12, dt) * NS).astype(np.int64)
    a = np.interp(grid.astype(float), t_true.astype(float), tr)
    i, w, ok, _, _ = _bracket(te, grid, options.max_gap_s * NS)
    b = np.where(ok, _lerp(er, i, w), np.nan)
    if np.nanstd(a) < 1e-6:
        return None
    return turn_lag_signals(a, b, dt, options.lag_max_s)


# --------------------------------------------------------------------------------------------- dropouts
@dataclass
class Recovery(_Record):
    """Recovery of one signal after a dropout [t0, t1]: nominal band = [0, q-quantile of the signal before t0]
    (q = 1: the largest value seen in nominal operation, so honest noise after recovery leaves the band over a
    hold window only rarely; a lower q makes every noisy sample count as "not recovered").
    recovery_s = (first sample time t_k >= t1 from which the signal stays in band for hold_s) - t1, 0 if it
    never left; None (NaN) if that never happens within the data."""
    threshold: float = math.nan
    peak: float = math.nan           # largest value in [t0, end of recovery or data]
    recovery_s: float = math.nan
    recovered: bool | None = None


def recovery_time(t_ns: np.ndarray, values: np.ndarray, t0_ns: int, t1_ns: int, quantile: float = 1.0,
                  hold_s: float = 1.0, pre_s: float | None = None, min_pre: int = 10) -> Recovery:
    t, v = np.asarray(t_ns, np.int64), np.asarray(values, float)
    pre = (t < t0_ns) & np.isfinite(v)
    if pre_s is not None:
        pre &= t >= t0_ns - int(pre_s * NS)
    if pre.sum() < min_pre:
        return Recovery()
    thr = float(np.quantile(v[pre], quantile))
    post = np.flatnonzero(t >= t1_ns)
    if len(post) == 0:
        return Recovery(thr)
    bad = ~(v <= thr)                    # NaN counts as out of band
    cbad = np.concatenate([[0], np.cumsum(bad)])
    hold = int(hold_s * NS)
    for k in post:
        end = int(np.searchsorted(t, t[k] + hold, side="right"))
        if t[end - 1] < t[k] + hold:     # not enough data left to see it hold
            break
        if cbad[end] - cbad[k] == 0:
            during = (t >= t0_ns) & (t <= t[k])
            return Recovery(thr, float(np.nanmax(v[during])) if during.any() else math.nan,
                            max(0.0, float(t[k] - t1_ns) / NS), True)
    during = t >= t0_ns
    return Recovery(thr, float(np.nanmax(v[during])), math.nan, False)


@dataclass
class DropoutRecovery(_Record):
    """After an input dropout [t0, t1]: recovery of the horizontal position error |e_xy|, of |e_yaw| and of the
    (x, y, yaw) NEES; recovery_s = the latest of the three (all back in band). Sigmas (sqrt of the covariance
    diagonal; sigma_xy = sqrt(P_xx + P_yy)) at t0 and t1 show how the uncertainty grew during the dropout."""
    t0: float = math.nan
    t1: float = math.nan
    recovery_s: float = math.nan
    recovered: bool | None = None
    position: Recovery = field(default_factory=Recovery)
    heading: Recovery = field(default_factory=Recovery)
    nees: Recovery = field(default_factory=Recovery)
    sigma_xy_at_t0: float = math.nan
    sigma_xy_at_t1: float = math.nan
    sigma_yaw_at_t0: float = math.nan
    sigma_yaw_at_t1: float = math.nan


def dropout_recovery(t_ns, err, cov, nees3, t0_ns: int, t1_ns: int, options: EvaluationOptions) -> DropoutRecovery:
    t = np.asarray(t_ns, np.int64)
    kw = dict(quantile=options.recovery_quantile, hold_s=options.recovery_hold_s, pre_s=options.recovery_pre_s)
    pos = recovery_time(t, np.hypot(err[:, 0], err[:, 1]), t0_ns, t1_ns, **kw)
    hdg = recovery_time(t, np.abs(err[:, 5]), t0_ns, t1_ns, **kw)
    nes = recovery_time(t, nees3, t0_ns, t1_ns, **kw)
    parts = (pos, hdg, nes)
    rec = all(p.recovered for p in parts)
    out = DropoutRecovery(t0_ns / NS, t1_ns / NS, max(p.recovery_s for p in parts) if rec else math.nan,
                          rec if all(p.recovered is not None for p in parts) else None, pos, hdg, nes)
    for name, tt in (("t0", t0_ns), ("t1", t1_ns)):
        k = int(np.searchsorted(t, tt))
        if len(t) and k < len(t):
            setattr(out, f"sigma_xy_at_{name}", float(np.sqrt(cov[k, 0, 0] + cov[k, 1, 1])))
            setattr(out, f"sigma_yaw_at_{name}", float(np.sqrt(cov[k, 5, 5])))
    return out


# --------------------------------------------------------------------------------------------- bias
@dataclass
class BiasError(_Record):
    """Estimated IMU bias b_hat (gyro or accelerometer, IMU frame) against truth b at the truth-bias stamps:
    e = b_hat - b per axis; final error, its sigma sqrt(P_ii) and z = e/sigma at the last stamp; RMSE per axis
    over time; NEES e' P^-1 e with 3 dof."""
    n: int = 0
    final_error: list[float] = field(default_factory=list)
    final_sigma: list[float] = field(default_factory=list)
    final_z: list = field(default_factory=list)
    final_norm: float = math.nan
    rmse: list = field(default_factory=list)
    nees: Consistency | None = None


def bias_error(states: StateTable, t_true: np.ndarray, b_true: np.ndarray, cols: slice,
               options: EvaluationOptions) -> tuple[BiasError | None, dict]:
    a = associate(states, t_true, options.max_gap_s)
    if a.n_used == 0:
        return None, {}
    b_hat, P = a.est["bias"][:, cols], a.est["bias_cov"][:, cols, cols]
    ok = np.all(np.isfinite(b_hat), axis=1)
    if not ok.any():
        return None, {}
    e = b_hat[ok] - np.asarray(b_true, float)[a.truth_index[ok]]
    P = P[ok]
    sig = np.sqrt(np.clip(np.diagonal(P, axis1=1, axis2=2), 0, None))
    nees = nees_values(e, P)
    with np.errstate(divide="ignore", invalid="ignore"):     # a zero sigma gives z = inf -> null in JSON
        z = e[-1] / sig[-1]
    res = BiasError(len(e), e[-1].tolist(), sig[-1].tolist(), z.tolist(),
                    float(np.linalg.norm(e[-1])), np.sqrt(np.mean(e ** 2, axis=0)).tolist(),
                    consistency(nees, 3, options.confidence))
    return res, {"t": a.t[ok], "error": e, "sigma": sig, "nees": nees}


# --------------------------------------------------------------------------------------------- transform age
@dataclass
class TransformAge(_Record):
    """Age of each estimate: a_k = t_k - (newest input header stamp among the messages received by t_k, i.e.
    with receive stamp <= t_k). Overall over all input topics, and per topic. Negative: the estimate is stamped
    before data it could already have had (e.g. an input stamped in the future by a time offset)."""
    n: int = 0
    mean: float = math.nan
    median: float = math.nan
    max: float = math.nan
    min: float = math.nan
    per_topic: dict = field(default_factory=dict)


def _age_summary(a: np.ndarray) -> dict:
    a = a[np.isfinite(a)]
    if len(a) == 0:
        return {"n": 0, "mean": math.nan, "median": math.nan, "max": math.nan, "min": math.nan}
    return {"n": len(a), "mean": float(a.mean()), "median": float(np.median(a)), "max": float(a.max()),
            "min": float(a.min())}


def transform_age(state_t: np.ndarray, inputs: Recording, exclude: Sequence[str] = ("/tf_static",)) -> TransformAge:
    t = np.asarray(state_t, np.int64)
    newest_all = np.full(len(t), np.iinfo(np.int64).min)
    per = {}
    for name, topic in inputs.topics.items():
        if name in exclude or name.startswith("/ground_truth/") or len(topic) == 0:
            continue
        order = np.argsort(topic.recv, kind="stable")
        newest = np.maximum.accumulate(topic.stamp[order])   # newest header stamp seen by each receive time
        k = np.searchsorted(topic.recv[order], t, side="right") - 1
        has = k >= 0
        nt = np.where(has, newest[np.maximum(k, 0)], np.iinfo(np.int64).min)
        newest_all = np.maximum(newest_all, nt)
        per[name] = _age_summary(np.where(has, (t - nt) / NS, np.nan))
    has = newest_all > np.iinfo(np.int64).min
    s = _age_summary(np.where(has, (t - newest_all) / NS, np.nan))
    return TransformAge(s["n"], s["mean"], s["median"], s["max"], s["min"], per)
