"""What the smoother takes from a Recording: the odometry and IMU streams, cleaned and checked.

REP-145 handling of IMU data (documented, never integrated as if it were correct):
- covariance -1 or all zero on angular velocity / linear acceleration: the noise density from the config
  (or its default) is used, with a diagnostic;
- a message covariance far below the spread the data show within short windows (drivers report the chip's
  datasheet noise, not the vehicle's vibration): the measured spread is used, with a warning;
- gravity already removed (stationary-ish mean |a| < 2 m/s^2): the accelerometer is not trusted: its noise
  density is inflated to 1e3 so the preintegration carries only the gyro, with a warning;
- orientation only (angular_velocity_covariance[0] = -1, gyro all zero): the IMU is not used at all;
- orientation: kept per message when provided (orientation_covariance[0] != -1 and a unit quaternion); a
  message whose quaternion is all zero or not unit (drivers send that without orientation) has none.
Messages with NaN/inf are dropped (counted in a diagnostic); stamps going backwards are put in stamp order
with a diagnostic (the data are used as stamped, never re-timed).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import ERROR, WARN, DiagnosticRecorder
from graphfuse.limits import beyond
from graphfuse.reasons import CLOCK_JUMP, NONFINITE, STAMP_BACKWARDS, first
from graphfuse.recording import CLOCK_JUMP_S, Recording, clock_jumps
from graphfuse.topics import ROLES, resolve_topic
from graphfuse.transforms import TfTree, quat_to_rpy

NOISE_RATIO = 2.0     # a measured spread this many times the message's sigma replaces it


def detect_topics(rec: Recording, odom: str, imu: str, use_odom: bool = True,
                  use_imu: bool = True) -> tuple[str | None, str | None, list[str]]:
    """The odometry and IMU topics, through the one resolver (configured, or the only candidate; none when the
    selection does not use that sensor). Returns (odom, imu, notes)."""
    notes = []

    def pick(role, want):
        name = resolve_topic(rec, role, want, where="smoother", option=f'[topics] {role} = "..." in the smoother '
                             f"config", required=False)
        if name is None:
            notes.append(f"no {ROLES[role]} topic: running without {role}")
        elif not want:
            notes.append(f"using {role} topic {name} (the only {ROLES[role]})")
        return name

    o = pick("odom", odom) if use_odom else None
    i = pick("imu", imu) if use_imu else None
    if o is None and i is None:
        raise GraphfuseError("the bag has neither a nav_msgs/Odometry nor a sensor_msgs/Imu topic to fuse")
    return o, i, notes


def _clock_plausible(topic, name: str, diag: DiagnosticRecorder, lag_median: float | None = None) -> np.ndarray:
    if lag_median is None:
        jumped = clock_jumps(topic)
    else:      # streaming: the median stamp-to-receive lag fixed at the set-up (recording.clock_jumps' test)
        jumped = np.abs((topic.stamp - topic.recv).astype(np.float64) * 1e-9 - lag_median) > CLOCK_JUMP_S
    if jumped.any():
        diag.add(int(topic.recv[np.argmax(jumped)]), WARN, name, f"{int(jumped.sum())} messages dropped: "
                                                                  f"{CLOCK_JUMP} ({first(jumped)})")
    return ~jumped


def _finite_rows(*arrays) -> np.ndarray:
    ok = np.ones(arrays[0].shape[0], bool)
    for a in arrays:
        ok &= np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)
    return ok


def _within_limits(topic, name: str, diag: DiagnosticRecorder, checks) -> np.ndarray:
    """Messages whose field stays within its declared physical limit (sensor full scale, vehicle speed);
    the others are dropped with one diagnostic per field naming the first message, its value and the limit."""
    keep = np.ones(len(topic), bool)
    for field, values, limit, unit in checks:
        with np.errstate(invalid="ignore"):
            over = np.any(np.abs(values) > limit, axis=1)
        if over.any():
            i = int(np.flatnonzero(over)[0])
            diag.add(int(topic.stamp[i]), WARN, name,
                         f"{int(over.sum())} messages with {beyond(field, limit, unit)} dropped "
                         f"(first: message {i}, {field} = {np.asarray(values[i]).round(3).tolist()})")
            keep &= ~over
    return keep


def _not_psd(cov: np.ndarray) -> np.ndarray:
    """Per message: a symmetric-part eigenvalue below -1e-9 times the largest, or an asymmetric matrix."""
    sym = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    with np.errstate(invalid="ignore"):
        ev = np.linalg.eigvalsh(np.where(np.isfinite(sym), sym, 0.0))
        scale = np.maximum(np.abs(ev).max(axis=1), 1e-300)
        asym = np.abs(cov - np.swapaxes(cov, 1, 2)).max(axis=(1, 2)) > 1e-9 * scale
    return (ev[:, 0] < -1e-9 * scale) | asym


def _stamp_order(stamp, name, diag: DiagnosticRecorder) -> np.ndarray:
    if np.any(np.diff(stamp) < 0):
        back = np.concatenate([[False], np.diff(stamp) < 0])
        diag.add(int(stamp[0]), WARN, name, f"{int(back.sum())} messages with a {STAMP_BACKWARDS}: taken in "
                                                f"stamp order ({first(back)})")
    return np.argsort(stamp, kind="stable")


@dataclass
class WheelStream:
    t: np.ndarray          # header stamps, s (relative to the run's t0)
    twist: np.ndarray      # (N, 3) vx vy wz in base_link
    cov: np.ndarray        # (N, 3, 3)
    frame: str
    child: str
    vz: np.ndarray | None = None       # (N,) vertical body velocity and its variance
    vz_var: np.ndarray | None = None
    pose: np.ndarray | None = None     # (N, 3) x y yaw in the odometry frame
    pose_cov: np.ndarray | None = None  # (N, 3, 3) over x y yaw




@dataclass
class ImuStream:
    t: np.ndarray
    gyro: np.ndarray       # (N, 3) in the IMU frame
    acc: np.ndarray
    gyro_density: float
    acc_density: float
    frame: str
    body_T_imu: np.ndarray  # 4x4, base frame <- IMU frame
    orientation: np.ndarray | None = None   # (N, 4) x y z w of the IMU frame in its world; None: not provided
    orientation_ok: np.ndarray | None = None  # (N,) this message carries a usable orientation
    orientation_var: np.ndarray | None = None  # (N, 3) roll pitch yaw variances from the message
    complete: bool = True      # every message is in (a batch run); False while streaming: the newest sample
                               # holds only up to the next one, not `timeout` beyond (imu_samples)


def wheel_stream(rec: Recording, name: str, cfg: dict, t0: int, diag: DiagnosticRecorder,
                 lag_median: float | None = None) -> WheelStream:
    topic = rec[name]
    twist = np.concatenate([topic["linear"][:, :2], topic["angular"][:, 2:3]], axis=1)
    cov = topic["twist_covariance"][:, [0, 1, 5]][:, :, [0, 1, 5]] * cfg["covariance_scale"]
    floor = np.square(np.asarray(cfg["min_twist_sigmas"], float))
    if np.any(floor > 0):       # a driver that claims too little noise on some axis (skid steer: yaw rate)
        d = np.einsum("nii->ni", cov)
        d[...] = np.where(np.isfinite(d) & (d > 0) & (d != -1), np.maximum(d, floor), d)
    ok = _finite_rows(twist)
    if not ok.all():
        diag.add(int(topic.stamp[0]), WARN, name, f"{int((~ok).sum())} messages dropped: {NONFINITE} "
                                                       f"({first(~ok)})")
    ok &= _clock_plausible(topic, name, diag, lag_median)
    ok &= _within_limits(topic, name, diag, (("linear", twist[:, :2], cfg["max_speed"], "m/s"),
                                             ("angular.z", twist[:, 2:], cfg["max_yaw_rate"], "rad/s")))
    cov_finite = _finite_rows(cov)
    if (ok & ~cov_finite).any():     # a covariance with NaN/inf: set it aside, fuse the twist (as the peer does)
        diag.add(int(topic.stamp[0]), WARN, name, f"{int((ok & ~cov_finite).sum())} messages with a {NONFINITE} in "
                                                       f"the twist covariance ({first(ok & ~cov_finite)}): their "
                                                       f"twist is fused with sigmas {cfg['default_sigmas']} (vx vy wz)")
    cov[~cov_finite] = np.diag(np.square(cfg["default_sigmas"]))
    diag_cov = np.diagonal(cov, axis1=1, axis2=2)
    bad_cov = ok & (np.any(diag_cov <= 0, axis=1) | (cov[:, 0, 0] == -1))
    not_psd = ok & ~bad_cov & _not_psd(cov)
    if not_psd.any():      # a covariance that is not one: set the field aside, fuse the twist (as the peer does)
        i = int(np.flatnonzero(not_psd)[0])
        diag.add(int(topic.stamp[i]), WARN, name,
                     f"{int(not_psd.sum())} messages with a twist covariance that is not positive semi-definite "
                     f"(first: message {i}, vx/vy/wz block eigenvalues {np.round(np.linalg.eigvalsh(cov[i]), 6).tolist()}): "
                     f"their twist is fused with sigmas {cfg['default_sigmas']} (vx vy wz)")
    if bad_cov.any():
        diag.add(int(topic.stamp[0]), WARN, name,
                     f"{int(bad_cov.sum())} messages with missing/zero/negative twist covariance: "
                     f"using sigmas {cfg['default_sigmas']} (vx vy wz)")
    cov[bad_cov | not_psd] = np.diag(np.square(cfg["default_sigmas"]))
    stamp = topic.stamp[ok]
    order = _stamp_order(stamp, name, diag)
    children = set(topic["child_frame_id"][ok].tolist())
    tc = topic["twist_covariance"][ok][order]
    vz, vz_var = topic["linear"][ok][order, 2], tc[:, 2, 2] * cfg["covariance_scale"]
    with np.errstate(invalid="ignore", divide="ignore"):    # an all-zero quaternion: NaN yaw, that pose unused
        yaw = quat_to_rpy(topic["orientation"][ok][order])[:, 2]
    pose = np.concatenate([topic["position"][ok][order, :2], yaw[:, None]], axis=1)
    pose_cov = topic["pose_covariance"][ok][order][:, [0, 1, 5]][:, :, [0, 1, 5]] * cfg["covariance_scale"]
    good = np.isfinite(pose).all(axis=1) & np.isfinite(pose_cov).all(axis=(1, 2))
    return WheelStream((stamp[order] - t0) * 1e-9, twist[ok][order], cov[ok][order],
                       str(topic.frame_id[0]) if len(topic) else "odom",
                       sorted(children)[0] if children else "base_link",
                       np.where(np.isfinite(vz), vz, 0.0), np.where(np.isfinite(vz_var) & (vz_var > 0), vz_var, np.nan),
                       np.where(good[:, None], pose, np.nan), pose_cov)


def imu_stream(rec: Recording, name: str, cfg: dict, base_frame: str, tf: TfTree, t0: int,
               diag: DiagnosticRecorder, lag_median: float | None = None) -> ImuStream | None:
    topic = rec[name]
    gyro, acc = topic["angular_velocity"], topic["linear_acceleration"]
    ok = _finite_rows(gyro, acc)
    if not ok.all():
        diag.add(int(topic.stamp[0]), WARN, name, f"{int((~ok).sum())} messages dropped: {NONFINITE} "
                                                       f"({first(~ok)})")
    ok &= _clock_plausible(topic, name, diag, lag_median)
    ok &= _within_limits(topic, name, diag, (("angular_velocity", gyro, cfg["max_angular_rate"], "rad/s"),
                                             ("linear_acceleration", acc, cfg["max_acceleration"], "m/s^2")))
    if not ok.any():
        diag.add(int(topic.stamp[0]), ERROR, name, "no usable IMU message: running without the IMU")
        return None
    gcov = topic["angular_velocity_covariance"][ok]
    acov = topic["linear_acceleration_covariance"][ok]
    if np.all(gcov[:, 0, 0] == -1) or np.allclose(gyro[ok], 0.0):
        diag.add(int(topic.stamp[0]), ERROR, name,
                     "IMU carries no angular velocity (REP-145 covariance -1 or all zero): not used")
        return None
    frames = set(topic.frame_id[ok].tolist())
    frame = sorted(frames)[0]
    body_T_imu = tf.lookup(base_frame, frame)          # raises naming the frame: never silently identity
    stamp = topic.stamp[ok]
    order = _stamp_order(stamp, name, diag)
    t = (stamp[order] - t0) * 1e-9
    rate = 1.0 / np.median(np.diff(t)) if t.size > 1 else 100.0

    def density(configured, cov, default, label, values):
        if configured > 0:
            return configured
        var = np.median(np.diagonal(cov, axis1=1, axis2=2), axis=0)
        spread = measured_spread(t, values, cfg["noise_window"]) if cfg["noise_from_data"] else 0.0
        if np.any(cov[:, 0, 0] == -1) or np.any(var <= 0):
            used = max(default, spread / float(np.sqrt(rate)))     # the data's own spread when it is larger
            diag.add(int(topic.stamp[0]), WARN, name, f"{label} covariance missing or zero (REP-145): "
                         f"using noise density {used:.3g}" + (f" (the spread the data show; default {default})"
                                                             if used > default else ""))
            return used
        claimed = float(np.sqrt(np.max(var)))           # per-sample sigma; variance = density^2 * rate
        if spread > NOISE_RATIO * claimed:
            diag.add(int(topic.stamp[0]), WARN, name,
                         f"{label} covariance in the messages (sigma {claimed:.3g} per sample) is below the spread "
                         f"measured within {cfg['noise_window']:g} s windows (sigma {spread:.3g}: noise and "
                         f"vibration): the measured spread is used")
            claimed = spread
        return claimed / float(np.sqrt(rate))

    gd = density(cfg["gyro_noise_density"], gcov, cfg["gyro_noise_density_default"], "angular velocity", gyro[ok][order])
    ad = density(cfg["accel_noise_density"], acov, cfg["accel_noise_density_default"], "linear acceleration",
                 acc[ok][order])
    a = acc[ok][order]
    g_norm = float(np.linalg.norm(np.mean(a[: max(1, int(rate))], axis=0)))
    if g_norm < 2.0:
        diag.add(int(topic.stamp[0]), WARN, name,
                     f"accelerometer mean |a| = {g_norm:.2f} m/s^2 at the start: gravity seems removed "
                     f"(REP-145 wants it included); accelerometer not trusted, gyro only")
        ad = 1e3
    q = topic["orientation"][ok][order]
    ocov = topic["orientation_covariance"][ok][order]
    norm = np.linalg.norm(q, axis=1)
    q_ok = (ocov[:, 0, 0] != -1) & np.isfinite(q).all(axis=1) & (np.abs(norm - 1.0) < 1e-2)
    q_ok &= np.isfinite(ocov).all(axis=(1, 2))
    ori = ori_ok = ori_var = None
    if q_ok.any():
        ori = q / np.where(norm > 0, norm, 1.0)[:, None]
        ori_ok = q_ok
        d = np.diagonal(ocov, axis1=1, axis2=2)
        ori_var = np.where(np.isfinite(d), d, 0.0)
        n_bad = int((~q_ok).sum())
        if n_bad:
            diag.add(int(topic.stamp[0]), WARN, name, f"{n_bad} of {q_ok.size} messages carry no usable "
                         f"orientation (covariance -1, zero or non-unit quaternion): no orientation factor there")
    return ImuStream(t, gyro[ok][order], a, gd, ad, frame, body_T_imu, ori, ori_ok, ori_var)


def measured_spread(t: np.ndarray, values: np.ndarray, window: float) -> float:
    """Per-sample noise as the data show it: the median, over windows of `window` seconds, of the samples'
    standard deviation about the window's mean (largest axis). Motion within a short window is nearly
    linear, so what remains is sensor noise plus vibration, which a vehicle's IMU driver rarely reports."""
    if t.size < 8:
        return 0.0
    idx = np.floor((t - t[0]) / window).astype(np.int64)
    starts = np.flatnonzero(np.diff(idx, prepend=-1))
    counts = np.diff(np.append(starts, t.size))
    keep = counts >= 4
    if not keep.any():
        return 0.0
    sums = np.add.reduceat(values, starts, axis=0)
    sq = np.add.reduceat(values * values, starts, axis=0)
    n = counts[:, None].astype(float)
    var = np.maximum(sq - sums * sums / n, 0.0) / np.maximum(n - 1.0, 1.0)
    return float(np.max(np.sqrt(np.median(var[keep], axis=0))))


def integrate_twist(w: WheelStream, a: float, b: float, timeout: float, yaw_rate: float | None = None):
    """Relative SE(2) motion of the base over (a, b] from piecewise-constant twists (message j holds over
    (t_{j-1}, t_j]), with its covariance propagated from the message covariances:
        x_{n+1} = x_n + R(th_m) u_xy,  th_{n+1} = th_n + u_th,  u = twist * dt,  th_m = th_n + u_th / 2
        P <- A P A' + B (Sigma_twist dt^2) B'
    `yaw_rate` replaces the wheels' wz (when their yaw rate is not fused: skid steer), e.g. by the IMU's.
    Returns (delta (dx, dy, dth), P 3x3, covered seconds)."""
    t = w.t
    lo = np.searchsorted(t, a, side="right")
    hi = min(int(np.searchsorted(t, b, side="left")) + 1, t.size)
    x = y = th = covered = 0.0
    P = np.zeros((3, 3))
    for j in range(max(int(lo), 1), hi):
        t_prev, t_j = t[j - 1], t[j]
        if t_j - t_prev > timeout:
            continue
        dt = min(t_j, b) - max(t_prev, a)
        if dt <= 0:
            continue
        vx, vy, wz = w.twist[j]
        if yaw_rate is not None:
            wz = yaw_rate
        ux, uy, ut = vx * dt, vy * dt, wz * dt
        thm = th + 0.5 * ut
        c, s = math.cos(thm), math.sin(thm)
        dxdth, dydth = -s * ux - c * uy, c * ux - s * uy
        A = np.array([[1.0, 0.0, dxdth], [0.0, 1.0, dydth], [0.0, 0.0, 1.0]])
        Bm = np.array([[c, -s, 0.5 * dxdth], [s, c, 0.5 * dydth], [0.0, 0.0, 1.0]])
        P = A @ P @ A.T + Bm @ (w.cov[j] * (dt * dt)) @ Bm.T
        x, y, th = x + c * ux - s * uy, y + s * ux + c * uy, th + ut
        covered += dt
    return np.array([x, y, th]), P, covered


def imu_samples(imu: ImuStream, a: float, b: float, timeout: float, hold: str = "midpoint"):
    """IMU samples applied over (a, b] piece by piece between sample stamps: [(gyro, acc, dt), ...] and the
    seconds covered. hold "midpoint": each piece takes the value at its middle, linearly interpolated between the
    samples around it (exact for a rate or acceleration that ramps, as VINS-Mono and OpenVINS integrate); "forward":
    each sample holds until the next (zero-order hold; for instantaneous samples it lags a ramp by half a sample
    period: +4.1 ms of IMU-to-wheel offset on the noise-free straight_turn_straight, smoother/time_offset.py). A
    sample older than `timeout` before the next one does not bridge the gap. The last sample of a complete stream
    holds for `timeout`; the newest of a stream still arriving (streaming) holds for nothing."""
    t = imu.t
    lo = max(np.searchsorted(t, a, side="right") - 1, 0)
    hi = np.searchsorted(t, b, side="left")
    out = []
    covered = 0.0
    for i in range(lo, hi):
        t_next = t[i + 1] if i + 1 < t.size else t[i] + timeout if imu.complete else math.inf
        if t_next - t[i] > timeout:
            continue
        start, end = max(t[i], a), min(t_next, b)
        dt = end - start
        if dt > 1e-9:
            if hold == "midpoint" and i + 1 < t.size:
                f = (0.5 * (start + end) - t[i]) / (t[i + 1] - t[i])
                out.append((imu.gyro[i] + f * (imu.gyro[i + 1] - imu.gyro[i]),
                            imu.acc[i] + f * (imu.acc[i + 1] - imu.acc[i]), dt))
            else:
                out.append((imu.gyro[i], imu.acc[i], dt))
            covered += dt
    return out, covered


def twist_samples(w: WheelStream, a: float, b: float) -> np.ndarray:
    """Indices of the wheel messages whose twist holds over part of (a, b] (message j holds over (t_{j-1}, t_j])."""
    lo = int(np.searchsorted(w.t, a, side="right"))
    hi = min(int(np.searchsorted(w.t, b, side="left")) + 1, w.t.size)
    return np.arange(lo, hi)


def vertical_travel(w: WheelStream, a: float, b: float, timeout: float) -> tuple[float, float, float]:
    """Body-frame vertical travel over (a, b] from vz (piecewise constant like the twist): (dz, var, covered s)."""
    dz = var = covered = 0.0
    for j in twist_samples(w, a, b):
        if j < 1 or w.t[j] - w.t[j - 1] > timeout or not np.isfinite(w.vz_var[j]):
            continue
        dt = min(w.t[j], b) - max(w.t[j - 1], a)
        if dt > 0:
            dz += w.vz[j] * dt
            var += w.vz_var[j] * dt * dt
            covered += dt
    return dz, var, covered


def pose_increment(w: WheelStream, a: float, b: float, timeout: float):
    """The odometry's own pose increment over [a, b] (poses interpolated at a and b), in the frame of the pose at
    a, and its covariance: the growth of the message pose covariance when it grows (a driver that accumulates
    it), else None. Returns (delta, P or None) or None when a or b is not bracketed within `timeout`."""
    def at(ts):
        i = int(np.searchsorted(w.t, ts, side="right"))
        if i < 1 or i >= w.t.size or w.t[i] - w.t[i - 1] > timeout:
            return None
        f = (ts - w.t[i - 1]) / (w.t[i] - w.t[i - 1])
        p0, p1 = w.pose[i - 1], w.pose[i]
        yaw = p0[2] + f * math.remainder(p1[2] - p0[2], 2 * math.pi)
        return np.array([p0[0] + f * (p1[0] - p0[0]), p0[1] + f * (p1[1] - p0[1]), yaw]), w.pose_cov[i]
    pa, pb = at(a), at(b)
    if pa is None or pb is None or not (np.isfinite(pa[0]).all() and np.isfinite(pb[0]).all()):
        return None
    (xa, ca), (xb, cb) = pa, pb
    c, s = math.cos(xa[2]), math.sin(xa[2])
    Ra = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    d = Ra @ (xb - xa)
    d[2] = math.remainder(xb[2] - xa[2], 2 * math.pi)
    growth = Ra @ (cb - ca) @ Ra.T
    P = 0.5 * (growth + growth.T) if np.all(np.diag(growth) > 0) else None
    return d, P
