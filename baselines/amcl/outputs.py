"""AMCL's extra output-bag topics, built from its EstimateLog (called by graphfuse.io.estimate_bag through the
log's meta["bag_topics"] hook):

- /amcl_pose (geometry_msgs/PoseWithCovarianceStamped): the pose after each filter update (nav2 publishes it
  only then), covariance = the log's pose_cov (x, y, yaw block of the heaviest cluster, z roll pitch 1e6);
- /particle_cloud (geometry_msgs/PoseArray): the logged cloud snapshots (a systematic subsample of
  cloud_snapshot_size particles every cloud_snapshot_period s; nav2 publishes every particle each update,
  nav2_msgs/ParticleCloud with weights, which the ROS 2 Humble typestore graphfuse writes with lacks);
- /tf: map -> odom at every logged state (AMCL owns map -> odom, not odom -> base_link).
"""
from __future__ import annotations

import numpy as np

from graphfuse.estimate_log import EstimateLog
from graphfuse.io.messages import POSE_ARRAY, POSE_COV, TF
from graphfuse.recording import Topic
from graphfuse.transforms import quat_from_rpy


def _strs(n: int, s: str) -> np.ndarray:
    return np.array([s] * n, dtype=str) if n else np.zeros(0, dtype=str)


def bag_topics(log: EstimateLog) -> dict[str, Topic]:
    meta = log.meta
    st = log.states
    frames = meta.get("frames", {})
    gframe, oframe = frames.get("global", log.frame), frames.get("odom", "odom")
    out: dict[str, Topic] = {}
    upd = np.flatnonzero(np.array(meta.get("series", {}).get("updated", []), bool))
    if len(upd):
        pose = st.pose[upd]
        q = quat_from_rpy(pose[:, 3], pose[:, 4], pose[:, 5]).reshape(-1, 4)
        out["/amcl_pose"] = Topic("/amcl_pose", POSE_COV, st.t[upd].copy(), st.t[upd].copy(),
                                  _strs(len(upd), gframe), {"position": pose[:, :3].copy(), "orientation": q,
                                                            "pose_covariance": st.pose_cov[upd].copy()})
    cloud = meta.get("particle_cloud") or {}
    if cloud.get("t"):
        t = np.array(cloud["t"], np.int64)
        n = np.array([len(p) for p in cloud["poses"]], np.int64)
        P = int(n.max())
        arr = np.full((len(t), P, 3), np.nan)
        for k, poses in enumerate(cloud["poses"]):
            arr[k, : len(poses)] = poses
        z = np.zeros(arr.shape[:2])
        quat = quat_from_rpy(z, z, np.nan_to_num(arr[:, :, 2]))
        pos = np.concatenate([arr[:, :, :2], z[:, :, None]], axis=2)
        out["/particle_cloud"] = Topic("/particle_cloud", POSE_ARRAY, t, t.copy(), _strs(len(t), gframe),
                                       {"n_poses": n, "position": pos, "orientation": quat})
    mo = np.array(meta.get("map_to_odom") or [], float).reshape(-1, 3)
    if len(mo) == len(st):
        z = np.zeros(len(mo))
        out["/tf"] = Topic("/tf", TF, st.t.copy(), st.t.copy(), _strs(len(mo), gframe), {
            "msg_index": np.arange(len(mo), dtype=np.int64), "child_frame_id": _strs(len(mo), oframe),
            "translation": np.stack([mo[:, 0], mo[:, 1], z], axis=1), "rotation": quat_from_rpy(z, z, mo[:, 2])})
    return out
