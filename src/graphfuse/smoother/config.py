"""Smoother configuration (TOML), validated like the scenarios: errors name the file, key, expected, found.

Every key has a default, so the smoother runs on any bag without a config file.
"""
from __future__ import annotations

from graphfuse.config import B, F, I, S, V, load_toml, validate

SCHEMA = {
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
        "initial_gyro_bias_sigma": F(0.02, min=1e-6, max=10.0),
        "initial_accel_bias_sigma": F(0.1, min=1e-6, max=100.0),
        "timeout": F(0.1, min=0.001, max=100.0, help="seconds without IMU samples before an interval counts as a dropout"),
    },
    "wheel": {
        "robust": S("none", choices=("none", "huber", "cauchy")),
        "robust_k": F(1.345, min=0.01, max=100.0, help="kernel width in sigmas"),
        "covariance_scale": F(1.0, min=1e-6, max=1e6),
        "default_sigmas": V(3, [0.05, 0.05, 0.05], min=1e-9, help="vx vy wz sigmas when messages carry no covariance"),
        "min_sigma_xy": F(1e-4, min=1e-9, max=1.0),
        "min_sigma_yaw": F(1e-5, min=1e-9, max=1.0),
        "timeout": F(0.2, min=0.001, max=100.0, help="seconds between messages beyond which twist is not integrated"),
    },
    "planar": {
        "roll_pitch_sigma": F(0.002, min=1e-9, max=10.0, help="rad per keyframe step"),
        "z_sigma": F(0.002, min=1e-9, max=10.0, help="m per keyframe step"),
    },
    "prior": {
        "position_sigma": F(1e-4, min=1e-9, max=1e3),
        "yaw_sigma": F(1e-4, min=1e-9, max=10.0),
        "roll_pitch_sigma": F(0.01, min=1e-9, max=10.0),
        "velocity_sigma": F(0.05, min=1e-9, max=100.0),
    },
    "scan": {
        "enabled": B(False, help="scan-match factors between keyframes (the smoother-scan estimator sets it)"),
        "topic": S("", help="sensor_msgs/LaserScan topic; empty: the only one"),
        "every": I(1, min=1, max=100, help="a scan-match factor X(k-N) -> X(k) every N keyframes"),
        "max_offset": F(0.02, min=0.0, max=1.0, help="s: largest scan-stamp to keyframe-time offset used"),
        "max_correspondence": F(0.5, min=0.01, max=10.0, help="m"),
        "degenerate_ratio": F(1e-2, min=0.0, max=1.0, help="Hessian eigenvalue ratio below which a direction "
                                                           "is unobservable"),
        "degenerate_sigma": F(10.0, min=1e-3, max=1e4, help="m: sigma reported along an unobservable direction"),
        "covariance_scale": F(1.4, min=1e-3, max=1e3, help="on sigma^2 H^-1; 1.4 from Monte-Carlo re-matching"),
        "min_sigma_xy": F(1e-3, min=1e-9, max=1.0, help="m, added to the ICP covariance"),
        "min_sigma_yaw": F(1e-3, min=1e-9, max=1.0, help="rad, added: bounds the information (ICP yaw bias ~ 0.3 mrad)"),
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
    cfg["_path"] = str(path) if path else None
    return cfg
