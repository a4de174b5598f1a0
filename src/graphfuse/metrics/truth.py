"""Ground truth as arrays: pose, twist and the optional IMU biases, from the /ground_truth/ topics."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from graphfuse.metrics.options import EvaluationOptions
from graphfuse.recording import Recording, Topic
from graphfuse.transforms import quat_to_rpy


@dataclass
class Truth:
    t: np.ndarray            # (N,) int64 ns
    pose: np.ndarray         # (N,6) x y z roll pitch yaw in `frame`
    twist: np.ndarray        # (N,6) base_link
    frame: str = ""
    gyro_bias_t: np.ndarray | None = None     # (M,) ns
    gyro_bias: np.ndarray | None = None       # (M,3) imu_link
    accel_bias_t: np.ndarray | None = None
    accel_bias: np.ndarray | None = None


def _sorted_unique(t: np.ndarray) -> tuple[np.ndarray, int]:
    """Indices that sort t and keep the last row of equal stamps; and how many duplicates were dropped."""
    order = np.argsort(t, kind="stable")
    ts = t[order]
    keep = np.ones(len(ts), bool)
    keep[:-1] = ts[1:] != ts[:-1]
    return order[keep], int((~keep).sum())


def truth_from_recording(truth: Recording, options: EvaluationOptions | None = None) -> Truth:
    """Ground truth from /ground_truth/odom (nav_msgs/Odometry) and the optional bias topics."""
    o = options or EvaluationOptions()
    odom: Topic = truth[o.odom_topic]
    idx, _ = _sorted_unique(odom.stamp)
    pose = np.hstack([odom["position"], quat_to_rpy(odom["orientation"]).reshape(-1, 3)])[idx]
    twist = np.hstack([odom["linear"], odom["angular"]])[idx] if "linear" in odom.data else \
        np.full((len(idx), 6), np.nan)
    out = Truth(odom.stamp[idx], pose, twist, str(odom.frame_id[0]) if len(odom) else "")
    for name, attr in ((o.gyro_bias_topic, "gyro_bias"), (o.accel_bias_topic, "accel_bias")):
        if name in truth and len(truth[name]):
            tb = truth[name]
            j, _ = _sorted_unique(tb.stamp)
            setattr(out, attr + "_t", tb.stamp[j])
            setattr(out, attr, np.asarray(tb["vector"], float)[j])
    return out
