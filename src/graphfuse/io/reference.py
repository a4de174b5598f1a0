"""A reference trajectory for scoring an estimate, from a user's own file: a TUM file, or a pose topic of a bag
(nav_msgs/Odometry, geometry_msgs/PoseWithCovarianceStamped). Errors name the file (and line or topic)."""
from __future__ import annotations

import os

import numpy as np

from graphfuse.errors import GraphfuseError
from graphfuse.metrics import Truth
from graphfuse.metrics.truth import _sorted_unique
from graphfuse.recording import Recording
from graphfuse.transforms import quat_to_rpy

POSE_COLUMNS = ("position", "orientation")


def _truth(t, position, orientation, twist, frame: str) -> Truth:
    idx, _ = _sorted_unique(np.asarray(t, np.int64))
    pose = np.hstack([np.asarray(position, float), quat_to_rpy(np.asarray(orientation, float)).reshape(-1, 3)])
    return Truth(np.asarray(t, np.int64)[idx], pose[idx], np.asarray(twist, float)[idx], frame)


def truth_from_tum(path: str | os.PathLike, frame: str = "") -> Truth:
    """A TUM file as truth: poses only (no twist, no covariance, no biases)."""
    from graphfuse.io.tum import read_tum

    try:
        tum = read_tum(path)
    except FileNotFoundError:
        raise GraphfuseError(f"{path}: no such TUM file") from None
    except UnicodeDecodeError:
        raise GraphfuseError(f"{path}: not a TUM text file (not UTF-8 text)") from None
    if len(tum) == 0:
        raise GraphfuseError(f"{path}: no poses (expected lines 'timestamp tx ty tz qx qy qz qw')")
    return _truth(tum.t, tum.position, tum.orientation, np.full((len(tum), 6), np.nan), frame)


def pose_topics(rec: Recording) -> list[str]:
    return sorted(n for n, t in rec.topics.items() if all(c in t.data for c in POSE_COLUMNS) and n != "/tf_static")


def truth_from_topic(rec: Recording, topic: str, where: str = "") -> Truth:
    """A pose topic of a recording as truth (Odometry: with its twist, for the turn lag)."""
    where = where or str(rec.metadata.get("source", "the bag"))
    if topic not in rec.topics:
        raise GraphfuseError(f"{where}: no topic '{topic}' (topics with poses: {', '.join(pose_topics(rec)) or 'none'})")
    t = rec.topics[topic]
    if not all(c in t.data for c in POSE_COLUMNS) or topic == "/tf":
        raise GraphfuseError(f"{where}: topic '{topic}' ({t.msgtype}) carries no pose; expected nav_msgs/Odometry or "
                             f"geometry_msgs/PoseWithCovarianceStamped (topics with poses: "
                             f"{', '.join(pose_topics(rec)) or 'none'})")
    if len(t) == 0:
        raise GraphfuseError(f"{where}: topic '{topic}' has no messages")
    pos, q = np.asarray(t["position"], float), np.asarray(t["orientation"], float)
    bad = ~(np.isfinite(pos).all(axis=1) & np.isfinite(q).all(axis=1) & (np.linalg.norm(q, axis=1) > 1e-6))
    if bad.any():
        keep = ~bad
        if not keep.any():
            raise GraphfuseError(f"{where}: topic '{topic}': no message with a finite pose and a rotation quaternion")
        t = t.select(keep)
        pos, q = pos[keep], q[keep]
    twist = np.hstack([t["linear"], t["angular"]]) if "linear" in t.data and "angular" in t.data else \
        np.full((len(t), 6), np.nan)
    return _truth(t.stamp, pos, q, twist, str(t.frame_id[0]))
