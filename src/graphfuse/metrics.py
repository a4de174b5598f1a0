"""Evaluation maths: error AND consistency of an EstimateLog against ground truth.

Pure functions on arrays; no files, CLI or plots. Results are dataclasses whose `to_dict()` gives plain JSON-ready
data (floats, lists, None for NaN) so two runs can be saved and compared.

Conventions
- Errors are estimate minus truth, e = x_hat - x, with angle components wrapped to [-pi, pi).
- Covariances are the EstimateLog's WORLD-frame pose_cov over (x y z roll pitch yaw) (robot_localization's
  convention). A smoother's marginals are body-frame (gtsam `Logmap(est^-1 * truth)`); the smoother converts them
  to this world frame *before logging* (position block rotated by R, yaw unchanged for a planar rover), so every
  estimator's NEES here is computed in the frame its covariance claims.
- Planar consistency is judged on (x, y, yaw): e3 = [ex, ey, e_yaw], P3 = pose_cov[[0,1,5]][:, [0,1,5]].
- Time: int64 ns at rest; float seconds inside the maths; reported times are seconds.

Time association
  The estimate is interpolated at each truth stamp tau with its bracketing states t_i <= tau <= t_{i+1}:
  w = (tau - t_i)/(t_{i+1} - t_i); positions, twist, bias and covariances blend linearly
  (x = (1-w) x_i + w x_{i+1}; a convex blend of covariances stays PSD); angles blend on the circle
  (a = a_i + w * wrap(a_{i+1} - a_i)). A truth stamp before the first or after the last state, or inside a gap
  t_{i+1} - t_i > max_gap_s, is dropped and counted: the estimate is never extrapolated.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, fields
from typing import Sequence

import numpy as np
from scipy.stats import chi2

from graphfuse.estimate_log import EstimateLog, InnovationTable, StateTable
from graphfuse.plain import to_plain
from graphfuse.recording import Recording, Topic
from graphfuse.transforms import quat_to_rpy, rpy_to_matrix, wrap_angle

XY_YAW = (0, 1, 5)                 # indices of x, y, yaw in the 6-vector pose
NS = 1_000_000_000
SIGMA_MASS = {k: math.erf(k / math.sqrt(2.0)) for k in (1, 2, 3)}   # 0.6827, 0.9545, 0.9973


# --------------------------------------------------------------------------------------------- plain data
class _Record:
    """to_dict(): every field as plain data; fields marked metadata={'series': True} (time series, can be
    long) only with series=True."""

    def to_dict(self, series: bool = False) -> dict:
        return {f.name: to_plain(getattr(self, f.name), series) for f in fields(self)
                if series or not f.metadata.get("series")}


def _series():
    return field(default_factory=dict, metadata={"series": True})


def to_json(record, series: bool = False, indent: int | None = 2) -> str:
    """JSON text of a result (NaN -> null); strict JSON (allow_nan=False)."""
    data = record.to_dict(series=series) if hasattr(record, "to_dict") else to_plain(record, series)
    return json.dumps(data, indent=indent, sort_keys=True, allow_nan=False)


# --------------------------------------------------------------------------------------------- options
@dataclass
class EvaluationOptions(_Record):
    """How to evaluate; stored in the Metrics record so a result says how it was computed."""
    max_gap_s: float = 0.5                  # longest estimate gap interpolated across
    align_se2: bool = True                  # also report ATE after SE(2) alignment
    rpe_delta_m: float = 1.0                # RPE segment length, travelled distance along truth
    rpe_all_pairs: bool = False             # evo's consecutive pairs (False) or all pairs (True)
    rpe_rel_tol: float = 0.1                # all-pairs distance tolerance, fraction of delta (evo's default)
    confidence: float = 0.95                # two-sided chi-square band probability
    whiteness_lags: int = 10                # autocorrelation lags 1..L
    lag_max_s: float = 1.0                  # turn-lag search window +-
    lag_dt_s: float | None = None           # turn-lag resampling step; None: median truth step
    dropouts: Sequence[tuple[int, int]] = ()  # windows [t0_ns, t1_ns] of input dropouts
    recovery_quantile: float = 1.0          # nominal band = this quantile of the pre-dropout values (1: max)
    recovery_hold_s: float = 1.0            # must stay in band this long to count as recovered
    recovery_pre_s: float | None = None     # pre-dropout period length; None: everything before t0
    odom_topic: str = "/ground_truth/odom"
    gyro_bias_topic: str = "/ground_truth/gyro_bias"
    accel_bias_topic: str = "/ground_truth/accel_bias"
    age_exclude_topics: Sequence[str] = ("/tf_static", "/diagnostics")


# --------------------------------------------------------------------------------------------- truth
@dataclass
class Truth:
    t: np.ndarray            # (N,) int64 ns
    pose: np.ndarray         # (N,6) x y z roll pitch yaw in `frame`
    twist: np.ndarray        # (N,6) base_link
    frame: str = ""
    gyro_bias_t: np.ndarray | None = None     # (M,) ns
    gyro_bias: np.ndarray | None = None       # (M,3) imu_link
    accel_bias_t: np.ndarray | None = None
    accel_bias: np.ndarray | None = None


def _sorted_unique(t: np.ndarray) -> tuple[np.ndarray, int]:
    """Indices that sort t and keep the last row of equal stamps; and how many duplicates were dropped."""
    order = np.argsort(t, kind="stable")
    ts = t[order]
    keep = np.ones(len(ts), bool)
    keep[:-1] = ts[1:] != ts[:-1]
    return order[keep], int((~keep).sum())


def truth_from_recording(truth: Recording, options: EvaluationOptions | None = None) -> Truth:
    """Ground truth from /ground_truth/odom (nav_msgs/Odometry) and the optional bias topics."""
    o = options or EvaluationOptions()
    odom: Topic = truth[o.odom_topic]
    idx, _ = _sorted_unique(odom.stamp)
    pose = np.hstack([odom["position"], quat_to_rpy(odom["orientation"]).reshape(-1, 3)])[idx]
    twist = np.hstack([odom["linear"], odom["angular"]])[idx] if "linear" in odom.data else \
        np.full((len(idx), 6), np.nan)
    out = Truth(odom.stamp[idx], pose, twist, str(odom.frame_id[0]) if len(odom) else "")
    for name, attr in ((o.gyro_bias_topic, "gyro_bias"), (o.accel_bias_topic, "accel_bias")):
        if name in truth and len(truth[name]):
            tb = truth[name]
            j, _ = _sorted_unique(tb.stamp)
            setattr(out, attr + "_t", tb.stamp[j])
            setattr(out, attr, np.asarray(tb["vector"], float)[j])
    return out


# --------------------------------------------------------------------------------------------- association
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


# --------------------------------------------------------------------------------------------- consistency
def chi2_band(dof: int, n: int = 1, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the average of n independent chi-square(dof) values:
    [chi2.ppf(a/2, n*dof)/n, chi2.ppf(1-a/2, n*dof)/n] with a = 1 - confidence.
    n=1 is the per-sample band; n=N the band of a time average over N samples (one run) or of the average
    over N runs at one time step. Time-averaging treats samples as independent, which correlated filter errors
    are not, so the single-run band is optimistic (Bar-Shalom, Li, Kirubarajan 2001, 5.4)."""
    if n <= 0 or dof <= 0:
        return math.nan, math.nan
    a = 1.0 - confidence
    return float(chi2.ppf(a / 2, n * dof) / n), float(chi2.ppf(1 - a / 2, n * dof) / n)


def nees_values(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """eps_k = e_k' P_k^-1 e_k; NaN where P_k is not finite or not positive definite."""
    err, cov = np.asarray(err, float), np.asarray(cov, float)
    out = np.full(len(err), np.nan)
    good = np.all(np.isfinite(cov), axis=(1, 2)) & np.all(np.isfinite(err), axis=1)
    for k in np.flatnonzero(good):
        try:
            L = np.linalg.cholesky(cov[k])
        except np.linalg.LinAlgError:
            continue
        z = np.linalg.solve(L, err[k])        # whitened error: |z|^2 = e' P^-1 e
        out[k] = float(z @ z)
    return out


@dataclass
class Consistency(_Record):
    """Chi-square consistency of a sequence of NEES or NIS values of `dof` degrees of freedom.
    mean_in_band: the time average lies in chi2_band(dof, n); fraction_in_band: share of samples inside the
    per-sample band chi2_band(dof, 1) (nominally `confidence`)."""
    dof: int = 0
    n: int = 0
    n_invalid: int = 0                      # samples without a usable (finite, positive definite) covariance
    mean: float = math.nan
    mean_per_dof: float = math.nan
    band_mean: tuple[float, float] = (math.nan, math.nan)
    mean_in_band: bool | None = None
    band_sample: tuple[float, float] = (math.nan, math.nan)
    fraction_in_band: float = math.nan
    fraction_above: float = math.nan
    fraction_below: float = math.nan


def consistency(values: np.ndarray, dof: int, confidence: float = 0.95) -> Consistency:
    v = np.asarray(values, float)
    fin = v[np.isfinite(v)]
    n = len(fin)
    if n == 0:
        return Consistency(dof, 0, len(v))
    lo, hi = chi2_band(dof, n, confidence)
    slo, shi = chi2_band(dof, 1, confidence)
    m = float(fin.mean())
    return Consistency(dof, n, len(v) - n, m, m / dof, (lo, hi), bool(lo <= m <= hi), (slo, shi),
                       float(np.mean((fin >= slo) & (fin <= shi))), float(np.mean(fin > shi)),
                       float(np.mean(fin < slo)))


@dataclass
class RunsConsistency(_Record):
    """NEES averaged over N Monte-Carlo runs at each time step, eps_bar_k = (1/N) sum_r eps_rk, against the
    band chi2_band(dof, N) (chi-square with N*dof dof, divided by N)."""
    n_runs: int = 0
    dof: int = 0
    band: tuple[float, float] = (math.nan, math.nan)
    fraction_in_band: float = math.nan
    mean: float = math.nan
    mean_nees: np.ndarray = field(default_factory=lambda: np.zeros(0), metadata={"series": True})


def nees_over_runs(nees_runs: Sequence[np.ndarray], dof: int = 3, confidence: float = 0.95) -> RunsConsistency:
    """nees_runs: one NEES array per run on common time steps (equal lengths)."""
    arr = np.vstack([np.asarray(r, float) for r in nees_runs])
    mean_k = arr.mean(axis=0)           # NaN where any run lacks a value
    lo, hi = chi2_band(dof, arr.shape[0], confidence)
    fin = mean_k[np.isfinite(mean_k)]
    return RunsConsistency(arr.shape[0], dof, (lo, hi),
                           float(np.mean((fin >= lo) & (fin <= hi))) if len(fin) else math.nan,
                           float(fin.mean()) if len(fin) else math.nan, mean_k)


@dataclass
class Coverage(_Record):
    """Share of samples inside k-sigma, k = 1, 2, 3.
    Per component c in (x, y, yaw): |e_c| <= k sqrt(P_cc). Joint ('mahalanobis'): the NEES of (x, y, yaw) is
    <= chi2.ppf(m_k, 3), the ellipsoid holding the same Gaussian mass m_k = erf(k/sqrt 2) as +-k sigma in 1D.
    For honest Gaussian errors every entry is near `expected` = {1: 0.683, 2: 0.954, 3: 0.997}."""
    n: int = 0
    x: dict = field(default_factory=dict)
    y: dict = field(default_factory=dict)
    yaw: dict = field(default_factory=dict)
    mahalanobis: dict[int, float] = field(default_factory=dict)
    expected: dict = field(default_factory=lambda: dict(SIGMA_MASS))


def coverage(err3: np.ndarray, cov3: np.ndarray, nees3: np.ndarray | None = None) -> Coverage:
    err3, cov3 = np.asarray(err3, float), np.asarray(cov3, float)
    nees3 = nees_values(err3, cov3) if nees3 is None else nees3
    ok = np.isfinite(nees3)
    if not ok.any():
        return Coverage()
    e, sig = np.abs(err3[ok]), np.sqrt(np.diagonal(cov3[ok], axis1=1, axis2=2))
    out = Coverage(int(ok.sum()))
    for c, name in enumerate(("x", "y", "yaw")):
        setattr(out, name, {k: float(np.mean(e[:, c] <= k * sig[:, c])) for k in (1, 2, 3)})
    out.mahalanobis = {k: float(np.mean(nees3[ok] <= chi2.ppf(SIGMA_MASS[k], 3))) for k in (1, 2, 3)}
    return out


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


# --------------------------------------------------------------------------------------------- innovations
@dataclass
class NisStats(_Record):
    """NIS of one sensor; each row is judged against the band of its own dimension (`by_dim`)."""
    n: int = 0
    accepted_fraction: float = math.nan
    mean: float = math.nan
    fraction_in_band: float = math.nan       # rows inside their per-sample band chi2_band(dim, 1)
    by_dim: dict[int, Consistency] = field(default_factory=dict)   # per measurement dimension


def nis_stats(table: InnovationTable, confidence: float = 0.95) -> NisStats:
    if len(table) == 0:
        return NisStats()
    by_dim, inside = {}, np.zeros(len(table), bool)
    for d in np.unique(table.dim):
        m = table.dim == d
        c = consistency(table.nis[m], int(d), confidence)
        by_dim[int(d)] = c
        inside[m] = (table.nis[m] >= c.band_sample[0]) & (table.nis[m] <= c.band_sample[1])
    return NisStats(len(table), float(np.mean(table.accepted)), float(np.nanmean(table.nis)),
                    float(np.mean(inside)), by_dim)


def autocorrelation(z: np.ndarray, max_lag: int) -> np.ndarray:
    """Normalised sample autocorrelation rho(l) = sum_t (z_t - m)(z_{t+l} - m) / sum_t (z_t - m)^2, l = 1..max_lag
    (biased estimator, as in Box-Jenkins; white noise has rho(l) ~ N(0, 1/N))."""
    z = np.asarray(z, float)
    zc = z - z.mean()
    den = float(zc @ zc)
    if den <= 0:
        return np.full(max_lag, np.nan)
    return np.array([float(zc[:-l] @ zc[l:]) / den if l < len(z) else np.nan for l in range(1, max_lag + 1)])


@dataclass
class InnovationStats(_Record):
    """One innovation component of one sensor, in time order. z = y / sqrt(S_cc) is the normalised innovation.
    Unbiased: |mean(z)| <= 1.96/sqrt(n). White: rho(l) within +-1.96/sqrt(n) for l = 1..L (about 5 % outside by
    chance)."""
    n: int = 0
    mean: float = math.nan                   # of y, in the measurement's units
    mean_normalized: float = math.nan
    std_normalized: float = math.nan
    mean_band: float = math.nan              # 1.96/sqrt(n)
    mean_in_band: bool | None = None
    autocorrelation: list[float] = field(default_factory=list)     # rho(1..L)
    whiteness_band: float = math.nan         # 1.96/sqrt(n)
    fraction_lags_outside: float = math.nan
    max_abs_autocorrelation: float = math.nan


def innovation_stats(y: np.ndarray, s: np.ndarray, max_lag: int = 10) -> InnovationStats:
    y, s = np.asarray(y, float), np.asarray(s, float)
    ok = np.isfinite(y) & np.isfinite(s) & (s > 0)
    y, s = y[ok], s[ok]
    n = len(y)
    if n < 2:
        return InnovationStats(n)
    z = y / np.sqrt(s)
    band = 1.96 / math.sqrt(n)
    rho = autocorrelation(z, max_lag)
    fin = rho[np.isfinite(rho)]
    return InnovationStats(n, float(y.mean()), float(z.mean()), float(z.std(ddof=1)), band,
                           bool(abs(z.mean()) <= band), rho.tolist(), band,
                           float(np.mean(np.abs(fin) > band)) if len(fin) else math.nan,
                           float(np.abs(fin).max()) if len(fin) else math.nan)


def innovation_components(table: InnovationTable, max_lag: int = 10) -> dict[str, InnovationStats]:
    """Per variable name (from the `variables` column) of one sensor's innovations."""
    series: dict[str, tuple[list, list]] = {}
    for r in np.argsort(table.t, kind="stable"):
        for c, name in enumerate(str(table.variables[r]).split(",")):
            if name and c < table.dim[r]:
                ys, ss = series.setdefault(name, ([], []))
                ys.append(table.y[r, c])
                ss.append(table.S[r, c, c])
    return {name: innovation_stats(np.array(ys), np.array(ss), max_lag) for name, (ys, ss) in series.items()}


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


# --------------------------------------------------------------------------------------------- evaluation
@dataclass
class TrajectoryMetrics(_Record):
    """Everything judged on one state table (online or smoothed) against truth."""
    association: Association = field(default_factory=Association)
    ate: Ate | None = None
    ate_se2: Ate | None = None
    rpe: Rpe | None = None
    heading: Heading | None = None
    nees: Consistency | None = None          # (x, y, yaw), 3 dof
    coverage: Coverage | None = None
    turn_lag: TurnLag | None = None
    dropouts: list[DropoutRecovery] = field(default_factory=list)    # one per window
    gyro_bias: BiasError | None = None
    accel_bias: BiasError | None = None
    skipped: dict = field(default_factory=dict)     # metric -> why it does not apply
    series: dict = _series()                        # t, err (N,6), sigma (N,6), nees, bias series


def evaluate_states(states: StateTable, truth: Truth, options: EvaluationOptions | None = None) -> TrajectoryMetrics:
    o = options or EvaluationOptions()
    a = associate(states, truth.t, o.max_gap_s)
    out = TrajectoryMetrics(a)
    if a.n_used == 0:
        out.skipped["all"] = "no truth stamp inside the estimate's time span"
        return out
    tp = truth.pose[a.truth_index]
    ep, cov = a.est["pose"], a.est["pose_cov"]
    err = pose_error(ep, tp)
    sig = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0, None))
    idx = list(XY_YAW)
    err3, cov3 = err[:, idx], cov[:, idx][:, :, idx]
    nees3 = nees_values(err3, cov3)
    out.series = {"t": a.t, "err": err, "sigma": sig, "nees": nees3}

    out.ate = ate(ep, tp)
    if o.align_se2:
        out.ate_se2 = ate(ep, tp, align_se2(ep, tp))
    out.rpe = rpe(ep, tp, o.rpe_delta_m, o.rpe_all_pairs, o.rpe_rel_tol)
    if out.rpe.n_pairs == 0:
        out.skipped["rpe"] = f"truth travels less than rpe_delta_m = {o.rpe_delta_m} m"
    out.heading = heading(err[:, 5], sig[:, 5], a.t)
    if np.isfinite(nees3).any():
        out.nees = consistency(nees3, 3, o.confidence)
        out.coverage = coverage(err3, cov3, nees3)
    else:
        out.skipped["nees"] = out.skipped["coverage"] = "no finite positive-definite (x, y, yaw) covariance"
    out.turn_lag = turn_lag(states, truth, o)
    if out.turn_lag is None:
        out.skipped["turn_lag"] = "no yaw-rate variation in truth (or no overlap)"
    out.dropouts = [dropout_recovery(a.t, err, cov, nees3, int(t0), int(t1), o) for t0, t1 in o.dropouts]
    for name, cols in (("gyro_bias", slice(3, 6)), ("accel_bias", slice(0, 3))):
        tb, vb = getattr(truth, name + "_t"), getattr(truth, name)
        if tb is None:
            out.skipped[name] = "no ground-truth bias topic"
            continue
        res, ser = bias_error(states, tb, vb, cols, o)
        if res is None:
            out.skipped[name] = "the estimator has no bias state (or no overlap with truth)"
        setattr(out, name, res)
        if ser:
            out.series[name] = ser
    return out


@dataclass
class Metrics(_Record):
    """The JSON-serialisable evaluation record of one run (scenario, fault, estimator, seed)."""
    estimator: str = ""
    frame: str = ""
    truth_frame: str = ""
    options: dict = field(default_factory=dict)
    online: TrajectoryMetrics = field(default_factory=TrajectoryMetrics)
    smoothed: TrajectoryMetrics | None = None
    nis: dict[str, NisStats] = field(default_factory=dict)                        # per sensor
    innovations: dict[str, dict[str, InnovationStats]] = field(default_factory=dict)  # sensor -> variable
    transform_age: TransformAge | None = None
    skipped: dict = field(default_factory=dict)

    def to_json(self, series: bool = False, indent: int | None = 2) -> str:
        return to_json(self, series, indent)


def evaluate(log: EstimateLog, truth: Recording, options: EvaluationOptions | None = None,
             inputs: Recording | None = None) -> Metrics:
    """All metrics that apply to `log` against the ground-truth Recording (topics under /ground_truth/).
    `inputs` (the estimator's input Recording) enables the transform age; `log.smoothed` is judged separately."""
    o = options or EvaluationOptions()
    tr = truth_from_recording(truth, o)
    m = Metrics(log.estimator, log.frame, tr.frame, o.to_dict())
    if tr.frame and log.frame and tr.frame != log.frame:
        m.skipped["frame"] = (f"estimate frame '{log.frame}' differs from truth frame '{tr.frame}': compared "
                              f"as if equal; see ate_se2 for the aligned error")
    m.online = evaluate_states(log.states, tr, o)
    if log.smoothed is not None and len(log.smoothed):
        m.smoothed = evaluate_states(log.smoothed, tr, o)
    inn = log.innovations
    if inn is not None and len(inn):
        for sensor in sorted(set(inn.sensor.tolist())):
            sub = inn.for_sensor(sensor)
            m.nis[sensor] = nis_stats(sub, o.confidence)
            m.innovations[sensor] = innovation_components(sub, o.whiteness_lags)
    else:
        m.skipped["nis"] = "the log has no innovations"
    if inputs is not None:
        m.transform_age = transform_age(log.states.t, inputs, tuple(o.age_exclude_topics))
    else:
        m.skipped["transform_age"] = "no input Recording given"
    return m
