"""Failure tests on a newly solved keyframe, as IMU-preintegration systems do them (LIO-SAM resets on a speed
above 30 m/s or a bias norm above 1.0; VINS-Mono on |ba| > 2.5, |bg| > 1.0): each returns the test's name and
a message with the values, or None when the state is healthy."""
from __future__ import annotations

import numpy as np


def finite(pose, vel, bias) -> bool:
    return bool(np.all(np.isfinite(pose.matrix())) and np.all(np.isfinite(vel))
                and np.all(np.isfinite(bias.vector())))


def bias_ok(bias, f: dict) -> bool:
    b = np.asarray(bias.vector())
    return bool(np.all(np.isfinite(b)) and np.linalg.norm(b[:3]) <= f["max_accel_bias"]
                and np.linalg.norm(b[3:]) <= f["max_gyro_bias"])


def check(pose, vel, bias, f: dict) -> tuple[str, str] | None:
    """(test, message) of the first failed test, or None. `f`: the [failure] config table."""
    if not finite(pose, vel, bias):
        return "finite", (f"non-finite estimate (position {np.asarray(pose.translation()).round(3).tolist()}, "
                          f"velocity {np.asarray(vel).round(3).tolist()})")
    speed = float(np.linalg.norm(vel))
    if speed > f["max_speed"]:
        return "speed", f"speed {speed:.3g} m/s > failure.max_speed {f['max_speed']:g}"
    b = np.asarray(bias.vector())
    ba, bg = float(np.linalg.norm(b[:3])), float(np.linalg.norm(b[3:]))
    if ba > f["max_accel_bias"]:
        return "accel-bias", f"accelerometer bias |ba| = {ba:.3g} m/s^2 > failure.max_accel_bias {f['max_accel_bias']:g}"
    if bg > f["max_gyro_bias"]:
        return "gyro-bias", f"gyro bias |bg| = {bg:.3g} rad/s > failure.max_gyro_bias {f['max_gyro_bias']:g}"
    return None
