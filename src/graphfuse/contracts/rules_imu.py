"""Rules on the IMU: spikes and rate units per topic, gravity and the gyro bias at rest (the standstills come from
the wheel odometry), and the mount yaw against the wheels' forward acceleration."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from graphfuse.contracts.limits import GRAVITY
from graphfuse.contracts.rule import rule
from graphfuse.contracts.rules_topics import report_spikes
from graphfuse.contracts.signals import despike, mean_with_sigma, mount_yaw_fit, stationary_segments
from graphfuse.io.messages import IMU
from graphfuse.recording import Topic

if TYPE_CHECKING:
    from graphfuse.contracts.checker import _Context


@rule("imu-outliers", ("outliers",), "isolated spikes in the gyro and accelerometer, per axis",
      limits=("spike_sigmas", "gyro_spike_floor", "accel_spike_floor"), per_topic=True, types=(IMU,))
def check_imu_spikes(ctx: _Context, topic: Topic) -> None:
    report_spikes(ctx, topic, "angular_velocity", ctx.limits.gyro_spike_floor, "rad/s")
    report_spikes(ctx, topic, "linear_acceleration", ctx.limits.accel_spike_floor, "m/s^2")


@rule("gyro-units", ("units",), "gyro rates too large for a ground rover: degrees/s read as rad/s",
      limits=("max_gyro_rate",), per_topic=True, types=(IMU,))
def check_gyro_units(ctx: _Context, topic: Topic) -> None:
    w = topic.data["angular_velocity"]
    fin = np.isfinite(w).all(axis=1)
    if fin.any() and float(np.max(np.abs(w[fin]))) > ctx.limits.max_gyro_rate:
        ctx.report.add("warn", topic.name, "units", f"angular velocity reaches {float(np.max(np.abs(w[fin]))):.1f} "
                       f"rad/s: degrees/s instead of rad/s?", max_rate=float(np.max(np.abs(w[fin]))))


def _standstills(ctx: _Context) -> list[tuple[float, float]]:
    """The wheel odometry's standstills (s): speed and yaw rate below their tolerances long enough."""
    odom = ctx.wheel()
    if odom is None or len(odom) < 2:
        return []
    lim = ctx.limits
    # Despiked first: one outlier in the wheel speed must not split a stationary segment.
    return stationary_segments(odom.t, despike(np.linalg.norm(odom.data["linear"], axis=1)),
                               despike(odom.data["angular"][:, 2]), min_duration_s=lim.still_min_duration_s,
                               speed_tol=lim.still_max_speed, rate_tol=lim.still_max_yaw_rate)


@rule("imu-physics", ("gravity", "rep103-gravity", "gyro-bias"),
      "at rest (else over the whole bag): gravity's magnitude (units, removed) and direction in the base frame "
      "(REP-103 z up, mount tilt), and the gyro bias in the IMU's axes",
      limits=("still_min_duration_s", "still_max_speed", "still_max_yaw_rate", "still_margin_s",
              "still_min_imu_samples", "gravity_tolerance", "gravity_in_g_low", "gravity_in_g_high",
              "gravity_removed_below", "gravity_direction_min", "gravity_down_z", "gravity_tilt_z",
              "gyro_bias_sigmas", "gyro_bias_floor"))
def check_imu_physics(ctx: _Context) -> None:
    rep, lim = ctx.report, ctx.limits
    segs = _standstills(ctx)
    for imu in ctx.imus:
        name = imu.name
        acc, mounted = ctx.imu_in_base(imu, "linear_acceleration")
        t = imu.t
        fin = np.isfinite(acc).all(axis=1)
        still = np.zeros(len(imu), bool)
        margin = lim.still_margin_s
        for a, b in segs:
            if b - a > 2 * margin:
                still |= (t >= a + margin) & (t <= b - margin)
        at_rest = still.sum() >= lim.still_min_imu_samples
        use = (still if at_rest else np.ones(len(imu), bool)) & fin
        if use.sum() >= 2:
            g = acc[use].mean(axis=0)
            mag = float(np.linalg.norm(g))
            where = "at rest" if at_rest else "averaged over the whole bag"
            if abs(mag - GRAVITY) <= lim.gravity_tolerance:
                rep.add("ok", name, "gravity", f"gravity magnitude {mag:.2f} m/s^2 {where}", magnitude=mag)
            elif lim.gravity_in_g_low <= mag <= lim.gravity_in_g_high:
                rep.add("error", name, "gravity", f"gravity magnitude {mag:.3f} {where}: accelerations are in g, not "
                        f"m/s^2", magnitude=mag)
            elif mag < lim.gravity_removed_below:
                rep.add("warn", name, "gravity", f"gravity magnitude {mag:.2f} m/s^2 {where}: gravity is already "
                        f"removed (REP-145 wants it present)", magnitude=mag)
            else:
                rep.add("error", name, "gravity", f"gravity magnitude {mag:.2f} m/s^2 {where}, expected about "
                        f"{GRAVITY:.2f}: wrong units or scale", magnitude=mag)
            if mag > lim.gravity_direction_min and mounted:
                up = g / mag
                if up[2] < lim.gravity_down_z:
                    rep.add("error", name, "rep103-gravity",
                            f"at rest gravity reads {g[2]:+.2f} m/s^2 on {ctx.base} z: "
                            f"the IMU's z axis points down (NED?); REP-103 wants z up (+9.81 at rest)",
                            gravity_base=g.tolist())
                elif up[2] < lim.gravity_tilt_z:
                    rep.add("warn", name, "rep103-gravity",
                            f"at rest gravity in {ctx.base} is ({g[0]:+.2f}, {g[1]:+.2f}, "
                            f"{g[2]:+.2f}) m/s^2: tilted by {math.degrees(math.acos(max(-1, min(1, up[2])))):.0f} deg; "
                            f"wrong mount rotation?", gravity_base=g.tolist())
        # Stationary gyro bias, in the IMU's own axes (a bias belongs to the sensor).
        if not at_rest:
            rep.add("ok", name, "gyro-bias", "no stationary segment of at least 2 s in the wheel odometry: gyro bias "
                    "not estimated")
            continue
        gyro = imu.data["angular_velocity"][still]
        est = [mean_with_sigma(gyro[:, k]) for k in range(3)]
        bias = [e[0] for e in est]
        sigma = [e[1] for e in est]
        seg = max(segs, key=lambda s: s[1] - s[0])
        vals = dict(bias=bias, sigma=sigma, samples=int(still.sum()), segments=[[ctx.bag_time(a * 1e9),
                    ctx.bag_time(b * 1e9)] for a, b in segs], frame=str(imu.frame_id[0]))
        text = ", ".join(f"{ax} {b:+.4f} +- {s:.4f}" for ax, b, s in zip("xyz", bias, sigma))
        big = [k for k in range(3) if math.isfinite(sigma[k])
               and abs(bias[k]) > max(lim.gyro_bias_sigmas * sigma[k], lim.gyro_bias_floor)]
        if big:
            drift = max(abs(bias[k]) for k in big) * 60.0
            rep.add("warn", name, "gyro-bias", f"stationary gyro bias (rad/s, {imu.frame_id[0]} axes, "
                    f"{int(still.sum())} samples from {ctx.bag_time(seg[0] * 1e9):.1f} s): {text}; uncorrected "
                    f"it turns heading by {math.degrees(drift):.1f} deg/min", **vals)
        else:
            rep.add("ok", name, "gyro-bias", f"stationary gyro bias (rad/s, {imu.frame_id[0]} axes): {text}", **vals)


@rule("imu-mount", ("imu-mount",),
      "the static TF's IMU mount yaw against the heading of the IMU's forward acceleration, fitted to the wheel "
      "speed (a yaw mount error is invisible to gravity and to the gyro's turn axis)",
      limits=("mount_smooth_s", "mount_min_accel", "mount_min_correlation", "mount_yaw_tolerance_deg"))
def check_imu_mount(ctx: _Context) -> None:
    lim = ctx.limits
    for odom, imu, acc in ctx.wheel_and_mounted_accels():
        v = odom.data["linear"][:, 0]
        psi, corr, rms = mount_yaw_fit(odom.t, v, imu.t, acc[:, :2], smooth_s=lim.mount_smooth_s)
        if not math.isfinite(psi) or rms < lim.mount_min_accel or not corr >= lim.mount_min_correlation:
            ctx.report.add("ok", imu.name, "imu-mount", f"IMU mount yaw not checked: too little forward "
                           f"acceleration to fit (rms {rms:.2f} m/s^2) or a poor fit (correlation {corr:.2f})")
            continue
        deg = math.degrees(psi)
        values = dict(yaw_fit_deg=deg, correlation=corr, frame=str(imu.frame_id[0]))
        if abs(deg) > lim.mount_yaw_tolerance_deg:
            ctx.report.add("warn", imu.name, "imu-mount", f"the IMU's forward acceleration points {deg:+.0f} deg "
                           f"from {ctx.base}'s x axis through the static TF (fit to the wheel speed, correlation "
                           f"{corr:.2f}): the mount yaw of {imu.frame_id[0]} is probably wrong; turning its "
                           f"rotation by {-deg:+.0f} deg about {ctx.base}'s z would fit", **values)
        else:
            ctx.report.add("ok", imu.name, "imu-mount", f"IMU forward acceleration agrees with the mount "
                           f"({deg:+.1f} deg, correlation {corr:.2f})", **values)
