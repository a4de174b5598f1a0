"""The one topic resolver: which topic of a recording plays a sensor role (wheel odometry, IMU, laser, map, TF).

Every user asks it the same way (the checker, the faults, each estimator, the CLI), so the checker audits the
topic an estimator fuses. One rule: a topic the user named (exactly, or without its leading '/', or by role), else
the only input topic of the role's message type. Input topics are the non-empty ones that are neither ground truth
nor an estimator's own output. No candidate, or several, is an error naming the candidates and the option that
picks one (or, when the role is optional, None).
"""
from __future__ import annotations

from graphfuse.errors import GraphfuseError
from graphfuse.io.messages import GRID, IMU, ODOM, SCAN, TF
from graphfuse.recording import TRUTH_PREFIX, Recording

ROLES = {"odom": ODOM, "wheel": ODOM, "imu": IMU, "scan": SCAN, "map": GRID, "tf": TF}
# What estimators publish: a bag that is an earlier estimate carries them, and they are no one's input.
OUTPUT_TOPICS = ("/odometry/filtered", "/odometry/smoothed", "/amcl_pose")
STATIC_TF = "/tf_static"          # latched: the robot's geometry, not the 'tf' role (the dynamic tree)


def candidates(rec: Recording, role: str) -> list[str]:
    """The input topics of the role's message type, sorted."""
    msgtype = ROLES[role]
    return sorted(t.name for t in rec.topics.values() if t.msgtype == msgtype and len(t)
                  and not t.name.startswith(TRUTH_PREFIX) and t.name not in OUTPUT_TOPICS and t.name != STATIC_TF)


def _listing(rec: Recording) -> str:
    return ", ".join(sorted(rec.topics)) or "none"


def resolve_topic(rec: Recording, role: str | None, want: str = "", *, where: str, option: str,
                  required: bool = True) -> str | None:
    """The topic playing `role` ('odom', 'imu', 'scan', 'map', 'tf'; None: any type): `want` when given (a topic,
    the same without its leading '/', or a role name), else the only candidate. `where` starts every error (the
    estimator, 'fault', 'check'); `option` is how the user names the topic there ("[topics] imu = ...")."""
    if want:
        name = want if want in rec.topics else "/" + want if "/" + want in rec.topics else None
        if name is None and want in ROLES and (role is None or ROLES[want] == ROLES[role]):
            return resolve_topic(rec, want, where=where, option=option, required=required)
        if name is None:
            roles = "" if role else f"; roles: {', '.join(ROLES)}"
            raise GraphfuseError(f"{where}: {option}: topic '{want}' is not in the bag (topics: {_listing(rec)}"
                                 f"{roles})")
        if role is not None and rec.topics[name].msgtype != ROLES[role]:
            raise GraphfuseError(f"{where}: {option}: topic {name} is {rec.topics[name].msgtype}, not {ROLES[role]}")
        return name
    if role is None:
        raise GraphfuseError(f"{where}: {option}: name a topic or a role ({', '.join(ROLES)})")
    msgtype = ROLES[role]
    found = candidates(rec, role)
    if len(found) == 1:
        return found[0]
    if len(found) > 1:
        raise GraphfuseError(f"{where}: several {msgtype} topics ({', '.join(found)}): name one with {option}")
    if required:
        raise GraphfuseError(f"{where}: the bag has no {msgtype} input topic (topics: {_listing(rec)})")
    return None
