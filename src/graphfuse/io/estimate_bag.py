"""An EstimateLog as a bag a ROS user can open: /odometry/filtered, /tf (world -> base_link), /diagnostics, and
for a smoother /odometry/smoothed (its final smoothed trajectory).
(An estimator may add or replace topics through log.meta["bag_topics"]; see _hook_topics.)

Estimator-agnostic (the EKF and the smoother share it). /odometry/filtered is nav_msgs/Odometry with the pose
and its covariance in the log's world frame and the twist in base_link; /tf carries the one world -> base_link
transform per state (this output is its only owner); /diagnostics has one DiagnosticArray per diagnostic row.
/odometry/smoothed has the same layout; the smoother knows it only at the end, so every message is received at the
last online stamp (header stamps are the keyframe times): a replay shows it when the run ends, as it happened.
"""
from __future__ import annotations

from dataclasses import fields
from pathlib import Path

import numpy as np

from graphfuse.estimate_log import EstimateLog, StateTable
from graphfuse.io.messages import DIAG, ODOM, TF
from graphfuse.recording import Recording, Topic
from graphfuse.transforms import quat_from_rpy


def _strs(n: int, s: str) -> np.ndarray:
    return np.array([s] * n, dtype=str) if n else np.zeros(0, dtype=str)


def _finite_states(st: StateTable) -> StateTable:
    finite = np.isfinite(st.pose).all(axis=1)
    if finite.all():
        return st
    return StateTable(*(getattr(st, f.name)[finite] for f in fields(StateTable)))   # never written: non-finite


def odometry_topic(name: str, st: StateTable, frame: str, base_frame: str, recv_ns: int | None = None) -> Topic:
    """nav_msgs/Odometry rows of a state table: pose and covariance in `frame`, twist in `base_frame`; received at
    the header stamps, or all at `recv_ns`."""
    n = len(st)
    q = quat_from_rpy(st.pose[:, 3], st.pose[:, 4], st.pose[:, 5]).reshape(n, 4)
    twist = np.nan_to_num(st.twist, nan=0.0)
    # REP-145: a twist the estimator does not estimate is "not provided" (-1 in the first element).
    twist_cov = st.twist_cov.copy()
    missing = ~np.isfinite(twist_cov).all(axis=(1, 2))
    twist_cov[missing] = 0.0
    twist_cov[missing, 0, 0] = -1.0
    recv = st.t.copy() if recv_ns is None else np.full(n, int(recv_ns), np.int64)
    return Topic(name, ODOM, st.t.copy(), recv, _strs(n, frame), {
        "child_frame_id": _strs(n, base_frame), "position": st.pose[:, :3].copy(), "orientation": q,
        "pose_covariance": st.pose_cov.copy(), "linear": twist[:, :3].copy(), "angular": twist[:, 3:].copy(),
        "twist_covariance": twist_cov})


def estimate_log_to_recording(log: EstimateLog) -> Recording:
    st = _finite_states(log.states)
    n = len(st)
    odom = odometry_topic("/odometry/filtered", st, log.frame, log.base_frame)
    q = odom["orientation"]
    tf = Topic("/tf", TF, st.t.copy(), st.t.copy(), _strs(n, log.frame), {
        "msg_index": np.arange(n, dtype=np.int64), "child_frame_id": _strs(n, log.base_frame),
        "translation": st.pose[:, :3].copy(), "rotation": q.copy()})
    d = log.diagnostics
    m = len(d)
    diag = Topic("/diagnostics", DIAG, d.t.copy(), d.t.copy(), _strs(m, ""), {
        "msg_index": np.arange(m, dtype=np.int64), "level": d.level.astype(np.int64),
        "name": np.array([f"{log.estimator}: {s}" for s in d.source], dtype=str) if m else np.zeros(0, str),
        "message": d.message.astype(str)})
    topics = {"/odometry/filtered": odom, "/tf": tf}
    if log.smoothed is not None and len(log.smoothed) and n:
        sm = _finite_states(log.smoothed)
        end = max(int(st.t[-1]), int(sm.t[-1]) if len(sm) else 0)
        topics["/odometry/smoothed"] = odometry_topic("/odometry/smoothed", sm, log.frame, log.base_frame, end)
    if m:
        topics["/diagnostics"] = diag
    topics.update(_hook_topics(log))
    return Recording(topics, {"estimator": log.estimator, "frame": log.frame, "base_frame": log.base_frame})


def _hook_topics(log: EstimateLog) -> dict[str, Topic]:
    """Estimator-specific topics: log.meta["bag_topics"] = "module:function" names a function(log) ->
    {name: Topic}; its topics are added, and replace same-named ones (e.g. AMCL's /tf carries map -> odom)."""
    spec = log.meta.get("bag_topics") if isinstance(log.meta, dict) else None
    if not spec:
        return {}
    import importlib

    from graphfuse.errors import GraphfuseError
    mod, _, fn = str(spec).partition(":")
    try:
        func = getattr(importlib.import_module(mod), fn)
    except (ImportError, AttributeError) as e:
        raise GraphfuseError(f"{log.estimator}: output-bag hook '{spec}' cannot be loaded: {e}") from None
    return dict(func(log))


def write_estimate_bag(log: EstimateLog, path: str | Path, inputs: Recording | None = None,
                       single_file: bool = False) -> Path:
    """Write the estimate bag (atomically): a rosbag2 folder, or one MCAP file with `single_file`. With `inputs`,
    its /tf_static is copied so the output stands alone."""
    from graphfuse.io.bag import write_bag

    rec = estimate_log_to_recording(log)
    if inputs is not None:
        if "/tf_static" in inputs:
            rec.topics["/tf_static"] = inputs["/tf_static"].copy()
        if inputs.metadata:
            rec.metadata["inputs"] = {k: v for k, v in inputs.metadata.items()}
    return write_bag(rec, path, single_file=single_file)
