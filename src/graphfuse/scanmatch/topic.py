"""Scan-match increments of a Recording as a new topic, so that a filter can fuse the same evidence.

`scan_match_topic(rec)` matches each LaserScan to the previous one (in the base frame, through the static TF)
and returns a geometry_msgs/msg/TwistWithCovarianceStamped topic: the constant body twist that moves the
base from scan i-1 to scan i (SE(2) logarithm / dt), with covariance J Sigma_icp J' / dt^2. Degenerate
directions keep their inflated ICP variance, so a filter fusing the topic is not told false confidence.
Stamped at the later scan (causal); frame_id = the base frame.

The topic depends on nothing but the laser messages, the mount and the parameters, so a process keeps the last
MEMO_SIZE topics it computed, keyed by a digest of exactly those: a study runs several scan-fed filters on the same
scans (every case that leaves the laser alone), and each gets a copy of one matching instead of its own.
"""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict

import numpy as np

from graphfuse.io.messages import TWIST_COV
from graphfuse.recording import Recording, Topic
from graphfuse.scanmatch.icp import IcpParams, IcpResult, icp, prepare, scan_points
from graphfuse.topics import resolve_topic

UNUSED_VARIANCE = 1e6     # twist rows the scan matcher does not measure (vz, wx, wy)
MEMO_SIZE = 4
_memo: OrderedDict[bytes, Topic] = OrderedDict()
_memo_lock = threading.Lock()


def scan_points_of(topic: Topic, i: int, base_T_laser: np.ndarray) -> np.ndarray:
    """Points of scan message i in the base frame."""
    n = int(topic["n_ranges"][i])
    return scan_points(topic["ranges"][i][:n], float(topic["angle_min"][i]), float(topic["angle_increment"][i]),
                       float(topic["range_min"][i]), float(topic["range_max"][i]), base_T_laser)


def se2_log(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vx, vy, w) * dt of the constant body twist whose exponential is the increment d = (x, y, th), and the
    Jacobian d log / d (x, y, th)."""
    th = float(d[2])
    h = 0.5 * th
    f = h / np.tan(h) if abs(h) > 1e-9 else 1.0          # chord length -> arc length
    c, s = np.cos(-h), np.sin(-h)
    R = np.array([[c, -s], [s, c]])                      # the chord points along th / 2
    v = f * (R @ d[:2])
    eps = 1e-6
    J = np.zeros((3, 3))
    J[:2, :2] = f * R
    dp = d.copy()
    dp[2] += eps
    hp = 0.5 * dp[2]
    fp = hp / np.tan(hp) if abs(hp) > 1e-9 else 1.0
    cp, sp = np.cos(-hp), np.sin(-hp)
    J[:2, 2] = (fp * (np.array([[cp, -sp], [sp, cp]]) @ d[:2]) - v) / eps
    J[2, 2] = 1.0
    return np.array([v[0], v[1], th]), J


def match_consecutive(rec: Recording, scan: str = "", base_frame: str = "base_link",
                      params: IcpParams | None = None, every: int = 1):
    """ICP of scan i (source) against scan i - every (target), in the base frame; initial guess: the previous
    increment (constant velocity). Returns (stamps of the later scans (M,), intervals s (M,), results)."""
    name = resolve_topic(rec, "scan", scan, where="scan matcher", option="the scan option")
    topic = rec[name]
    frames = sorted(set(topic.frame_id.tolist()))
    T = rec.static_tf().lookup(base_frame, frames[0])     # raises naming the frames when missing
    order = np.argsort(topic.stamp, kind="stable")[::every]
    stamps, dts, results = [], [], []
    guess = np.zeros(3)
    prev = prepare(scan_points_of(topic, int(order[0]), T), params)
    for a, b in zip(order[:-1], order[1:]):
        pts = scan_points_of(topic, int(b), T)
        res: IcpResult = icp(pts, prev, guess, params)
        if np.all(np.isfinite(res.cov)):
            guess = res.pose
        stamps.append(int(topic.stamp[b]))
        dts.append((int(topic.stamp[b]) - int(topic.stamp[a])) * 1e-9)
        results.append(res)
        prev = prepare(pts, params)
    return np.array(stamps, np.int64), np.array(dts), results


def scan_match_topic(rec: Recording, scan: str = "", base_frame: str = "base_link",
                     params: IcpParams | None = None, name: str = "/scan_match/twist",
                     min_sigma_xy: float = 1e-3, min_sigma_yaw: float = 1e-3) -> Topic:
    """The consecutive-scan increments as a TwistWithCovarianceStamped topic (failed matches left out).
    The same added floor as the smoother's scan factors (smoother config [scan] min_sigma_*), so that both
    are fed the same evidence. A copy of the memo's topic when these scans were matched with these settings."""
    name_in = resolve_topic(rec, "scan", scan, where="scan matcher", option="the scan option")
    topic = rec[name_in]
    frames = sorted(set(topic.frame_id.tolist()))
    T = rec.static_tf().lookup(base_frame, frames[0])     # raises naming the frames when missing
    key = _digest(topic, T, (base_frame, params or IcpParams(), name, min_sigma_xy, min_sigma_yaw))
    with _memo_lock:
        hit = _memo.get(key)
        if hit is not None:
            _memo.move_to_end(key)
            return hit.copy()
    out = _increments_topic(rec, scan, base_frame, params, name, min_sigma_xy, min_sigma_yaw)
    with _memo_lock:
        _memo[key] = out.copy()
        while len(_memo) > MEMO_SIZE:
            _memo.popitem(last=False)
    return out


def _digest(topic: Topic, base_T_laser: np.ndarray, settings: tuple) -> bytes:
    """What the increments depend on: the scans' stamps, frames and every array of theirs, the mount, the settings."""
    h = hashlib.blake2b(digest_size=20)
    arrays = [("stamp", topic.stamp), ("frame_id", topic.frame_id), ("mount", base_T_laser)]
    for label, a in arrays + sorted(topic.data.items()):
        a = np.ascontiguousarray(a)
        h.update(f"{label}{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    h.update(repr(settings).encode())
    return h.digest()


def _increments_topic(rec: Recording, scan: str, base_frame: str, params: IcpParams | None, name: str,
                      min_sigma_xy: float, min_sigma_yaw: float) -> Topic:
    stamps, dts, results = match_consecutive(rec, scan, base_frame, params)
    keep, lin, ang, cov = [], [], [], []
    for i, (res, dt) in enumerate(zip(results, dts)):
        if dt <= 0 or not np.all(np.isfinite(res.cov)):
            continue
        xi, J = se2_log(res.pose)
        C3 = J @ (res.cov + np.diag([min_sigma_xy ** 2, min_sigma_xy ** 2, min_sigma_yaw ** 2])) @ J.T / dt ** 2
        C = np.eye(6) * UNUSED_VARIANCE
        idx = [0, 1, 5]
        C[np.ix_(idx, idx)] = C3
        keep.append(i)
        lin.append([xi[0] / dt, xi[1] / dt, 0.0])
        ang.append([0.0, 0.0, xi[2] / dt])
        cov.append(C)
    m = len(keep)
    st = stamps[keep] if m else np.zeros(0, np.int64)
    return Topic(name, TWIST_COV, st, st.copy(), np.full(m, base_frame, dtype=f"<U{max(len(base_frame), 1)}"), {
        "linear": np.array(lin, float).reshape(m, 3), "angular": np.array(ang, float).reshape(m, 3),
        "twist_covariance": np.array(cov, float).reshape(m, 6, 6)})
