"""Every threshold the input checker applies, in one frozen dataclass: its unit and why that value.

`LIMITS` is what `check_recording` uses unless it is given another `CheckLimits` (e.g.
`dataclasses.replace(LIMITS, time_offset_error_s=0.05)`); `graphfuse check --list` prints them with the rules
that read them. The physical limits every estimator shares (graphfuse.limits.PHYSICAL) stay there: the
physical-limits rule reads them from there, so the checker and the estimators set aside the same messages.

Numerical guards inside the signal maths (a floor against dividing by zero, a grid step, an FFT size) are not
verdict thresholds and stay next to the maths in graphfuse.contracts.signals.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

# Standard gravity (m/s^2, CGPM 1901): what an accelerometer at rest reads in magnitude.
GRAVITY = 9.80665


def _limit(value: float, unit: str, why: str):
    """A CheckLimits field: its default, unit and reason (read by `graphfuse check --list`)."""
    return field(default=value, metadata={"unit": unit, "why": why})


@dataclass(frozen=True)
class CheckLimits:
    # ---- stamps and gaps (every input topic) ----------------------------------------------------------------
    gap_timeout_s: float = _limit(
        0.5, "s", "a silence longer than this is a gap (graphfuse check --timeout)")
    stamp_ahead_ms: float = _limit(
        1.0, "ms", "a header stamp later than its receive time by more than this is a publisher clock offset "
                   "(below it: rounding)")
    stamp_lag_ms: float = _limit(
        200.0, "ms", "a median header-to-receive lag above this makes a filter fuse stale data")

    # ---- covariances and quaternions --------------------------------------------------------------------------
    cov_tiny_variance: float = _limit(
        1e-12, "unit^2", "a variance below this claims an implausible certainty (a placeholder, not a sensor)")
    cov_tiny_share: float = _limit(
        0.5, "fraction of messages", "cov-tiny is reported when more messages than this are tiny: a dead-reckoned "
                                     "pose may start near zero, a typical message must not")
    cov_relative_tolerance: float = _limit(
        1e-9, "x largest entry", "asymmetry and negative eigenvalues smaller than this are float rounding")
    quaternion_zero_norm: float = _limit(
        1e-6, "norm", "a quaternion shorter than this is all zeros (a driver that never sets orientation)")
    quaternion_norm_tolerance: float = _limit(
        1e-3, "norm", "| |q| - 1 | beyond this is not float32 rounding: the quaternion is not a rotation")

    # ---- outlier spikes ---------------------------------------------------------------------------------------
    spike_sigmas: float = _limit(
        15.0, "robust sigma", "a sample this many MADs from the running median, neighbours agreeing, is a spike")
    wheel_speed_spike_floor: float = _limit(
        0.2, "m/s", "wheel speed spikes smaller than this are wheel-tick quantisation noise")
    wheel_rate_spike_floor: float = _limit(
        0.2, "rad/s", "wheel yaw-rate spikes smaller than this are wheel-tick quantisation noise")
    gyro_spike_floor: float = _limit(
        0.1, "rad/s", "gyro spikes smaller than this are within a MEMS gyro's noise")
    accel_spike_floor: float = _limit(
        1.0, "m/s^2", "accelerometer spikes smaller than this are vibration, not a bad sample")

    # ---- units (plausible values, below the physical limits) ---------------------------------------------------
    max_wheel_speed: float = _limit(
        5.0, "m/s", "a forward wheel speed beyond this on a ground rover is wrong units or a runaway encoder")
    max_wheel_yaw_rate: float = _limit(
        6.0, "rad/s", "a wheel yaw rate beyond this is degrees/s read as rad/s")
    max_gyro_rate: float = _limit(
        20.0, "rad/s", "a gyro rate beyond this on a ground rover is degrees/s read as rad/s")

    # ---- REP-103: the twist against the pose's own motion --------------------------------------------------------
    rep103_min_samples: int = _limit(
        10, "messages", "fewer finite, time-ordered odometry messages than this give no motion to compare")
    rep103_min_pose_std: float = _limit(
        1e-3, "m/s or rad/s", "a pose-derived rate varying less than this has no sign to compare")
    rep103_min_twist_std: float = _limit(
        1e-6, "m/s or rad/s", "a twist varying less than this is constant (e.g. unset): nothing to correlate")
    opposite_sign_correlation: float = _limit(
        -0.5, "correlation", "a correlation below this is the same motion with the opposite sign, not noise "
                             "(twist vs pose, IMU vs wheel yaw rate)")

    # ---- standstill, gravity and gyro bias ----------------------------------------------------------------------
    still_min_duration_s: float = _limit(
        1.0, "s", "a standstill shorter than this gives too few samples to average")
    still_max_speed: float = _limit(
        0.005, "m/s", "wheel speeds below this are standing still (above wheel-tick noise at rest)")
    still_max_yaw_rate: float = _limit(
        0.005, "rad/s", "wheel yaw rates below this are standing still")
    still_margin_s: float = _limit(
        0.5, "s", "each standstill is trimmed by this at both ends: clear of starts, stops and small time offsets")
    still_min_imu_samples: int = _limit(
        20, "samples", "fewer IMU samples at rest than this: gravity is averaged over the whole bag and the gyro "
                       "bias is not estimated")
    gravity_tolerance: float = _limit(
        0.5, "m/s^2", "a gravity magnitude within this of standard gravity is right (tilt, bias, vibration)")
    gravity_in_g_low: float = _limit(
        0.8, "m/s^2 as read", "a magnitude between this and gravity_in_g_high is 1 g read as m/s^2: accelerations in g")
    gravity_in_g_high: float = _limit(
        1.2, "m/s^2 as read", "upper end of the 'accelerations in g' band")
    gravity_removed_below: float = _limit(
        0.5, "m/s^2", "a magnitude below this at rest: gravity already removed (REP-145 wants it present)")
    gravity_direction_min: float = _limit(
        5.0, "m/s^2", "the gravity direction is judged only when the magnitude exceeds this")
    gravity_down_z: float = _limit(
        -0.8, "cos(angle)", "gravity's unit vector z below this in the base frame: the IMU's z points down (NED?)")
    gravity_tilt_z: float = _limit(
        0.9, "cos(angle)", "gravity's unit vector z below this (about 26 deg of tilt): a wrong mount rotation")
    gyro_bias_sigmas: float = _limit(
        5.0, "standard errors", "a stationary gyro mean beyond this many standard errors is a bias, not noise")
    gyro_bias_floor: float = _limit(
        0.002, "rad/s", "biases below this (7 deg/min) are not worth a warning")

    # ---- wheel yaw rate vs IMU yaw rate (sign, scale, time offset) ----------------------------------------------
    yaw_rate_min_odometry: int = _limit(
        10, "messages", "a wheel odometry with fewer messages than this is not compared with the IMU")
    yaw_rate_min_std: float = _limit(
        0.02, "rad/s", "a wheel yaw rate varying less than this is too little turning to correlate")
    offset_max_lag_s: float = _limit(
        0.5, "s", "the cross-correlation searches offsets up to this either way")
    offset_smooth_s: float = _limit(
        0.2, "s", "both yaw rates are smoothed (zero-phase) over this before correlating: wheel-tick noise")
    yaw_rate_min_correlation: float = _limit(
        0.8, "correlation", "below this the yaw rates agree too poorly for the peak's position to be an offset")
    time_offset_warn_s: float = _limit(
        0.01, "s", "an IMU offset beyond this (half a 50 Hz step) is reported as a warning")
    time_offset_error_s: float = _limit(
        0.03, "s", "an IMU offset beyond this lags a 1 rad/s turn by 1.7 deg: an error")
    yaw_rate_scale_tolerance: float = _limit(
        0.1, "fraction", "an IMU/wheel yaw-rate ratio further than this from 1: wrong track width or gyro scale")

    # ---- wheel speed vs IMU forward acceleration (slip) ---------------------------------------------------------
    slip_accel_difference: float = _limit(
        1.5, "m/s^2", "wheel-derived and IMU forward accelerations differing by more than this: slip or a wrong "
                      "wheel radius")
    slip_smooth_s: float = _limit(
        0.2, "s", "both accelerations are smoothed over this before comparing: differentiation noise")

    # ---- IMU mount yaw (forward acceleration against the wheels) -----------------------------------------------
    mount_smooth_s: float = _limit(
        0.5, "s", "the accelerations are smoothed over this before the fit")
    mount_min_accel: float = _limit(
        0.05, "m/s^2 rms", "the fit needs at least this much forward acceleration")
    mount_min_correlation: float = _limit(
        0.6, "correlation", "a fit correlating less than this says nothing about the mount")
    mount_yaw_tolerance_deg: float = _limit(
        15.0, "deg", "a mount yaw error beyond this moves a 1 m/s^2 push 0.26 m/s^2 sideways")

    # ---- TF ownership ----------------------------------------------------------------------------------------------
    tf_min_quaternion_norm: float = _limit(
        1e-9, "norm", "a TF rotation shorter than this has no yaw: the transform joins no publisher track")
    tf_track_position_tolerance: float = _limit(
        0.01, "m", "a transform within this of a track's constant-velocity prediction continues that publisher")
    tf_track_yaw_tolerance: float = _limit(
        0.01, "rad", "the same for yaw")
    tf_owner_min_share: float = _limit(
        0.02, "fraction of transforms", "tracks with fewer transforms than this are noise, not a publisher")
    tf_owner_match_m: float = _limit(
        0.005, "m", "a publisher whose median distance to an odometry's position is below this repeats it")

    # ---- robot_localization configs ----------------------------------------------------------------------------
    config_unknown_share: float = _limit(
        0.5, "fraction of messages", "a fused variable whose covariance is REP-145 'not provided' in more "
                                     "messages than this fuses an unknown")
    config_uninformative_variance: float = _limit(
        1e3, "unit^2", "a median variance at or above this is a driver's 'unmeasured' marker")

    def described(self) -> list[tuple[str, float, str, str]]:
        """(name, value, unit, why) of every field, in declaration order."""
        return [(f.name, getattr(self, f.name), f.metadata["unit"], f.metadata["why"]) for f in fields(self)]


LIMITS = CheckLimits()


def scientific(x: float) -> str:
    """A limit as the checker's messages write it: 1e3, 1e-12, 1.5e-3."""
    mantissa, exponent = f"{x:e}".split("e")
    return f"{mantissa.rstrip('0').rstrip('.')}e{int(exponent)}"
