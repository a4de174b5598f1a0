"""End-point error: how far the last estimated position is from a target, the pass criterion of a regression
test on a recording without ground truth (robot_localization's test2.bag: the last /odometry/filtered position
within 0.1383 m of the mean of 30 runs)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from graphfuse.estimate_log import StateTable
from graphfuse.metrics.records import _Record


@dataclass
class EndTarget:
    """A target position ([x, y] or [x, y, z], m) and the tolerance of the distance from it (m)."""
    position: tuple[float, ...]
    tolerance_m: float
    frame: str = ""
    what: str = ""


@dataclass
class EndPoint(_Record):
    """The last finite position of a state table against a target. error_m is the 3D distance (the plane's when the
    target has no z); within: error_m <= tolerance_m."""
    t: int | None = None                   # stamp of the last state (ns)
    position: list[float] = field(default_factory=list)     # x y z
    target: list[float] = field(default_factory=list)
    tolerance_m: float = math.nan
    error_m: float = math.nan
    error_xy_m: float = math.nan
    error_z_m: float | None = None          # signed, estimate - target; None without a target z
    within: bool | None = None


def end_point(states: StateTable, target: EndTarget) -> EndPoint | None:
    """None when the table has no finite position."""
    pos = np.asarray(states.pose, float).reshape(-1, 6)[:, :3]
    ok = np.flatnonzero(np.isfinite(pos).all(axis=1))
    if not len(ok):
        return None
    i = int(ok[-1])
    p, tgt = pos[i], np.asarray(target.position, float)
    exy = float(np.linalg.norm(p[:2] - tgt[:2]))
    ez = float(p[2] - tgt[2]) if len(tgt) > 2 else None
    err = math.hypot(exy, ez) if ez is not None else exy
    return EndPoint(int(states.t[i]), p.tolist(), tgt.tolist(), float(target.tolerance_m), err, exy, ez,
                    bool(err <= target.tolerance_m))
