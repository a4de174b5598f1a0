"""nav2_amcl's parameter YAML, read and validated (names, meanings and defaults as nav2's configuring-amcl page).

Accepted layouts: ROS 2 ``amcl: {ros__parameters: {...}}`` (any node name; the node whose parameters look like
AMCL's is used) or a flat mapping. Every error names the file, the key, what was expected and what was found.
nav2 parameters that have no meaning offline (tf_broadcast, transform_tolerance, save_pose_rate, ...) are
accepted silently; those graphfuse does not implement (beam model, beam skipping, omni model) are errors or
warnings as noted in README.md. graphfuse extensions (not in nav2) are marked "extension" below.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path

from graphfuse.config import load_yaml
from graphfuse.errors import GraphfuseError
from graphfuse.limits import PHYSICAL

DIFF_MODEL = "nav2_amcl::DifferentialMotionModel"
LASER_MODELS = ("likelihood_field", "likelihood_field_prob")


@dataclass
class AmclParams:
    # --- motion model (nav2: DifferentialMotionModel, Thrun's sample_motion_model_odometry)
    alpha1: float = 0.2          # rotation noise from rotation
    alpha2: float = 0.2          # rotation noise from translation
    alpha3: float = 0.2          # translation noise from translation
    alpha4: float = 0.2          # translation noise from rotation
    alpha5: float = 0.2          # omni only (accepted, unused)
    robot_model_type: str = DIFF_MODEL
    # --- laser model
    laser_model_type: str = "likelihood_field"
    z_hit: float = 0.5
    z_rand: float = 0.5
    z_short: float = 0.05        # beam model only (accepted, unused)
    z_max: float = 0.05          # beam model only (accepted, unused)
    lambda_short: float = 0.1    # beam model only (accepted, unused)
    sigma_hit: float = 0.2
    laser_likelihood_max_dist: float = 2.0
    laser_max_range: float = 100.0     # -1: the scan's range_max
    laser_min_range: float = -1.0      # -1: the scan's range_min
    max_beams: int = 60
    do_beamskip: bool = False
    # --- filter
    min_particles: int = 500
    max_particles: int = 2000
    pf_err: float = 0.05
    pf_z: float = 0.99
    resample_interval: int = 1
    update_min_d: float = 0.25
    update_min_a: float = 0.2
    recovery_alpha_slow: float = 0.0
    recovery_alpha_fast: float = 0.0
    # --- frames and topics
    global_frame_id: str = "map"
    odom_frame_id: str = "odom"
    base_frame_id: str = "base_footprint"
    scan_topic: str = "scan"
    map_topic: str = "map"
    # --- initial pose
    set_initial_pose: bool = False
    initial_pose: dict = field(default_factory=lambda: {"x": 0.0, "y": 0.0, "z": 0.0, "yaw": 0.0})
    # --- extensions (not nav2 parameters)
    odom_topic: str = "/wheel/odom"        # odom -> base_link source (nav2 reads it from TF)
    initial_cov_xx: float = 0.25           # ROS 1 amcl's names; nav2 hard-codes these three values
    initial_cov_yy: float = 0.25
    initial_cov_aa: float = (math.pi / 12) ** 2
    global_localization: bool = False      # nav2: the reinitialize_global_localization service at start
    random_seed: int = 0                   # every random draw comes from numpy Generator(random_seed)
    recovery_reset_averages: bool = True   # nav2: w_slow = w_fast = 0 after injecting; false: the book's Augmented_MCL
    selective_resampling: bool = False     # resample only when ESS < N/2 (nav2 has this flag, off by default)
    kld_bin_xy: float = 0.5                # KLD / cluster histogram cells (nav2: 0.5 m, 0.5 m, 10 deg)
    kld_bin_yaw: float = math.radians(10.0)
    cloud_snapshot_period: float = 1.0     # s between particle-cloud snapshots kept in the log (0: every update)
    cloud_snapshot_size: int = 200         # particles per snapshot (a systematic subsample)
    max_odom_speed: float = PHYSICAL.max_speed  # m/s: an odometry jump faster than this is a spike or a reset
    warnings: list = field(default_factory=list)


_SILENT = {"use_sim_time", "tf_broadcast", "transform_tolerance", "save_pose_rate", "always_reset_initial_pose",
           "first_map_only", "beam_skip_distance", "beam_skip_error_threshold", "beam_skip_threshold",
           "use_map_topic", "gui_publish_rate", "map_topic", "qos_overrides", "service_introspection_mode"}


def _where(path, key):
    return f"{path}: {key}"


def _coerce(path, key, value, default):
    def bad(expected):
        raise GraphfuseError(f"{_where(path, key)}: expected {expected}, found {type(value).__name__} {value!r}")

    if isinstance(default, bool):
        if not isinstance(value, bool):
            bad("true or false")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            bad("an integer")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            bad("a finite number")
        return float(value)
    if isinstance(default, str):
        if not isinstance(value, str):
            bad("a string")
        return value
    if isinstance(default, dict):
        if not isinstance(value, dict):
            bad("a mapping with x, y, z, yaw")
        out = dict(default)
        for k, v in value.items():
            if k not in default:
                raise GraphfuseError(f"{_where(path, key + '.' + str(k))}: unknown key (known: x, y, z, yaw)")
            out[k] = _coerce(path, f"{key}.{k}", v, 0.0)
        return out
    return value


def _check(p: AmclParams, path: str) -> None:
    def bad(key, expected):
        raise GraphfuseError(f"{_where(path, key)}: expected {expected}, found {getattr(p, key)!r}")

    for k in ("alpha1", "alpha2", "alpha3", "alpha4", "alpha5", "z_hit", "z_rand", "update_min_d", "update_min_a",
              "recovery_alpha_slow", "recovery_alpha_fast", "initial_cov_xx", "initial_cov_yy", "initial_cov_aa",
              "cloud_snapshot_period"):
        if getattr(p, k) < 0:
            bad(k, "a value >= 0")
    for k in ("sigma_hit", "laser_likelihood_max_dist", "pf_err", "pf_z", "kld_bin_xy", "kld_bin_yaw"):
        if getattr(p, k) <= 0:
            bad(k, "a value > 0")
    for k in ("recovery_alpha_slow", "recovery_alpha_fast"):
        if getattr(p, k) > 1:
            bad(k, "a value in [0, 1]")
    if p.z_hit + p.z_rand <= 0:
        bad("z_hit", "z_hit + z_rand > 0")
    if p.min_particles < 1:
        bad("min_particles", "an integer >= 1")
    if p.max_particles < p.min_particles:
        bad("max_particles", f"an integer >= min_particles ({p.min_particles})")
    if p.max_beams < 2:
        bad("max_beams", "an integer >= 2")
    if p.resample_interval < 1:
        bad("resample_interval", "an integer >= 1")
    if p.cloud_snapshot_size < 1:
        bad("cloud_snapshot_size", "an integer >= 1")
    if not (math.isfinite(p.max_odom_speed) and p.max_odom_speed > 0):
        bad("max_odom_speed", "a finite speed > 0 (m/s)")
    if p.laser_model_type not in LASER_MODELS:
        hint = " (the beam model is not implemented)" if p.laser_model_type == "beam" else ""
        bad("laser_model_type", "one of " + ", ".join(repr(m) for m in LASER_MODELS) + hint)
    if p.robot_model_type not in (DIFF_MODEL, "differential", "diff"):
        bad("robot_model_type", f"'{DIFF_MODEL}' (only the differential-drive model is implemented)")
    if p.do_beamskip:
        p.warnings.append(f"{path}: do_beamskip: beam skipping is not implemented; every selected beam is used")


def parse_params(doc, path: str = "<dict>") -> AmclParams:
    """AmclParams from a parsed YAML document (see module doc for the layouts)."""
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise GraphfuseError(f"{path}: expected a mapping of parameters, found {type(doc).__name__}")
    params = doc
    nodes = {k: v["ros__parameters"] for k, v in doc.items()
             if isinstance(v, dict) and isinstance(v.get("ros__parameters"), dict)}
    warnings = []
    if nodes:
        amclish = [k for k, v in nodes.items() if any(x in v for x in ("alpha1", "max_particles", "z_hit"))]
        name = "amcl" if "amcl" in nodes else (amclish[0] if amclish else next(iter(nodes)))
        params = nodes[name]
        others = [k for k in nodes if k != name]
        if others:
            warnings.append(f"{path}: using the parameters of node '{name}'; ignored node(s): {', '.join(others)}")
    defaults = AmclParams()
    known = {f.name: getattr(defaults, f.name) for f in fields(AmclParams) if f.name != "warnings"}
    values = {}
    for key, value in params.items():
        if key in known:
            values[key] = _coerce(path, key, value, known[key])
        elif key in _SILENT:
            continue
        else:
            warnings.append(f"{path}: {key}: unknown parameter, ignored")
    p = AmclParams(**values, warnings=warnings)
    _check(p, path)
    return p


def load_params(path: str | Path) -> AmclParams:
    return parse_params(load_yaml(path, "parameter file"), str(path))
