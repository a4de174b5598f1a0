"""Rules on robot_localization parameters against the bag (only with --config): what each sensor reads and
fuses, the same evidence fused twice, and what the fused variables' covariances say."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from graphfuse.contracts.limits import scientific
from graphfuse.contracts.rule import rule
from graphfuse.io.messages import IMU, ODOM, POSE_COV, TWIST_COV
from graphfuse.io.rl_params import KIND_VARIABLES, STATE_NAMES

if TYPE_CHECKING:
    from graphfuse.contracts.checker import _Context

# What each robot_localization sensor kind reads from its message type.
KIND_TYPES = {"odom": ODOM, "imu": IMU, "pose": POSE_COV, "twist": TWIST_COV}
# Pose variables and the velocity each is the integral of (for duplicated-evidence checks).
POSE_RATE_PAIRS = (("x", "vx"), ("y", "vy"), ("z", "vz"), ("roll", "vroll"), ("pitch", "vpitch"), ("yaw", "vyaw"))
# Which covariance (and index in it) carries each state variable, per message type.
_COV_OF = {
    ODOM: {"x": ("pose_covariance", 0), "y": ("pose_covariance", 1), "z": ("pose_covariance", 2),
           "roll": ("pose_covariance", 3), "pitch": ("pose_covariance", 4), "yaw": ("pose_covariance", 5),
           "vx": ("twist_covariance", 0), "vy": ("twist_covariance", 1), "vz": ("twist_covariance", 2),
           "vroll": ("twist_covariance", 3), "vpitch": ("twist_covariance", 4), "vyaw": ("twist_covariance", 5)},
    IMU: {"roll": ("orientation_covariance", 0), "pitch": ("orientation_covariance", 1),
          "yaw": ("orientation_covariance", 2), "vroll": ("angular_velocity_covariance", 0),
          "vpitch": ("angular_velocity_covariance", 1), "vyaw": ("angular_velocity_covariance", 2),
          "ax": ("linear_acceleration_covariance", 0), "ay": ("linear_acceleration_covariance", 1),
          "az": ("linear_acceleration_covariance", 2)},
}
_COV_OF[POSE_COV] = {k: v for k, v in _COV_OF[ODOM].items() if v[0] == "pose_covariance"}
_COV_OF[TWIST_COV] = {k: v for k, v in _COV_OF[ODOM].items() if v[0] == "twist_covariance"}
# Variables two_d_mode leaves out of the filter.
_NOT_IN_2D = ("z", "roll", "pitch", "vz", "vroll", "vpitch", "az")


def _where(ctx: _Context) -> str:
    return str(getattr(ctx.rl, "path", "config"))


def _sensors(ctx: _Context) -> list:
    return list(getattr(ctx.rl, "sensors", []) or [])


def _fusing(ctx: _Context):
    """(sensor, its topic when present with the right type, the variables it fuses) for every sensor that fuses
    something its message carries."""
    for s in _sensors(ctx):
        if any(s.config) and s.fused:
            topic = ctx.inputs.get(s.topic)
            yield s, (topic if topic is not None and topic.msgtype == KIND_TYPES[s.kind] else None), list(s.fused)


@rule("config-sensors", ("config-warning", "config-no-sensors", "config-topic-missing", "config-topic-type",
                         "config-all-false", "config-unmeasurable", "config-gravity"),
      "each configured sensor: its topic in the bag with the message type its kind reads, a config that fuses "
      "something its message can measure, gravity removed when accelerations are fused; the loader's warnings",
      needs_config=True)
def check_config_sensors(ctx: _Context) -> None:
    rep, where = ctx.report, _where(ctx)
    for w in getattr(ctx.rl, "warnings", []) or []:
        # These two the config-duplicated and config-unmeasurable findings report per sensor, variables named.
        if "duplicated evidence" in str(w) or "message does not carry" in str(w):
            continue
        rep.add("warn", "", "config-warning", str(w))
    sensors = _sensors(ctx)
    if not sensors:
        rep.add("error", "", "config-no-sensors", f"{where}: no sensors (odom0, imu0, ...) configured")
    for s in sensors:
        label = f"{s.name} ({s.topic})"
        topic = ctx.inputs.get(s.topic)
        if topic is None:
            rep.add("error", s.topic, "config-topic-missing", f"{where}: {s.name} reads {s.topic}, which is not in the "
                    f"bag", sensor=s.name)
        elif topic.msgtype != KIND_TYPES[s.kind]:
            rep.add("error", s.topic, "config-topic-type", f"{where}: {s.name} expects {KIND_TYPES[s.kind]} but "
                    f"{s.topic} is {topic.msgtype}", sensor=s.name)
        if not any(s.config):
            rep.add("warn", s.topic, "config-all-false", f"{where}: {s.name}_config is all false: {label} is never "
                    f"fused", sensor=s.name)
            continue
        cannot = [STATE_NAMES[j] for j in range(len(STATE_NAMES)) if s.config[j] and j not in KIND_VARIABLES[s.kind]]
        if cannot:
            rep.add("warn", s.topic, "config-unmeasurable", f"{where}: {s.name}_config sets {', '.join(cannot)} but a "
                    f"{s.kind} message cannot measure {'it' if len(cannot) == 1 else 'them'}", sensor=s.name,
                    variables=cannot)
        if not s.fused:
            rep.add("warn", s.topic, "config-all-false", f"{where}: {s.name}_config fuses nothing a {s.kind} message "
                    f"carries", sensor=s.name)
            continue
        if s.kind == "imu" and any(v in s.fused for v in ("ax", "ay", "az")) \
                and not s.remove_gravitational_acceleration:
            rep.add("warn", s.topic, "config-gravity", f"{where}: {s.name} fuses linear acceleration without "
                    f"{s.name}_remove_gravitational_acceleration: gravity is read as acceleration", sensor=s.name)


@rule("config-duplicated", ("config-duplicated",),
      "the same evidence fused twice: a wheel odometry's pose with the velocities it integrates, or one topic "
      "read by several sensors fusing the same variables",
      needs_config=True)
def check_config_duplicated(ctx: _Context) -> None:
    rep, where = ctx.report, _where(ctx)
    for s, _topic, fused in _fusing(ctx):
        if s.kind != "odom":
            continue
        label = f"{s.name} ({s.topic})"
        # World position is the integral of the body velocities (rotated), so any position with any
        # linear velocity is the same wheel evidence; angles pair with their own rates.
        pos, vel = [v for v in ("x", "y", "z") if v in fused], [v for v in ("vx", "vy", "vz") if v in fused]
        pairs = [(",".join(pos), ",".join(vel))] if pos and vel else []
        pairs += [(p, r) for p, r in POSE_RATE_PAIRS[3:] if p in fused and r in fused]
        if pairs:
            names = sorted({v for p in pairs for part in p for v in part.split(",")}, key=STATE_NAMES.index)
            text = ", ".join(f"{p.replace(',', '/')} with {r.replace(',', '/')}" for p, r in pairs)
            rep.add("warn", s.topic, "config-duplicated", f"{where}: {label} fuses {text} from one wheel odometry: "
                    f"its pose is the integral of the same wheel speeds, so the evidence counts twice "
                    f"(duplicated: {', '.join(names)})", sensor=s.name, variables=names,
                    pairs=[list(p) for p in pairs])
    by_topic: dict[str, list] = {}
    for s in _sensors(ctx):
        by_topic.setdefault(s.topic, []).append(s)
    for topic, group in by_topic.items():
        if len(group) < 2:
            continue
        shared = [v for v in group[0].fused if all(v in g.fused for g in group[1:])]
        if shared:
            rep.add("warn", topic, "config-duplicated", f"{where}: {', '.join(g.name for g in group)} all read {topic} "
                    f"and fuse {', '.join(shared)}: the same measurement counted {len(group)} times "
                    f"(duplicated: {', '.join(shared)})", sensors=[g.name for g in group], variables=shared)


@rule("config-covariances", ("config-fuses-unknown", "config-fuses-zero-cov", "config-fuses-uninformative"),
      "the covariance of every fused variable in the bag: REP-145 'not provided', zero in every message, or "
      "the driver's 'unmeasured' marker (two_d_mode's dropped variables excepted)",
      limits=("config_unknown_share", "config_uninformative_variance"), needs_config=True)
def check_config_covariances(ctx: _Context) -> None:
    rep, where, lim = ctx.report, _where(ctx), ctx.limits
    two_d = bool(getattr(ctx.rl, "two_d_mode", False))
    for s, topic, fused in _fusing(ctx):
        if topic is None or not len(topic):
            continue
        cov_of = _COV_OF.get(topic.msgtype, {})
        unknown, zero, huge = [], [], []
        for v in fused:
            if v not in cov_of or (two_d and v in _NOT_IN_2D):
                continue
            key, k = cov_of[v]
            c = topic.data[key]
            if np.mean(c[:, 0, 0] == -1.0) > lim.config_unknown_share:
                unknown.append(v)
                continue
            var = c[:, k, k]
            var = var[np.isfinite(var)]
            if var.size and np.all(var == 0):
                zero.append(v)
            elif var.size and np.median(var) >= lim.config_uninformative_variance:
                huge.append(v)
        if unknown:
            rep.add("error", topic.name, "config-fuses-unknown", f"{where}: {s.name} fuses {', '.join(unknown)} but "
                    f"{topic.name} marks that covariance 'not provided' (REP-145 -1)", sensor=s.name,
                    variables=unknown)
        if zero:
            rep.add("warn", topic.name, "config-fuses-zero-cov", f"{where}: {s.name} fuses {', '.join(zero)} with "
                    f"zero variance in every message", sensor=s.name, variables=zero)
        if huge:
            rep.add("warn", topic.name, "config-fuses-uninformative", f"{where}: {s.name} fuses {', '.join(huge)} "
                    f"whose variance is >= {scientific(lim.config_uninformative_variance)} (the driver's "
                    f"'unmeasured' marker): fusing it adds nothing but cost", sensor=s.name, variables=huge)
