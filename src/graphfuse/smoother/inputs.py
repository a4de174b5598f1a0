"""What the smoother takes from a Recording: the odometry and IMU streams, cleaned and checked.

REP-145 handling of IMU data (documented, never integrated as if it were correct):
- covariance -1 or all zero on angular velocity / linear acceleration: the noise density from the config
  (or its default) is used, with a diagnostic;
- gravity already removed (stationary-ish mean |a| < 2 m/s^2): the accelerometer is not trusted: its noise
  density is inflated to 1e3 so the preintegration carries only the gyro, with a warning;
- orientation only (angular_velocity_covariance[0] = -1, gyro all zero): the IMU is not used at all.
Messages with NaN/inf are dropped (counted in a diagnostic); stamps going backwards are put in stamp order
with a diagnostic (the data are used as stamped, never re-timed).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import ERROR, WARN
from graphfuse.recording import TRUTH_PREFIX, Recording
from graphfuse.transforms import TfTree

ODOM, IMU = "nav_msgs/msg/Odometry", "sensor_msgs/msg/Imu"
OUTPUT_TOPICS = ("/odometry/filtered",)


def detect_topics(rec: Recording, odom: str, imu: str) -> tuple[str | None, str | None, list[str]]:
    """Pick the odometry and IMU topics (configured, or the only candidate). Returns (odom, imu, notes)."""
    notes = []

    def pick(kind, want, label):
        if want:
            if want not in rec.topics:
                raise GraphfuseError(f"configured {label} topic '{want}' is not in the bag "
                                     f"(topics: {', '.join(sorted(rec.topics))})")
            return want
        cands = [t.name for t in rec.of_type(kind)
                 if not t.name.startswith(TRUTH_PREFIX) and t.name not in OUTPUT_TOPICS and len(t)]
        if len(cands) == 1:
            notes.append(f"using {label} topic {cands[0]} (the only {kind})")
            return cands[0]
        if not cands:
            notes.append(f"no {kind} topic: running without {label}")
            return None
        raise GraphfuseError(f"several {kind} topics ({', '.join(cands)}): name one in the smoother config "
                             f"([topics] {label} = \"...\")")

    o = pick(ODOM, odom, "odom")
    i = pick(IMU, imu, "imu")
    if o is None and i is None:
        raise GraphfuseError("the bag has neither a nav_msgs/Odometry nor a sensor_msgs/Imu topic to fuse")
    return o, i, notes


def _finite_rows(*arrays) -> np.ndarray:
    ok = np.ones(arrays[0].shape[0], bool)
    for a in arrays:
        ok &= np.all(np.isfinite(a.reshape(a.shape[0], -1)), axis=1)
    return ok


def _stamp_order(stamp, name, diag) -> np.ndarray:
    if np.any(np.diff(stamp) < 0):
        n = int(np.sum(np.diff(stamp) < 0))
        diag.append((int(stamp[0]), WARN, name, f"{n} header stamps go backwards: messages taken in stamp order"))
    return np.argsort(stamp, kind="stable")


@dataclass
class WheelStream:
    t: np.ndarray          # header stamps, s (relative to the run's t0)
    twist: np.ndarray      # (N, 3) vx vy wz in base_link
    cov: np.ndarray        # (N, 3, 3)
    frame: str
    child: str


@dataclass
class ImuStream:
    t: np.ndarray
    gyro: np.ndarray       # (N, 3) in the IMU frame
    acc: np.ndarray
    gyro_density: float
    acc_density: float
    frame: str
    body_T_imu: np.ndarray  # 4x4, base frame <- IMU frame


def wheel_stream(rec: Recording, name: str, cfg: dict, t0: int, diag: list) -> WheelStream:
    topic = rec[name]
    twist = np.concatenate([topic["linear"][:, :2], topic["angular"][:, 2:3]], axis=1)
    cov = topic["twist_covariance"][:, [0, 1, 5]][:, :, [0, 1, 5]] * cfg["covariance_scale"]
    ok = _finite_rows(twist, cov)
    if not ok.all():
        diag.append((int(topic.stamp[0]), WARN, name, f"{int((~ok).sum())} messages with NaN/inf dropped"))
    diag_cov = np.diagonal(cov, axis1=1, axis2=2)
    bad_cov = ok & (np.any(diag_cov <= 0, axis=1) | (cov[:, 0, 0] == -1))
    if bad_cov.any():
        diag.append((int(topic.stamp[0]), WARN, name,
                     f"{int(bad_cov.sum())} messages with missing/zero/negative twist covariance: "
                     f"using sigmas {cfg['default_sigmas']} (vx vy wz)"))
        cov[bad_cov] = np.diag(np.square(cfg["default_sigmas"]))
    stamp = topic.stamp[ok]
    order = _stamp_order(stamp, name, diag)
    children = set(topic["child_frame_id"][ok].tolist())
    return WheelStream((stamp[order] - t0) * 1e-9, twist[ok][order], cov[ok][order],
                       str(topic.frame_id[0]) if len(topic) else "odom",
                       sorted(children)[0] if children else "base_link")


def imu_stream(rec: Recording, name: str, cfg: dict, base_frame: str, tf: TfTree, t0: int,
               diag: list) -> ImuStream | None:
    topic = rec[name]
    gyro, acc = topic["angular_velocity"], topic["linear_acceleration"]
    ok = _finite_rows(gyro, acc)
    if not ok.all():
        diag.append((int(topic.stamp[0]), WARN, name, f"{int((~ok).sum())} messages with NaN/inf dropped"))
    if not ok.any():
        diag.append((int(topic.stamp[0]), ERROR, name, "no usable IMU message: running without the IMU"))
        return None
    gcov = topic["angular_velocity_covariance"][ok]
    acov = topic["linear_acceleration_covariance"][ok]
    if np.all(gcov[:, 0, 0] == -1) or np.allclose(gyro[ok], 0.0):
        diag.append((int(topic.stamp[0]), ERROR, name,
                     "IMU carries no angular velocity (REP-145 covariance -1 or all zero): not used"))
        return None
    frames = set(topic.frame_id[ok].tolist())
    frame = sorted(frames)[0]
    body_T_imu = tf.lookup(base_frame, frame)          # raises naming the frame: never silently identity
    stamp = topic.stamp[ok]
    order = _stamp_order(stamp, name, diag)
    t = (stamp[order] - t0) * 1e-9
    rate = 1.0 / np.median(np.diff(t)) if t.size > 1 else 100.0

    def density(configured, cov, default, label):
        if configured > 0:
            return configured
        var = np.median(np.diagonal(cov, axis1=1, axis2=2), axis=0)
        if np.any(cov[:, 0, 0] == -1) or np.any(var <= 0):
            diag.append((int(topic.stamp[0]), WARN, name, f"{label} covariance missing or zero (REP-145): "
                         f"using noise density {default}"))
            return default
        return float(np.sqrt(np.max(var) / rate))       # per-sample variance = density^2 * rate

    gd = density(cfg["gyro_noise_density"], gcov, cfg["gyro_noise_density_default"], "angular velocity")
    ad = density(cfg["accel_noise_density"], acov, cfg["accel_noise_density_default"], "linear acceleration")
    a = acc[ok][order]
    g_norm = float(np.linalg.norm(np.mean(a[: max(1, int(rate))], axis=0)))
    if g_norm < 2.0:
        diag.append((int(topic.stamp[0]), WARN, name,
                     f"accelerometer mean |a| = {g_norm:.2f} m/s^2 at the start: gravity seems removed "
                     f"(REP-145 wants it included); accelerometer not trusted, gyro only"))
        ad = 1e3
    return ImuStream(t, gyro[ok][order], a, gd, ad, frame, body_T_imu)


def integrate_twist(w: WheelStream, a: float, b: float, timeout: float):
    """Relative SE(2) motion of the base over (a, b] from piecewise-constant twists (message j holds over
    (t_{j-1}, t_j]), with its covariance propagated from the message covariances:
        x_{n+1} = x_n + R(th_m) u_xy,  th_{n+1} = th_n + u_th,  u = twist * dt,  th_m = th_n + u_th / 2
        P <- A P A' + B (Sigma_twist dt^2) B'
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


def imu_samples(imu: ImuStream, a: float, b: float, timeout: float):
    """IMU samples applied over (a, b] with a zero-order hold forward: [(gyro, acc, dt), ...] and the seconds
    covered. A sample older than `timeout` before the next one does not bridge the gap."""
    t = imu.t
    lo = max(np.searchsorted(t, a, side="right") - 1, 0)
    hi = np.searchsorted(t, b, side="left")
    out = []
    covered = 0.0
    for i in range(lo, hi):
        t_next = t[i + 1] if i + 1 < t.size else t[i] + timeout
        if t_next - t[i] > timeout:
            continue
        dt = min(t_next, b) - max(t[i], a)
        if dt > 1e-9:
            out.append((imu.gyro[i], imu.acc[i], dt))
            covered += dt
    return out, covered
