"""Rotations, rigid transforms and the static TF tree.

Conventions: quaternions are stored [x, y, z, w] (ROS order); Euler angles are roll-pitch-yaw applied as
R = Rz(yaw) Ry(pitch) Rx(roll) (ROS/tf2 "static" RPY, REP-103). A transform T_parent_child maps points from
the child frame into the parent frame: p_parent = T_parent_child @ p_child.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from graphfuse.errors import GraphfuseError

TWO_PI = 2.0 * math.pi


def wrap_angle(a):
    """Wrap angles to [-pi, pi); floats stay floats (no numpy call: it sits on filters' hot paths)."""
    return (a + math.pi) % TWO_PI - math.pi


def rpy_to_matrix(roll, pitch, yaw) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of rpy_to_matrix (yaw-pitch-roll extraction); vectorised: (..., 3, 3) -> (..., 3)."""
    R = np.asarray(R, float)
    pitch = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    roll = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    yaw = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrices of quaternions [x, y, z, w] (normalised first); vectorised: (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], -2)


def quat_from_rpy(roll, pitch, yaw) -> np.ndarray:
    """Quaternion [x, y, z, w] of Rz(yaw) Ry(pitch) Rx(roll); vectorised over equal-shaped inputs."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    return np.stack([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ], axis=-1)


def quat_to_rpy(q) -> np.ndarray:
    """Roll, pitch, yaw of quaternions [..., 4] ([x, y, z, w]); vectorised."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def make_transform(translation, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = translation
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(-R.T @ t, R.T)


@dataclass
class TfTree:
    """Static transforms as a graph of frames; lookup walks it in either direction."""

    edges: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)  # (parent, child) -> T_parent_child

    def add(self, parent: str, child: str, T: np.ndarray) -> None:
        self.edges[(parent, child)] = np.asarray(T, dtype=float)

    def frames(self) -> set[str]:
        return {f for pc in self.edges for f in pc}

    def lookup(self, target: str, source: str) -> np.ndarray:
        """T_target_source: maps points in `source` into `target`. Raises naming both frames if unconnected."""
        if target == source:
            return np.eye(4)
        adj: dict[str, list[tuple[str, np.ndarray]]] = {}
        for (p, c), T in self.edges.items():
            adj.setdefault(p, []).append((c, T))            # T_p_c: from c into p, walking p -> c
            adj.setdefault(c, []).append((p, invert_transform(T)))
        # Breadth-first from target: accumulate T_target_frame.
        seen = {target: np.eye(4)}
        queue = deque([target])
        while queue:
            f = queue.popleft()
            for g, T_f_g in adj.get(f, []):
                if g not in seen:
                    seen[g] = seen[f] @ T_f_g
                    if g == source:
                        return seen[g]
                    queue.append(g)
        raise GraphfuseError(
            f"no static transform from frame '{source}' to frame '{target}' "
            f"(known frames: {', '.join(sorted(self.frames())) or 'none'}); "
            f"give it with --static-tf \"X Y Z YAW PITCH ROLL {target} {source}\"")

    def can_transform(self, target: str, source: str) -> bool:
        try:
            self.lookup(target, source)
            return True
        except GraphfuseError:
            return False


def parse_static_tf(text: str, where: str = "--static-tf") -> tuple[str, str, np.ndarray]:
    """Parse "X Y Z YAW PITCH ROLL PARENT CHILD" (static_transform_publisher's positional order)."""
    parts = text.split()
    if len(parts) != 8:
        raise GraphfuseError(f"{where}: expected 'X Y Z YAW PITCH ROLL PARENT CHILD' (8 fields), found {len(parts)} "
                             f"in '{text}'")
    try:
        x, y, z, yaw, pitch, roll = (float(v) for v in parts[:6])
    except ValueError:
        raise GraphfuseError(f"{where}: the first six fields must be numbers, found '{' '.join(parts[:6])}'") from None
    return parts[6], parts[7], make_transform([x, y, z], rpy_to_matrix(roll, pitch, yaw))


def euler_rate_matrix(roll, pitch, yaw) -> np.ndarray:
    """E with w_world = E @ d(roll, pitch, yaw)/dt for R = Rz(yaw) Ry(pitch) Rx(roll); vectorised (..., 3, 3)."""
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(cp), np.ones_like(cp)
    return np.stack([np.stack([cy * cp, -sy, z], -1), np.stack([sy * cp, cy, z], -1), np.stack([-sp, z, o], -1)], -2)


def body_to_world_pose_covariance(R: np.ndarray, rpy, cov_body: np.ndarray) -> np.ndarray:
    """Convert Pose3 marginal covariances in GTSAM's body tangent space (order rx ry rz tx ty tz;
    T_true = T_est * Exp(xi)) into the EstimateLog's world-frame order (x y z roll pitch yaw).
    Vectorised: R (..., 3, 3), rpy (..., 3), cov_body (..., 6, 6).

    First order: position error in world = R dt_body; rotation error in world = R dr_body; the Euler-angle
    error is E^-1 times the world rotation error (E from euler_rate_matrix)."""
    R, rpy, cov_body = np.asarray(R, float), np.asarray(rpy, float), np.asarray(cov_body, float)
    E = euler_rate_matrix(rpy[..., 0], rpy[..., 1], rpy[..., 2])
    J = np.zeros(cov_body.shape)
    J[..., 0:3, 3:6] = R                           # x y z  <- tx ty tz
    J[..., 3:6, 0:3] = np.linalg.solve(E, R)       # roll pitch yaw <- rx ry rz
    out = J @ cov_body @ np.swapaxes(J, -1, -2)
    return 0.5 * (out + np.swapaxes(out, -1, -2))
