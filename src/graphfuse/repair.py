"""Repair: undo the faults the input-contract checker can name with confidence, and say what it will not undo.

`repair_recording(rec, report=None, rl_params=None, limits=None) -> RepairResult` is pure (no files, no CLI): it
reads the checker's findings (`graphfuse.contracts.check_recording`; `report` is the first pass's report when the
caller has one), makes the corrections it can back with evidence on a copy of the Recording, checks the copy
again, and repeats until nothing more is to be done (at most MAX_PASSES passes; a correction never repeats).

Corrections (each a `Correction`: kind, topic, params, evidence, and the one line saying it):

- ``time-offset``: the ``yaw-rate`` rule's ``time-offset`` finding at warn or error level (|offset| >=
  CheckLimits.time_offset_warn_s) with a correlation of at least MIN_OFFSET_CORRELATION: the IMU topic's header
  stamps are shifted by minus the estimated offset (receive times unchanged, as `faults.time_offset` shifts them).
  The evidence is the finding's offset, correlation and scale, and the offset the checker estimates after the
  shift (``residual_offset_s``, ~0 when the shift was right). Below the warn level nothing is done.
- ``imu-sign``: the ``yaw-rate-sign`` finding (the IMU's yaw rate has the opposite sign of the wheels'): the IMU
  axis that lies along the base frame's z axis through the static TF mount is negated in the gyro; in the
  accelerometer only when gravity says so too (``rep103-gravity``: gravity reads down on base z); in the
  orientation (angle about that axis, REP-145 "provided" rows only, as `faults.imu_sign_flip`) only when the
  orientation's own rate about the axis agrees in sign with the flipped gyro. Refused when the axis is not clear:
  base z not along one IMU axis, the forward acceleration also disagrees with the mount (``imu-mount``), or the
  lateral (centripetal) acceleration is reversed too (a 180 deg roll of the mount, not one axis sign).
- ``duplicates``: the ``duplicate-stamps`` finding on a topic whose repeated rows are exact copies of the row
  before (stamp, frame and every value): the copies are removed. Repeats with different content are refused (which
  one is right is unknown).

Refusals (each a `Refusal`: kind, topic, reason, evidence): a time offset with a poor correlation, yaw rates that
agree too poorly to estimate an offset (``yaw-rate-agreement``), stamps ahead of or behind their receive times on
an IMU that does not turn enough to estimate an offset against the wheels, gravity pointing down with a gyro that
agrees with the wheels, a wrong mount yaw (``imu-mount``: a static TF to fix, not the data), duplicated evidence
in a robot_localization config (``config-duplicated``: the config keys to change are named; a bag repair does
not edit configs), and every other error-level finding (not a fault a bag repair can undo).

The corrected copy records every correction in ``metadata["repairs"]`` ({kind, topic, params, evidence}), after
those of earlier repairs, so `graphfuse info` and `graphfuse check` of it show them, and repairing it again finds
nothing to do.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from graphfuse.contracts import LIMITS, CheckLimits, CheckReport, Finding, check_recording
from graphfuse.contracts.signals import despike
from graphfuse.io.messages import IMU, ODOM, TF
from graphfuse.plain import to_plain
from graphfuse.recording import Recording, Topic
from graphfuse.transforms import quat_from_rpy, quat_to_rpy

MAX_PASSES = 4
# A time offset is corrected only with a yaw-rate cross-correlation at least this good (the checker reports an
# offset from CheckLimits.yaw_rate_min_correlation = 0.8 on; a shift is a stronger claim than a report).
MIN_OFFSET_CORRELATION = 0.9
# The IMU axis taken to be the base z axis must lie within acos(0.95) = 18 deg of it through the mount.
AXIS_ALIGNMENT = 0.95
# Lateral acceleration v * w below this RMS (m/s^2) says nothing about the y axis sign.
LATERAL_MIN_RMS = 0.05
LATERAL_SMOOTH_S = 0.5
AXIS_NAMES = "xyz"
METADATA_KEY = "repairs"


@dataclass
class Correction:
    kind: str           # "time-offset" | "imu-sign" | "duplicates"
    topic: str
    params: dict        # what was done: {"offset": -0.0966} (s added to the stamps), {"axis": "z", "parts": ...}
    evidence: dict      # the finding(s) it rests on: code, level, values; and what the re-check measured after
    message: str = ""

    def to_dict(self) -> dict:
        return to_plain({"kind": self.kind, "topic": self.topic, "params": self.params, "evidence": self.evidence})


@dataclass
class Refusal:
    kind: str           # what could not be repaired (a kind above, "mount", "config-duplicated", or the code)
    topic: str
    reason: str         # one sentence: why not, and what to change instead
    evidence: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return to_plain(asdict(self))


@dataclass
class RepairResult:
    recording: Recording                    # the corrected copy (the input itself when nothing was corrected)
    corrections: list[Correction]
    refusals: list[Refusal]
    report: CheckReport                     # the checker's report of the corrected copy
    passes: int = 0

    @property
    def changed(self) -> bool:
        return bool(self.corrections)

    def to_dict(self) -> dict:
        return {"corrections": [c.to_dict() | {"message": c.message} for c in self.corrections],
                "refusals": [r.to_dict() for r in self.refusals], "passes": self.passes,
                "summary": {"corrected": len(self.corrections), "refused": len(self.refusals)}}


# ---------------------------------------------------------------------------------------------- the loop
def repair_recording(rec: Recording, report: CheckReport | None = None, rl_params=None,
                     limits: CheckLimits | None = None) -> RepairResult:
    """Correct what the checker names with confidence (see the module docstring); never modifies `rec`."""
    limits = limits or LIMITS
    report = report if report is not None else check_recording(rec, rl_params, limits=limits)
    out, corrections, done, passes = rec, [], set(), 0
    refusals: list[Refusal] = []
    while passes < MAX_PASSES:
        passes += 1
        proposed, refusals = _plan(out, report, limits)
        fresh = []
        for c in proposed:
            key = (c.kind, c.topic)
            if key in done:       # already corrected once in this run and still found: do not go round in circles
                refusals.append(Refusal(c.kind, c.topic, f"still found after correcting it once ({c.message}); "
                                        f"left as it is", c.evidence))
            else:
                fresh.append(c)
        if not fresh:
            break
        if out is rec:
            out = rec.copy()
        for c in fresh:
            _apply(out, c)
            done.add((c.kind, c.topic))
        report = check_recording(out, rl_params, limits=limits)
        for c in fresh:
            _after(c, report)
        corrections += fresh
    if corrections:
        out.metadata.setdefault(METADATA_KEY, []).extend(c.to_dict() for c in corrections)
    return RepairResult(out, corrections, refusals, report, passes)


def _values(f: Finding, *keys) -> dict:
    v = {"code": f.code, "level": f.level}
    v.update({k: f.values[k] for k in keys if k in f.values} if keys else f.values)
    return v


def _plan(rec: Recording, report: CheckReport, lim: CheckLimits) -> tuple[list[Correction], list[Refusal]]:
    """One pass: the corrections the report supports, and the refusals, from one report."""
    corr: list[Correction] = []
    ref: list[Refusal] = []
    used: set[int] = set()          # findings (by id) a correction or a refusal accounts for
    by = {}
    for f in report.findings:
        by.setdefault((f.topic, f.code), []).append(f)

    def one(topic, code):
        got = by.get((topic, code)) or []
        return got[0] if got else None

    imus = [t for t in rec.topics.values() if t.msgtype == IMU and len(t)]
    for imu in imus:
        name = imu.name
        sign = one(name, "yaw-rate-sign")
        if sign is not None:
            used.add(id(sign))
            grav = one(name, "rep103-gravity")
            if grav is not None:
                used.add(id(grav))
            _sign_flip(rec, imu, sign, grav, one(name, "gravity"), one(name, "imu-mount"), lim, corr, ref)
            continue
        grav = one(name, "rep103-gravity")
        if grav is not None and grav.level == "error":
            used.add(id(grav))
            ref.append(Refusal("imu-sign", name, "gravity reads down on the base z axis but the IMU yaw rate agrees "
                               "with the wheels: an upside-down mount or an NED driver, not one axis sign; fix the "
                               "static TF (or the driver's frame convention)", _values(grav)))
        mount = one(name, "imu-mount")
        if mount is not None and mount.level != "ok":
            used.add(id(mount))
            ref.append(Refusal("mount", name, f"the IMU's forward acceleration points "
                               f"{mount.values.get('yaw_fit_deg', math.nan):+.0f} deg from the base x axis: the mount "
                               f"rotation in the static TF (frame {mount.values.get('frame', '?')}) is wrong; a bag "
                               f"repair does not guess a mount", _values(mount)))
        off = one(name, "time-offset")
        if off is not None and off.level != "ok":
            used.add(id(off))
            c, o = off.values.get("correlation"), off.values.get("offset_s")
            if c is not None and o is not None and c >= MIN_OFFSET_CORRELATION:
                corr.append(Correction("time-offset", name, {"offset": -float(o)},
                                       _values(off, "reference", "offset_s", "correlation", "scale", "mount_known"),
                                       f"IMU stamps shifted by {-o * 1e3:+.1f} ms (estimated offset {o * 1e3:+.1f} "
                                       f"ms against {off.values.get('reference')}, correlation {c:+.3f})"))
            else:
                ref.append(Refusal("time-offset", name, f"estimated offset {(o or math.nan) * 1e3:+.1f} ms, but the "
                                   f"yaw-rate correlation {c if c is not None else math.nan:+.3f} is below "
                                   f"{MIN_OFFSET_CORRELATION}: not shifted", _values(off)))
        agree = one(name, "yaw-rate-agreement")
        if agree is not None:
            used.add(id(agree))
            ref.append(Refusal("time-offset", name, f"the IMU yaw rate agrees poorly with the wheels' (correlation "
                               f"{agree.values.get('correlation', math.nan):+.2f}): neither a time offset nor an "
                               f"axis sign can be estimated from it", _values(agree)))
        turning = one(name, "yaw-rate")
        skew = one(name, "stamp-ahead") or one(name, "stamp-lag")
        if turning is not None and skew is not None:
            used.add(id(skew))
            ref.append(Refusal("time-offset", name, f"{skew.message.rstrip('?')}, but there is too little turning "
                               f"to estimate an offset against the wheels (wheel yaw-rate std "
                               f"{turning.values.get('signal_std', math.nan):.3f} rad/s, needs "
                               f"{lim.yaw_rate_min_std:g}): stamps not shifted", _values(skew) |
                               {"signal_std": turning.values.get("signal_std")}))
    for f in report.findings:
        if f.code == "duplicate-stamps" and f.topic in rec.topics:
            used.add(id(f))
            _duplicates(rec.topics[f.topic], f, corr, ref)
        elif f.code == "config-duplicated":
            used.add(id(f))
            ref.append(Refusal("config-duplicated", f.topic, _config_advice(f), _values(f)))
    for f in report.findings:
        if f.level == "error" and id(f) not in used:
            ref.append(Refusal(f.code, f.topic, f"not a fault this repair undoes: {f.message}", _values(f)))
    return corr, ref


def _config_advice(f: Finding) -> str:
    v = f.values
    if "sensor" in v:
        pairs = v.get("pairs") or []
        pose = sorted({x for p, _ in pairs for x in p.split(",")})
        rates = sorted({x for _, r in pairs for x in r.split(",")})
        return (f"the config fuses the same wheel evidence twice ({', '.join(v.get('variables', []))}); a bag repair "
                f"does not edit configs: in {v['sensor']}_config set {', '.join(pose)} to false (fuse the wheel "
                f"velocities only), or set {', '.join(rates)} to false, or set {v['sensor']}_differential: true")
    sensors = v.get("sensors") or []
    return (f"{', '.join(sensors)} read {f.topic} and all fuse {', '.join(v.get('variables', []))}; a bag repair "
            f"does not edit configs: set those variables to false in all but one of "
            f"{', '.join(s + '_config' for s in sensors)}")


# ---------------------------------------------------------------------------------------------- IMU axis sign
def _base_frame(rec: Recording) -> str:
    odoms = [t for t in rec.topics.values() if t.msgtype == ODOM and len(t)]
    names = [str(t.data["child_frame_id"][0]) for t in odoms]
    return max(set(names), key=names.count) if names else "base_link"


def _mount(rec: Recording, frame: str) -> np.ndarray | None:
    """R_base_imu from the static TF (identity for the base frame), None when the frame is not in it."""
    base = _base_frame(rec)
    if frame == base:
        return np.eye(3)
    try:
        return rec.static_tf(skip_broken=True).lookup(base, frame)[:3, :3]
    except Exception:
        return None


def _box(x: np.ndarray, n: int) -> np.ndarray:
    n = max(1, n // 2 * 2 + 1)
    if x.size < n:
        return x
    k = np.ones(n)
    return np.convolve(x, k, "same") / np.convolve(np.ones_like(x), k, "same")


def lateral_sign(rec: Recording, imu: Topic, odom: Topic, R: np.ndarray) -> tuple[float | None, float]:
    """Correlation of the IMU's lateral acceleration (base y, through the mount R) with the wheels' centripetal
    acceleration v * w, both on the IMU's stamps and smoothed: ~+1 when the base y axis reads right, ~-1 when it
    is reversed; None when the wheels turn too little at speed (RMS of v * w below LATERAL_MIN_RMS)."""
    t_o, t_i = odom.t, imu.t
    if len(t_o) < 20 or len(t_i) < 20 or not (np.all(np.diff(t_o) > 0) and np.all(np.diff(t_i) > 0)):
        return None, 0.0
    vw = despike(odom.data["linear"][:, 0]) * despike(odom.data["angular"][:, 2])
    inside = (t_i >= t_o[0]) & (t_i <= t_o[-1])
    ay = (imu.data["linear_acceleration"] @ R.T)[:, 1]
    ok = inside & np.isfinite(ay)
    if ok.sum() < 50:
        return None, 0.0
    step = float(np.median(np.diff(t_i)))
    n = int(round(LATERAL_SMOOTH_S / max(step, 1e-6)))
    a = _box(despike(ay[ok]), n)
    c = _box(np.interp(t_i[ok], t_o, vw), n)
    rms = float(np.sqrt(np.mean(c ** 2)))
    a, c = a - np.median(a), c - np.median(c)
    den = float(np.linalg.norm(a) * np.linalg.norm(c))
    if rms < LATERAL_MIN_RMS or den == 0:
        return None, rms
    return float(a @ c) / den, rms


def _orientation_rows(imu: Topic) -> np.ndarray:
    q = imu.data["orientation"]
    return (imu.data["orientation_covariance"][:, 0, 0] != -1.0) & (np.linalg.norm(q, axis=1) > 0.5) \
        & np.isfinite(q).all(axis=1)


def _orientation_agrees(imu: Topic, k: int) -> float | None:
    """Correlation of the orientation's rate about IMU axis k with the gyro's axis k (both as recorded); None
    without enough provided orientation."""
    rows = _orientation_rows(imu)
    if rows.sum() < 20:
        return None
    t = imu.t[rows]
    if not np.all(np.diff(t) > 0):
        return None
    ang = np.unwrap(quat_to_rpy(imu.data["orientation"][rows])[:, k])
    rate = np.gradient(ang, t)
    w = imu.data["angular_velocity"][rows, k]
    if np.std(rate) < 1e-6 or np.std(w) < 1e-6:
        return None
    return float(np.corrcoef(rate, w)[0, 1])


def _sign_flip(rec, imu, sign, grav, gravity, mount, lim, corr, ref) -> None:
    name = imu.name
    ev = {"yaw_rate": _values(sign, "reference", "correlation", "scale", "offset_s", "mount_known")}
    R = _mount(rec, str(imu.frame_id[0]))
    mount_known = R is not None
    if R is None:
        R = np.eye(3)       # the checker compared unrotated too (its finding says so)
    col = np.abs(R[2, :])   # |cos| between base z and each IMU axis
    k = int(np.argmax(col))
    ev["axis_alignment"] = float(col[k])
    ev["mount_known"] = mount_known
    if col[k] < AXIS_ALIGNMENT:
        ref.append(Refusal("imu-sign", name, f"the yaw rate is reversed, but base z lies along no single IMU axis "
                           f"(best |cos| {col[k]:.2f} on {AXIS_NAMES[k]}): cannot say which axis is flipped", ev))
        return
    if mount is not None:
        ev["imu_mount"] = _values(mount, "yaw_fit_deg", "correlation")
        if mount.level != "ok":
            ref.append(Refusal("imu-sign", name, f"the yaw rate is reversed and the forward acceleration points "
                               f"{mount.values.get('yaw_fit_deg', math.nan):+.0f} deg off the mount: more than one "
                               f"axis (or the mount) is wrong; not attributable to one axis sign", ev))
            return
    odom = rec.topics.get(str(sign.values.get("reference", "")))
    if odom is not None and odom.msgtype == ODOM:
        lat, rms = lateral_sign(rec, imu, odom, R)
        ev["lateral_correlation"], ev["lateral_rms"] = lat, rms
        if lat is not None and lat < lim.opposite_sign_correlation:
            ref.append(Refusal("imu-sign", name, f"the yaw rate is reversed and so is the lateral acceleration "
                               f"(correlation {lat:+.2f} with the wheels' v*w): the IMU is rolled 180 deg (y and z), "
                               f"a mount error for the static TF, not one axis sign", ev))
            return
    parts = ["angular_velocity"]
    skipped = []
    if grav is not None and grav.level == "error":
        ev["gravity"] = _values(grav, "gravity_base")
        parts.append("linear_acceleration")
    elif gravity is not None and gravity.level == "ok" and grav is None:
        ev["gravity"] = _values(gravity, "magnitude") | {"reads": "up on base z: accelerometer left as it is"}
    else:
        ev["gravity"] = _values(gravity, "magnitude") if gravity is not None else None
        skipped.append(Refusal("imu-sign", name, f"the gyro's {AXIS_NAMES[k]} axis is negated, but gravity gives "
                               f"no clear sign for the accelerometer's {AXIS_NAMES[k]} axis (magnitude "
                               f"{(gravity.values.get('magnitude') if gravity else None) or math.nan:.2f} m/s^2): "
                               f"accelerometer left as it is", dict(ev)))
    agree = _orientation_agrees(imu, k)
    ev["orientation_vs_gyro_correlation"] = agree
    if agree is not None and agree > 0:
        parts.append("orientation")     # the orientation turns with the reversed gyro: reversed too
    corr.append(Correction("imu-sign", name, {"axis": AXIS_NAMES[k], "parts": ",".join(parts)}, ev,
                           f"IMU {AXIS_NAMES[k]} axis negated in {', '.join(parts)} (yaw rate correlation "
                           f"{sign.values.get('correlation', math.nan):+.2f} with {sign.values.get('reference')}"
                           + (f", gravity on base z {grav.values['gravity_base'][2]:+.2f} m/s^2"
                              if grav is not None and "gravity_base" in grav.values else "")
                           + (f", lateral correlation {ev['lateral_correlation']:+.2f}"
                              if ev.get("lateral_correlation") is not None else "") + ")"))
    ref.extend(skipped)


# ---------------------------------------------------------------------------------------------- duplicates
def _same_as_previous(t: Topic) -> np.ndarray:
    """Rows (from the second on) whose stamp, frame and every value equal the row before."""
    n = len(t)
    same = np.zeros(n, bool)
    if n < 2:
        return same
    same[1:] = (t.stamp[1:] == t.stamp[:-1]) & (t.frame_id[1:] == t.frame_id[:-1])
    for v in t.data.values():
        a, b = v[1:], v[:-1]
        eq = (a == b) | ((a != a) & (b != b)) if v.dtype.kind == "f" else (a == b)
        same[1:] &= eq.reshape(n - 1, -1).all(axis=1)
    return same


def _duplicates(t: Topic, f: Finding, corr, ref) -> None:
    if t.msgtype == TF:
        ref.append(Refusal("duplicates", t.name, "transforms repeating their pair's stamp on /tf: a message holds "
                           "many transforms, so which are copies is not decided here", _values(f)))
        return
    copies = _same_as_previous(t)
    repeats = int(np.sum(np.diff(t.stamp) == 0))
    n = int(copies.sum())
    if n:
        corr.append(Correction("duplicates", t.name, {"removed": n}, _values(f, "count"),
                               f"{n} exact copies of the message before removed"))
    if repeats > n:
        ref.append(Refusal("duplicates", t.name, f"{repeats - n} messages repeat the previous header stamp with "
                           f"different content: which one is right is unknown; left as they are", _values(f)))


# ---------------------------------------------------------------------------------------------- applying
def _apply(rec: Recording, c: Correction) -> None:
    t = rec.topics[c.topic]
    if c.kind == "time-offset":
        t.stamp = t.stamp + np.int64(round(c.params["offset"] * 1e9))
    elif c.kind == "imu-sign":
        negate_axis(t, "xyz".index(c.params["axis"]), c.params["parts"].split(","))
    elif c.kind == "duplicates":
        rec.topics[c.topic] = t.select(~_same_as_previous(t))
    else:
        raise ValueError(f"unknown correction {c.kind}")


def negate_axis(t: Topic, k: int, parts) -> int:
    """Negate IMU axis k in place in the parts named (angular_velocity, linear_acceleration, orientation: the angle
    about that axis, provided rows only), as faults.imu_sign_flip does; the orientation rows changed."""
    for p in ("angular_velocity", "linear_acceleration"):
        if p in parts:
            t.data[p][:, k] *= -1.0
    if "orientation" not in parts:
        return 0
    rows = _orientation_rows(t)
    if rows.any():
        rpy = quat_to_rpy(t.data["orientation"][rows])
        rpy[:, k] *= -1.0
        t.data["orientation"][rows] = quat_from_rpy(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    return int(rows.sum())


def _after(c: Correction, report: CheckReport) -> None:
    """What the checker sees once the correction is made: the evidence that it worked."""
    if c.kind == "time-offset":
        f = next(iter(report.find("time-offset", c.topic)), None)
        c.evidence["after"] = ({"level": f.level, "residual_offset_s": f.values.get("offset_s"),
                                "correlation": f.values.get("correlation")} if f is not None else None)
        if f is not None:
            c.message += f"; residual {f.values.get('offset_s', math.nan) * 1e3:+.1f} ms"
    elif c.kind == "imu-sign":
        found = [f for f in report.findings if f.topic == c.topic and f.code in
                 ("time-offset", "yaw-rate-sign", "yaw-rate-agreement", "rep103-gravity")]
        c.evidence["after"] = {f.code: {"level": f.level, "correlation": f.values.get("correlation")}
                               for f in found}
        f = next((f for f in found if f.code in ("time-offset", "yaw-rate-sign")), None)
        if f is not None:
            c.message += f"; after: {f.code} correlation {f.values.get('correlation', math.nan):+.3f}"
    elif c.kind == "duplicates":
        c.evidence["after"] = {"duplicate_stamps": sum(f.values.get("count", 0)
                                                       for f in report.find("duplicate-stamps", c.topic))}


__all__ = ["Correction", "Refusal", "RepairResult", "lateral_sign", "negate_axis", "repair_recording",
           "MIN_OFFSET_CORRELATION", "METADATA_KEY"]
