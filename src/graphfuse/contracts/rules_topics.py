"""Rules on each input topic by itself: header stamps and gaps, non-finite values, frame ids, covariances,
quaternions; the outlier-spike helper the wheel and IMU rules share; and the physical limits."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from graphfuse.contracts.limits import scientific
from graphfuse.contracts.rule import rule
from graphfuse.contracts.signals import covariance_stats, find_gaps, find_spikes, median5, stamp_stats
from graphfuse.io.messages import IMU, ODOM, POSE_COV, SCAN, TF, TWIST_COV
from graphfuse.limits import PHYSICAL, beyond
from graphfuse.reasons import (BAD_QUATERNION, CLOCK_JUMP, NEGATIVE_VARIANCE, NONFINITE, NOT_PSD, STAMP_BACKWARDS,
                               first)
from graphfuse.recording import CLOCK_JUMP_S, Topic, clock_jumps

if TYPE_CHECKING:
    from graphfuse.contracts.checker import _Context

# Topics published once and latched: no rate, so no stamp-order or gap checks.
LATCHED_TOPICS = ("/tf_static", "/map")
# Odometry parents REP-105 allows for a robot's own odometry.
WORLD_FRAMES = ("odom", "map", "world", "earth")
COVARIANCE_FIELDS = ("orientation_covariance", "angular_velocity_covariance", "linear_acceleration_covariance",
                     "pose_covariance", "twist_covariance")
# Gaps and spikes named in a message; the rest are counted.
LISTED = 5


def is_latched(topic: Topic) -> bool:
    """Latched topics (/tf_static, /map, or anything published once) have no rate."""
    return topic.name in LATCHED_TOPICS or len(topic) <= 1


@rule("stamps", ("empty", "stamps", "zero-stamp"),
      "message count, rate, jitter and header-to-receive lag of every input topic; empty topics and zero stamps",
      per_topic=True, on_empty=True)
def check_stamps(ctx: _Context, topic: Topic) -> None:
    rep, name = ctx.report, topic.name
    stats = stamp_stats(topic.stamp, topic.recv)
    frames = sorted(set(topic.frame_id.tolist()))
    stats.update(type=topic.msgtype, frame_id=frames[:5])
    if "child_frame_id" in topic.data and topic.msgtype != TF:
        stats["child_frame_id"] = sorted(set(topic.data["child_frame_id"].tolist()))[:5]
    rep.topics[name] = stats            # the stamp-order rule reads them from here
    if len(topic) == 0:
        rep.add("error", name, "empty", f"{name} ({topic.msgtype}) has no messages")
        return
    rate = f"{stats['rate_hz']:.1f} Hz" if stats["rate_hz"] else "rate n/a"
    jitter = f", jitter {stats['jitter_ms']:.2f} ms" if stats["jitter_ms"] is not None else ""
    rep.add("ok", name, "stamps", f"{len(topic)} messages, {rate}{jitter}, header->receive lag "
            f"{stats['lag_ms_median']:.1f} ms (min {stats['lag_ms_min']:.1f}, max {stats['lag_ms_max']:.1f})",
            **{k: stats[k] for k in ("count", "rate_hz", "jitter_ms", "lag_ms_median", "lag_ms_min", "lag_ms_max")})
    if stats["zero_stamps"]:
        rep.add("warn" if is_latched(topic) else "error", name, "zero-stamp",
                f"{stats['zero_stamps']} messages have a zero header stamp (a driver that never sets it)",
                count=stats["zero_stamps"])


@rule("stamp-order", ("non-monotonic", "duplicate-stamps", "stamp-ahead", "stamp-lag", "gap", "clock-jump"),
      "header stamps going backwards or repeating, stamps ahead of or far behind receive time, and gaps in "
      "receive time (the bag's start and end count as edges); latched topics are skipped",
      limits=("stamp_ahead_ms", "stamp_lag_ms", "gap_timeout_s"), per_topic=True)
def check_stamp_order(ctx: _Context, topic: Topic) -> None:
    if is_latched(topic):
        return
    rep, name, lim = ctx.report, topic.name, ctx.limits
    stats = rep.topics[name]
    grouped = topic.msgtype == TF
    if grouped:
        # Several transforms share a message; order per parent/child pair is what matters.
        nonmono = dup = 0
        for p, c in sorted({(str(a), str(b)) for a, b in zip(topic.frame_id, topic.data["child_frame_id"])}):
            m = (topic.frame_id == p) & (topic.data["child_frame_id"] == c)
            d = np.diff(topic.stamp[m])
            nonmono += int(np.sum(d < 0))
            dup += int(np.sum(d == 0))
    else:
        nonmono, dup = stats["non_monotonic"], stats["duplicates"]
    if nonmono:
        i = np.flatnonzero(np.diff(topic.stamp) < 0)
        where = f"first: message {i[0] + 1} at {ctx.bag_time(topic.recv[i[0] + 1]):.3f} s" if i.size else "per pair"
        rep.add("warn", name, "non-monotonic", f"{nonmono} messages with a {STAMP_BACKWARDS} ({where}); a filter "
                f"drops or reorders them", count=nonmono)
    if dup:
        rep.add("warn", name, "duplicate-stamps", f"{dup} messages repeat the previous header stamp", count=dup)
    jumped = clock_jumps(topic)
    if jumped.any() and not grouped:
        rep.add("warn", name, "clock-jump", f"{int(jumped.sum())} messages with a {CLOCK_JUMP} ({first(jumped)}, "
                f"more than {CLOCK_JUMP_S:g} s): the estimators drop them", count=int(jumped.sum()))
    if stats["lag_ms_min"] is not None and stats["lag_ms_min"] < -lim.stamp_ahead_ms:
        rep.add("warn", name, "stamp-ahead", f"header stamps are up to {-stats['lag_ms_min']:.1f} ms ahead of "
                f"receive time (median lag {stats['lag_ms_median']:.1f} ms): a clock offset on the publisher?",
                lag_ms_min=stats["lag_ms_min"], lag_ms_median=stats["lag_ms_median"])
    elif stats["lag_ms_median"] is not None and stats["lag_ms_median"] > lim.stamp_lag_ms:
        rep.add("warn", name, "stamp-lag", f"messages arrive {stats['lag_ms_median']:.0f} ms (median) after their "
                f"header stamp", lag_ms_median=stats["lag_ms_median"])
    recv_s = (topic.recv - ctx.origin) * 1e-9
    if grouped:
        recv_s = np.unique(recv_s)
    # The bag's own start and end count as edges: a dropout running to the end of the bag is a gap too.
    end_s = (ctx.rec.end_ns - ctx.origin) * 1e-9
    timeout_s = lim.gap_timeout_s
    gaps = find_gaps(np.concatenate([[0.0], recv_s, [end_s]]), timeout_s)
    if gaps:
        text = ", ".join(f"{a:.2f}-{b:.2f} s" + (" (bag start)" if a == 0.0 else " (bag end)" if b == end_s else "")
                         for a, b in gaps[:LISTED]) + (f" and {len(gaps) - LISTED} more" if len(gaps) > LISTED else "")
        longest = max(b - a for a, b in gaps)
        rep.add("warn", name, "gap", f"{len(gaps)} gap(s) longer than the {timeout_s:g} s timeout "
                f"(bag time): {text}; longest {longest:.2f} s", intervals=gaps, timeout_s=timeout_s,
                longest_s=longest)


@rule("nonfinite", ("nonfinite",), "NaN or inf in any float field (REP-117 laser ranges and padding excepted)",
      per_topic=True)
def check_nonfinite(ctx: _Context, topic: Topic) -> None:
    skip = {"ranges", "intensities"}      # REP-117: inf/NaN ranges are legal, and padding is NaN
    for key, a in topic.data.items():
        if key in skip or a.dtype.kind != "f" or a.size == 0:
            continue
        bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            ctx.report.add("error", topic.name, "nonfinite", f"{int(bad.sum())} messages with a {NONFINITE} in "
                           f"{key} (first: message {i} at {ctx.bag_time(topic.recv[i]):.3f} s)", field=key,
                           count=int(bad.sum()))


@rule("frames", ("frame-empty", "frame-varies", "frame-convention", "child-frame", "frames", "frame-missing"),
      "header frame ids: set, constant, REP-105 world frames for odometry, child frame the base frame, sensor "
      "frames placed on the robot by the static TF tree",
      per_topic=True, types=(IMU, ODOM, SCAN, POSE_COV, TWIST_COV))
def check_frames(ctx: _Context, topic: Topic) -> None:
    rep, name = ctx.report, topic.name
    frames = sorted(set(topic.frame_id.tolist()))
    if "" in frames:
        rep.add("error", name, "frame-empty", "messages with an empty header frame_id")
    if len(frames) > 1:
        rep.add("warn", name, "frame-varies", f"frame_id changes between messages: {', '.join(frames[:5])}",
                frames=frames[:10])
    frame = frames[0] if frames else ""
    if topic.msgtype == ODOM:
        world = {getattr(ctx.rl, "odom_frame", "odom"), getattr(ctx.rl, "world_frame", "odom"),
                 getattr(ctx.rl, "map_frame", "map")} if ctx.rl is not None else set(WORLD_FRAMES)
        if frame and frame not in world:
            rep.add("warn", name, "frame-convention", f"odometry frame_id is '{frame}'; REP-105 expects a world "
                    f"frame ({', '.join(sorted(world))})", frame_id=frame)
        children = sorted(set(topic.data["child_frame_id"].tolist()))
        child = children[0] if children else ""
        if child != ctx.base:
            connected = ctx.mount(child) is not None
            rep.add("warn" if connected else "error", name, "child-frame",
                    f"child_frame_id is '{child}' but the base frame is '{ctx.base}'"
                    + ("" if connected else f" and '{child}' is not in the TF tree"),
                    child_frame_id=child, base_frame=ctx.base)
        else:
            rep.add("ok", name, "frames", f"frame {frame} -> child {child} (the base frame; odom -> {child} is "
                    f"the estimator's to publish)", frame_id=frame, child_frame_id=child)
        return
    if frame == ctx.base:
        rep.add("ok", name, "frames", f"frame_id {frame} is the base frame itself (no mount transform needed)",
                frame_id=frame)
    elif ctx.mount(frame) is not None:
        rep.add("ok", name, "frames", f"frame_id {frame}: in the static TF tree, connected to {ctx.base}",
                frame_id=frame)
    elif frame:
        known = sorted(ctx.static.frames() | {f for e in ctx.dynamic_edges for f in e})
        dyn = ctx.in_tree(frame)
        rep.add("error", name, "frame-missing",
                f"frame_id '{frame}' is {'only on /tf, not' if dyn else 'not'} in the static TF tree to "
                f"'{ctx.base}' (known frames: {', '.join(known) or 'none: the bag has no /tf_static'})",
                frame_id=frame, known_frames=known)


@rule("covariance", ("cov-not-provided", "cov-nonfinite", "cov-zero", "cov-negative", "cov-asymmetric",
                     "cov-not-psd", "cov-tiny", "cov-zero-variance", "covariance"),
      "every covariance field: REP-145 'not provided', non-finite, all zero, negative variance, asymmetric, not "
      "PSD, implausibly tiny, a diagonal entry zero in every message",
      limits=("cov_tiny_variance", "cov_tiny_share", "cov_relative_tolerance"), per_topic=True)
def check_covariances(ctx: _Context, topic: Topic) -> None:
    for key in COVARIANCE_FIELDS:
        if key in topic.data:
            _check_covariance(ctx, topic, key)


def _check_covariance(ctx: _Context, topic: Topic, key: str) -> None:
    rep, name, lim = ctx.report, topic.name, ctx.limits
    s = covariance_stats(topic.data[key], tiny=lim.cov_tiny_variance, rel_tol=lim.cov_relative_tolerance)
    n = s["rows"]
    if s["not_provided"]:
        # REP-145: fine for an IMU without its own orientation filter; unusual elsewhere.
        level = "ok" if key == "orientation_covariance" else "warn"
        rep.add(level, name, "cov-not-provided", f"{key}: {s['not_provided']}/{n} messages say 'not provided' "
                f"(REP-145 -1); such a measurement must not be fused", field=key, count=s["not_provided"])
    if s["nonfinite"]:
        rep.add("error", name, "cov-nonfinite", f"{key}: {s['nonfinite']} messages have NaN/inf", field=key,
                count=s["nonfinite"])
    if s["zero"]:
        rep.add("warn", name, "cov-zero", f"{key}: {s['zero']}/{n} messages have an all-zero covariance (claims "
                f"perfect certainty; robot_localization silently replaces it)", field=key, count=s["zero"])
    if s["negative"]:
        rep.add("error", name, "cov-negative", f"{key}: {s['negative']} messages with a {NEGATIVE_VARIANCE} "
                f"(not the REP-145 -1 marker; first: message {s['first_negative']})", field=key,
                count=s["negative"])
    if s["asymmetric"]:
        rep.add("error", name, "cov-asymmetric", f"{key}: {s['asymmetric']} messages are not symmetric", field=key,
                count=s["asymmetric"])
    if s["not_psd"]:
        rep.add("error", name, "cov-not-psd", f"{key}: {s['not_psd']} messages with a {NOT_PSD}",
                field=key, count=s["not_psd"])
    if s["tiny"] > lim.cov_tiny_share * n:
        rep.add("warn", name, "cov-tiny", f"{key}: {s['tiny']} messages have a variance below "
                f"{scientific(lim.cov_tiny_variance)} (implausibly certain)", field=key, count=s["tiny"])
    if s["always_zero_diag"] and not s["zero"] == n:
        rep.add("warn", name, "cov-zero-variance", f"{key}: diagonal entries {s['always_zero_diag']} are zero in "
                f"every message", field=key, indices=s["always_zero_diag"])
    if not any(s[k] for k in ("not_provided", "nonfinite", "zero", "negative", "asymmetric", "not_psd", "tiny")):
        rep.add("ok", name, "covariance", f"{key}: provided, symmetric PSD; median variances "
                + ", ".join(f"{v:.3g}" for v in s["diag_median"]), field=key, diag_median=s["diag_median"])


@rule("quaternions", ("quaternion-invalid", "quaternion"),
      "orientations and TF rotations: all-zero quaternions (skipped by a fusing estimator) and non-unit ones",
      limits=("quaternion_zero_norm", "quaternion_norm_tolerance"), per_topic=True)
def check_quaternions(ctx: _Context, topic: Topic) -> None:
    if "orientation" in topic.data:
        _check_quaternion_field(ctx, topic, "orientation")
    if topic.msgtype == TF:
        _check_quaternion_field(ctx, topic, "rotation")


def _check_quaternion_field(ctx: _Context, topic: Topic, key: str) -> None:
    lim = ctx.limits
    q = topic.data[key]
    provided = np.ones(len(q), bool)
    if key == "orientation" and "orientation_covariance" in topic.data:
        provided = topic.data["orientation_covariance"][:, 0, 0] != -1.0
    norm = np.linalg.norm(q, axis=1)
    zero = provided & np.isfinite(norm) & (norm < lim.quaternion_zero_norm)   # non-finite: the nonfinite rule's
    if zero.any():
        ctx.report.add("warn", topic.name, "quaternion-invalid", f"{key}: {int(zero.sum())} messages with an "
                       f"{BAD_QUATERNION} ({first(zero)}): an estimator fusing it skips them", field=key,
                       count=int(zero.sum()))
    bad = provided & np.isfinite(norm) & ~zero & (np.abs(norm - 1.0) > lim.quaternion_norm_tolerance)
    if bad.any():
        ctx.report.add("error", topic.name, "quaternion", f"{key}: {int(bad.sum())} quaternions are not unit "
                       f"length (norm {float(norm[bad][0]):.4f})", field=key, count=int(bad.sum()))


def report_spikes(ctx: _Context, topic: Topic, key: str, floor: float, unit: str) -> None:
    """An 'outliers' finding for isolated spikes in any column of `key` (find_spikes at ctx.limits.spike_sigmas
    and `floor`)."""
    a = topic.data[key]
    hits = np.zeros(len(topic), bool)
    worst = 0.0
    for k in range(a.shape[1]):
        m = find_spikes(a[:, k], k=ctx.limits.spike_sigmas, floor=floor)
        if m.any():
            hits |= m
            worst = max(worst, float(np.max(np.abs(a[m, k] - median5(a[:, k])[m]))))
    if hits.any():
        t_first = ctx.bag_time(topic.recv[np.flatnonzero(hits)[0]])
        ctx.report.add("warn", topic.name, "outliers", f"{key}: {int(hits.sum())} outlier spikes (up to {worst:.3g} "
                       f"{unit} from the running median; first at {t_first:.2f} s)", field=key, count=int(hits.sum()),
                       max_size=worst)


# (field, PHYSICAL limit, unit) per message type: what every estimator sets aside.
_PHYSICAL_FIELDS = {IMU: (("angular_velocity", "max_angular_rate", "rad/s"),
                          ("linear_acceleration", "max_acceleration", "m/s^2")),
                    ODOM: (("linear", "max_speed", "m/s"), ("position", "max_position", "m"))}


@rule("laser-beams", ("scan-no-beams", "scan-geometry"),
      "laser scans that carry no usable beam (every range non-finite or outside [range_min, range_max]) and "
      "scans whose angle_increment is zero or not finite (no bearing can be given to a beam)",
      per_topic=True, types=(SCAN,))
def check_laser_beams(ctx: _Context, topic: Topic) -> None:
    d = topic.data
    inc = np.asarray(d["angle_increment"], float)
    bad_geometry = ~np.isfinite(inc) | (inc == 0)
    if bad_geometry.any():
        ctx.report.add("error", topic.name, "scan-geometry", f"{int(bad_geometry.sum())} scans with angle_increment "
                       f"zero or not finite ({first(bad_geometry)}): a laser estimator cannot use them",
                       count=int(bad_geometry.sum()))
    n = np.asarray(d["n_ranges"], int)
    ranges = np.asarray(d["ranges"], float)
    cols = np.arange(ranges.shape[1])[None, :] if ranges.ndim == 2 else np.zeros((1, 0), int)
    with np.errstate(invalid="ignore"):
        usable = ((cols < n[:, None]) & np.isfinite(ranges) & (ranges >= np.asarray(d["range_min"])[:, None])
                  & (ranges <= np.asarray(d["range_max"])[:, None]))
    empty = ~usable.any(axis=1) if usable.size else np.ones(len(topic), bool)
    if empty.any():
        level = "error" if empty.all() else "warn"
        ctx.report.add(level, topic.name, "scan-no-beams", f"{int(empty.sum())} of {len(topic)} scans have no usable "
                       f"beam ({first(empty)}): every range is NaN, inf or outside [range_min, range_max]",
                       count=int(empty.sum()))


@rule("physical-limits", ("physical-limits",),
      "IMU rates and accelerations, wheel speeds and odometry positions beyond the physical limits every estimator "
      "sets aside",
      physical=tuple((limit, unit) for rows in _PHYSICAL_FIELDS.values() for _, limit, unit in rows))
def check_physical_limits(ctx: _Context) -> None:
    checks = [(t, key, getattr(PHYSICAL, limit), unit) for msgtype, topics in ((IMU, ctx.imus), (ODOM, ctx.odoms))
              for key, limit, unit in _PHYSICAL_FIELDS[msgtype] for t in topics]
    for topic, key, limit, unit in checks:
        values = topic.data[key][:, :2] if key == "linear" else topic.data[key]
        with np.errstate(invalid="ignore"):
            over = np.flatnonzero(np.any(np.abs(values) > limit, axis=1))
        if over.size:
            i = int(over[0])
            ctx.report.add("warn", topic.name, "physical-limits",
                           f"{over.size} messages with {beyond(key, limit, unit)} (first: message {i}, {key} = "
                           f"{np.asarray(values[i]).round(3).tolist()}): the estimators set them aside",
                           field=key, limit=limit, count=int(over.size), first=i)
