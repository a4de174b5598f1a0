"""Physical limits: the values no real ground rover or IMU reports. Every estimator sets aside a measurement beyond
them (with a diagnostic naming topic, message, field and value) and the checker reports the same messages in the
same words. Each is an estimator option too (EKF options, smoother TOML, AMCL YAML); these are the defaults."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PhysicalLimits:
    max_speed: float = 10.0           # m/s: far above any ground rover this workbench models
    max_yaw_rate: float = 10.0        # rad/s of the wheel odometry's yaw rate
    max_angular_rate: float = 35.0    # rad/s: 2000 deg/s, a MEMS gyro's largest full scale
    max_acceleration: float = 160.0   # m/s^2: 16 g, an accelerometer's usual largest full scale
    max_position: float = 1e6         # m: a pose this far from its frame's origin is corrupt, not a drive
    max_gyro_bias: float = 0.1        # rad/s (5.7 deg/s): beyond a MEMS gyro's turn-on bias; an estimate this
                                      #   large absorbs a disagreement between sensors, not a drift


PHYSICAL = PhysicalLimits()


def beyond(field: str, limit: float, unit: str) -> str:
    """The words estimators and the checker use for a value beyond its limit."""
    return f"{field} beyond the physical limit {limit:g} {unit}"
