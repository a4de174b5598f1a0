"""The checker: the context every rule reads, the rules in the order they run, and `check_recording`.

To add a rule: write a function `(ctx)` (or `(ctx, topic)` with per_topic=True) in the rules module of its
subject, decorate it with `@rule(name, codes, measures, limits=...)` (graphfuse.contracts.rule), put any new
threshold in CheckLimits (graphfuse.contracts.limits) and read it as `ctx.limits.<field>`, and add the rule to
RULES below where it belongs. `graphfuse check --list` and tests/test_check_list.py pick it up from there.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from graphfuse.contracts import rules_bag, rules_config, rules_imu, rules_odometry, rules_tf, rules_topics
from graphfuse.contracts.limits import LIMITS, CheckLimits
from graphfuse.contracts.report import LEVELS, CheckReport
from graphfuse.contracts.rule import Rule
from graphfuse.errors import GraphfuseError
from graphfuse.io.messages import IMU, ODOM, TF
from graphfuse.recording import TRUTH_PREFIX, Recording, Topic
from graphfuse.topics import resolve_topic
from graphfuse.transforms import TfTree

# Every rule, in the order it runs. Consecutive per-topic rules run as one pass over the input topics: all of
# them on the first topic, then on the next. Findings are sorted at the end (errors first, then topic, code).
RULES: tuple[Rule, ...] = (
    rules_tf.check_static_transforms,
    rules_bag.check_unused,
    rules_bag.report_faults,
    rules_bag.check_inputs,
    rules_bag.report_truth,
    # ---- each input topic by itself
    rules_topics.check_stamps,
    rules_topics.check_stamp_order,
    rules_topics.check_nonfinite,
    rules_topics.check_frames,
    rules_topics.check_covariances,
    rules_topics.check_quaternions,
    rules_topics.check_laser_beams,
    rules_odometry.check_wheel_spikes,
    rules_odometry.check_wheel_units,
    rules_odometry.check_twist_vs_pose,
    rules_imu.check_imu_spikes,
    rules_imu.check_gyro_units,
    # ---- the bag as a whole and across topics
    rules_tf.check_tf_tree,
    rules_bag.check_presence,
    rules_bag.report_resolved_topics,
    rules_imu.check_imu_physics,
    rules_odometry.check_yaw_rate_agreement,
    rules_odometry.check_wheel_speed_vs_imu,
    rules_imu.check_imu_mount,
    rules_topics.check_physical_limits,
    rules_tf.check_tf_ownership,
    # ---- with robot_localization parameters
    rules_config.check_config_sensors,
    rules_config.check_config_duplicated,
    rules_config.check_config_covariances,
)


def check_recording(rec: Recording, rl_params=None, timeout_s: float | None = None,
                    max_wheel_speed: float | None = None, max_wheel_yaw_rate: float | None = None,
                    limits: CheckLimits | None = None, rules: tuple[Rule, ...] = RULES) -> CheckReport:
    """Check every input topic and the relations between them; with robot_localization parameters, the
    sensor configs too. Never raises on bad data: everything it finds is a finding.

    The thresholds are `limits` (default LIMITS); timeout_s, max_wheel_speed and max_wheel_yaw_rate, when given,
    replace its gap_timeout_s, max_wheel_speed and max_wheel_yaw_rate (the CLI's --timeout and --max-speed).
    `rules` are the rules to run, in order (default RULES, e.g. a subset to try one rule alone)."""
    limits = with_overrides(limits or LIMITS, timeout_s=timeout_s, max_wheel_speed=max_wheel_speed,
                            max_wheel_yaw_rate=max_wheel_yaw_rate)
    report = CheckReport(source=str(rec.metadata.get("source", "")))
    ctx = _Context(rec, rl_params, report, limits)
    for group in _passes(rules):
        if group[0].per_topic:
            for topic in ctx.inputs.values():
                for r in group:
                    if (r.types is None or topic.msgtype in r.types) and (len(topic) or r.on_empty):
                        r.run(ctx, topic)
            continue
        r = group[0]
        if r.needs_config and rl_params is None:
            continue
        if r.run(ctx) is False and r.gate:
            return report           # nothing to check: the findings so far, unsorted
    order = {lvl: i for i, lvl in enumerate(LEVELS)}
    report.findings.sort(key=lambda f: (-order.get(f.level, 0), f.topic, f.code))
    return report


def with_overrides(limits: CheckLimits, timeout_s: float | None = None, max_wheel_speed: float | None = None,
                   max_wheel_yaw_rate: float | None = None) -> CheckLimits:
    """`limits` with the check_recording / CLI options that were given."""
    given = {"gap_timeout_s": timeout_s, "max_wheel_speed": max_wheel_speed, "max_wheel_yaw_rate": max_wheel_yaw_rate}
    given = {k: float(v) for k, v in given.items() if v is not None}
    return replace(limits, **given) if given else limits


def _passes(rules: tuple[Rule, ...]) -> list[list[Rule]]:
    """The rules as passes: each run of consecutive per-topic rules is one pass, every other rule its own."""
    out: list[list[Rule]] = []
    for r in rules:
        if r.per_topic and out and out[-1][0].per_topic:
            out[-1].append(r)
        else:
            out.append([r])
    return out


class _Context:
    """What the rules read: the recording and its inputs (truth set aside), the robot_localization parameters
    (or None), the limits, the static TF tree without its broken transforms (the tf-static rule reports them),
    the dynamic /tf edges, the base frame, and the report every rule adds to."""

    def __init__(self, rec: Recording, rl_params, report: CheckReport, limits: CheckLimits):
        self.rec, self.rl, self.report, self.limits = rec, rl_params, report, limits
        self.inputs = {n: t for n, t in rec.topics.items() if not n.startswith(TRUTH_PREFIX)}
        self.origin = rec.start_ns
        static = rec.topics.get("/tf_static")
        self.static = rec.static_tf(skip_broken=True) if static is not None and static.msgtype == TF else TfTree()
        self.imus = [t for t in self.inputs.values() if t.msgtype == IMU and len(t)]
        self.odoms = [t for t in self.inputs.values() if t.msgtype == ODOM and len(t)]
        self.base = (getattr(rl_params, "base_link_frame", None) or _most_common(
            [str(c) for t in self.odoms for c in t.data["child_frame_id"][:1]]) or "base_link")
        self.dynamic_edges = set()
        tf = self.inputs.get("/tf")
        if tf is not None and tf.msgtype == TF and len(tf):
            self.dynamic_edges = {(str(p), str(c)) for p, c in zip(tf.frame_id, tf.data["child_frame_id"])}

    def wheel(self) -> Topic | None:
        """The wheel odometry: the configured odom0 topic, else the one the estimators resolve (graphfuse.topics);
        when that is ambiguous (an estimator without a config stops), the Odometry input with the most messages."""
        if self.rl is not None:
            for s in getattr(self.rl, "sensors", []):
                if s.kind == "odom" and s.topic in self.inputs and self.inputs[s.topic].msgtype == ODOM:
                    return self.inputs[s.topic]
        try:
            name = resolve_topic(self.rec, "odom", where="check", option="a config", required=False)
        except GraphfuseError:
            return max(self.odoms, key=len)
        return self.inputs[name] if name else None

    def bag_time(self, stamp_ns) -> float:
        """Seconds since the bag's first receive time."""
        return (float(stamp_ns) - self.origin) * 1e-9

    def mount(self, frame: str) -> np.ndarray | None:
        """R_base_frame from the static tree, identity for the base frame itself, None if unknown."""
        if frame == self.base:
            return np.eye(3)
        try:
            return self.static.lookup(self.base, frame)[:3, :3]
        except Exception:
            return None

    def in_tree(self, frame: str) -> bool:
        """The frame is in the static tree or on a /tf edge."""
        return frame in self.static.frames() or any(frame in e for e in self.dynamic_edges)

    def imu_in_base(self, imu: Topic, key: str) -> tuple[np.ndarray, bool]:
        """An IMU vector column rotated into the base frame (identity when the mount is unknown, flagged False)."""
        R = self.mount(str(imu.frame_id[0]))
        a = imu.data[key]
        return (a @ R.T, True) if R is not None else (a, False)

    def wheel_and_mounted_accels(self):
        """(odometry, IMU, its acceleration in the base frame) for every IMU whose mount is known: without the
        mount, forward is unknown."""
        odom = self.wheel()
        if odom is None:
            return
        for imu in self.imus:
            acc, mounted = self.imu_in_base(imu, "linear_acceleration")
            if mounted:
                yield odom, imu, acc


def _most_common(items: list[str]) -> str | None:
    return max(set(items), key=items.count) if items else None
