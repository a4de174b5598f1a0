"""Kidnapped robot: the rover is carried to another pose in truth, and the wheels and the IMU do not see it.

A scenario gives one or more teleports:

    [[kidnap]]
    time = 40.0          # s from the bag start
    dx = 1.0             # m, map frame: the rover's position jumps by (dx, dy)
    dy = -1.0
    dyaw_deg = 0.0       # and its heading by dyaw (about its own position)

After a kidnap at t_k the rover carries on with the same commanded motion from its new pose, so its true
trajectory is the old one moved rigidly: T_new(t) = D T_old(t) for t >= t_k, with D = T_new(t_k) T_old(t_k)^-1
(later kidnaps compose on top). What changes in a Recording: the truth topic (pose; the body-frame twist is
unchanged) and the laser scans stamped at or after t_k, ray cast again from the moved pose (the same range
noise model, drawn from a generator seeded by (seed, kidnap index)). Wheel odometry and the IMU measure body
motion only and stay as they are: that is the kidnap. `rec.metadata["kidnap"]` lists the teleports (truth
metadata: an estimator never sees it).

`apply_kidnaps(rec, sc, seed)` post-processes simulate()'s Recording (simulate() calls it before any fault).
"""
from __future__ import annotations

import copy

import numpy as np

from graphfuse.config import F
from graphfuse.recording import Recording
from graphfuse.sim.world import World
from graphfuse.transforms import quat_from_rpy, quat_to_rpy

KIDNAP = {
    "time": F(min=0.0, help="s from the bag start"),
    "dx": F(0.0, min=-1e4, max=1e4, help="m, map frame"),
    "dy": F(0.0, min=-1e4, max=1e4, help="m, map frame"),
    "dyaw_deg": F(0.0, min=-360.0, max=360.0, help="heading jump, degrees, left positive"),
}


def _se2(x, y, yaw) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, x], [s, c, y], [0.0, 0.0, 1.0]])


def kidnap_transforms(kidnaps: list, t0_ns: int, truth_t_ns: np.ndarray, truth_pose: np.ndarray):
    """[(t_k ns, D_k (3x3))] with D_k the cumulative map-frame displacement applied from t_k on.
    truth_pose (N, 3) x, y, yaw before any kidnap, at truth_t_ns (sorted)."""
    out = []
    D = np.eye(3)
    for k in sorted(kidnaps, key=lambda k: k["time"]):
        tk = t0_ns + int(round(k["time"] * 1e9))
        i = min(int(np.searchsorted(truth_t_ns, tk)), len(truth_t_ns) - 1)
        T_old = D @ _se2(*truth_pose[i])                  # the pose just before this kidnap (earlier ones applied)
        x, y, yaw = T_old[0, 2], T_old[1, 2], np.arctan2(T_old[1, 0], T_old[0, 0])
        T_new = _se2(x + k["dx"], y + k["dy"], yaw + np.radians(k["dyaw_deg"]))
        D = T_new @ np.linalg.inv(T_old) @ D
        out.append((tk, D.copy()))
    return out


def _displace(t_ns: np.ndarray, xy: np.ndarray, yaw: np.ndarray, transforms):
    """Apply to each row the newest D_k with t_k <= t (each D_k is already cumulative)."""
    xy, yaw = xy.copy(), yaw.copy()
    which = np.searchsorted(np.array([tk for tk, _ in transforms]), t_ns, side="right") - 1
    for k, (_, D) in enumerate(transforms):
        m = which == k
        xy[m] = xy[m] @ D[:2, :2].T + D[:2, 2]
        yaw[m] = yaw[m] + np.arctan2(D[1, 0], D[0, 0])
    return xy, (yaw + np.pi) % (2 * np.pi) - np.pi


def apply_kidnaps(rec: Recording, sc: dict, seed: int | None = None, truth_topic: str = "/ground_truth/odom",
                  scan_topic: str = "/scan") -> Recording:
    """A new Recording with sc["kidnap"] applied to truth and laser (see the module doc)."""
    kidnaps = sc.get("kidnap") or []
    if not kidnaps:
        return rec
    from graphfuse.sim.simulate import Truth

    seed = sc["seed"] if seed is None else int(seed)
    out = rec.copy()
    t0 = int(round(sc["start_time"] * 1e9))
    truth = Truth(sc)
    tt = t0 + np.round(truth.t * 1e9).astype(np.int64)
    base = np.stack([truth.x, truth.y, truth.yaw], axis=1)
    transforms = kidnap_transforms(kidnaps, t0, tt, base)

    gt = out[truth_topic]
    yaw = quat_to_rpy(gt["orientation"])[:, 2]
    xy, yaw = _displace(gt.stamp, gt["position"][:, :2], yaw, transforms)
    gt.data["position"][:, :2] = xy
    gt.data["orientation"] = quat_from_rpy(np.zeros_like(yaw), np.zeros_like(yaw), yaw)

    if scan_topic in out and sc["sensors"]["laser"]["enabled"]:
        scans = out[scan_topic]
        cfg, w = sc["sensors"]["laser"], sc["world"]
        world = World(w["walls"], w["polygons"], w["landmarks"], w["landmark_radius"])
        first = transforms[0][0]
        rows = np.flatnonzero(scans.stamp >= first)
        idx = np.clip(np.round((scans.stamp[rows] - t0) / 1e9 * truth.rate).astype(np.int64), 0, len(truth.t) - 1)
        pxy, pyaw = _displace(scans.stamp[rows], base[idx, :2], base[idx, 2], transforms)
        mx, my, _ = cfg["mount_xyz"]
        myaw = np.radians(cfg["mount_rpy_deg"][2])
        c, s = np.cos(pyaw), np.sin(pyaw)
        origins = np.stack([pxy[:, 0] + c * mx - s * my, pxy[:, 1] + s * mx + c * my], axis=1)
        B = scans["ranges"].shape[1]
        beam = scans["angle_min"][rows][:, None] + scans["angle_increment"][rows][:, None] * np.arange(B)[None, :]
        rng = np.random.default_rng(np.random.SeedSequence([seed, 0x6B1D, len(kidnaps)]))
        ranges = scans.data["ranges"]
        chunk = max(1, 200_000 // max(B, 1))
        for j in range(0, rows.size, chunk):
            sl = slice(j, min(j + chunk, rows.size))
            r = world.raycast_many(origins[sl], (pyaw[sl] + myaw)[:, None] + beam[sl])
            r = r + rng.standard_normal(r.shape) * cfg["range_noise"]
            r = np.where(r > cfg["range_max"], np.inf, r)
            r = np.where(r < cfg["range_min"], -np.inf, r)
            nb = scans["n_ranges"][rows[sl]]
            r[np.arange(B)[None, :] >= nb[:, None]] = np.nan       # keep the topic's padding
            ranges[rows[sl]] = r.astype(np.float32)
    out.metadata["kidnap"] = copy.deepcopy(kidnaps)
    if isinstance(out.metadata.get("scenario"), dict):
        out.metadata["scenario"]["kidnap"] = copy.deepcopy(kidnaps)
    return out
