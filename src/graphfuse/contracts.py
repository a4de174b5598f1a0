"""The input-contract checker: diagnose a Recording before anything is fused.

`check_recording(rec, rl_params=None, timeout_s=0.5) -> CheckReport`. A report is a list of findings, each
with a level (ok / warn / error), the topic it is about ("" for the whole bag), a stable code, a readable
message and the measured values (JSON-serialisable), plus per-topic statistics.

The maths lives in plain functions that know nothing of bags, files or the CLI: `stamp_stats`, `find_gaps`,
`covariance_stats`, `estimate_time_offset` (cross-correlation with sub-sample interpolation),
`stationary_segments`, `mean_with_sigma`, `tf_owners`.

Ground-truth topics (/ground_truth/...) are evaluation-only: they are listed, never checked as inputs.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from graphfuse.errors import GraphfuseError
from graphfuse.io.messages import IMU, ODOM, POSE_COV, SCAN, TF, TWIST_COV
from graphfuse.limits import PHYSICAL, beyond
from graphfuse.plain import to_plain
from graphfuse.reasons import (
    BAD_QUATERNION,
    NEGATIVE_VARIANCE,
    NONFINITE,
    NOT_PSD,
    STAMP_BACKWARDS,
    first,
)
from graphfuse.recording import TRUTH_PREFIX, Recording, Topic, static_transform_problem
from graphfuse.topics import candidates, resolve_topic
from graphfuse.transforms import (
    TfTree,
    quat_to_rpy,
    wrap_angle,
)

LEVELS = ("ok", "warn", "error")
GRAVITY = 9.80665
# IMU mount check: the fit needs some forward acceleration (m/s^2 rms) and a clear correlation; beyond the
# tolerance the mount yaw is flagged (a level mount error of 15 deg moves a 1 m/s^2 push 0.26 m/s^2 sideways)
MOUNT_MIN_ACCEL, MOUNT_MIN_CORRELATION, MOUNT_YAW_TOLERANCE_DEG = 0.05, 0.6, 15.0
# Odometry parents REP-105 allows for a robot's own odometry.
WORLD_FRAMES = ("odom", "map", "world", "earth")
# What each robot_localization sensor kind reads from its message type.
KIND_TYPES = {"odom": ODOM, "imu": IMU, "pose": POSE_COV, "twist": TWIST_COV}
# Pose variables and the velocity each is the integral of (for duplicated-evidence checks).
POSE_RATE_PAIRS = (("x", "vx"), ("y", "vy"), ("z", "vz"), ("roll", "vroll"), ("pitch", "vpitch"), ("yaw", "vyaw"))
# Which covariance (and index in it) carries each state variable, per message type.
_COV_OF = {
    ODOM: {"x": ("pose_covariance", 0), "y": ("pose_covariance", 1), "z": ("pose_covariance", 2),
           "roll": ("pose_covariance", 3), "pitch": ("pose_covariance", 4), "yaw": ("pose_covariance", 5),
           "vx": ("twist_covariance", 0), "vy": ("twist_covariance", 1), "vz": ("twist_covariance", 2),
           "vroll": ("twist_covariance", 3), "vpitch": ("twist_covariance", 4), "vyaw": ("twist_covariance", 5)},
    IMU: {"roll": ("orientation_covariance", 0), "pitch": ("orientation_covariance", 1),
          "yaw": ("orientation_covariance", 2), "vroll": ("angular_velocity_covariance", 0),
          "vpitch": ("angular_velocity_covariance", 1), "vyaw": ("angular_velocity_covariance", 2),
          "ax": ("linear_acceleration_covariance", 0), "ay": ("linear_acceleration_covariance", 1),
          "az": ("linear_acceleration_covariance", 2)},
}
_COV_OF[POSE_COV] = {k: v for k, v in _COV_OF[ODOM].items() if v[0] == "pose_covariance"}
_COV_OF[TWIST_COV] = {k: v for k, v in _COV_OF[ODOM].items() if v[0] == "twist_covariance"}


# ---------------------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------------------
LATCHED_TOPICS = ("/tf_static", "/map")

@dataclass
class Finding:
    level: str          # "ok" | "warn" | "error"
    topic: str          # "" for the whole bag
    code: str           # stable, e.g. "time-offset", "gap", "tf-owners"
    message: str
    values: dict = field(default_factory=dict)


@dataclass
class CheckReport:
    source: str = ""
    findings: list[Finding] = field(default_factory=list)
    topics: dict[str, dict] = field(default_factory=dict)     # per-topic statistics (count, rate, jitter, ...)

    def add(self, level: str, topic: str, code: str, message: str, **values) -> Finding:
        f = Finding(level, topic, code, message, to_plain(values))
        self.findings.append(f)
        return f

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "error"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "warn"]

    def find(self, code: str, topic: str | None = None) -> list[Finding]:
        return [f for f in self.findings if f.code == code and (topic is None or f.topic == topic)]

    def exit_code(self, strict: bool = False) -> int:
        """0 clean, 1 warnings (only with strict), 2 errors."""
        if self.errors:
            return 2
        return 1 if strict and self.warnings else 0

    def to_dict(self) -> dict:
        return {"source": self.source, "topics": self.topics, "findings": [asdict(f) for f in self.findings],
                "summary": {lvl: sum(f.level == lvl for f in self.findings) for lvl in LEVELS}}


# ---------------------------------------------------------------------------------------------------------
# Plain maths
# ---------------------------------------------------------------------------------------------------------
def stamp_stats(stamp_ns: np.ndarray, recv_ns: np.ndarray) -> dict:
    """Count, rate (1 / median header-stamp step), jitter (std of steps), header-to-receive lag, and counts of
    non-monotonic and duplicate header stamps (rows in bag order)."""
    n = int(len(stamp_ns))
    out = {"count": n, "rate_hz": None, "jitter_ms": None, "max_step_s": None, "lag_ms_median": None,
           "lag_ms_min": None, "lag_ms_max": None, "non_monotonic": 0, "duplicates": 0, "zero_stamps": 0}
    if n == 0:
        return out
    lag = (recv_ns.astype(np.int64) - stamp_ns.astype(np.int64)) * 1e-6
    out.update(lag_ms_median=float(np.median(lag)), lag_ms_min=float(lag.min()), lag_ms_max=float(lag.max()),
               zero_stamps=int(np.sum(stamp_ns == 0)))
    if n < 2:
        return out
    d = np.diff(stamp_ns).astype(np.float64) * 1e-9
    out["non_monotonic"] = int(np.sum(d < 0))
    out["duplicates"] = int(np.sum(d == 0))
    pos = d[d > 0]
    if pos.size:
        med = float(np.median(pos))
        regular = pos[pos <= 3 * med]        # gaps are reported as gaps, not as jitter
        out.update(rate_hz=1.0 / med, jitter_ms=float(np.std(regular) * 1e3), max_step_s=float(pos.max()))
    return out


def find_gaps(t_s: np.ndarray, timeout_s: float) -> list[tuple[float, float]]:
    """Intervals (last message before, first after) where consecutive times differ by more than timeout_s."""
    if len(t_s) < 2:
        return []
    t = np.sort(t_s)
    i = np.flatnonzero(np.diff(t) > timeout_s)
    return [(float(t[k]), float(t[k + 1])) for k in i]


def covariance_stats(cov: np.ndarray) -> dict:
    """Row counts of covariance problems in an (N, n, n) stack: REP-145 'not provided' (-1 in [0,0]),
    non-finite, all zero, negative variance, asymmetric, not positive semi-definite, implausibly tiny
    (0 < variance < 1e-12); and which diagonal entries are zero in every provided row."""
    cov = np.asarray(cov, dtype=np.float64)
    n_rows = int(cov.shape[0])
    out = {"rows": n_rows, "not_provided": 0, "nonfinite": 0, "zero": 0, "negative": 0, "asymmetric": 0,
           "not_psd": 0, "tiny": 0, "always_zero_diag": [], "diag_median": []}
    if n_rows == 0:
        return out
    unknown = cov[:, 0, 0] == -1.0
    finite = np.all(np.isfinite(cov), axis=(1, 2))
    out["not_provided"] = int(unknown.sum())
    out["nonfinite"] = int((~finite).sum())
    c = cov[~unknown & finite]
    if c.shape[0] == 0:
        return out
    diag = np.diagonal(c, axis1=1, axis2=2)
    out["zero"] = int(np.sum(np.all(c == 0.0, axis=(1, 2))))
    rows = np.flatnonzero(~unknown & finite)          # message index of each row of c
    negative = np.any(diag < 0, axis=1)
    out["negative"] = int(negative.sum())
    out["first_negative"] = int(rows[np.argmax(negative)]) if negative.any() else None
    scale = np.maximum(np.max(np.abs(c), axis=(1, 2)), 1e-300)
    asym = np.max(np.abs(c - np.transpose(c, (0, 2, 1))), axis=(1, 2)) > 1e-9 * scale
    out["asymmetric"] = int(asym.sum())
    sym = 0.5 * (c + np.transpose(c, (0, 2, 1)))
    # Eigenvalues of each distinct matrix only: covariances are often constant over thousands of rows.
    uniq, inverse = np.unique(sym.reshape(sym.shape[0], -1), axis=0, return_inverse=True)
    mins = np.linalg.eigvalsh(uniq.reshape(-1, c.shape[1], c.shape[2]))[:, 0]
    uscale = np.maximum(np.max(np.abs(uniq), axis=1), 1e-300)
    out["not_psd"] = int(np.sum((mins < -1e-9 * uscale)[np.ravel(inverse)]))
    out["tiny"] = int(np.sum(np.any((diag > 0) & (diag < 1e-12), axis=1)))
    if out["zero"] < len(c):
        out["always_zero_diag"] = [int(k) for k in np.flatnonzero(np.all(diag == 0.0, axis=0))]
    out["diag_median"] = [float(v) for v in np.median(diag, axis=0)]
    return out


@dataclass
class OffsetEstimate:
    offset_s: float | None      # signal(t) ~ scale * reference(t - offset): > 0 means the signal's stamps are late
    correlation: float | None   # normalised cross-correlation at the best lag (sign kept)
    scale: float | None         # least-squares scale of signal on reference after alignment
    n: int                      # grid samples compared
    signal_std: float           # std of the reference signal (too small: nothing to correlate)


def estimate_time_offset(t_ref: np.ndarray, x_ref: np.ndarray, t_sig: np.ndarray, x_sig: np.ndarray,
                         max_lag_s: float = 0.5, dt: float = 0.002, smooth_s: float = 0.2,
                         fit_s: float = 0.1) -> OffsetEstimate:
    """Time offset of `sig` against `ref`: both resampled on a grid of step `dt` and smoothed by a centred
    (zero-phase) moving average of `smooth_s`; the Pearson correlation of a fixed core of `ref` (max_lag_s
    clear of the ends, so every lag sees the same samples) with `sig` at each lag; the peak refined to a
    fraction of a step by a least-squares parabola over +-fit_s (sub-sample interpolation). Grid points with no
    sample within 3 median steps (gaps, dropouts) are left out."""
    none = OffsetEstimate(None, None, None, 0, 0.0)
    t_ref, x_ref, t_sig, x_sig = (np.asarray(v, dtype=np.float64) for v in (t_ref, x_ref, t_sig, x_sig))
    ok_r, ok_s = np.isfinite(t_ref) & np.isfinite(x_ref), np.isfinite(t_sig) & np.isfinite(x_sig)
    t_ref, x_ref, t_sig, x_sig = t_ref[ok_r], x_ref[ok_r], t_sig[ok_s], x_sig[ok_s]
    if len(t_ref) < 4 or len(t_sig) < 4:
        return none
    o_r, o_s = np.argsort(t_ref, kind="stable"), np.argsort(t_sig, kind="stable")
    # Spikes replaced by the running median: single-sample outliers must not move the correlation peak.
    t_ref, x_ref, t_sig, x_sig = t_ref[o_r], despike(x_ref[o_r]), t_sig[o_s], despike(x_sig[o_s])
    t0, t1 = max(t_ref[0], t_sig[0]), min(t_ref[-1], t_sig[-1])
    if not t1 - t0 >= 4 * max_lag_s:
        return none
    dt = max(dt, (t1 - t0) / 2_000_000)          # a very long bag: a coarser grid, same maths
    grid = np.arange(t0, t1, dt)
    valid_r, valid_s = _near_samples(grid, t_ref), _near_samples(grid, t_sig)
    k = int(round(max_lag_s / dt))
    core = valid_r.copy()
    core[:k], core[grid.size - k:] = False, False
    if core.sum() < 10 or valid_s.sum() < 10:
        return none
    a = _box(np.interp(grid, t_ref, x_ref), smooth_s, dt)
    b = _box(np.interp(grid, t_sig, x_sig), smooth_s, dt)
    a = np.where(core, a - a[core].mean(), 0.0)
    b = np.where(valid_s, b - b[valid_s].mean(), 0.0)
    sa = float(np.sqrt(np.sum(a * a)))
    n_core = int(core.sum())
    ref_std = sa / math.sqrt(n_core)
    if sa == 0.0:
        return OffsetEstimate(None, None, None, n_core, ref_std)
    zero = a.size - 1
    lags = slice(zero - k, zero + k + 1)
    ma, mb = core.astype(np.float64), valid_s.astype(np.float64)
    # Pearson correlation per lag over the pairs where both signals have data (a, b are zero elsewhere).
    n = _xcorr(mb, ma)[lags]
    s_a, s_b = _xcorr(mb, a)[lags], _xcorr(b, ma)[lags]
    s_aa, s_bb, s_ab = _xcorr(mb, a * a)[lags], _xcorr(b * b, ma)[lags], _xcorr(b, a)[lags]
    with np.errstate(divide="ignore", invalid="ignore"):
        cov = s_ab - s_a * s_b / n
        den = np.sqrt(np.maximum(s_aa - s_a ** 2 / n, 0.0) * np.maximum(s_bb - s_b ** 2 / n, 0.0))
        c = np.where((n > 10) & (den > 0), cov / den, 0.0)
    c = np.nan_to_num(c)
    if not np.any(c != 0):
        return OffsetEstimate(None, None, None, n_core, ref_std)
    i = int(np.argmax(np.abs(c)))
    peak = float(i)
    m = max(1, int(round(fit_s / dt)))
    for _ in range(2):          # refit once, centred on the first vertex
        centre = int(round(peak))
        lo, hi = max(0, centre - m), min(c.size, centre + m + 1)
        if hi - lo < 3:
            break
        x = np.arange(lo, hi) - centre
        p2, p1, _p0 = np.polyfit(x, np.abs(c[lo:hi]), 2)
        if p2 >= 0:
            break
        peak = float(np.clip(centre - p1 / (2 * p2), i - m, i + m))
    offset = (peak - k) * dt
    corr = float(np.interp(peak, np.arange(c.size), c))
    # Scale after aligning: sig(t) ~ scale * ref(t - offset), on the smoothed signals (less noise bias).
    a_shift = np.interp(grid - offset, grid, a)
    v = valid_s & (np.interp(grid - offset, grid, ma) > 0.99)
    den = float(np.sum(a_shift[v] ** 2))
    scale = float(np.sum(a_shift[v] * b[v]) / den) if den > 0 else None
    return OffsetEstimate(float(offset), corr, scale, n_core, ref_std)


def _box(x: np.ndarray, width_s: float, dt: float) -> np.ndarray:
    """Centred moving average (odd length, so zero-phase), edges averaged over what exists."""
    n = int(round(width_s / dt)) // 2 * 2 + 1
    if n <= 1 or x.size < n:
        return x
    k = np.ones(n)
    return np.convolve(x, k, "same") / np.convolve(np.ones_like(x), k, "same")


def median5(x: np.ndarray) -> np.ndarray:
    """Running median over 5 samples (ends kept as they are)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size < 5:
        return x.copy()
    out = x.copy()
    out[2:-2] = np.median(np.lib.stride_tricks.sliding_window_view(x, 5), axis=1)
    return out


def find_spikes(x: np.ndarray, k: float = 15.0, floor: float = 0.0) -> np.ndarray:
    """Isolated samples: further than k robust sigmas (1.4826 MAD of the residual) and `floor` from the running
    median, while their two neighbours agree with each other (a real motion moves the neighbours too)."""
    x = np.asarray(x, dtype=np.float64)
    if x.size < 5:
        return np.zeros(x.size, bool)
    r = x - median5(x)
    fin = np.isfinite(r)
    if not fin.any():
        return np.zeros(x.size, bool)
    mad = float(np.median(np.abs(r[fin])))
    big = fin & (np.abs(r) > max(k * 1.4826 * mad, floor, 1e-12))
    neighbours = np.full(x.size, np.inf)
    neighbours[1:-1] = np.abs(x[2:] - x[:-2])
    return big & (neighbours < 0.5 * np.abs(r))


def despike(x: np.ndarray) -> np.ndarray:
    """`x` with the samples find_spikes flags replaced by the running median."""
    x = np.asarray(x, dtype=np.float64)
    m = find_spikes(x)
    if not m.any():
        return x
    out = x.copy()
    out[m] = median5(x)[m]
    return out


def _xcorr(b: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Full cross-correlation sum_n b[n + k] a[n] for k = -(N-1)..N-1, by FFT (index N-1 is lag 0)."""
    n = a.size + b.size - 1
    size = 1 << (n - 1).bit_length()
    c = np.fft.irfft(np.fft.rfft(b, size) * np.conj(np.fft.rfft(a, size)), size)
    return np.concatenate([c[size - (a.size - 1):], c[:b.size]])


def _near_samples(grid: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Grid points with a sample of `t` (sorted) within 3 median steps."""
    step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    j = np.clip(np.searchsorted(t, grid), 1, len(t) - 1)
    near = np.minimum(np.abs(grid - t[j - 1]), np.abs(t[j] - grid))
    return (near <= 3 * max(step, 1e-9)) & (grid >= t[0]) & (grid <= t[-1])


def stationary_segments(t: np.ndarray, speed: np.ndarray, yaw_rate: np.ndarray, min_duration_s: float = 1.0,
                        speed_tol: float = 0.005, rate_tol: float = 0.005) -> list[tuple[float, float]]:
    """Time intervals where the wheel speed and yaw rate stay below tolerance for at least min_duration_s."""
    still = (np.abs(speed) < speed_tol) & (np.abs(yaw_rate) < rate_tol) & np.isfinite(speed) & np.isfinite(yaw_rate)
    segs, start = [], None
    for k in range(len(t)):
        if still[k] and start is None:
            start = k
        if (not still[k] or k == len(t) - 1) and start is not None:
            end = k if still[k] else k - 1
            if t[end] - t[start] >= min_duration_s:
                segs.append((float(t[start]), float(t[end])))
            start = None
    return segs


def mean_with_sigma(x: np.ndarray) -> tuple[float, float, float]:
    """Mean of a series and its standard error, with the sample count reduced for lag-1 autocorrelation
    (N_eff = N (1 - rho) / (1 + rho)); returns (mean, sigma, n_eff)."""
    x = np.asarray(x, dtype=np.float64)
    x = x[np.isfinite(x)]
    n = x.size
    if n == 0:
        return math.nan, math.nan, 0.0
    m = float(x.mean())
    if n < 3:
        return m, math.nan, float(n)
    d = x - m
    var = float(np.mean(d * d))
    rho = float(np.mean(d[1:] * d[:-1]) / var) if var > 0 else 0.0
    rho = min(max(rho, 0.0), 0.99)
    n_eff = n * (1 - rho) / (1 + rho)
    return m, math.sqrt(var * n / (n - 1) / n_eff), float(n_eff)


@dataclass
class TfOwner:
    rows: np.ndarray            # row indices (into the pair's rows) on this smooth trajectory
    t0: float
    t1: float

    @property
    def count(self) -> int:
        return int(self.rows.size)

    @property
    def rate_hz(self) -> float:
        return (self.count - 1) / (self.t1 - self.t0) if self.t1 > self.t0 else 0.0


def tf_owners(t: np.ndarray, xy: np.ndarray, yaw: np.ndarray, pos_tol: float = 0.01, yaw_tol: float = 0.01,
              min_share: float = 0.02) -> list[TfOwner]:
    """Separate the transforms of one parent -> child pair into publishers: each publisher's transforms lie on
    one smooth trajectory, so every transform joins the track whose constant-velocity prediction it matches
    (within pos_tol m and yaw_tol rad), or starts a new one. Tracks that follow one another in time (after a
    jump or a pause) are chained into one owner; tracks with fewer than min_share of the rows are dropped."""
    n = len(t)
    if n == 0:
        return []
    order = np.argsort(t, kind="stable")
    tracks: list[dict] = []
    for i in order:
        ti, pi, yi = float(t[i]), xy[i], float(yaw[i])
        if not (np.all(np.isfinite(pi)) and math.isfinite(yi) and math.isfinite(ti)):
            continue
        best, best_err = None, math.inf
        for tr in tracks:
            dt = ti - tr["t"]
            if dt > 2.0:
                continue
            pred = tr["p"] + tr["v"] * dt
            e_p = float(np.hypot(*(pi - pred)))
            e_y = abs(float(wrap_angle(yi - (tr["y"] + tr["w"] * dt))))
            # Tolerances grow with the prediction horizon: wheel-tick quantisation makes rates jumpy.
            if e_p < pos_tol + 0.3 * abs(dt) and e_y < yaw_tol + 0.1 * abs(dt):
                err = e_p + e_y
                if err < best_err:
                    best, best_err = tr, err
        if best is None:
            tracks.append({"t": ti, "p": pi.astype(float), "y": yi, "v": np.zeros(2), "w": 0.0, "rows": [i],
                           "t0": ti, "steps": []})
            continue
        dt = ti - best["t"]
        if dt > 1e-4:
            best["v"] = (pi - best["p"]) / dt
            best["w"] = float(wrap_angle(yi - best["y"])) / dt
            best["steps"].append(dt)
        best.update(t=ti, p=pi.astype(float), y=yi)
        best["rows"].append(i)
    keep = [tr for tr in tracks if len(tr["rows"]) >= max(3, min_share * n)]
    # Chain a track to an earlier one that ended before it began at a similar rate: one publisher after a
    # pause or a reset, not a second owner.
    keep.sort(key=lambda tr: tr["t0"])
    owners: list[dict] = []
    for tr in keep:
        step = float(np.median(tr["steps"])) if tr["steps"] else None
        fits = [ow for ow in owners if tr["t0"] > ow["t1"] and (step is None or ow["step"] is None
                                                               or 0.67 < step / ow["step"] < 1.5)]
        if fits:
            ow = max(fits, key=lambda o: o["t1"])
            ow["rows"] += tr["rows"]
            ow["t1"] = tr["t"]
        else:
            owners.append({"rows": list(tr["rows"]), "t0": tr["t0"], "t1": tr["t"], "step": step})
    owners.sort(key=lambda o: -len(o["rows"]))
    return [TfOwner(np.array(sorted(o["rows"])), o["t0"], o["t1"]) for o in owners]


# ---------------------------------------------------------------------------------------------------------
# The checker
# ---------------------------------------------------------------------------------------------------------
def check_recording(rec: Recording, rl_params=None, timeout_s: float = 0.5, max_wheel_speed: float = 5.0,
                    max_wheel_yaw_rate: float = 6.0) -> CheckReport:
    """Check every input topic and the relations between them; with robot_localization parameters, the
    sensor configs too. Never raises on bad data: everything it finds is a finding."""
    report = CheckReport(source=str(rec.metadata.get("source", "")))
    ctx = _Context(rec, rl_params, report, timeout_s)
    ctx.limits = {"speed": float(max_wheel_speed), "yaw_rate": float(max_wheel_yaw_rate)}
    if rec.unused:
        for line in rec.unused:
            report.add("warn", line.split(" ", 1)[0], "unused", f"not read: {line}")
    faults = rec.metadata.get("faults") or []
    if faults:
        report.add("ok", "", "faults", f"bag carries {len(faults)} injected fault(s): "
                   + "; ".join(str(f.get("kind")) + (" " + str(f["topic"]) if f.get("topic") else "") for f in faults),
                   faults=faults)
    if not ctx.inputs:
        report.add("error", "", "no-topics", "the bag has no readable input topics")
        return report
    for name, topic in rec.topics.items():
        if name.startswith(TRUTH_PREFIX):
            report.topics[name] = {"type": topic.msgtype, "count": len(topic), "truth": True}
            report.add("ok", name, "truth", f"ground truth: evaluation only, not checked as an input "
                       f"({len(topic)} messages)")
    for name, topic in ctx.inputs.items():
        _check_topic(ctx, topic)
    _check_tf_tree(ctx)
    _check_presence(ctx)
    _report_resolved_topics(ctx)
    _check_imu_physics(ctx)
    _check_yaw_rate_agreement(ctx)
    _check_wheel_speed_vs_imu(ctx)
    _check_imu_mount(ctx)
    _check_physical_limits(ctx)
    _check_tf_ownership(ctx)
    if rl_params is not None:
        _check_config(ctx, rl_params)
    order = {lvl: i for i, lvl in enumerate(LEVELS)}
    report.findings.sort(key=lambda f: (-order.get(f.level, 0), f.topic, f.code))
    return report


class _Context:
    def __init__(self, rec: Recording, rl_params, report: CheckReport, timeout_s: float):
        self.rec, self.rl, self.report, self.timeout_s = rec, rl_params, report, float(timeout_s)
        self.limits = {"speed": 5.0, "yaw_rate": 6.0}
        self.inputs = {n: t for n, t in rec.topics.items() if not n.startswith(TRUTH_PREFIX)}
        self.origin = rec.start_ns
        self.static = _safe_static_tree(rec, report)
        self.imus = [t for t in self.inputs.values() if t.msgtype == IMU and len(t)]
        self.odoms = [t for t in self.inputs.values() if t.msgtype == ODOM and len(t)]
        self.base = (getattr(rl_params, "base_link_frame", None) or _most_common(
            [str(c) for t in self.odoms for c in t.data["child_frame_id"][:1]]) or "base_link")
        self.dynamic_edges = set()
        tf = self.inputs.get("/tf")
        if tf is not None and tf.msgtype == TF and len(tf):
            self.dynamic_edges = {(str(p), str(c)) for p, c in zip(tf.frame_id, tf.data["child_frame_id"])}

    def wheel(self) -> Topic | None:
        """The wheel odometry: the configured odom0 topic, else the one the estimators resolve (graphfuse.topics);
        when that is ambiguous (an estimator without a config stops), the Odometry input with the most messages."""
        if self.rl is not None:
            for s in getattr(self.rl, "sensors", []):
                if s.kind == "odom" and s.topic in self.inputs and self.inputs[s.topic].msgtype == ODOM:
                    return self.inputs[s.topic]
        try:
            name = resolve_topic(self.rec, "odom", where="check", option="a config", required=False)
        except GraphfuseError:
            return max(self.odoms, key=len)
        return self.inputs[name] if name else None

    def bag_time(self, stamp_ns) -> float:
        return (float(stamp_ns) - self.origin) * 1e-9

    def mount(self, frame: str) -> np.ndarray | None:
        """R_base_frame from the static tree, identity for the base frame itself, None if unknown."""
        if frame == self.base:
            return np.eye(3)
        try:
            return self.static.lookup(self.base, frame)[:3, :3]
        except Exception:
            return None


def _most_common(items: list[str]) -> str | None:
    return max(set(items), key=items.count) if items else None


def _safe_static_tree(rec: Recording, report: CheckReport) -> TfTree:
    """The static tree without its broken transforms, each reported in the words the estimators stop with."""
    topic = rec.topics.get("/tf_static")
    if topic is None or topic.msgtype != TF:
        return TfTree()
    for i in range(len(topic)):
        problem = static_transform_problem(topic, i)
        if problem:
            report.add("error", topic.name, "tf-static-broken", problem + ": every estimator stops on it")
    return rec.static_tf(skip_broken=True)


# ---- per topic ------------------------------------------------------------------------------------------
def _check_topic(ctx: _Context, topic: Topic) -> None:
    rep, name = ctx.report, topic.name
    stats = stamp_stats(topic.stamp, topic.recv)
    frames = sorted(set(topic.frame_id.tolist()))
    stats.update(type=topic.msgtype, frame_id=frames[:5])
    if "child_frame_id" in topic.data and topic.msgtype != TF:
        stats["child_frame_id"] = sorted(set(topic.data["child_frame_id"].tolist()))[:5]
    rep.topics[name] = stats
    if len(topic) == 0:
        rep.add("error", name, "empty", f"{name} ({topic.msgtype}) has no messages")
        return
    rate = f"{stats['rate_hz']:.1f} Hz" if stats["rate_hz"] else "rate n/a"
    jitter = f", jitter {stats['jitter_ms']:.2f} ms" if stats["jitter_ms"] is not None else ""
    rep.add("ok", name, "stamps", f"{len(topic)} messages, {rate}{jitter}, header->receive lag "
            f"{stats['lag_ms_median']:.1f} ms (min {stats['lag_ms_min']:.1f}, max {stats['lag_ms_max']:.1f})",
            **{k: stats[k] for k in ("count", "rate_hz", "jitter_ms", "lag_ms_median", "lag_ms_min", "lag_ms_max")})
    # Latched topics (/tf_static, /map, or anything published once) have no rate: no stamp-order or gap checks.
    static = name in LATCHED_TOPICS or len(topic) <= 1
    if stats["zero_stamps"]:
        rep.add("warn" if static else "error", name, "zero-stamp",
                f"{stats['zero_stamps']} messages have a zero header stamp (a driver that never sets it)",
                count=stats["zero_stamps"])
    if not static:
        _stamp_order_findings(ctx, topic, stats)
    _nonfinite(ctx, topic)
    if topic.msgtype in (IMU, ODOM, SCAN, POSE_COV, TWIST_COV):
        _check_frames(ctx, topic)
    for f in ("orientation_covariance", "angular_velocity_covariance", "linear_acceleration_covariance",
              "pose_covariance", "twist_covariance"):
        if f in topic.data:
            _check_covariance(ctx, topic, f)
    if "orientation" in topic.data:
        _check_quaternions(ctx, topic, "orientation")
    if topic.msgtype == TF:
        _check_quaternions(ctx, topic, "rotation")
    if topic.msgtype == ODOM:
        _check_odometry(ctx, topic)
    if topic.msgtype == IMU:
        _check_imu_units(ctx, topic)


def _stamp_order_findings(ctx: _Context, topic: Topic, stats: dict) -> None:
    rep, name = ctx.report, topic.name
    grouped = topic.msgtype == TF
    if grouped:
        # Several transforms share a message; order per parent/child pair is what matters.
        nonmono = dup = 0
        for p, c in sorted({(str(a), str(b)) for a, b in zip(topic.frame_id, topic.data["child_frame_id"])}):
            m = (topic.frame_id == p) & (topic.data["child_frame_id"] == c)
            d = np.diff(topic.stamp[m])
            nonmono += int(np.sum(d < 0))
            dup += int(np.sum(d == 0))
    else:
        nonmono, dup = stats["non_monotonic"], stats["duplicates"]
    if nonmono:
        i = np.flatnonzero(np.diff(topic.stamp) < 0)
        where = f"first: message {i[0] + 1} at {ctx.bag_time(topic.recv[i[0] + 1]):.3f} s" if i.size else "per pair"
        rep.add("warn", name, "non-monotonic", f"{nonmono} messages with a {STAMP_BACKWARDS} ({where}); a filter "
                f"drops or reorders them", count=nonmono)
    if dup:
        rep.add("warn", name, "duplicate-stamps", f"{dup} messages repeat the previous header stamp", count=dup)
    if stats["lag_ms_min"] is not None and stats["lag_ms_min"] < -1.0:
        rep.add("warn", name, "stamp-ahead", f"header stamps are up to {-stats['lag_ms_min']:.1f} ms ahead of "
                f"receive time (median lag {stats['lag_ms_median']:.1f} ms): a clock offset on the publisher?",
                lag_ms_min=stats["lag_ms_min"], lag_ms_median=stats["lag_ms_median"])
    elif stats["lag_ms_median"] is not None and stats["lag_ms_median"] > 200.0:
        rep.add("warn", name, "stamp-lag", f"messages arrive {stats['lag_ms_median']:.0f} ms (median) after their "
                f"header stamp", lag_ms_median=stats["lag_ms_median"])
    recv_s = (topic.recv - ctx.origin) * 1e-9
    if grouped:
        recv_s = np.unique(recv_s)
    # The bag's own start and end count as edges: a dropout running to the end of the bag is a gap too.
    end_s = (ctx.rec.end_ns - ctx.origin) * 1e-9
    gaps = find_gaps(np.concatenate([[0.0], recv_s, [end_s]]), ctx.timeout_s)
    if gaps:
        text = ", ".join(f"{a:.2f}-{b:.2f} s" + (" (bag start)" if a == 0.0 else " (bag end)" if b == end_s else "")
                         for a, b in gaps[:5]) + (f" and {len(gaps) - 5} more" if len(gaps) > 5 else "")
        longest = max(b - a for a, b in gaps)
        rep.add("warn", name, "gap", f"{len(gaps)} gap(s) longer than the {ctx.timeout_s:g} s timeout "
                f"(bag time): {text}; longest {longest:.2f} s", intervals=gaps, timeout_s=ctx.timeout_s,
                longest_s=longest)


def _nonfinite(ctx: _Context, topic: Topic) -> None:
    skip = {"ranges", "intensities"}      # REP-117: inf/NaN ranges are legal, and padding is NaN
    for key, a in topic.data.items():
        if key in skip or a.dtype.kind != "f" or a.size == 0:
            continue
        bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            ctx.report.add("error", topic.name, "nonfinite", f"{int(bad.sum())} messages with a {NONFINITE} in "
                           f"{key} (first: message {i} at {ctx.bag_time(topic.recv[i]):.3f} s)", field=key,
                           count=int(bad.sum()))


def _in_tree(ctx: _Context, frame: str) -> bool:
    return frame in ctx.static.frames() or any(frame in e for e in ctx.dynamic_edges)


def _check_frames(ctx: _Context, topic: Topic) -> None:
    rep, name = ctx.report, topic.name
    frames = sorted(set(topic.frame_id.tolist()))
    if "" in frames:
        rep.add("error", name, "frame-empty", "messages with an empty header frame_id")
    if len(frames) > 1:
        rep.add("warn", name, "frame-varies", f"frame_id changes between messages: {', '.join(frames[:5])}",
                frames=frames[:10])
    frame = frames[0] if frames else ""
    if topic.msgtype == ODOM:
        world = {getattr(ctx.rl, "odom_frame", "odom"), getattr(ctx.rl, "world_frame", "odom"),
                 getattr(ctx.rl, "map_frame", "map")} if ctx.rl is not None else set(WORLD_FRAMES)
        if frame and frame not in world:
            rep.add("warn", name, "frame-convention", f"odometry frame_id is '{frame}'; REP-105 expects a world "
                    f"frame ({', '.join(sorted(world))})", frame_id=frame)
        children = sorted(set(topic.data["child_frame_id"].tolist()))
        child = children[0] if children else ""
        if child != ctx.base:
            connected = ctx.mount(child) is not None
            rep.add("warn" if connected else "error", name, "child-frame",
                    f"child_frame_id is '{child}' but the base frame is '{ctx.base}'"
                    + ("" if connected else f" and '{child}' is not in the TF tree"),
                    child_frame_id=child, base_frame=ctx.base)
        else:
            rep.add("ok", name, "frames", f"frame {frame} -> child {child} (the base frame; odom -> {child} is "
                    f"the estimator's to publish)", frame_id=frame, child_frame_id=child)
        return
    if frame == ctx.base:
        rep.add("ok", name, "frames", f"frame_id {frame} is the base frame itself (no mount transform needed)",
                frame_id=frame)
    elif ctx.mount(frame) is not None:
        rep.add("ok", name, "frames", f"frame_id {frame}: in the static TF tree, connected to {ctx.base}",
                frame_id=frame)
    elif frame:
        known = sorted(ctx.static.frames() | {f for e in ctx.dynamic_edges for f in e})
        dyn = _in_tree(ctx, frame)
        rep.add("error", name, "frame-missing",
                f"frame_id '{frame}' is {'only on /tf, not' if dyn else 'not'} in the static TF tree to "
                f"'{ctx.base}' (known frames: {', '.join(known) or 'none: the bag has no /tf_static'})",
                frame_id=frame, known_frames=known)


def _check_covariance(ctx: _Context, topic: Topic, key: str) -> None:
    rep, name = ctx.report, topic.name
    s = covariance_stats(topic.data[key])
    n = s["rows"]
    if s["not_provided"]:
        # REP-145: fine for an IMU without its own orientation filter; unusual elsewhere.
        level = "ok" if key == "orientation_covariance" else "warn"
        rep.add(level, name, "cov-not-provided", f"{key}: {s['not_provided']}/{n} messages say 'not provided' "
                f"(REP-145 -1); such a measurement must not be fused", field=key, count=s["not_provided"])
    if s["nonfinite"]:
        rep.add("error", name, "cov-nonfinite", f"{key}: {s['nonfinite']} messages have NaN/inf", field=key,
                count=s["nonfinite"])
    if s["zero"]:
        rep.add("warn", name, "cov-zero", f"{key}: {s['zero']}/{n} messages have an all-zero covariance (claims "
                f"perfect certainty; robot_localization silently replaces it)", field=key, count=s["zero"])
    if s["negative"]:
        rep.add("error", name, "cov-negative", f"{key}: {s['negative']} messages with a {NEGATIVE_VARIANCE} "
                f"(not the REP-145 -1 marker; first: message {s['first_negative']})", field=key,
                count=s["negative"])
    if s["asymmetric"]:
        rep.add("error", name, "cov-asymmetric", f"{key}: {s['asymmetric']} messages are not symmetric", field=key,
                count=s["asymmetric"])
    if s["not_psd"]:
        rep.add("error", name, "cov-not-psd", f"{key}: {s['not_psd']} messages with a {NOT_PSD}",
                field=key, count=s["not_psd"])
    if s["tiny"] > 0.5 * n:       # a dead-reckoned pose may start near zero; a typical message must not
        rep.add("warn", name, "cov-tiny", f"{key}: {s['tiny']} messages have a variance below 1e-12 (implausibly "
                f"certain)", field=key, count=s["tiny"])
    if s["always_zero_diag"] and not s["zero"] == n:
        rep.add("warn", name, "cov-zero-variance", f"{key}: diagonal entries {s['always_zero_diag']} are zero in "
                f"every message", field=key, indices=s["always_zero_diag"])
    if not any(s[k] for k in ("not_provided", "nonfinite", "zero", "negative", "asymmetric", "not_psd", "tiny")):
        rep.add("ok", name, "covariance", f"{key}: provided, symmetric PSD; median variances "
                + ", ".join(f"{v:.3g}" for v in s["diag_median"]), field=key, diag_median=s["diag_median"])


def _check_quaternions(ctx: _Context, topic: Topic, key: str) -> None:
    q = topic.data[key]
    provided = np.ones(len(q), bool)
    if key == "orientation" and "orientation_covariance" in topic.data:
        provided = topic.data["orientation_covariance"][:, 0, 0] != -1.0
    norm = np.linalg.norm(q, axis=1)
    zero = provided & np.isfinite(norm) & (norm < 1e-6)     # non-finite ones are the nonfinite rule's
    if zero.any():
        ctx.report.add("warn", topic.name, "quaternion-invalid", f"{key}: {int(zero.sum())} messages with an "
                       f"{BAD_QUATERNION} ({first(zero)}): an estimator fusing it skips them", field=key,
                       count=int(zero.sum()))
    bad = provided & np.isfinite(norm) & ~zero & (np.abs(norm - 1.0) > 1e-3)
    if bad.any():
        ctx.report.add("error", topic.name, "quaternion", f"{key}: {int(bad.sum())} quaternions are not unit "
                       f"length (norm {float(norm[bad][0]):.4f})", field=key, count=int(bad.sum()))


def _odom_yaw_rate(topic: Topic) -> tuple[np.ndarray, np.ndarray]:
    """Wheel yaw rate and the times it belongs to. A driver's twist is a finite difference over the previous
    sample interval, so it describes the middle of that interval: half a step before its stamp. When the
    twist is empty, the pose's yaw differentiated by central differences (no shift)."""
    w, t = topic.data["angular"][:, 2], topic.t
    step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    if np.any(w != 0) or len(topic) < 3 or not np.all(np.diff(t) > 0):
        return w, t - 0.5 * max(step, 0.0)
    yaw = np.unwrap(quat_to_rpy(topic.data["orientation"])[:, 2])
    return np.gradient(yaw, t), t


def _check_odometry(ctx: _Context, topic: Topic) -> None:
    rep, name = ctx.report, topic.name
    v, w = topic.data["linear"], topic.data["angular"]
    fin = np.isfinite(v).all(axis=1) & np.isfinite(w).all(axis=1)
    if not fin.any():
        return
    _check_spikes(ctx, topic, "linear", 0.2, "m/s")       # floors above wheel-tick quantisation noise
    _check_spikes(ctx, topic, "angular", 0.2, "rad/s")
    vmax, wmax = float(np.max(np.abs(v[fin, 0]))), float(np.max(np.abs(w[fin, 2])))
    if vmax > ctx.limits["speed"]:
        rep.add("warn", name, "units", f"forward speed reaches {vmax:.2f} m/s (limit {ctx.limits['speed']:g}): "
                f"wrong units or a runaway encoder?", max_speed=vmax)
    if wmax > ctx.limits["yaw_rate"]:
        rep.add("warn", name, "units", f"yaw rate reaches {wmax:.2f} rad/s (limit {ctx.limits['yaw_rate']:g}): "
                f"degrees/s instead of rad/s?", max_yaw_rate=wmax)
    # REP-103 (x forward, yaw counter-clockwise): the twist must agree with how the pose moves.
    t = topic.t
    ok = fin & np.isfinite(topic.data["position"]).all(axis=1) & np.isfinite(topic.data["orientation"]).all(axis=1)
    if ok.sum() < 10 or not np.all(np.diff(t[ok]) > 0):
        return
    tt, p = t[ok], topic.data["position"][ok]
    yaw = np.unwrap(quat_to_rpy(topic.data["orientation"][ok])[:, 2])
    vx_pose = np.cos(yaw) * np.gradient(p[:, 0], tt) + np.sin(yaw) * np.gradient(p[:, 1], tt)
    w_pose = np.gradient(yaw, tt)
    for label, twist, pose, code in (("linear.x", v[ok, 0], vx_pose, "rep103-forward"),
                                     ("angular.z", w[ok, 2], w_pose, "rep103-yaw")):
        if np.std(pose) < 1e-3 or np.std(twist) < 1e-6:
            continue
        c = float(np.corrcoef(twist, pose)[0, 1])
        if c < -0.5:
            rep.add("error", name, code, f"twist {label} has the opposite sign of the pose's own motion "
                    f"(correlation {c:+.2f}); REP-103: x forward, yaw counter-clockwise", correlation=c)


def _check_spikes(ctx: _Context, topic: Topic, key: str, floor: float, unit: str) -> None:
    a = topic.data[key]
    hits = np.zeros(len(topic), bool)
    worst = 0.0
    for k in range(a.shape[1]):
        m = find_spikes(a[:, k], floor=floor)
        if m.any():
            hits |= m
            worst = max(worst, float(np.max(np.abs(a[m, k] - median5(a[:, k])[m]))))
    if hits.any():
        first = ctx.bag_time(topic.recv[np.flatnonzero(hits)[0]])
        ctx.report.add("warn", topic.name, "outliers", f"{key}: {int(hits.sum())} outlier spikes (up to {worst:.3g} "
                       f"{unit} from the running median; first at {first:.2f} s)", field=key, count=int(hits.sum()),
                       max_size=worst)


def _check_imu_units(ctx: _Context, topic: Topic) -> None:
    _check_spikes(ctx, topic, "angular_velocity", 0.1, "rad/s")
    _check_spikes(ctx, topic, "linear_acceleration", 1.0, "m/s^2")
    w = topic.data["angular_velocity"]
    fin = np.isfinite(w).all(axis=1)
    if fin.any() and float(np.max(np.abs(w[fin]))) > 20.0:
        ctx.report.add("warn", topic.name, "units", f"angular velocity reaches {float(np.max(np.abs(w[fin]))):.1f} "
                       f"rad/s: degrees/s instead of rad/s?", max_rate=float(np.max(np.abs(w[fin]))))


# ---- the TF tree ------------------------------------------------------------------------------------------
def _check_tf_tree(ctx: _Context) -> None:
    rep = ctx.report
    edges = list(ctx.static.edges) + sorted(ctx.dynamic_edges)
    if "/tf_static" not in ctx.inputs:
        rep.add("warn", "/tf_static", "tf-static-missing", "the bag has no /tf_static: sensor frames other than "
                f"'{ctx.base}' cannot be placed on the robot")
    parents: dict[str, set[str]] = {}
    for p, c in edges:
        parents.setdefault(c, set()).add(p)
    for child, ps in sorted(parents.items()):
        if len(ps) > 1:
            rep.add("error", "/tf", "tf-two-parents",
                    f"frame '{child}' has {len(ps)} parents ({', '.join(sorted(ps))}): "
                    f"TF needs a tree", frame=child, parents=sorted(ps))
    if edges:
        rep.add("ok", "", "tf-tree", "TF edges: " + ", ".join(f"{p} -> {c}" for p, c in edges[:12]),
                edges=[list(e) for e in edges])


def _report_resolved_topics(ctx: _Context) -> None:
    """The topics an estimator without a config would fuse, as the one resolver picks them."""
    said = []
    for role in ("odom", "imu", "scan"):
        try:
            said.append(f"{role} {resolve_topic(ctx.rec, role, where='check', option='a config', required=False)}")
        except GraphfuseError:
            said.append(f"{role} ambiguous ({', '.join(candidates(ctx.rec, role))}: an estimator needs a config "
                        f"naming one)")
    ctx.report.add("ok", "", "topics", "without a config the estimators use: " + "; ".join(said))


def _check_tf_ownership(ctx: _Context) -> None:
    rep = ctx.report
    tf = ctx.inputs.get("/tf")
    if tf is None or tf.msgtype != TF or not len(tf):
        return
    odom_frame = getattr(ctx.rl, "odom_frame", "odom") if ctx.rl is not None else "odom"
    for parent, child in sorted(ctx.dynamic_edges):
        m = np.flatnonzero((tf.frame_id == parent) & (tf.data["child_frame_id"] == child))
        if m.size < 2:
            continue
        t = tf.stamp[m] * 1e-9
        xy = tf.data["translation"][m, :2]
        q = tf.data["rotation"][m]
        fin = np.isfinite(q).all(axis=1) & (np.linalg.norm(q, axis=1) > 1e-9)
        yaw = np.full(m.size, np.nan)
        if fin.any():
            yaw[fin] = quat_to_rpy(q[fin])[:, 2]
        owners = tf_owners(t, xy, yaw)
        described = [_describe_owner(ctx, o, t, xy, yaw, owners[0] if k else None) for k, o in enumerate(owners)]
        key = f"{parent} -> {child}"
        if len(owners) > 1:
            text = "; ".join(f"owner {k + 1}: {d['text']}" for k, d in enumerate(described))
            rep.add("error", "/tf", "tf-owners", f"{key} has {len(owners)} publishers (one owner allowed): {text}",
                    parent=parent, child=child, owners=[{k: v for k, v in d.items() if k != "text"} for d in described])
        elif parent == odom_frame and child == ctx.base and owners:
            rep.add("warn", "/tf", "tf-owner-in-bag",
                    f"{key} is already published in the bag ({described[0]['text']}); "
                    f"the estimator under test publishes it too, so disable one (e.g. the driver's enable_odom_tf)",
                    parent=parent, child=child, owners=[{k: v for k, v in described[0].items() if k != "text"}])


def _describe_owner(ctx: _Context, o: TfOwner, t, xy, yaw, first: TfOwner | None) -> dict:
    rows = o.rows
    d = {"count": o.count, "rate_hz": o.rate_hz, "t0": ctx.bag_time(t[rows[0]] * 1e9),
         "t1": ctx.bag_time(t[rows[-1]] * 1e9)}
    parts = [f"{o.count} transforms at {o.rate_hz:.1f} Hz ({d['t0']:.1f}-{d['t1']:.1f} s)"]
    for od in ctx.odoms:            # which odometry does this publisher repeat?
        ot = od.t
        if len(ot) < 2 or not np.all(np.diff(ot) > 0):
            continue
        px = np.interp(t[rows], ot, od.data["position"][:, 0])
        py = np.interp(t[rows], ot, od.data["position"][:, 1])
        err = np.hypot(xy[rows, 0] - px, xy[rows, 1] - py)
        if np.all(np.isfinite(err)) and float(np.median(err)) < 0.005:
            d["matches"] = od.name
            parts.append(f"matches {od.name}")
            break
    if first is not None and first.count >= 2:
        f = first.rows
        tf_, order = t[f], np.argsort(t[f])
        ix = np.interp(t[rows], tf_[order], xy[f, 0][order])
        iy = np.interp(t[rows], tf_[order], xy[f, 1][order])
        iyaw = np.interp(t[rows], tf_[order], np.unwrap(np.nan_to_num(yaw[f]))[order])
        dpos = float(np.median(np.hypot(xy[rows, 0] - ix, xy[rows, 1] - iy)))
        dyaw = float(np.median(wrap_angle(yaw[rows] - iyaw)))
        d.update(offset_m=dpos, offset_yaw_rad=dyaw)
        parts.append(f"{dpos:.3f} m / {dyaw:+.3f} rad from owner 1")
    d["text"] = ", ".join(parts)
    return d


# ---- across topics ----------------------------------------------------------------------------------------
def _check_presence(ctx: _Context) -> None:
    rep = ctx.report
    if not ctx.imus:
        empty = [n for n, t in ctx.inputs.items() if t.msgtype == IMU]
        rep.add("error", "", "no-imu", "no IMU data: the bag has no sensor_msgs/Imu input topic"
                + (f" with messages ({', '.join(empty)} is empty)" if empty else ""))
    if not ctx.odoms:
        rep.add("error", "", "no-odom", "no wheel odometry: the bag has no nav_msgs/Odometry input topic with messages")


def _imu_in_base(ctx: _Context, imu: Topic, key: str) -> tuple[np.ndarray, bool]:
    """An IMU vector column rotated into the base frame (identity when the mount is unknown, flagged False)."""
    R = ctx.mount(str(imu.frame_id[0]))
    a = imu.data[key]
    return (a @ R.T, True) if R is not None else (a, False)


def _stationary(ctx: _Context) -> list[tuple[float, float]]:
    odom = ctx.wheel()
    if odom is None or len(odom) < 2:
        return []
    # Despiked first: one outlier in the wheel speed must not split a stationary segment.
    return stationary_segments(odom.t, despike(np.linalg.norm(odom.data["linear"], axis=1)),
                               despike(odom.data["angular"][:, 2]))


def _check_imu_physics(ctx: _Context) -> None:
    """Gravity magnitude and direction, and the gyro bias from the longest stationary segment."""
    rep = ctx.report
    segs = _stationary(ctx)
    for imu in ctx.imus:
        name = imu.name
        acc, mounted = _imu_in_base(ctx, imu, "linear_acceleration")
        t = imu.t
        fin = np.isfinite(acc).all(axis=1)
        still = np.zeros(len(imu), bool)
        margin = 0.5            # stay clear of starts/stops and of small time offsets
        for a, b in segs:
            if b - a > 2 * margin:
                still |= (t >= a + margin) & (t <= b - margin)
        use = (still if still.sum() >= 20 else np.ones(len(imu), bool)) & fin
        if use.sum() >= 2:
            g = acc[use].mean(axis=0)
            mag = float(np.linalg.norm(g))
            where = "at rest" if still.sum() >= 20 else "averaged over the whole bag"
            if abs(mag - GRAVITY) <= 0.5:
                rep.add("ok", name, "gravity", f"gravity magnitude {mag:.2f} m/s^2 {where}", magnitude=mag)
            elif 0.8 <= mag <= 1.2:
                rep.add("error", name, "gravity", f"gravity magnitude {mag:.3f} {where}: accelerations are in g, not "
                        f"m/s^2", magnitude=mag)
            elif mag < 0.5:
                rep.add("warn", name, "gravity", f"gravity magnitude {mag:.2f} m/s^2 {where}: gravity is already "
                        f"removed (REP-145 wants it present)", magnitude=mag)
            else:
                rep.add("error", name, "gravity", f"gravity magnitude {mag:.2f} m/s^2 {where}, expected about "
                        f"{GRAVITY:.2f}: wrong units or scale", magnitude=mag)
            if mag > 5.0 and mounted:
                up = g / mag
                if up[2] < -0.8:
                    rep.add("error", name, "rep103-gravity",
                            f"at rest gravity reads {g[2]:+.2f} m/s^2 on {ctx.base} z: "
                            f"the IMU's z axis points down (NED?); REP-103 wants z up (+9.81 at rest)",
                            gravity_base=g.tolist())
                elif up[2] < 0.9:
                    rep.add("warn", name, "rep103-gravity",
                            f"at rest gravity in {ctx.base} is ({g[0]:+.2f}, {g[1]:+.2f}, "
                            f"{g[2]:+.2f}) m/s^2: tilted by {math.degrees(math.acos(max(-1, min(1, up[2])))):.0f} deg; "
                            f"wrong mount rotation?", gravity_base=g.tolist())
        # Stationary gyro bias, in the IMU's own axes (a bias belongs to the sensor).
        if still.sum() < 20:
            rep.add("ok", name, "gyro-bias", "no stationary segment of at least 2 s in the wheel odometry: gyro bias "
                    "not estimated")
            continue
        gyro = imu.data["angular_velocity"][still]
        est = [mean_with_sigma(gyro[:, k]) for k in range(3)]
        bias = [e[0] for e in est]
        sigma = [e[1] for e in est]
        seg = max(segs, key=lambda s: s[1] - s[0])
        vals = dict(bias=bias, sigma=sigma, samples=int(still.sum()), segments=[[ctx.bag_time(a * 1e9),
                    ctx.bag_time(b * 1e9)] for a, b in segs], frame=str(imu.frame_id[0]))
        text = ", ".join(f"{ax} {b:+.4f} +- {s:.4f}" for ax, b, s in zip("xyz", bias, sigma))
        big = [k for k in range(3) if math.isfinite(sigma[k]) and abs(bias[k]) > max(5 * sigma[k], 0.002)]
        if big:
            drift = max(abs(bias[k]) for k in big) * 60.0
            rep.add("warn", name, "gyro-bias", f"stationary gyro bias (rad/s, {imu.frame_id[0]} axes, "
                    f"{int(still.sum())} samples from {ctx.bag_time(seg[0] * 1e9):.1f} s): {text}; uncorrected "
                    f"it turns heading by {math.degrees(drift):.1f} deg/min", **vals)
        else:
            rep.add("ok", name, "gyro-bias", f"stationary gyro bias (rad/s, {imu.frame_id[0]} axes): {text}", **vals)


def speed_jumps(t_wheel: np.ndarray, v_wheel: np.ndarray, t_imu: np.ndarray, a_imu: np.ndarray,
                threshold: float = 1.5, smooth_s: float = 0.2) -> list[tuple[float, float, float]]:
    """Intervals (start, end, worst m/s^2) where the wheel-derived forward acceleration and the IMU's forward
    acceleration (both smoothed over smooth_s, their median difference removed: a tilt or a bias) differ by more
    than `threshold`: the wheels changed speed and the body did not (slip) or the reverse."""
    if len(t_wheel) < 10 or len(t_imu) < 10 or not (np.all(np.diff(t_wheel) > 0) and np.all(np.diff(t_imu) > 0)):
        return []
    t0, t1 = max(t_wheel[0], t_imu[0]), min(t_wheel[-1], t_imu[-1])
    if t1 - t0 < 4 * smooth_s:
        return []
    dt = 0.01
    grid = np.arange(t0, t1, dt)
    ok = _near_samples(grid, t_wheel) & _near_samples(grid, t_imu)
    v = _box(np.interp(grid, t_wheel, despike(v_wheel)), smooth_s, dt)
    a_w = np.gradient(v, dt)
    a_i = _box(np.interp(grid, t_imu, despike(a_imu)), smooth_s, dt)
    d = a_w - a_i
    if not ok.any() or not np.all(np.isfinite(d[ok])):
        return []
    d = np.where(ok, d - np.median(d[ok]), 0.0)
    bad = np.abs(d) > threshold
    out = []
    for seg in np.split(np.flatnonzero(bad), np.flatnonzero(np.diff(np.flatnonzero(bad)) > 1) + 1):
        if seg.size:
            out.append((float(grid[seg[0]]), float(grid[seg[-1]]), float(np.max(np.abs(d[seg])))))
    return out


def _wheel_and_mounted_accels(ctx: _Context):
    """(odometry, IMU, its acceleration in the base frame) for every IMU whose mount is known: without the
    mount, forward is unknown."""
    odom = ctx.wheel()
    if odom is None:
        return
    for imu in ctx.imus:
        acc, mounted = _imu_in_base(ctx, imu, "linear_acceleration")
        if mounted:
            yield odom, imu, acc


def _check_wheel_speed_vs_imu(ctx: _Context) -> None:
    for odom, imu, acc in _wheel_and_mounted_accels(ctx):
        v, t_v = odom.data["linear"][:, 0], odom.t - 0.5 * (float(np.median(np.diff(odom.t))) if len(odom) > 1 else 0)
        jumps = speed_jumps(t_v, v, imu.t, acc[:, 0])
        if jumps:
            text = ", ".join(f"{ctx.bag_time(a * 1e9):.2f}-{ctx.bag_time(b * 1e9):.2f} s ({w:.1f} m/s^2)"
                             for a, b, w in jumps[:5]) + (f" and {len(jumps) - 5} more" if len(jumps) > 5 else "")
            ctx.report.add("warn", odom.name, "wheel-vs-imu", f"wheel speed changes that {imu.name} does not feel: "
                           f"{text}: wheel slip, or a wrong wheel radius/ticks", imu=imu.name,
                           intervals=[[ctx.bag_time(a * 1e9), ctx.bag_time(b * 1e9)] for a, b, _ in jumps],
                           worst=[w for _, _, w in jumps])


def mount_yaw_fit(t_wheel: np.ndarray, v_wheel: np.ndarray, t_imu: np.ndarray, a_xy: np.ndarray,
                  smooth_s: float = 0.5) -> tuple[float, float, float]:
    """The rotation about the base z axis that best maps the IMU's horizontal acceleration (base frame, by the
    static TF) onto the wheels' forward acceleration dv/dt: psi = atan2(sum a_w a_y, sum a_w a_x), with the
    correlation of the rotated IMU signal and the wheels' and the RMS wheel acceleration the fit rests on.
    A right mount gives psi ~ 0; a mount yaw wrong by d gives psi ~ d. Returns (psi, correlation, rms)."""
    nan = (math.nan, math.nan, 0.0)
    if len(t_wheel) < 20 or len(t_imu) < 20 or not (np.all(np.diff(t_wheel) > 0) and np.all(np.diff(t_imu) > 0)):
        return nan
    t0, t1 = max(t_wheel[0], t_imu[0]), min(t_wheel[-1], t_imu[-1])
    dt = 0.02
    if t1 - t0 < 10 * smooth_s:
        return nan
    grid = np.arange(t0, t1, dt)
    ok = _near_samples(grid, t_wheel) & _near_samples(grid, t_imu)
    a_w = np.gradient(_box(np.interp(grid, t_wheel, despike(v_wheel)), smooth_s, dt), dt)
    ax = _box(np.interp(grid, t_imu, despike(a_xy[:, 0])), smooth_s, dt)
    ay = _box(np.interp(grid, t_imu, despike(a_xy[:, 1])), smooth_s, dt)
    ok &= np.isfinite(a_w) & np.isfinite(ax) & np.isfinite(ay)
    if ok.sum() < 50:
        return nan
    a_w, ax, ay = a_w[ok], ax[ok] - np.median(ax[ok]), ay[ok] - np.median(ay[ok])   # medians: tilt and bias
    psi = math.atan2(float(a_w @ ay), float(a_w @ ax))
    rotated = math.cos(psi) * ax + math.sin(psi) * ay
    den = float(np.linalg.norm(a_w) * np.linalg.norm(rotated))
    corr = float(a_w @ rotated) / den if den > 0 else math.nan
    return psi, corr, float(np.sqrt(np.mean(a_w ** 2)))


def _check_physical_limits(ctx: _Context) -> None:
    """Messages beyond the physical limits (graphfuse.limits): what every estimator sets aside, said the same way."""
    checks = [(t, "angular_velocity", PHYSICAL.max_angular_rate, "rad/s") for t in ctx.imus] + \
             [(t, "linear_acceleration", PHYSICAL.max_acceleration, "m/s^2") for t in ctx.imus] + \
             [(t, "linear", PHYSICAL.max_speed, "m/s") for t in ctx.odoms]
    for topic, key, limit, unit in checks:
        values = topic.data[key][:, :2] if key == "linear" else topic.data[key]
        with np.errstate(invalid="ignore"):
            over = np.flatnonzero(np.any(np.abs(values) > limit, axis=1))
        if over.size:
            i = int(over[0])
            ctx.report.add("warn", topic.name, "physical-limits",
                           f"{over.size} messages with {beyond(key, limit, unit)} (first: message {i}, {key} = "
                           f"{np.asarray(values[i]).round(3).tolist()}): the estimators set them aside",
                           field=key, limit=limit, count=int(over.size), first=i)


def _check_imu_mount(ctx: _Context) -> None:
    """The static TF's IMU mount against what the data show: the heading of the IMU's forward acceleration
    (a yaw mount error is invisible to gravity and to the gyro's turn axis)."""
    for odom, imu, acc in _wheel_and_mounted_accels(ctx):
        v = odom.data["linear"][:, 0]
        psi, corr, rms = mount_yaw_fit(odom.t, v, imu.t, acc[:, :2])
        if not math.isfinite(psi) or rms < MOUNT_MIN_ACCEL or not corr >= MOUNT_MIN_CORRELATION:
            ctx.report.add("ok", imu.name, "imu-mount", f"IMU mount yaw not checked: too little forward "
                           f"acceleration to fit (rms {rms:.2f} m/s^2) or a poor fit (correlation {corr:.2f})")
            continue
        deg = math.degrees(psi)
        values = dict(yaw_fit_deg=deg, correlation=corr, frame=str(imu.frame_id[0]))
        if abs(deg) > MOUNT_YAW_TOLERANCE_DEG:
            ctx.report.add("warn", imu.name, "imu-mount", f"the IMU's forward acceleration points {deg:+.0f} deg "
                           f"from {ctx.base}'s x axis through the static TF (fit to the wheel speed, correlation "
                           f"{corr:.2f}): the mount yaw of {imu.frame_id[0]} is probably wrong; turning its "
                           f"rotation by {-deg:+.0f} deg about {ctx.base}'s z would fit", **values)
        else:
            ctx.report.add("ok", imu.name, "imu-mount", f"IMU forward acceleration agrees with the mount "
                           f"({deg:+.1f} deg, correlation {corr:.2f})", **values)


def _check_yaw_rate_agreement(ctx: _Context) -> None:
    """Wheel yaw rate vs IMU yaw rate in the base frame: sign (correlation), scale and time offset."""
    rep = ctx.report
    odom = ctx.wheel()
    if odom is None or len(odom) < 10:
        return
    w_odom, t_odom = _odom_yaw_rate(odom)
    for imu in ctx.imus:
        name = imu.name
        gyro, mounted = _imu_in_base(ctx, imu, "angular_velocity")
        est = estimate_time_offset(t_odom, w_odom, imu.t, gyro[:, 2])
        if est.offset_s is None or est.signal_std < 0.02:
            rep.add("ok", name, "yaw-rate", f"too little turning to compare the IMU yaw rate with {odom.name} "
                    f"(wheel yaw-rate std {est.signal_std:.3f} rad/s)", signal_std=est.signal_std)
            continue
        vals = dict(reference=odom.name, offset_s=est.offset_s, correlation=est.correlation, scale=est.scale,
                    mount_known=mounted)
        mount_note = "" if mounted else f" (mount of {imu.frame_id[0]} unknown: compared unrotated)"
        c, off, sc = est.correlation, est.offset_s, est.scale
        if c < -0.5:
            rep.add("error", name, "yaw-rate-sign", f"IMU yaw rate has the opposite sign of {odom.name}'s "
                    f"(correlation {c:+.2f}){mount_note}: an axis sign flip or a wrong mount", **vals)
            continue
        if c < 0.8:
            # A poor match (e.g. skid-steer wheel yaw rates) makes the peak's position meaningless.
            rep.add("warn", name, "yaw-rate-agreement", f"IMU yaw rate agrees poorly with {odom.name} (best "
                    f"correlation {c:+.2f} at {off * 1e3:+.0f} ms, scale {sc if sc is not None else math.nan:.2f})"
                    f"{mount_note}: wheel yaw rate unreliable (skid steer, slip), a wrong mount, or data "
                    f"missing where it turns; time offset not estimated", **vals)
            continue
        level = "error" if abs(off) >= 0.03 else "warn" if abs(off) >= 0.01 else "ok"
        rep.add(level, name, "time-offset", f"IMU stamps are {off * 1e3:+.1f} ms relative to {odom.name} "
                f"(yaw-rate cross-correlation {c:+.3f}, scale {sc if sc is not None else math.nan:.3f})"
                f"{mount_note}" + ("" if level == "ok" else ": a clock or stamping offset"), **vals)
        if sc is not None and abs(sc - 1.0) > 0.1:
            rep.add("warn", name, "yaw-rate-scale", f"IMU yaw rate is {sc:.2f} x {odom.name}'s: wheel base "
                    f"(track width) or gyro scale wrong?", **vals)


# ---- with robot_localization parameters ---------------------------------------------------------------
def _check_config(ctx: _Context, rl) -> None:
    rep = ctx.report
    where = str(getattr(rl, "path", "config"))
    for w in getattr(rl, "warnings", []) or []:
        # These two the checks below report per sensor, with the variables named.
        if "duplicated evidence" in str(w) or "message does not carry" in str(w):
            continue
        rep.add("warn", "", "config-warning", str(w))
    sensors = list(getattr(rl, "sensors", []) or [])
    if not sensors:
        rep.add("error", "", "config-no-sensors", f"{where}: no sensors (odom0, imu0, ...) configured")
    two_d = bool(getattr(rl, "two_d_mode", False))
    for s in sensors:
        label = f"{s.name} ({s.topic})"
        fused = list(s.fused)
        topic = ctx.inputs.get(s.topic)
        if topic is None:
            rep.add("error", s.topic, "config-topic-missing", f"{where}: {s.name} reads {s.topic}, which is not in the "
                    f"bag", sensor=s.name)
        elif topic.msgtype != KIND_TYPES[s.kind]:
            rep.add("error", s.topic, "config-topic-type", f"{where}: {s.name} expects {KIND_TYPES[s.kind]} but "
                    f"{s.topic} is {topic.msgtype}", sensor=s.name)
            topic = None
        if not any(s.config):
            rep.add("warn", s.topic, "config-all-false", f"{where}: {s.name}_config is all false: {label} is never "
                    f"fused", sensor=s.name)
            continue
        from graphfuse.rl_params import KIND_VARIABLES, STATE_NAMES
        cannot = [STATE_NAMES[j] for j in range(len(STATE_NAMES)) if s.config[j] and j not in KIND_VARIABLES[s.kind]]
        if cannot:
            rep.add("warn", s.topic, "config-unmeasurable", f"{where}: {s.name}_config sets {', '.join(cannot)} but a "
                    f"{s.kind} message cannot measure {'it' if len(cannot) == 1 else 'them'}", sensor=s.name,
                    variables=cannot)
        if not fused:
            rep.add("warn", s.topic, "config-all-false", f"{where}: {s.name}_config fuses nothing a {s.kind} message "
                    f"carries", sensor=s.name)
            continue
        if s.kind == "odom":
            # World position is the integral of the body velocities (rotated), so any position with any
            # linear velocity is the same wheel evidence; angles pair with their own rates.
            pos, vel = [v for v in ("x", "y", "z") if v in fused], [v for v in ("vx", "vy", "vz") if v in fused]
            pairs = [(",".join(pos), ",".join(vel))] if pos and vel else []
            pairs += [(p, r) for p, r in POSE_RATE_PAIRS[3:] if p in fused and r in fused]
            if pairs:
                names = sorted({v for p in pairs for part in p for v in part.split(",")}, key=STATE_NAMES.index)
                text = ", ".join(f"{p.replace(',', '/')} with {r.replace(',', '/')}" for p, r in pairs)
                rep.add("warn", s.topic, "config-duplicated", f"{where}: {label} fuses {text} from one wheel odometry: "
                        f"its pose is the integral of the same wheel speeds, so the evidence counts twice "
                        f"(duplicated: {', '.join(names)})", sensor=s.name, variables=names,
                        pairs=[list(p) for p in pairs])
        if topic is not None and len(topic):
            _check_fused_covariances(ctx, s, topic, fused, where, two_d)
        if s.kind == "imu" and any(v in fused for v in ("ax", "ay", "az")) and not s.remove_gravitational_acceleration:
            rep.add("warn", s.topic, "config-gravity", f"{where}: {s.name} fuses linear acceleration without "
                    f"{s.name}_remove_gravitational_acceleration: gravity is read as acceleration", sensor=s.name)
    by_topic: dict[str, list] = {}
    for s in sensors:
        by_topic.setdefault(s.topic, []).append(s)
    for topic, group in by_topic.items():
        if len(group) < 2:
            continue
        shared = [v for v in group[0].fused if all(v in g.fused for g in group[1:])]
        if shared:
            rep.add("warn", topic, "config-duplicated", f"{where}: {', '.join(g.name for g in group)} all read {topic} "
                    f"and fuse {', '.join(shared)}: the same measurement counted {len(group)} times "
                    f"(duplicated: {', '.join(shared)})", sensors=[g.name for g in group], variables=shared)


def _check_fused_covariances(ctx: _Context, s, topic: Topic, fused: list[str], where: str, two_d: bool) -> None:
    rep = ctx.report
    cov_of = _COV_OF.get(topic.msgtype, {})
    unknown, zero, huge = [], [], []
    for v in fused:
        if v not in cov_of or (two_d and v in ("z", "roll", "pitch", "vz", "vroll", "vpitch", "az")):
            continue
        key, k = cov_of[v]
        c = topic.data[key]
        if np.mean(c[:, 0, 0] == -1.0) > 0.5:
            unknown.append(v)
            continue
        var = c[:, k, k]
        var = var[np.isfinite(var)]
        if var.size and np.all(var == 0):
            zero.append(v)
        elif var.size and np.median(var) >= 1e3:
            huge.append(v)
    if unknown:
        rep.add("error", topic.name, "config-fuses-unknown", f"{where}: {s.name} fuses {', '.join(unknown)} but "
                f"{topic.name} marks that covariance 'not provided' (REP-145 -1)", sensor=s.name, variables=unknown)
    if zero:
        rep.add("warn", topic.name, "config-fuses-zero-cov", f"{where}: {s.name} fuses {', '.join(zero)} with zero "
                f"variance in every message", sensor=s.name, variables=zero)
    if huge:
        rep.add("warn", topic.name, "config-fuses-uninformative", f"{where}: {s.name} fuses {', '.join(huge)} whose "
                f"variance is >= 1e3 (the driver's 'unmeasured' marker): fusing it adds nothing but cost",
                sensor=s.name, variables=huge)
