"""The checker's signal maths: plain functions on arrays that know nothing of bags, topics, reports or the CLI.

Per-stream statistics (`stamp_stats`, `find_gaps`, `covariance_stats`), robust pre-processing (`median5`,
`find_spikes`, `despike`), relations between two streams (`estimate_time_offset`, `speed_jumps`,
`mount_yaw_fit`), motion summaries (`wheel_yaw_rate`, `pose_rates`, `stationary_segments`, `mean_with_sigma`)
and TF publisher separation (`tf_owners`). The defaults of every verdict threshold are graphfuse.contracts.limits'
LIMITS; the rules pass their own CheckLimits' values. What stays inline here are numerical guards and grid steps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from graphfuse.contracts.limits import LIMITS
from graphfuse.transforms import quat_to_rpy, wrap_angle

# Spikes removed before correlating or fitting (pre-processing, not a verdict): one outlier must not move a peak.
DESPIKE_SIGMAS = 15.0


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


def covariance_stats(cov: np.ndarray, tiny: float = LIMITS.cov_tiny_variance,
                     rel_tol: float = LIMITS.cov_relative_tolerance) -> dict:
    """Row counts of covariance problems in an (N, n, n) stack: REP-145 'not provided' (-1 in [0,0]),
    non-finite, all zero, negative variance, asymmetric or not positive semi-definite (beyond rel_tol of the
    largest entry), implausibly tiny (0 < variance < tiny); and which diagonal entries are zero in every
    provided row."""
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
    asym = np.max(np.abs(c - np.transpose(c, (0, 2, 1))), axis=(1, 2)) > rel_tol * scale
    out["asymmetric"] = int(asym.sum())
    sym = 0.5 * (c + np.transpose(c, (0, 2, 1)))
    # Eigenvalues of each distinct matrix only: covariances are often constant over thousands of rows.
    uniq, inverse = np.unique(sym.reshape(sym.shape[0], -1), axis=0, return_inverse=True)
    mins = np.linalg.eigvalsh(uniq.reshape(-1, c.shape[1], c.shape[2]))[:, 0]
    uscale = np.maximum(np.max(np.abs(uniq), axis=1), 1e-300)
    out["not_psd"] = int(np.sum((mins < -rel_tol * uscale)[np.ravel(inverse)]))
    out["tiny"] = int(np.sum(np.any((diag > 0) & (diag < tiny), axis=1)))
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
                         max_lag_s: float = LIMITS.offset_max_lag_s, dt: float = 0.002,
                         smooth_s: float = LIMITS.offset_smooth_s,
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


def find_spikes(x: np.ndarray, k: float = LIMITS.spike_sigmas, floor: float = 0.0) -> np.ndarray:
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
    """`x` with the samples find_spikes flags (at DESPIKE_SIGMAS) replaced by the running median."""
    x = np.asarray(x, dtype=np.float64)
    m = find_spikes(x, k=DESPIKE_SIGMAS)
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


def stationary_segments(t: np.ndarray, speed: np.ndarray, yaw_rate: np.ndarray, min_duration_s: float = LIMITS.still_min_duration_s,
                        speed_tol: float = LIMITS.still_max_speed,
                        rate_tol: float = LIMITS.still_max_yaw_rate) -> list[tuple[float, float]]:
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


def tf_owners(t: np.ndarray, xy: np.ndarray, yaw: np.ndarray, pos_tol: float = LIMITS.tf_track_position_tolerance,
              yaw_tol: float = LIMITS.tf_track_yaw_tolerance,
              min_share: float = LIMITS.tf_owner_min_share) -> list[TfOwner]:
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



def speed_jumps(t_wheel: np.ndarray, v_wheel: np.ndarray, t_imu: np.ndarray, a_imu: np.ndarray,
                threshold: float = LIMITS.slip_accel_difference,
                smooth_s: float = LIMITS.slip_smooth_s) -> list[tuple[float, float, float]]:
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



def mount_yaw_fit(t_wheel: np.ndarray, v_wheel: np.ndarray, t_imu: np.ndarray, a_xy: np.ndarray,
                  smooth_s: float = LIMITS.mount_smooth_s) -> tuple[float, float, float]:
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



def wheel_yaw_rate(t: np.ndarray, w_z: np.ndarray, orientation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Wheel yaw rate and the times it belongs to. A driver's twist is a finite difference over the previous
    sample interval, so it describes the middle of that interval: half a step before its stamp. When the
    twist is empty, the pose's yaw differentiated by central differences (no shift)."""
    step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    if np.any(w_z != 0) or len(t) < 3 or not np.all(np.diff(t) > 0):
        return w_z, t - 0.5 * max(step, 0.0)
    yaw = np.unwrap(quat_to_rpy(orientation)[:, 2])
    return np.gradient(yaw, t), t


def pose_rates(t: np.ndarray, position: np.ndarray, orientation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward speed (the world velocity turned into the heading) and yaw rate of a pose track, by central
    differences: how the pose itself moves, to compare with the twist it came with (REP-103)."""
    yaw = np.unwrap(quat_to_rpy(orientation)[:, 2])
    vx = np.cos(yaw) * np.gradient(position[:, 0], t) + np.sin(yaw) * np.gradient(position[:, 1], t)
    return vx, np.gradient(yaw, t)
