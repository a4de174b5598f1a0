"""Fault injection: each fault is a pure function Recording -> Recording (the input is never modified).

Faults compose (`apply_faults(rec, [f1, f2])` applies them in order) and every one appends its full spec
(kind, resolved topic, parameters, and what it changed) to `metadata["faults"]`, so every later result knows
which fault it came from.

A fault is named the same way everywhere (CLI, scenario and study files) through `parse_fault_spec`:

- a dict: ``{"kind": "time-offset", "topic": "imu", "offset": 0.1}`` (TOML: ``{kind = "dropout", ...}``);
- a string of key=value pairs: ``"dropout topic=imu start=30 end=40"``;
- a string in the CLI's short form: ``"time-offset imu=+0.100"``, ``"dropout imu=30:40"``, ``"imu-sign z"``
  (exactly what follows ``--time-offset``, ``--dropout``, ``--imu-sign`` on the command line).

Topics may be given by name (``/imu/data``) or by role: ``imu`` (the one IMU input topic), ``odom``/``wheel``
(the one wheel Odometry input topic), ``scan``, ``tf``. Times are seconds relative to the bag start
(`Recording.start_ns`, the earliest receive time).

The competing TF publisher (``competing-tf``): a Recording does not keep rosbag2 connections/publishers, so
the second owner of odom -> base_link is made distinguishable by content and timing alone: its transforms
are the wheel odometry pose composed with a small body-frame offset (dx, dy, dyaw), published in their own
TFMessages at their own rate. If the bag has no odom -> base_link on /tf yet, the wheel driver's own stream
(the odometry pose, one transform per odometry message) is added first, so there are two owners. The
checker (graphfuse.contracts.tf_owners) separates owners by tracking which transforms lie on one smooth
trajectory.
"""
from __future__ import annotations

import math
import shlex
from dataclasses import dataclass, field

import numpy as np

from graphfuse.config import ConfigError, F, I, S, validate
from graphfuse.errors import GraphfuseError
from graphfuse.io.messages import IMU, ODOM, SCAN, TF
from graphfuse.recording import Recording, Topic
from graphfuse.topics import resolve_topic
from graphfuse.transforms import quat_from_rpy, quat_to_rpy, wrap_angle

AXES = {"x": 0, "y": 1, "z": 2}
COVARIANCE_FIELDS = ("orientation_covariance", "angular_velocity_covariance", "linear_acceleration_covariance",
                     "pose_covariance", "twist_covariance")


def _topic(rec: Recording, name: str, kind: str, types: tuple[str, ...] | None = None) -> Topic:
    topic = rec.topics[resolve_topic(rec, None, name, where=kind, option=f"topic={name}")]
    if types and topic.msgtype not in types:
        raise GraphfuseError(f"{kind}: topic {topic.name} is {topic.msgtype}; this fault needs {' or '.join(types)}")
    return topic


def _record(rec: Recording, kind: str, effect: dict | None = None, **params) -> Recording:
    """Append the fault's spec (parseable again by parse_fault_spec) and what it changed (`effect`)."""
    rec.metadata.setdefault("faults", []).append({"kind": kind, **params, "effect": effect or {}})
    return rec


def _window_mask(rec: Recording, topic: Topic, start: float, end: float) -> np.ndarray:
    """Rows received in [start, end) seconds after the bag start."""
    t = (topic.recv - rec.start_ns) * 1e-9
    return (t >= start) & (t < end)


# ---------------------------------------------------------------------------------------------------------
# The faults (pure: each works on a copy)
# ---------------------------------------------------------------------------------------------------------
def imu_sign_flip(rec: Recording, axis: str, topic: str = "imu",
                  parts: str = "angular_velocity,linear_acceleration,orientation") -> Recording:
    """Negate one IMU axis, as a driver with a wrong axis sign would: angular velocity and linear acceleration
    components, and (where provided, REP-145) the orientation's angle about that axis (roll/pitch/yaw)."""
    if axis not in AXES:
        raise GraphfuseError(f"imu-sign: axis: expected x, y or z, found '{axis}'")
    out = rec.copy()
    t = _topic(out, topic, "imu-sign", (IMU,))
    k = AXES[axis]
    names = [p.strip() for p in parts.split(",") if p.strip()]
    for p in names:
        if p not in ("angular_velocity", "linear_acceleration", "orientation"):
            raise GraphfuseError(f"imu-sign: parts: expected angular_velocity, linear_acceleration, orientation; "
                                 f"found '{p}'")
    for p in ("angular_velocity", "linear_acceleration"):
        if p in names:
            t.data[p][:, k] *= -1.0
    flipped_orientation = 0
    if "orientation" in names and len(t):
        q = t.data["orientation"]
        provided = (t.data["orientation_covariance"][:, 0, 0] != -1.0) & (np.linalg.norm(q, axis=1) > 0.5)
        if provided.any():
            rpy = quat_to_rpy(q[provided])
            rpy[:, k] *= -1.0
            q[provided] = quat_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2])
            flipped_orientation = int(provided.sum())
    return _record(out, "imu-sign", topic=t.name, axis=axis, parts=",".join(names),
                   effect={"orientation_rows": flipped_orientation})


def time_offset(rec: Recording, topic: str, offset: float) -> Recording:
    """Shift one topic's header stamps by `offset` seconds (receive times unchanged), as a mis-set clock would."""
    out = rec.copy()
    t = _topic(out, topic, "time-offset")
    t.stamp += np.int64(round(offset * 1e9))
    return _record(out, "time-offset", topic=t.name, offset=float(offset))


def dropout(rec: Recording, topic: str, start: float, end: float) -> Recording:
    """Remove every message of one topic received in [start, end) seconds after the bag start."""
    if not end > start:
        raise GraphfuseError(f"dropout: expected end > start, found start={start} end={end}")
    out = rec.copy()
    t = _topic(out, topic, "dropout")
    drop = _window_mask(out, t, start, end)
    out.topics[t.name] = t.select(~drop)
    return _record(out, "dropout", topic=t.name, start=float(start), end=float(end),
                   effect={"removed": int(drop.sum())})


_DEFAULT_OUTLIER_FIELD = {IMU: "angular_velocity", ODOM: "linear", SCAN: "ranges",
                          "geometry_msgs/msg/TwistWithCovarianceStamped": "linear",
                          "geometry_msgs/msg/PoseWithCovarianceStamped": "position"}


def outlier_spikes(rec: Recording, topic: str, rate: float, size: float, seed: int = 0, field: str = "",
                   axis: int = -1) -> Recording:
    """Add spikes of +-`size` (the field's units) to about `rate` messages per second of one topic; each spike
    hits one component (`axis`, or a random one when -1). All randomness from `numpy.random.default_rng(seed)`."""
    if rate <= 0 or size <= 0:
        raise GraphfuseError(f"outliers: expected rate > 0 and size > 0, found rate={rate} size={size}")
    out = rec.copy()
    t = _topic(out, topic, "outliers")
    field = field or _DEFAULT_OUTLIER_FIELD.get(t.msgtype, "")
    if field not in t.data or t.data[field].dtype.kind != "f" or t.data[field].ndim != 2:
        raise GraphfuseError(f"outliers: topic {t.name} ({t.msgtype}) has no vector field '{field}'")
    rng = np.random.default_rng(seed)
    n = len(t)
    duration = max((t.recv[-1] - t.recv[0]) * 1e-9, 1e-9) if n else 1.0
    p = min(1.0, rate * duration / max(n, 1))
    rows = add_spikes(t, field, axis, size, p, rng)
    return _record(out, "outliers", topic=t.name, rate=float(rate), size=float(size), seed=int(seed), field=field,
                   axis=int(axis), effect={"spikes": int(rows.size)})


def add_spikes(t: Topic, field: str, axis: int, size: float, p: float, rng: np.random.Generator) -> np.ndarray:
    """Each row of `t` gets a spike of +-size on one component of `field` (`axis`, or a random one when -1) with
    probability p, in place; the rows hit. Per message (the closed-loop simulator calls it on each interval's
    rows with one generator for the whole run)."""
    n = len(t)
    hit = rng.random(n) < p
    width = t.data[field].shape[1]
    if axis >= width:
        raise GraphfuseError(f"outliers: axis {axis} out of range for {field} ({width} components)")
    cols = rng.integers(0, width, n) if axis < 0 else np.full(n, axis)
    signs = rng.choice([-1.0, 1.0], n)
    rows = np.flatnonzero(hit)
    t.data[field][rows, cols[rows]] += signs[rows] * size
    return rows


def _odom_to_tf_rows(odom: Topic, idx: np.ndarray, dx=0.0, dy=0.0, dyaw=0.0):
    """TF rows (stamp, recv, translation, rotation) of odometry poses composed with a body-frame offset."""
    pos = odom.data["position"][idx].copy()
    rpy = quat_to_rpy(odom.data["orientation"][idx])
    yaw = rpy[:, 2]
    pos[:, 0] += np.cos(yaw) * dx - np.sin(yaw) * dy
    pos[:, 1] += np.sin(yaw) * dx + np.cos(yaw) * dy
    rot = quat_from_rpy(rpy[:, 0], rpy[:, 1], wrap_angle(yaw + dyaw))
    return odom.stamp[idx], odom.recv[idx], pos, rot


def competing_tf(rec: Recording, rate: float = 20.0, dx: float = 0.05, dy: float = 0.0, dyaw: float = 0.02,
                 source: str = "odom", parent: str = "odom", child: str = "base_link",
                 delay: float = 0.003) -> Recording:
    """Add a second publisher of parent -> child on /tf: the `source` odometry pose offset by (dx, dy, dyaw) in
    the body frame, at `rate` Hz, received `delay` s after its stamp, in its own TFMessages (see the module
    docstring for how the checker tells the owners apart)."""
    if rate <= 0:
        raise GraphfuseError(f"competing-tf: expected rate > 0, found {rate}")
    out = rec.copy()
    odom = _topic(out, source, "competing-tf", (ODOM,))
    if len(odom) == 0:
        raise GraphfuseError(f"competing-tf: source {odom.name} has no messages")
    tf = out.topics.get("/tf")
    has_owner = tf is not None and bool(np.any((tf.frame_id == parent) & (tf.data["child_frame_id"] == child)))
    rows = []
    if not has_owner:
        # The wheel driver's own stream: the odometry pose itself, one transform per odometry message.
        rows.append(_odom_to_tf_rows(odom, np.arange(len(odom))))
    # The competitor publishes at its own rate: the newest odometry pose at each of its ticks.
    t0, t1 = int(odom.stamp[0]), int(odom.stamp[-1])
    ticks = np.arange(t0, t1 + 1, int(round(1e9 / rate)), dtype=np.int64)
    idx = np.clip(np.searchsorted(odom.stamp, ticks, side="right") - 1, 0, len(odom) - 1)
    idx = np.unique(idx)
    stamp, _recv, pos, rot = _odom_to_tf_rows(odom, idx, dx, dy, dyaw)
    rows.append((stamp, stamp + np.int64(round(delay * 1e9)), pos, rot))
    out.topics["/tf"] = _merge_tf(tf, rows, parent, child)
    return _record(out, "competing-tf", parent=parent, child=child, source=odom.name, rate=float(rate),
                   dx=float(dx), dy=float(dy), dyaw=float(dyaw), delay=float(delay),
                   effect={"added_driver_stream": not has_owner, "transforms": int(idx.size)})


def _merge_tf(tf: Topic | None, new_rows, parent: str, child: str) -> Topic:
    """A /tf topic with the new transforms added as their own messages, all rows in receive order."""
    stamps, recvs, trans, rots, frames, childs, groups = [], [], [], [], [], [], []
    if tf is not None and len(tf):
        stamps.append(tf.stamp); recvs.append(tf.recv); trans.append(tf.data["translation"])
        rots.append(tf.data["rotation"]); frames.append(tf.frame_id); childs.append(tf.data["child_frame_id"])
        groups.append(tf.data["msg_index"].astype(np.int64))
    next_group = int(groups[0].max()) + 1 if groups else 0
    for stamp, recv, pos, rot in new_rows:
        n = len(stamp)
        stamps.append(stamp); recvs.append(recv); trans.append(pos); rots.append(rot)
        frames.append(np.full(n, parent)); childs.append(np.full(n, child))
        groups.append(next_group + np.arange(n, dtype=np.int64))      # one transform per TFMessage
        next_group += n
    stamp, recv = np.concatenate(stamps), np.concatenate(recvs)
    group = np.concatenate(groups)
    # Messages in receive order; rows of one message stay together; msg_index renumbered 0..M-1.
    order = np.lexsort((np.arange(len(stamp)), group, recv))
    group = group[order]
    new_index = np.cumsum(np.r_[True, group[1:] != group[:-1]]) - 1
    return Topic("/tf", TF, stamp[order], recv[order], np.concatenate(frames).astype(str)[order], {
        "msg_index": new_index.astype(np.int64), "child_frame_id": np.concatenate(childs).astype(str)[order],
        "translation": np.concatenate(trans)[order], "rotation": np.concatenate(rots)[order]})


def wrong_frame_id(rec: Recording, topic: str, frame: str, child: str = "") -> Recording:
    """Replace a topic's header frame_id (and for Odometry/TF, with `child`, its child_frame_id)."""
    if not frame.strip():
        raise GraphfuseError("wrong-frame: frame: expected a frame name, found an empty string")
    out = rec.copy()
    t = _topic(out, topic, "wrong-frame")
    before = sorted(set(t.frame_id.tolist()))
    t.frame_id = np.full(len(t), frame)
    if child:
        if "child_frame_id" not in t.data:
            raise GraphfuseError(f"wrong-frame: topic {t.name} ({t.msgtype}) has no child_frame_id")
        t.data["child_frame_id"] = np.full(len(t), child)
    return _record(out, "wrong-frame", topic=t.name, frame=frame, child=child, effect={"was": before})


def _cov_fields(t: Topic, fields: str, kind: str) -> list[str]:
    have = [f for f in COVARIANCE_FIELDS if f in t.data]
    if fields in ("", "all"):
        if not have:
            raise GraphfuseError(f"{kind}: topic {t.name} ({t.msgtype}) has no covariance")
        return have
    names = [f.strip() if f.strip().endswith("covariance") else f.strip() + "_covariance" for f in fields.split(",")]
    for f in names:
        if f not in have:
            raise GraphfuseError(f"{kind}: topic {t.name} has no {f} (has: {', '.join(have) or 'none'})")
    return names


def covariance_fault(rec: Recording, topic: str, mode: str, fields: str = "all") -> Recording:
    """Zero (mode "zero") or mark as not provided (mode "unknown": REP-145's -1 in [0,0], rest 0) a topic's
    covariances."""
    if mode not in ("zero", "unknown"):
        raise GraphfuseError(f"covariance: mode: expected zero or unknown (-1), found '{mode}'")
    out = rec.copy()
    t = _topic(out, topic, "covariance")
    names = _cov_fields(t, fields, "covariance")
    for f in names:
        t.data[f][...] = 0.0
        if mode == "unknown":
            t.data[f][:, 0, 0] = -1.0
    return _record(out, "covariance", topic=t.name, mode=mode, fields=",".join(names))


def covariance_scale(rec: Recording, topic: str, factor: float, fields: str = "all") -> Recording:
    """Scale a topic's reported covariances by `factor` (e.g. IMU R x10); REP-145 -1 entries are left alone."""
    if not factor > 0:
        raise GraphfuseError(f"covariance-scale: factor: expected > 0, found {factor}")
    out = rec.copy()
    t = _topic(out, topic, "covariance-scale")
    names = _cov_fields(t, fields, "covariance-scale")
    for f in names:
        provided = t.data[f][:, 0, 0] != -1.0
        t.data[f][provided] *= factor
    return _record(out, "covariance-scale", topic=t.name, factor=float(factor), fields=",".join(names))


def wheel_slip(rec: Recording, start: float, end: float, factor: float = 1.5, yaw_rate: float = 0.0,
               topic: str = "odom") -> Recording:
    """A wheel-slip burst in [start, end) s: the wheels report `factor` x the forward speed and an extra yaw
    rate `yaw_rate` (one side slipping); the odometry pose integrates the false increments, so its error
    persists after the burst, as a real wheel odometry's would."""
    if not end > start:
        raise GraphfuseError(f"wheel-slip: expected end > start, found start={start} end={end}")
    if factor < 0:
        raise GraphfuseError(f"wheel-slip: factor: expected >= 0, found {factor}")
    out = rec.copy()
    t = _topic(out, topic, "wheel-slip", (ODOM,))
    rows = np.flatnonzero(_window_mask(out, t, start, end))
    if rows.size:
        pos, q = t.data["position"], t.data["orientation"]
        rpy = quat_to_rpy(q)
        x, y, yaw = pos[:, 0].copy(), pos[:, 1].copy(), rpy[:, 2].copy()
        nx, ny, nyaw = x.copy(), y.copy(), yaw.copy()
        for i in rows:
            if i == 0:
                continue
            # The odometry's own step between rows i-1 and i (in the body frame at i-1), falsified.
            c, s = math.cos(yaw[i - 1]), math.sin(yaw[i - 1])
            dxb = c * (x[i] - x[i - 1]) + s * (y[i] - y[i - 1])
            dyb = -s * (x[i] - x[i - 1]) + c * (y[i] - y[i - 1])
            dt = (t.stamp[i] - t.stamp[i - 1]) * 1e-9
            dth = float(wrap_angle(yaw[i] - yaw[i - 1])) + yaw_rate * dt
            dxb *= factor
            c2, s2 = math.cos(nyaw[i - 1]), math.sin(nyaw[i - 1])
            nx[i] = nx[i - 1] + c2 * dxb - s2 * dyb
            ny[i] = ny[i - 1] + s2 * dxb + c2 * dyb
            nyaw[i] = nyaw[i - 1] + dth
        last = rows[-1]
        # After the burst the true increments resume from the falsified pose: one fixed SE(2) correction.
        after = np.arange(last + 1, len(t))
        dyaw = nyaw[last] - yaw[last]
        c, s = math.cos(dyaw), math.sin(dyaw)
        rx, ry = x[after] - x[last], y[after] - y[last]
        nx[after] = nx[last] + c * rx - s * ry
        ny[after] = ny[last] + s * rx + c * ry
        nyaw[after] = yaw[after] + dyaw
        pos[:, 0], pos[:, 1] = nx, ny
        q[:] = quat_from_rpy(rpy[:, 0], rpy[:, 1], wrap_angle(nyaw))
        t.data["linear"][rows, 0] *= factor
        t.data["angular"][rows, 2] += yaw_rate
    return _record(out, "wheel-slip", topic=t.name, start=float(start), end=float(end), factor=float(factor),
                   yaw_rate=float(yaw_rate), effect={"rows": int(rows.size)})


# ---------------------------------------------------------------------------------------------------------
# Specs: one parser for the CLI, scenario and study files
# ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FaultKind:
    func: object
    schema: dict
    short: object           # short-form parser: str -> dict of parameters
    help: str


def _split_topic(value: str, kind: str, default_topic: str | None = None) -> tuple[str, str]:
    if "=" in value:
        topic, rest = value.split("=", 1)
        return topic.strip(), rest.strip()
    if default_topic is None:
        raise ConfigError(f"{kind}: expected TOPIC=..., found '{value}'")
    return default_topic, value.strip()


def _num(text: str, kind: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ConfigError(f"{kind}: {what}: expected a number, found '{text}'") from None


def _fields(value: str, kind: str, names: tuple[str, ...], required: int) -> dict:
    parts = [p for p in value.split(":")] if value else []
    if not required <= len(parts) <= len(names):
        raise ConfigError(f"{kind}: expected {':'.join(names[:required])}"
                          f"{''.join('[:' + n + ']' for n in names[required:])}, found '{value}'")
    return {n: _num(p, kind, n) for n, p in zip(names, parts)}


def _short_imu_sign(v):
    topic, axis = _split_topic(v, "imu-sign", "imu")
    return {"topic": topic, "axis": axis}


def _short_offset(v):
    topic, rest = _split_topic(v, "time-offset")
    return {"topic": topic, "offset": _num(rest, "time-offset", "offset")}


def _short_window(kind, extra=()):
    def parse(v):
        topic, rest = _split_topic(v, kind, "odom" if kind == "wheel-slip" else None)
        return {"topic": topic, **_fields(rest, kind, ("start", "end") + extra, 2)}
    return parse


def _short_outliers(v):
    topic, rest = _split_topic(v, "outliers")
    d = _fields(rest, "outliers", ("rate", "size", "seed"), 2)
    if "seed" in d:
        if d["seed"] != int(d["seed"]):
            raise ConfigError(f"outliers: seed: expected an integer, found {d['seed']}")
        d["seed"] = int(d["seed"])
    return {"topic": topic, **d}


def _short_competing(v):
    return _fields(v.strip(), "competing-tf", ("rate", "dx", "dyaw"), 0)


def _short_frame(v):
    topic, rest = _split_topic(v, "wrong-frame")
    frame, _, child = rest.partition(":")
    return {"topic": topic, "frame": frame, **({"child": child} if child else {})}


def _short_covariance(v):
    topic, rest = _split_topic(v, "covariance")
    mode, _, fields = rest.partition(":")
    mode = {"-1": "unknown", "0": "zero"}.get(mode, mode)
    return {"topic": topic, "mode": mode, **({"fields": fields} if fields else {})}


def _short_scale(v):
    topic, rest = _split_topic(v, "covariance-scale", "imu")
    factor, _, fields = rest.partition(":")
    return {"topic": topic, "factor": _num(factor, "covariance-scale", "factor"),
            **({"fields": fields} if fields else {})}


FAULTS: dict[str, FaultKind] = {
    "imu-sign": FaultKind(imu_sign_flip, {"topic": S("imu"), "axis": S(choices=("x", "y", "z")),
                                          "parts": S("angular_velocity,linear_acceleration,orientation")},
                          _short_imu_sign, "[TOPIC=]AXIS: negate one IMU axis, e.g. z"),
    "time-offset": FaultKind(time_offset, {"topic": S(), "offset": F(min=-3600.0, max=3600.0)}, _short_offset,
                             "TOPIC=SECONDS: shift header stamps, e.g. imu=+0.100"),
    "dropout": FaultKind(dropout, {"topic": S(), "start": F(min=0.0), "end": F(min=0.0)}, _short_window("dropout"),
                         "TOPIC=START:END: drop messages in a window (s from bag start), e.g. imu=30:40"),
    "outliers": FaultKind(outlier_spikes, {"topic": S(), "rate": F(min=1e-9), "size": F(min=1e-12),
                                           "seed": I(0, min=0), "field": S(""), "axis": I(-1, min=-1, max=1000)},
                          _short_outliers, "TOPIC=RATE:SIZE[:SEED]: spikes per second of a size, e.g. imu=2:1.0:7"),
    "competing-tf": FaultKind(competing_tf, {"rate": F(20.0, min=1e-3, max=10000.0), "dx": F(0.05), "dy": F(0.0),
                                             "dyaw": F(0.02), "source": S("odom"), "parent": S("odom"),
                                             "child": S("base_link"), "delay": F(0.003, min=0.0, max=10.0)},
                              _short_competing, "[RATE[:DX[:DYAW]]]: a second odom->base_link owner on /tf"),
    "wrong-frame": FaultKind(wrong_frame_id, {"topic": S(), "frame": S(), "child": S("")}, _short_frame,
                             "TOPIC=FRAME[:CHILD]: set frame_id (and child_frame_id), e.g. imu=imu_lnk"),
    "covariance": FaultKind(covariance_fault, {"topic": S(), "mode": S(choices=("zero", "unknown")),
                                               "fields": S("all")}, _short_covariance,
                            "TOPIC=zero|-1[:FIELDS]: zeroed or REP-145 'not provided' covariances"),
    "covariance-scale": FaultKind(covariance_scale, {"topic": S("imu"), "factor": F(min=1e-12), "fields": S("all")},
                                  _short_scale, "[TOPIC=]FACTOR[:FIELDS]: scale reported covariances, e.g. imu=10"),
    "wheel-slip": FaultKind(wheel_slip, {"topic": S("odom"), "start": F(min=0.0), "end": F(min=0.0),
                                         "factor": F(1.5, min=0.0, max=100.0), "yaw_rate": F(0.0, min=-50.0, max=50.0)},
                            _short_window("wheel-slip", ("factor", "yaw_rate")),
                            "[TOPIC=]START:END[:FACTOR[:YAW_RATE]]: wheels over-report speed in a window"),
}


@dataclass
class Fault:
    """One fault with validated parameters; `apply` is pure and records the fault in the metadata."""
    kind: str
    params: dict = field(default_factory=dict)

    def apply(self, rec: Recording) -> Recording:
        return FAULTS[self.kind].func(rec, **self.params)

    def spec(self) -> dict:
        return {"kind": self.kind, **self.params}

    def __str__(self) -> str:
        return " ".join([self.kind] + [f"{k}={shlex.quote(str(v))}" for k, v in self.params.items()])


def parse_fault_spec(spec, where: str = "fault", seed: int | None = None) -> Fault:
    """A Fault from a dict ({"kind": ..., params}), a "kind key=value ..." string or a "kind SHORT" string.
    `seed` is the default for a random fault (outliers) whose spec does not name its own."""
    if isinstance(spec, Fault):
        return spec
    if isinstance(spec, str):
        words = shlex.split(spec)
        if not words:
            raise ConfigError(f"{where}: empty fault spec; kinds: {', '.join(FAULTS)}")
        kind, rest = words[0], words[1:]
        _known(kind, where)
        schema = FAULTS[kind].schema
        # key=value words for the kind's parameters; whatever else is there is the short form.
        named = [w for w in rest if "=" in w and w.split("=", 1)[0] in schema]
        short = [w for w in rest if w not in named]
        doc = {}
        if short or not named:
            try:
                doc = FAULTS[kind].short(" ".join(short))
            except ConfigError as e:
                raise ConfigError(f"{where}: {e}") from None
        doc.update({k: _typed(v, schema[k]) for k, v in (w.split("=", 1) for w in named)})
        spec = {"kind": kind, **doc}
    if not isinstance(spec, dict):
        raise ConfigError(f"{where}: expected a fault table or string, found {type(spec).__name__} {spec!r}")
    if "kind" not in spec:
        raise ConfigError(f"{where}: kind: required key is missing (kinds: {', '.join(FAULTS)})")
    kind = spec["kind"]
    _known(kind, where)
    # "effect" is what applying recorded in metadata["faults"]: ignored, so recorded specs parse again.
    doc = {k: v for k, v in spec.items() if k not in ("kind", "effect")}
    if seed is not None and "seed" in FAULTS[kind].schema and "seed" not in doc:
        doc["seed"] = int(seed)
    params = validate(doc, FAULTS[kind].schema, f"{where}: {kind}")
    if kind in ("dropout", "wheel-slip") and not params["end"] > params["start"]:
        raise ConfigError(f"{where}: {kind}: end: expected > start ({params['start']}), found {params['end']}")
    return Fault(kind, params)


def parse_fault_option(kind: str, value: str, seed: int | None = None) -> Fault:
    """The CLI's --KIND VALUE (short form), e.g. ("dropout", "imu=30:40")."""
    return parse_fault_spec(f"{kind} {shlex.quote(value)}" if value else kind, where=f"--{kind}", seed=seed)


def _known(kind, where):
    if kind not in FAULTS:
        raise ConfigError(f"{where}: unknown fault kind '{kind}' (kinds: {', '.join(FAULTS)})")


def _typed(text: str, f):
    if f.kind == "float":
        try:
            return float(text)
        except ValueError:
            return text          # validate() names the key and what it found
    if f.kind == "int":
        try:
            return int(text)
        except ValueError:
            return text
    if f.kind == "bool":
        return {"true": True, "false": False}.get(text.lower(), text)
    return text


def apply_faults(rec: Recording, faults, seed: int | None = None, where: str = "faults") -> Recording:
    """Apply faults (Fault objects, dicts or strings) in order; `seed` seeds random faults that name none
    (the k-th fault gets seed + k, so two outlier faults do not repeat each other's draws)."""
    for k, f in enumerate(faults):
        rec = parse_fault_spec(f, where=f"{where}[{k}]", seed=None if seed is None else int(seed) + k).apply(rec)
    return rec

