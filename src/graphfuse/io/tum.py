"""TUM trajectory files: one pose per line, `timestamp tx ty tz qx qy qz qw` (seconds, metres, unit quaternion
[x y z w]), single-space separated, `#` comments. This is the format evo, rpg_trajectory_evaluation and the TUM
RGB-D tools read.

Writing is atomic (graphfuse.atomic): an interrupted export never leaves a half-written file. Timestamps are
written with 9 decimals from the int64 nanoseconds, and read back exactly (string arithmetic, not float).
"""
from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from graphfuse.atomic import atomic_write_text
from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import StateTable
from graphfuse.recording import Topic
from graphfuse.transforms import quat_from_rpy, quat_to_rpy

HEADER = "# timestamp tx ty tz qx qy qz qw"


@dataclass
class TumTrajectory:
    t: np.ndarray            # (N,) int64 ns
    position: np.ndarray     # (N,3)
    orientation: np.ndarray  # (N,4) [x y z w]

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def pose(self) -> np.ndarray:
        """(N,6) x y z roll pitch yaw, the EstimateLog pose layout."""
        return np.hstack([self.position, quat_to_rpy(self.orientation).reshape(-1, 3)])


def _stamp_text(t_ns: int) -> str:
    sign = "-" if t_ns < 0 else ""
    s, ns = divmod(abs(int(t_ns)), 1_000_000_000)
    return f"{sign}{s}.{ns:09d}"


def _parse_stamp(text: str) -> int:
    """Seconds text -> int64 ns without float rounding ('12.5' -> 12_500_000_000); exponents fall back to float."""
    if "e" in text.lower():
        return int(round(float(text) * 1e9))
    neg = text.startswith("-")
    whole, _, frac = text.lstrip("+-").partition(".")
    ns = int(whole or 0) * 1_000_000_000 + int((frac + "000000000")[:9] or 0)
    return -ns if neg else ns


def _fixed(v: float, decimals: int) -> str:
    text = f"{v:.{decimals}f}".rstrip("0").rstrip(".")
    return "0" if text in ("", "-0") else text


def tum_text(t_ns, position, orientation, decimals: tuple[int, int] | None = None) -> str:
    """The TUM text; `decimals` = (position, quaternion) rounds to that many decimals (trailing zeros dropped)
    for files kept in bulk, e.g. (6, 9): 1 um and 1e-9; without it, floats round-trip exactly."""
    t_ns = np.asarray(t_ns, np.int64)
    position = np.asarray(position, float).reshape(-1, 3)
    orientation = np.asarray(orientation, float).reshape(-1, 4)
    if not (len(t_ns) == len(position) == len(orientation)):
        raise GraphfuseError(f"TUM export: {len(t_ns)} stamps, {len(position)} positions and "
                             f"{len(orientation)} orientations; expected equal counts")
    out = io.StringIO()
    out.write(HEADER + "\n")
    for t, p, q in zip(t_ns, position, orientation):
        # repr-precision floats: a reader gets back the same doubles.
        if decimals is None:
            out.write(" ".join([_stamp_text(t), *(repr(float(v)) for v in p), *(repr(float(v)) for v in q)]) + "\n")
        else:
            stamp = _stamp_text(t).rstrip("0").rstrip(".")      # still exact: the dropped digits are zeros
            out.write(" ".join([stamp, *(_fixed(float(v), decimals[0]) for v in p),
                                *(_fixed(float(v), decimals[1]) for v in q)]) + "\n")
    return out.getvalue()


def write_tum(path: str | os.PathLike, t_ns, position, orientation, decimals: tuple[int, int] | None = None) -> None:
    atomic_write_text(Path(path), tum_text(t_ns, position, orientation, decimals))


def write_states_tum(path: str | os.PathLike, states: StateTable, decimals: tuple[int, int] | None = None) -> None:
    """Export an EstimateLog state table (x y z roll pitch yaw) as a TUM trajectory. A non-finite pose is never
    written (the estimator's diagnostics say why it has one)."""
    pose = np.asarray(states.pose, float).reshape(-1, 6)
    ok = np.isfinite(pose).all(axis=1)
    pose = pose[ok]
    q = quat_from_rpy(pose[:, 3], pose[:, 4], pose[:, 5]).reshape(-1, 4)
    write_tum(path, np.asarray(states.t)[ok], pose[:, :3], q, decimals)


def write_odometry_tum(path: str | os.PathLike, topic: Topic, decimals: tuple[int, int] | None = None) -> None:
    """Export a nav_msgs/Odometry topic (e.g. /ground_truth/odom) as a TUM trajectory (header stamps)."""
    write_tum(path, topic.stamp, topic["position"], topic["orientation"], decimals)


def read_tum(path: str | os.PathLike) -> TumTrajectory:
    t, pos, quat = [], [], []
    with open(path, encoding="utf-8") as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            parts = line.split()
            if len(parts) != 8:
                raise GraphfuseError(f"{path}:{lineno}: expected 8 fields 'timestamp tx ty tz qx qy qz qw', "
                                     f"found {len(parts)}")
            try:
                t.append(_parse_stamp(parts[0]))
                vals = [float(v) for v in parts[1:]]
            except ValueError:
                raise GraphfuseError(f"{path}:{lineno}: fields must be numbers, found '{line}'") from None
            if not all(np.isfinite(vals)):
                raise GraphfuseError(f"{path}:{lineno}: fields must be finite numbers, found '{line}'")
            if float(np.linalg.norm(vals[3:])) < 1e-6:
                raise GraphfuseError(f"{path}:{lineno}: quaternion qx qy qz qw is zero, not a rotation")
            pos.append(vals[:3])
            quat.append(vals[3:])
    return TumTrajectory(np.array(t, np.int64), np.array(pos, float).reshape(-1, 3),
                         np.array(quat, float).reshape(-1, 4))
