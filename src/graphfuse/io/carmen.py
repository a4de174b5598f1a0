"""CARMEN log reader (FLASER lines): laser ranges with the pose stamped on each scan.

`FLASER num_readings r1 ... rN x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp`
The front laser covers 180 degrees starting at -90 degrees (CARMEN's default for `num_readings` beams over
pi, one beam per pi/num_readings... with 180 beams: 1 degree apart, -90 .. +89 degrees).
Plain or gzip-compressed files; other message types are counted, not parsed.
"""
from __future__ import annotations

import gzip
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from graphfuse.errors import GraphfuseError


@dataclass
class CarmenLaser:
    ranges: np.ndarray          # (N, B) metres
    pose: np.ndarray            # (N, 3) x, y, theta of the robot at the scan (the corrected pose in a corrected log)
    odom: np.ndarray            # (N, 3) odometry pose on the same line
    stamp: np.ndarray           # (N,) ipc timestamp, float seconds
    angle_min: float
    angle_increment: float
    other: dict = field(default_factory=dict)   # message type -> line count of what was not parsed

    def __len__(self):
        return int(self.ranges.shape[0])


def read_carmen(path: str | Path, max_range: float = 50.0) -> CarmenLaser:
    """Read the FLASER lines of a CARMEN log. Ranges at or above `max_range` (no return) become inf."""
    path = Path(path)
    opener = gzip.open if path.suffix == ".gz" else open
    ranges, pose, odom, stamp, other = [], [], [], [], {}
    with opener(path, "rt") as f:
        for lineno, line in enumerate(f, 1):
            tok = line.split()
            if not tok or tok[0].startswith("#"):
                continue
            if tok[0] != "FLASER":
                other[tok[0]] = other.get(tok[0], 0) + 1
                continue
            try:
                n = int(tok[1])
                r = np.array(tok[2:2 + n], float)
                x, y, th, ox, oy, oth, ts = map(float, tok[2 + n:2 + n + 7])
            except (ValueError, IndexError) as e:
                raise GraphfuseError(f"{path}:{lineno}: malformed FLASER line ({e})") from None
            if ranges and r.size != ranges[0].size:
                raise GraphfuseError(f"{path}:{lineno}: FLASER with {r.size} beams after {ranges[0].size}")
            ranges.append(r)
            pose.append((x, y, th))
            odom.append((ox, oy, oth))
            stamp.append(ts)
    if not ranges:
        raise GraphfuseError(f"{path}: no FLASER line")
    R = np.array(ranges)
    R[R >= max_range] = np.inf
    nb = R.shape[1]
    inc = np.pi / nb
    return CarmenLaser(R, np.array(pose), np.array(odom), np.array(stamp), -np.pi / 2, inc, other)
