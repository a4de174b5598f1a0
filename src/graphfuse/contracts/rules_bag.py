"""Rules about what the bag holds: unread topics, recorded faults, whether there is any input, the ground truth
set aside, the IMU and odometry an estimator needs, and the topics an estimator without a config would use."""
from __future__ import annotations

from typing import TYPE_CHECKING

from graphfuse.contracts.rule import rule
from graphfuse.errors import GraphfuseError
from graphfuse.io.messages import IMU
from graphfuse.recording import TRUTH_PREFIX
from graphfuse.topics import candidates, resolve_topic

if TYPE_CHECKING:
    from graphfuse.contracts.checker import _Context


@rule("unused", ("unused",), "topics the bag reader could not use (unsupported type, unreadable messages)")
def check_unused(ctx: _Context) -> None:
    for line in ctx.rec.unused:
        ctx.report.add("warn", line.split(" ", 1)[0], "unused", f"not read: {line}")


@rule("faults", ("faults", "repairs"), "the faults graphfuse injected into this bag and the repairs `graphfuse "
      "repair` made to it, as its metadata records them")
def report_faults(ctx: _Context) -> None:
    for key, what in (("faults", "injected fault(s)"), ("repairs", "repair(s) by graphfuse repair")):
        items = ctx.rec.metadata.get(key) or []
        if items:
            ctx.report.add("ok", "", key, f"bag carries {len(items)} {what}: "
                           + "; ".join(str(f.get("kind")) + (" " + str(f["topic"]) if f.get("topic") else "")
                                       for f in items), **{key: items})


@rule("inputs", ("no-topics",), "whether the bag has any readable input topic at all (else the check ends here)",
      gate=True)
def check_inputs(ctx: _Context) -> bool:
    if not ctx.inputs:
        ctx.report.add("error", "", "no-topics", "the bag has no readable input topics")
        return False
    return True


@rule("truth", ("truth",), "ground-truth topics: listed as evaluation-only, never checked as inputs")
def report_truth(ctx: _Context) -> None:
    for name, topic in ctx.rec.topics.items():
        if name.startswith(TRUTH_PREFIX):
            ctx.report.topics[name] = {"type": topic.msgtype, "count": len(topic), "truth": True}
            ctx.report.add("ok", name, "truth", f"ground truth: evaluation only, not checked as an input "
                           f"({len(topic)} messages)")


@rule("presence", ("no-imu", "no-odom"), "an IMU and a wheel odometry with messages: what every estimator fuses")
def check_presence(ctx: _Context) -> None:
    rep = ctx.report
    if not ctx.imus:
        empty = [n for n, t in ctx.inputs.items() if t.msgtype == IMU]
        rep.add("error", "", "no-imu", "no IMU data: the bag has no sensor_msgs/Imu input topic"
                + (f" with messages ({', '.join(empty)} is empty)" if empty else ""))
    if not ctx.odoms:
        rep.add("error", "", "no-odom", "no wheel odometry: the bag has no nav_msgs/Odometry input topic with messages")


@rule("resolved-topics", ("topics",), "the odometry, IMU and scan topics an estimator without a config would fuse "
      "(graphfuse.topics, the one resolver)")
def report_resolved_topics(ctx: _Context) -> None:
    said = []
    for role in ("odom", "imu", "scan"):
        try:
            said.append(f"{role} {resolve_topic(ctx.rec, role, where='check', option='a config', required=False)}")
        except GraphfuseError:
            said.append(f"{role} ambiguous ({', '.join(candidates(ctx.rec, role))}: an estimator needs a config "
                        f"naming one)")
    ctx.report.add("ok", "", "topics", "without a config the estimators use: " + "; ".join(said))
