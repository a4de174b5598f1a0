"""Trajectory error: SE(2) alignment, absolute trajectory error, relative pose error, heading error, smoothness."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from graphfuse.metrics.records import NS, _Record
from graphfuse.transforms import rpy_to_matrix, wrap_angle


# --------------------------------------------------------------------------------------------- ATE / alignment
@dataclass
class SE2Alignment(_Record):
    theta: float = 0.0
    tx: float = 0.0
    ty: float = 0.0

    def apply(self, pose: np.ndarray) -> np.ndarray:
        """x' = R(theta) [x y] + t, yaw' = yaw + theta; z, roll, pitch unchanged."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        out = np.array(pose, float, copy=True)
        out[:, 0] = c * pose[:, 0] - s * pose[:, 1] + self.tx
        out[:, 1] = s * pose[:, 0] + c * pose[:, 1] + self.ty
        out[:, 5] = wrap_angle(pose[:, 5] + self.theta)
        return out


def align_se2(est_pose: np.ndarray, true_pose: np.ndarray) -> SE2Alignment:
    """Closed-form least-squares rigid 2D alignment (Umeyama/Horn without scale) of the estimate onto truth.

    With centred positions a_i = p_i - mean(p), b_i = q_i - mean(q) (estimate p, truth q, x-y only), the rotation
    minimising sum |R(theta) a_i - b_i|^2 maximises sum b_i' R a_i = cos(theta) sum a.b + sin(theta) sum a x b,
    so theta = atan2(sum (a_x b_y - a_y b_x), sum (a_x b_x + a_y b_y)) and t = mean(q) - R mean(p).
    R(theta) is a rotation by construction (det = +1): a reflection can never be fitted.
    If the positions have no spread (a stationary robot), theta is the circular mean of yaw_true - yaw_est.
    """
    p, q = np.asarray(est_pose, float), np.asarray(true_pose, float)
    if len(p) == 0:
        return SE2Alignment(math.nan, math.nan, math.nan)
    mp, mq = p[:, :2].mean(0), q[:, :2].mean(0)
    a, b = p[:, :2] - mp, q[:, :2] - mq
    dot = float(np.sum(a * b))
    cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    if math.hypot(dot, cross) < 1e-12 * max(1.0, len(p)):
        d = wrap_angle(q[:, 5] - p[:, 5])
        theta = math.atan2(np.sin(d).mean(), np.cos(d).mean())
    else:
        theta = math.atan2(cross, dot)
    c, s = math.cos(theta), math.sin(theta)
    t = mq - np.array([c * mp[0] - s * mp[1], s * mp[0] + c * mp[1]])
    return SE2Alignment(theta, float(t[0]), float(t[1]))


@dataclass
class Ate(_Record):
    """Absolute trajectory error: position error norms |p_hat - p| (3D, as evo's APE translation part)."""
    n: int = 0
    rmse: float = math.nan          # sqrt(mean |e_p|^2)
    mean: float = math.nan
    median: float = math.nan
    max: float = math.nan
    rmse_xy: float = math.nan       # horizontal only
    alignment: SE2Alignment | None = None


def ate(est_pose: np.ndarray, true_pose: np.ndarray, alignment: SE2Alignment | None = None) -> Ate:
    p = alignment.apply(est_pose) if alignment is not None else np.asarray(est_pose, float)
    if len(p) == 0:
        return Ate(alignment=alignment)
    d = p[:, :3] - np.asarray(true_pose, float)[:, :3]
    n = np.linalg.norm(d, axis=1)
    return Ate(len(n), float(np.sqrt(np.mean(n ** 2))), float(n.mean()), float(np.median(n)), float(n.max()),
               float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, axis=1)))), alignment)


# --------------------------------------------------------------------------------------------- RPE
def _se3(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (N,3,3), p (N,3)) of x y z roll pitch yaw rows; R = Rz Ry Rx (graphfuse.transforms)."""
    pose = np.asarray(pose, float).reshape(-1, 6)
    R = np.moveaxis(np.asarray(rpy_to_matrix(pose[:, 3], pose[:, 4], pose[:, 5]), float), -1, 0)
    return R.reshape(-1, 3, 3), pose[:, :3]


def distance_pairs(positions: np.ndarray, delta_m: float, all_pairs: bool = False,
                   rel_tol: float = 0.1) -> np.ndarray:
    """Index pairs (i, j) whose travelled path s_j - s_i spans delta_m, evo's `filter_pairs_by_path`:
    consecutive: start at 0, close a segment at the first sample whose accumulated path reaches delta_m, restart;
    all pairs: for every i, the j > i with |s_j - s_i - delta_m| smallest, kept if within rel_tol * delta_m."""
    positions = np.asarray(positions, float)
    if len(positions) < 2:
        return np.zeros((0, 2), int)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    if all_pairs:
        s = np.concatenate([[0.0], np.cumsum(steps)])
        pairs = []
        tol = delta_m * rel_tol
        for i in range(len(s) - 1):
            d = s[i + 1:] - s[i]
            k = int(np.argmin(np.abs(d - delta_m)))
            if abs(d[k] - delta_m) <= tol:
                pairs.append((i, i + 1 + k))
        return np.array(pairs, int).reshape(-1, 2)
    ids, path = [0], 0.0
    for i, step in enumerate(steps, start=1):
        path += float(step)      # sequential sum, as evo, so segment ends match it exactly
        if path >= delta_m:
            ids.append(i)
            path = 0.0
    return np.array(list(zip(ids, ids[1:])), int).reshape(-1, 2)


@dataclass
class Rpe(_Record):
    """Relative pose error over segments of delta_m travelled (along truth):
    E = (Q_i^-1 Q_j)^-1 (P_i^-1 P_j) with truth poses Q and estimate poses P (SE(3));
    translation error |t(E)| in metres, rotation error = angle of R(E) in rad."""
    delta_m: float = math.nan
    all_pairs: bool = False
    n_pairs: int = 0
    trans_rmse: float = math.nan
    trans_mean: float = math.nan
    trans_median: float = math.nan
    trans_max: float = math.nan
    trans_rmse_percent: float = math.nan     # 100 * trans_rmse / delta_m
    rot_rmse: float = math.nan
    rot_mean: float = math.nan


def rpe(est_pose: np.ndarray, true_pose: np.ndarray, delta_m: float = 1.0, all_pairs: bool = False,
        rel_tol: float = 0.1) -> Rpe:
    pairs = distance_pairs(np.asarray(true_pose)[:, :3], delta_m, all_pairs, rel_tol)
    if len(pairs) == 0:
        return Rpe(delta_m, all_pairs)
    Rq, tq = _se3(true_pose)
    Rp, tp = _se3(est_pose)
    i, j = pairs[:, 0], pairs[:, 1]

    def rel(R, t):   # T_i^-1 T_j
        Ri_T = np.transpose(R[i], (0, 2, 1))
        return Ri_T @ R[j], np.einsum("nab,nb->na", Ri_T, t[j] - t[i])

    Rqr, tqr = rel(Rq, tq)
    Rpr, tpr = rel(Rp, tp)
    Rqr_T = np.transpose(Rqr, (0, 2, 1))
    RE, tE = Rqr_T @ Rpr, np.einsum("nab,nb->na", Rqr_T, tpr - tqr)
    et = np.linalg.norm(tE, axis=1)
    # angle of RE from sin (skew part) and cos (trace): accurate near 0 and pi
    skew = np.stack([RE[:, 2, 1] - RE[:, 1, 2], RE[:, 0, 2] - RE[:, 2, 0], RE[:, 1, 0] - RE[:, 0, 1]], axis=1)
    er = np.arctan2(0.5 * np.linalg.norm(skew, axis=1), 0.5 * (np.trace(RE, axis1=1, axis2=2) - 1.0))
    rmse = float(np.sqrt(np.mean(et ** 2)))
    return Rpe(delta_m, all_pairs, len(pairs), rmse, float(et.mean()), float(np.median(et)), float(et.max()),
               100.0 * rmse / delta_m, float(np.sqrt(np.mean(er ** 2))), float(er.mean()))


# --------------------------------------------------------------------------------------------- heading
@dataclass
class Heading(_Record):
    """Heading (yaw) error e_yaw = wrap(yaw_hat - yaw) over time; `final` at the last associated truth stamp."""
    n: int = 0
    rmse: float = math.nan
    mean: float = math.nan
    mean_abs: float = math.nan
    max_abs: float = math.nan
    final: float = math.nan
    final_sigma: float = math.nan
    final_t: float = math.nan


def heading(err_yaw: np.ndarray, sigma_yaw: np.ndarray, t_ns: np.ndarray) -> Heading:
    e = np.asarray(err_yaw, float)
    if len(e) == 0:
        return Heading()
    return Heading(len(e), float(np.sqrt(np.mean(e ** 2))), float(e.mean()), float(np.abs(e).mean()),
                   float(np.abs(e).max()), float(e[-1]), float(sigma_yaw[-1]), float(t_ns[-1]) / NS)


@dataclass
class Smoothness(_Record):
    """How much the estimate's error changes from one state to the next: e_k = x_hat_k - x(t_k) at the estimate's
    own stamps (truth interpolated there), d_k = e_k - e_{k-1}. An estimate that follows the true motion smoothly
    has small d even while it drifts; jitter and correction jumps show in d. Per state, so compare one estimator
    across cases (estimators publish at different rates; rate_hz says which)."""
    n_steps: int = 0
    rate_hz: float = math.nan
    step_rms_m: float = math.nan        # sqrt(mean |d_xy|^2)
    step_max_m: float = math.nan
    step_rms_yaw_rad: float = math.nan  # sqrt(mean d_yaw^2)
    step_max_yaw_rad: float = math.nan


def smoothness(t_ns: np.ndarray, est_pose: np.ndarray, truth_t_ns: np.ndarray, true_pose: np.ndarray) -> Smoothness:
    """Smoothness of an estimate at its own stamps inside the truth's time span (see Smoothness)."""
    t = np.asarray(t_ns, np.int64)
    inside = (t >= truth_t_ns[0]) & (t <= truth_t_ns[-1]) & np.isfinite(est_pose).all(axis=1)
    t, p = t[inside], np.asarray(est_pose, float)[inside]
    if len(t) < 3:
        return Smoothness()
    tq, tt = t.astype(float), np.asarray(truth_t_ns).astype(float)
    true_yaw = np.unwrap(true_pose[:, 5])
    e_xy = p[:, :2] - np.column_stack([np.interp(tq, tt, true_pose[:, i]) for i in (0, 1)])
    e_yaw = wrap_angle(p[:, 5] - np.interp(tq, tt, true_yaw))
    d_xy = np.linalg.norm(np.diff(e_xy, axis=0), axis=1)
    d_yaw = wrap_angle(np.diff(e_yaw))
    span = (t[-1] - t[0]) / NS
    return Smoothness(len(d_xy), (len(t) - 1) / span if span > 0 else math.nan,
                      float(np.sqrt(np.mean(d_xy ** 2))), float(d_xy.max()),
                      float(np.sqrt(np.mean(d_yaw ** 2))), float(np.abs(d_yaw).max()))
