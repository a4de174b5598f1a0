"""Smoother configuration (TOML), validated like the scenarios: errors name the file, key, expected, found.

Every key has a default, so the smoother runs on any bag without a config file. Which measurements are fused
can come from robot_localization's parameter YAML instead (`[sensors] robot_localization = "ekf.yaml"`, or the
YAML given directly as the config): see selection.py.
"""
from __future__ import annotations

from dataclasses import fields

from graphfuse.config import B, F, I, S, V, load_toml, validate
from graphfuse.limits import PHYSICAL
from graphfuse.sensor_health import HealthConfig


def _guard_schema() -> dict:
    """The [guard] table: the sensor-health monitor's options (graphfuse.sensor_health), its defaults and help."""
    out = {}
    for f in fields(HealthConfig):
        d, h = f.default, HealthConfig.HELP[f.name]
        out[f.name] = B(d, help=h) if isinstance(d, bool) else I(d, min=1, max=10**6, help=h) if isinstance(d, int) \
            else F(d, min=-1.0, max=1e6, help=h)
    return out

SCHEMA = {
    "sensors": {
        "robot_localization": S("", help="robot_localization parameter YAML (relative to this file) that selects "
                                         "the measurements, as the EKF reads it; empty: the defaults below"),
    },
    "topics": {
        "odom": S("", help="nav_msgs/Odometry topic; empty: detect the one non-truth Odometry topic"),
        "imu": S("", help="sensor_msgs/Imu topic; empty: detect the one Imu topic"),
    },
    "keyframes": {
        "rate": F(10.0, min=0.1, max=200.0, help="keyframes per second"),
    },
    "solver": {
        "kind": S("isam2", choices=("isam2", "fixed_lag", "batch")),
        "lag": F(5.0, min=0.2, max=1e6, help="fixed_lag: smoother window, seconds"),
        "relinearize_threshold": F(0.1, min=0.0, max=10.0),
        "relinearize_skip": I(10, min=1, max=1000),
        "marginals_every": I(1, min=1, max=1000, help="online marginal covariance every N keyframes (others reuse it)"),
    },
    "imu": {
        "gyro_noise_density": F(0.0, min=0.0, max=1.0, help="rad/s/sqrt(Hz); 0: from the message covariance"),
        "accel_noise_density": F(0.0, min=0.0, max=10.0, help="m/s^2/sqrt(Hz); 0: from the message covariance"),
        "gyro_noise_density_default": F(0.005, min=1e-6, max=1.0, help="used when messages carry no covariance"),
        "accel_noise_density_default": F(0.05, min=1e-6, max=10.0),
        "gyro_bias_random_walk": F(1e-4, min=1e-9, max=1.0, help="rad/s^2/sqrt(Hz)"),
        "accel_bias_random_walk": F(1e-3, min=1e-9, max=10.0, help="m/s^3/sqrt(Hz)"),
        "integration_sigma": F(1e-4, min=0.0, max=1.0),
        "gravity": F(9.81, min=0.0, max=30.0),
        "max_angular_rate": F(PHYSICAL.max_angular_rate, min=0.1, max=1e4, help="rad/s: a gyro sample beyond it is dropped (2000 deg/s, "
                                                           "a MEMS gyro's largest full scale)"),
        "max_acceleration": F(PHYSICAL.max_acceleration, min=1.0, max=1e5, help="m/s^2: an accelerometer sample beyond it is dropped "
                                                            "(16 g full scale)"),
        "noise_from_data": B(True, help="use the spread measured in the data when it is over twice the message's "
                                        "sigma (vibration the driver does not report)"),
        "noise_window": F(0.1, min=0.01, max=10.0, help="s: window of that spread estimate"),
        "initial_gyro_bias_sigma": F(0.02, min=1e-6, max=10.0),
        "initial_accel_bias_sigma": F(0.1, min=1e-6, max=100.0),
        "timeout": F(0.1, min=0.001, max=100.0, help="seconds without IMU samples before an interval counts as a dropout"),
        "integration": S("midpoint", choices=("midpoint", "forward"),
                         help="value of the IMU between two samples: midpoint (linear between them, at each "
                              "piece's middle); forward (each sample held until the next: lags a ramp by half a "
                              "sample period)"),
        "orientation": S("auto", choices=("auto", "none", "roll_pitch", "full"),
                         help="IMU orientation factors without a YAML; auto: roll, pitch, yaw when the messages "
                              "carry an orientation (REP-145 orientation_covariance[0] != -1)"),
        "orientation_min_sigma": F(0.001, min=1e-6, max=10.0, help="rad: floor on the message's roll/pitch sigma "
                                                                      "(far above gtsam's 1e-8 hard-constraint limit)"),
        "yaw_min_sigma": F(0.002, min=1e-6, max=10.0, help="rad: floor on the message's yaw sigma"),
        "yaw_robust_k": F(1.345, min=0.01, max=100.0, help="Huber width of the yaw factor, sigmas "
                                                            "(magnetometer disturbances)"),
    },
    "wheel": {
        "robust": S("none", choices=("none", "huber", "cauchy")),
        "robust_k": F(1.345, min=0.01, max=100.0, help="kernel width in sigmas"),
        "covariance_scale": F(1.0, min=1e-6, max=1e6),
        "default_sigmas": V(3, [0.05, 0.05, 0.05], min=1e-9, help="vx vy wz sigmas when messages carry no covariance"),
        "max_speed": F(PHYSICAL.max_speed, min=0.01, max=1e4, help="m/s: a twist beyond it (vx or vy) is dropped"),
        "max_yaw_rate": F(PHYSICAL.max_yaw_rate, min=0.01, max=1e4, help="rad/s: a twist whose wz is beyond it is dropped"),
        "min_twist_sigmas": V(3, [0.0, 0.0, 0.0], min=0.0, help="vx vy wz: per-axis floor on the messages' twist "
                                                               "sigmas (a driver that claims too little; 0: none)"),
        "min_sigma_xy": F(1e-4, min=1e-9, max=1.0),
        "min_sigma_yaw": F(1e-5, min=1e-9, max=1.0),
        "timeout": F(0.2, min=0.001, max=100.0, help="seconds between messages beyond which twist is not integrated"),
    },
    "ground": {
        "two_d_mode": B(False, help="planar world (robot_localization's two_d_mode; the YAML's value wins): "
                                    "roll, pitch and relative z held near zero"),
        "roll_pitch_sigma": F(0.002, min=1e-9, max=10.0, help="two_d_mode: relative roll/pitch, rad per keyframe"),
        "level_sigma": F(0.01, min=1e-9, max=10.0, help="two_d_mode: absolute roll/pitch, rad"),
        "tilt_random_walk": F(0.05, min=1e-9, max=10.0, help="3D ground: relative roll/pitch, rad/sqrt(s)"),
        "vertical_sigma": F(0.002, min=1e-9, max=10.0, help="body-frame vertical motion per keyframe, m (a ground "
                                                            "rover does not move along its own z), unless the "
                                                            "odometry's vz is fused"),
    },
    "standstill": {
        "enabled": B(True, help="zero-velocity factor while the wheels and the IMU agree the rover stands"),
        "max_speed": F(0.01, min=0.0, max=10.0, help="m/s: wheel speed below which the rover may stand"),
        "max_yaw_rate": F(0.01, min=0.0, max=10.0, help="rad/s"),
        "max_gyro_std": F(0.05, min=0.0, max=10.0, help="rad/s: gyro spread within a keyframe interval"),
        "max_accel_std": F(0.5, min=0.0, max=100.0, help="m/s^2: accelerometer spread within the interval"),
        "velocity_sigma": F(0.005, min=1e-6, max=10.0, help="m/s of the zero-velocity factor"),
        "rotation_sigma": F(1e-4, min=1e-7, max=10.0, help="rad per keyframe of the no-rotation factor"),
    },
    "failure": {
        "max_speed": F(10.0, min=0.01, max=1e4, help="m/s: a faster estimate is a failure"),
        "max_accel_bias": F(1.0, min=1e-6, max=100.0, help="m/s^2, norm (LIO-SAM resets above 1.0)"),
        "max_gyro_bias": F(0.5, min=1e-6, max=100.0, help="rad/s, norm"),
        "max_initial_tilt_deg": F(45.0, min=1.0, max=180.0, help="gravity at rest further than this from the base's "
                                                                 "up axis: a wrong mount or axis sign (ERROR)"),
        "step_gate": F(1e-9, min=0.0, max=0.5, help="tail probability of the chi-square gate on the wheel-vs-IMU "
                                                    "step; an IMU interval beyond it (and beyond the physical "
                                                    "bounds below) is rejected; 0: off"),
        "step_max_yaw_rate": F(3.0, min=0.0, max=1e4, help="rad/s: wheel-vs-IMU yaw disagreement that is impossible"),
        "step_max_speed": F(3.0, min=0.0, max=1e4, help="m/s: wheel-vs-IMU position disagreement per second"),
        "max_consecutive_resets": I(5, min=1, max=1000000, help="resets on this many consecutive keyframes: the IMU "
                                                                 "is not fused from there on (ERROR)"),
        "reset_position_sigma": F(0.5, min=1e-6, max=1e3, help="m: prior after a reset"),
        "reset_rotation_sigma": F(0.1, min=1e-6, max=10.0, help="rad"),
        "reset_velocity_sigma": F(1.0, min=1e-6, max=100.0, help="m/s"),
    },
    "prior": {
        "position_sigma": F(1e-4, min=1e-9, max=1e3),
        "yaw_sigma": F(1e-4, min=1e-9, max=10.0),
        "roll_pitch_sigma": F(0.01, min=1e-9, max=10.0, help="rad, when roll/pitch come from the IMU orientation "
                                                             "or from gravity at rest"),
        "unknown_tilt_sigma": F(0.1, min=1e-9, max=10.0, help="rad, when neither is available and the start is "
                                                              "taken as level"),
        "velocity_sigma": F(0.05, min=1e-9, max=100.0),
    },
    "scan": {
        "enabled": B(False, help="scan-match factors between keyframes (the smoother-scan estimator sets it)"),
        "topic": S("", help="sensor_msgs/LaserScan topic; empty: the only one"),
        "every": I(1, min=1, max=100, help="a scan-match factor X(k-N) -> X(k) every N keyframes"),
        "max_offset": F(0.0, min=0.0, max=1.0, help="s: largest scan-stamp to keyframe-time offset used (0: half the "
                                                    "keyframe interval, so a scan off the grid still finds its "
                                                    "keyframe)"),
        "max_correspondence": F(0.5, min=0.01, max=10.0, help="m"),
        "degenerate_ratio": F(1e-2, min=0.0, max=1.0, help="Hessian eigenvalue ratio below which a direction "
                                                           "is unobservable"),
        "degenerate_sigma": F(10.0, min=1e-3, max=1e4, help="m: sigma reported along an unobservable direction"),
        "covariance_scale": F(1.4, min=1e-3, max=1e3, help="on sigma^2 H^-1; 1.4 from Monte-Carlo re-matching"),
        "min_sigma_xy": F(1e-3, min=1e-9, max=1.0, help="m, added to the ICP covariance"),
        "min_sigma_yaw": F(1e-3, min=1e-9, max=1.0, help="rad, added: bounds the information (ICP yaw bias ~ 0.3 mrad)"),
        "degenerate_min_sigma_yaw": F(2e-4, min=1e-9, max=1.0, help="rad, added instead of min_sigma_yaw to a "
                                      "degenerate (corridor) match: its yaw from two long walls is good to ~0.05 mrad "
                                      "on straights, and 1 mrad per match would leave the heading to the gyro"),
        "degenerate_sigma_yaw_per_rad": F(0.05, min=0.0, max=10.0, help="rad of yaw sigma per rad of matched "
                                          "rotation, added to a degenerate match (ICP under-measures turns by ~0.5 %)"),
        "min_fitness": F(0.5, min=0.0, max=1.0, help="below it the match is not used"),
    },
    "loop_closure": {
        "enabled": B(False),
        "every": I(10, min=1, max=10000, help="keyframes between closure searches (bounds the cost)"),
        "min_separation": F(15.0, min=0.0, max=1e6, help="s: a candidate is at least this much older"),
        "overlap_radius": F(1.0, min=0.0, max=100.0, help="m: poses this far apart still see the same walls"),
        "gate": F(0.99, min=0.5, max=0.999999, help="chi-square probability of the candidate gate"),
        "max_candidates": I(2, min=1, max=50),
        "min_fitness": F(0.7, min=0.0, max=1.0),
        "max_rmse": F(0.05, min=0.001, max=10.0, help="m"),
        "agreement_gate": F(0.999, min=0.5, max=0.999999999, help="ICP vs predicted relative pose"),
        "cauchy_k": F(2.0, min=0.01, max=100.0, help="Cauchy kernel width, sigmas"),
        "post_gate": F(0.999, min=0.5, max=0.999999999, help="after the update, remove a closure whose "
                                                            "residual chi2 (3 dof) is above this quantile"),
        "min_sigma_xy": F(0.02, min=1e-6, max=10.0, help="m, added to a closure's ICP covariance"),
        "min_sigma_yaw": F(0.01, min=1e-6, max=10.0, help="rad, added"),
        "allow_degenerate": B(True, help="a degenerate (corridor) match may close its observable directions"),
        "same_floor_z_sigma": F(0.01, min=1e-6, max=1e3, help="m: relative z of a revisit (planar rover); "
                                                              "1e3 turns the same-floor factor off"),
        "same_floor_roll_pitch_sigma": F(0.005, min=1e-6, max=1e3, help="rad"),
        "min_interval": F(5.0, min=0.0, max=1e6, help="s between two accepted closures"),
        "extra_iterations": I(2, min=0, max=20, help="extra iSAM2 updates after a closure"),
        "record_trajectories": B(False, help="keep the trajectory before/after each closure in meta "
                                             "(for ATE-before/after evaluation)"),
    },
    "guard": _guard_schema(),
    "time_offset": {
        "enabled": B(False, help="estimate the IMU-to-odometry time offset td online, one scalar state in the graph "
                                 "(smoother/time_offset.py); td > 0: IMU stamps late relative to the odometry"),
        "prior_sigma": F(0.1, min=1e-6, max=10.0, help="s: prior on td around 0 (after a reset: around the last "
                                                       "estimate)"),
        "max": F(0.5, min=1e-3, max=10.0, help="s: |td| beyond it is reported (WARN) and the wheel data are not "
                                               "shifted by it: a clock that far off is a fault to fix"),
        "relinearize_threshold": F(0.002, min=1e-6, max=1.0, help="s: iSAM2 relinearizes td when it moved by more "
                                                                   "(every wheel factor holds td: keep it coarse)"),
        "restamp_step": F(0.01, min=1e-5, max=1.0, help="s: the wheel data are shifted again by the estimate when "
                          "it moved by more than this and 2 sigma from the shift in use (iSAM2; the factors made "
                          "with another shift are measured again)"),
        "twist_change_p": F(1e-3, min=0.0, max=1.0, help="a moving step's wheel factor carries td only where the "
                            "IMU sees its twist change (yaw rate, body velocity against the step before) beyond its "
                            "noise at this chi-square tail probability; elsewhere the plain factor (a shifted one "
                            "fits the estimated twist's noise: false information, a bias); 0: every moving step"),
        "settle_sigma": F(0.005, min=1e-6, max=1.0, help="s: td's marginal sigma below which it counts as settled "
                                                          "(an OK diagnostic, once), after a whole consistency_window "
                                                          "without a violation"),
        "consistency_window": F(5.0, min=0.1, max=3600.0, help="s: the estimate's move over this window is checked "
                                "against what its own sigma allowed (sqrt(sigma_then^2 - sigma_now^2 + floor^2)); "
                                "settled needs a window without a violation, a violation after it is a WARN"),
        "consistency_floor": F(0.002, min=0.0, max=1.0, help="s: added to the allowed move (re-stamping and "
                               "relinearization steps)"),
        "consistency_z": F(4.0, min=0.5, max=100.0, help="a move beyond this many allowed sigmas violates the check"),
        "output_clock": S("odom", choices=("odom", "imu"), help="clock of the logged poses: odom shifts each "
                          "keyframe by td onto the odometry's clock; imu logs the states as estimated"),
    },
    "dropout": {
        "velocity_random_walk": F(1.0, min=1e-6, max=100.0,
                                  help="m/s per sqrt(s): keeps velocity determined while the IMU is missing"),
    },
}


def load_smoother_config(path: str | None = None, **overrides) -> dict:
    """Validated config dict; `overrides` are dotted keys, e.g. {"solver.kind": "fixed_lag"}."""
    doc = load_toml(path) if path else {}
    for dotted, value in overrides.items():
        table, _, key = dotted.rpartition(".")
        node = doc
        for part in table.split(".") if table else []:
            node = node.setdefault(part, {})
        node[key] = value
    cfg = validate(doc, SCHEMA, str(path) if path else "smoother config")
    cfg["_guard"] = HealthConfig.from_options(cfg["guard"], str(path) if path else "smoother config")
    cfg["_path"] = str(path) if path else None
    return cfg
