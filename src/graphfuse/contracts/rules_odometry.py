"""Rules on the wheel odometry: spikes and units per topic, its twist against its own pose (REP-103), and the
wheels against the IMU: yaw rate (sign, agreement, time offset, scale) and forward acceleration (slip)."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from graphfuse.contracts.rule import rule
from graphfuse.contracts.rules_topics import LISTED, report_spikes
from graphfuse.contracts.signals import estimate_time_offset, pose_rates, speed_jumps, wheel_yaw_rate
from graphfuse.io.messages import ODOM
from graphfuse.recording import Topic

if TYPE_CHECKING:
    from graphfuse.contracts.checker import _Context


def _finite_twist(topic: Topic) -> np.ndarray:
    """Rows whose linear and angular twist are finite (a topic with none gets no wheel rules)."""
    return np.isfinite(topic.data["linear"]).all(axis=1) & np.isfinite(topic.data["angular"]).all(axis=1)


@rule("wheel-outliers", ("outliers",), "isolated spikes in the odometry twist, per axis",
      limits=("spike_sigmas", "wheel_speed_spike_floor", "wheel_rate_spike_floor"), per_topic=True, types=(ODOM,))
def check_wheel_spikes(ctx: _Context, topic: Topic) -> None:
    if not _finite_twist(topic).any():
        return
    report_spikes(ctx, topic, "linear", ctx.limits.wheel_speed_spike_floor, "m/s")
    report_spikes(ctx, topic, "angular", ctx.limits.wheel_rate_spike_floor, "rad/s")


@rule("wheel-units", ("units",), "forward speed and yaw rate too large for a ground rover: wrong units",
      limits=("max_wheel_speed", "max_wheel_yaw_rate"), per_topic=True, types=(ODOM,))
def check_wheel_units(ctx: _Context, topic: Topic) -> None:
    rep, name, lim = ctx.report, topic.name, ctx.limits
    fin = _finite_twist(topic)
    if not fin.any():
        return
    v, w = topic.data["linear"], topic.data["angular"]
    vmax, wmax = float(np.max(np.abs(v[fin, 0]))), float(np.max(np.abs(w[fin, 2])))
    if vmax > lim.max_wheel_speed:
        rep.add("warn", name, "units", f"forward speed reaches {vmax:.2f} m/s (limit {lim.max_wheel_speed:g}): "
                f"wrong units or a runaway encoder?", max_speed=vmax)
    if wmax > lim.max_wheel_yaw_rate:
        rep.add("warn", name, "units", f"yaw rate reaches {wmax:.2f} rad/s (limit {lim.max_wheel_yaw_rate:g}): "
                f"degrees/s instead of rad/s?", max_yaw_rate=wmax)


@rule("rep103-twist", ("rep103-forward", "rep103-yaw"),
      "the twist's forward speed and yaw rate against the pose's own motion: opposite signs break REP-103",
      limits=("rep103_min_samples", "rep103_min_pose_std", "rep103_min_twist_std", "opposite_sign_correlation"),
      per_topic=True, types=(ODOM,))
def check_twist_vs_pose(ctx: _Context, topic: Topic) -> None:
    # REP-103 (x forward, yaw counter-clockwise): the twist must agree with how the pose moves.
    lim = ctx.limits
    v, w, t = topic.data["linear"], topic.data["angular"], topic.t
    ok = _finite_twist(topic) & np.isfinite(topic.data["position"]).all(axis=1) \
        & np.isfinite(topic.data["orientation"]).all(axis=1)
    if ok.sum() < lim.rep103_min_samples or not np.all(np.diff(t[ok]) > 0):
        return
    vx_pose, w_pose = pose_rates(t[ok], topic.data["position"][ok], topic.data["orientation"][ok])
    for label, twist, pose, code in (("linear.x", v[ok, 0], vx_pose, "rep103-forward"),
                                     ("angular.z", w[ok, 2], w_pose, "rep103-yaw")):
        if np.std(pose) < lim.rep103_min_pose_std or np.std(twist) < lim.rep103_min_twist_std:
            continue
        c = float(np.corrcoef(twist, pose)[0, 1])
        if c < lim.opposite_sign_correlation:
            ctx.report.add("error", topic.name, code, f"twist {label} has the opposite sign of the pose's own motion "
                           f"(correlation {c:+.2f}); REP-103: x forward, yaw counter-clockwise", correlation=c)


@rule("yaw-rate", ("yaw-rate", "yaw-rate-sign", "yaw-rate-agreement", "time-offset", "yaw-rate-scale"),
      "wheel yaw rate against each IMU's yaw rate in the base frame, by cross-correlation: sign, agreement, "
      "time offset of the IMU stamps, scale",
      limits=("yaw_rate_min_odometry", "yaw_rate_min_std", "offset_max_lag_s", "offset_smooth_s",
              "opposite_sign_correlation", "yaw_rate_min_correlation", "time_offset_warn_s", "time_offset_error_s",
              "yaw_rate_scale_tolerance"))
def check_yaw_rate_agreement(ctx: _Context) -> None:
    rep, lim = ctx.report, ctx.limits
    odom = ctx.wheel()
    if odom is None or len(odom) < lim.yaw_rate_min_odometry:
        return
    w_odom, t_odom = wheel_yaw_rate(odom.t, odom.data["angular"][:, 2], odom.data["orientation"])
    for imu in ctx.imus:
        name = imu.name
        gyro, mounted = ctx.imu_in_base(imu, "angular_velocity")
        est = estimate_time_offset(t_odom, w_odom, imu.t, gyro[:, 2], max_lag_s=lim.offset_max_lag_s,
                                   smooth_s=lim.offset_smooth_s)
        if est.offset_s is None or est.signal_std < lim.yaw_rate_min_std:
            rep.add("ok", name, "yaw-rate", f"too little turning to compare the IMU yaw rate with {odom.name} "
                    f"(wheel yaw-rate std {est.signal_std:.3f} rad/s)", signal_std=est.signal_std)
            continue
        vals = dict(reference=odom.name, offset_s=est.offset_s, correlation=est.correlation, scale=est.scale,
                    mount_known=mounted)
        mount_note = "" if mounted else f" (mount of {imu.frame_id[0]} unknown: compared unrotated)"
        c, off, sc = est.correlation, est.offset_s, est.scale
        if c < lim.opposite_sign_correlation:
            rep.add("error", name, "yaw-rate-sign", f"IMU yaw rate has the opposite sign of {odom.name}'s "
                    f"(correlation {c:+.2f}){mount_note}: an axis sign flip or a wrong mount", **vals)
            continue
        if c < lim.yaw_rate_min_correlation:
            # A poor match (e.g. skid-steer wheel yaw rates) makes the peak's position meaningless.
            rep.add("warn", name, "yaw-rate-agreement", f"IMU yaw rate agrees poorly with {odom.name} (best "
                    f"correlation {c:+.2f} at {off * 1e3:+.0f} ms, scale {sc if sc is not None else math.nan:.2f})"
                    f"{mount_note}: wheel yaw rate unreliable (skid steer, slip), a wrong mount, or data "
                    f"missing where it turns; time offset not estimated", **vals)
            continue
        level = ("error" if abs(off) >= lim.time_offset_error_s else
                 "warn" if abs(off) >= lim.time_offset_warn_s else "ok")
        rep.add(level, name, "time-offset", f"IMU stamps are {off * 1e3:+.1f} ms relative to {odom.name} "
                f"(yaw-rate cross-correlation {c:+.3f}, scale {sc if sc is not None else math.nan:.3f})"
                f"{mount_note}" + ("" if level == "ok" else ": a clock or stamping offset"), **vals)
        if sc is not None and abs(sc - 1.0) > lim.yaw_rate_scale_tolerance:
            rep.add("warn", name, "yaw-rate-scale", f"IMU yaw rate is {sc:.2f} x {odom.name}'s: wheel base "
                    f"(track width) or gyro scale wrong?", **vals)


@rule("wheel-vs-imu", ("wheel-vs-imu",),
      "wheel-derived forward acceleration against each mounted IMU's: speed changes the body does not feel (slip, "
      "a wrong wheel radius)",
      limits=("slip_accel_difference", "slip_smooth_s"))
def check_wheel_speed_vs_imu(ctx: _Context) -> None:
    lim = ctx.limits
    for odom, imu, acc in ctx.wheel_and_mounted_accels():
        # The twist describes the middle of the sample interval before its stamp (see wheel_yaw_rate).
        v, t_v = odom.data["linear"][:, 0], odom.t - 0.5 * (float(np.median(np.diff(odom.t))) if len(odom) > 1 else 0)
        jumps = speed_jumps(t_v, v, imu.t, acc[:, 0], threshold=lim.slip_accel_difference,
                            smooth_s=lim.slip_smooth_s)
        if jumps:
            text = ", ".join(f"{ctx.bag_time(a * 1e9):.2f}-{ctx.bag_time(b * 1e9):.2f} s ({w:.1f} m/s^2)"
                             for a, b, w in jumps[:LISTED]) + \
                (f" and {len(jumps) - LISTED} more" if len(jumps) > LISTED else "")
            ctx.report.add("warn", odom.name, "wheel-vs-imu", f"wheel speed changes that {imu.name} does not feel: "
                           f"{text}: wheel slip, or a wrong wheel radius/ticks", imu=imu.name,
                           intervals=[[ctx.bag_time(a * 1e9), ctx.bag_time(b * 1e9)] for a, b, _ in jumps],
                           worst=[w for _, _, w in jumps])
