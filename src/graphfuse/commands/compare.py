"""graphfuse compare LOG.npz [LOG.npz ...] -o PLOT.png: trajectories and end points of several estimates of
one bag (e.g. `graphfuse estimate` outputs on a real recording without ground truth)."""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from graphfuse.errors import GraphfuseError


def add_parser(sub) -> None:
    p = sub.add_parser("compare", help="plot the trajectories and end points of several estimate logs")
    p.add_argument("logs", nargs="+", help="EstimateLog .npz files (written by graphfuse estimate)")
    p.add_argument("-o", "--output", required=True, help="output PNG")
    p.add_argument("--title", default="")
    p.set_defaults(func=run)


def run(args) -> int:
    from graphfuse.atomic import atomic_write_bytes
    from graphfuse.estimate_log import EstimateLog
    from graphfuse.report import fig_end_points

    logs = {}
    for path in args.logs:
        if not Path(path).is_file():
            raise GraphfuseError(f"{path}: no such estimate log")
        try:
            log = EstimateLog.load(path)
        except Exception as e:
            raise GraphfuseError(f"{path}: not an EstimateLog .npz ({type(e).__name__}: {e})") from None
        if len(log.states) == 0:
            raise GraphfuseError(f"{path}: the log has no states")
        name = log.estimator if log.estimator not in logs else f"{log.estimator} ({Path(path).stem})"
        logs[name] = log
    atomic_write_bytes(Path(args.output), fig_end_points(logs, args.title))
    for name, log in logs.items():
        x, y, z = log.states.pose[-1, :3]
        print(f"{name:<24} end point ({x:8.3f}, {y:8.3f}, {z:7.3f}) m after {len(log.states)} states")
    for (a, la), (b, lb) in itertools.combinations(logs.items(), 2):
        d = np.linalg.norm(la.states.pose[-1, :2] - lb.states.pose[-1, :2])
        print(f"end points {a} vs {b}: {d:.3f} m apart in x-y")
    print(f"wrote {args.output}")
    return 0
