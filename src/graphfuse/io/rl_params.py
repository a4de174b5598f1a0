"""robot_localization's parameter YAML, parsed and validated into plain data.

Shared by the EKF baseline (baselines.ekf) and graphfuse's input checker (`graphfuse check --config`), so it
lives in graphfuse (which may not import baselines). It reads the file a robot_localization user already has:

- ROS 2 style ``node_name: {ros__parameters: {...}}`` (the node-name level is ignored; when the file holds
  several nodes, the one with filter parameters is used and the others are named in `warnings`), or a flat
  ROS 1 style mapping of parameters;
- defaults are robot_localization's own (frequency 30 Hz, sensor_timeout 1/frequency, queue size 10,
  rejection thresholds +inf, its default process noise, initial covariance 1e-9 I, ...);
- sensors ``odomN``/``imuN``/``poseN``/``twistN`` are read like robot_localization does: N = 0, 1, 2, ...
  until the first missing index; a sensor after a gap is not read (a warning says so).

A malformed value raises GraphfuseError naming the file, the key, what was expected and what was found. An
unknown key, or a known robot_localization parameter that graphfuse does not implement, gives a warning.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from graphfuse.config import load_yaml
from graphfuse.errors import GraphfuseError

STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "vx", "vy", "vz", "vroll", "vpitch", "vyaw", "ax", "ay", "az")
N_STATE = len(STATE_NAMES)
SENSOR_KINDS = ("odom", "imu", "pose", "twist")

# robot_localization's defaults (ros_filter.cpp / the template parameter files).
DEFAULT_PROCESS_NOISE_DIAG = (0.05, 0.05, 0.06, 0.03, 0.03, 0.06, 0.025, 0.025, 0.04, 0.01, 0.01, 0.02,
                              0.01, 0.01, 0.015)
DEFAULT_INITIAL_COV_DIAG = (1e-9,) * N_STATE
DEFAULT_FREQUENCY = 30.0
DEFAULT_QUEUE_SIZE = 10
GRAVITY = 9.80665

# Variables each message type can carry (robot_localization ignores the other config entries for that type).
KIND_VARIABLES = {
    "odom": tuple(range(0, 12)),          # pose + twist
    "pose": tuple(range(0, 6)),
    "twist": tuple(range(6, 12)),
    "imu": (3, 4, 5, 9, 10, 11, 12, 13, 14),  # orientation, angular velocity, linear acceleration
}

# Parameters robot_localization knows that have no effect on an offline replay (accepted silently).
_SILENT_KEYS = {
    "use_sim_time", "clear_params", "filter_type", "print_diagnostics", "debug", "debug_out_file",
    "transform_time_offset", "transform_timeout", "permit_corrected_publication", "publish_acceleration",
    "reset_on_time_jump", "base_link_frame_output", "tf_prefix", "gravitational_acceleration",
    "disabled_at_startup", "qos_overrides",
}
# Parameters robot_localization knows that graphfuse does not implement (a warning when given).
_UNIMPLEMENTED_KEYS = {
    "use_control", "stamped_control", "control_timeout", "control_config", "acceleration_limits",
    "acceleration_gains", "deceleration_limits", "deceleration_gains", "alpha", "kappa", "beta",
}
_TOP_KEYS = {
    "frequency", "sensor_timeout", "two_d_mode", "map_frame", "odom_frame", "base_link_frame", "world_frame",
    "process_noise_covariance", "initial_estimate_covariance", "initial_state", "publish_tf",
    "predict_to_current_time", "smooth_lagged_data", "history_length", "dynamic_process_noise_covariance",
}
_SENSOR_SUFFIXES = {
    "config", "differential", "relative", "queue_size", "pose_rejection_threshold",
    "twist_rejection_threshold", "linear_acceleration_rejection_threshold",
    "angular_velocity_rejection_threshold", "remove_gravitational_acceleration", "nodelay",
    "pose_use_child_frame",
}
_SENSOR_RE = re.compile(r"^(odom|imu|pose|twist)(\d+)(?:_(.+))?$")


@dataclass
class SensorParams:
    name: str                       # "odom0", "imu1", ...
    kind: str                       # "odom" | "imu" | "pose" | "twist"
    topic: str
    config: tuple[bool, ...]        # 15 booleans in STATE_NAMES order, in the sensor's frame
    differential: bool = False
    relative: bool = False
    queue_size: int = DEFAULT_QUEUE_SIZE
    pose_rejection_threshold: float = math.inf          # Mahalanobis distance (sigmas), not squared
    twist_rejection_threshold: float = math.inf         # for an IMU: its angular velocity
    linear_acceleration_rejection_threshold: float = math.inf
    remove_gravitational_acceleration: bool = False

    @property
    def fused(self) -> tuple[str, ...]:
        """Names of the state variables this sensor's config fuses (only those its message type carries)."""
        return tuple(STATE_NAMES[i] for i in KIND_VARIABLES[self.kind] if self.config[i])


@dataclass
class RlParams:
    path: str
    frequency: float = DEFAULT_FREQUENCY
    sensor_timeout: float = 1.0 / DEFAULT_FREQUENCY
    two_d_mode: bool = False
    map_frame: str = "map"
    odom_frame: str = "odom"
    base_link_frame: str = "base_link"
    world_frame: str = "odom"
    sensors: list[SensorParams] = field(default_factory=list)
    process_noise_covariance: np.ndarray = field(default_factory=lambda: np.diag(DEFAULT_PROCESS_NOISE_DIAG))
    initial_estimate_covariance: np.ndarray = field(default_factory=lambda: np.diag(DEFAULT_INITIAL_COV_DIAG))
    initial_state: np.ndarray = field(default_factory=lambda: np.zeros(N_STATE))
    publish_tf: bool = True
    predict_to_current_time: bool = False
    smooth_lagged_data: bool = False
    history_length: float = 0.0
    dynamic_process_noise_covariance: bool = False
    warnings: list[str] = field(default_factory=list)
    gravitational_acceleration: float = GRAVITY

    def sensor(self, name: str) -> SensorParams:
        for s in self.sensors:
            if s.name == name:
                return s
        raise KeyError(name)


# ---------------------------------------------------------------------------------------------------------
def _describe(value) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) < 60 else text[:57] + '...'}"


class _Reader:
    """Typed access to one parameter mapping; every error names the file and the key."""

    def __init__(self, path: str, params: dict):
        self.path = path
        self.params = params

    def fail(self, key: str, expected: str, value) -> GraphfuseError:
        return GraphfuseError(f"{self.path}: {key}: expected {expected}, found {_describe(value)}")

    def number(self, key, default, minimum=None, strict_min=False):
        if key not in self.params:
            return default
        v = self.params[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(key, "a finite number", v)
        v = float(v)
        if minimum is not None and (v <= minimum if strict_min else v < minimum):
            raise self.fail(key, f"a number {'>' if strict_min else '>='} {minimum}", v)
        return v

    def threshold(self, key):
        """Rejection thresholds: robot_localization's default is 'never reject' (the largest double)."""
        if key not in self.params:
            return math.inf
        v = self.params[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or v < 0:
            raise self.fail(key, "a number >= 0 (Mahalanobis distance in sigmas)", v)
        return float(v)

    def integer(self, key, default, minimum=None):
        if key not in self.params:
            return default
        v = self.params[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, "an integer", v)
        if minimum is not None and v < minimum:
            raise self.fail(key, f"an integer >= {minimum}", v)
        return int(v)

    def boolean(self, key, default):
        if key not in self.params:
            return default
        v = self.params[key]
        if not isinstance(v, bool):
            raise self.fail(key, "true or false", v)
        return v

    def string(self, key, default):
        if key not in self.params:
            return default
        v = self.params[key]
        if not isinstance(v, str) or not v.strip():
            raise self.fail(key, "a non-empty string", v)
        return v.strip()

    def vector(self, key, lengths: tuple[int, ...]):
        v = self.params[key]
        want = " or ".join(str(n) for n in lengths)
        if not isinstance(v, list) or any(isinstance(e, bool) or not isinstance(e, (int, float)) for e in v):
            raise self.fail(key, f"a list of {want} numbers", v)
        if len(v) not in lengths:
            raise GraphfuseError(f"{self.path}: {key}: expected a list of {want} numbers, found {len(v)} numbers")
        a = np.array(v, dtype=float)
        if not np.all(np.isfinite(a)):
            raise GraphfuseError(f"{self.path}: {key}: expected finite numbers, found NaN or infinity")
        return a

    def covariance(self, key, default_diag):
        """A 15x15 covariance given as 225 row-major values or its 15-value diagonal; must be symmetric PSD."""
        if key not in self.params:
            return np.diag(np.array(default_diag, float))
        a = self.vector(key, (N_STATE * N_STATE, N_STATE))
        M = np.diag(a) if a.size == N_STATE else a.reshape(N_STATE, N_STATE)
        scale = max(1.0, float(np.abs(M).max()))
        asym = float(np.abs(M - M.T).max())
        if asym > 1e-9 * scale:
            raise GraphfuseError(f"{self.path}: {key}: expected a symmetric 15x15 covariance (225 values, row-major) "
                                 f"or its 15-value diagonal, found asymmetry {asym:g}")
        M = 0.5 * (M + M.T)
        lam = float(np.linalg.eigvalsh(M).min())
        if lam < -1e-9 * scale:
            raise GraphfuseError(f"{self.path}: {key}: expected a positive semi-definite 15x15 covariance, found "
                                 f"smallest eigenvalue {lam:g}")
        return M

    def bools(self, key, n):
        v = self.params[key]
        if not isinstance(v, list) or any(not isinstance(e, bool) for e in v):
            raise self.fail(key, f"a list of {n} booleans (x y z roll pitch yaw vx vy vz vroll vpitch vyaw ax ay az)", v)
        if len(v) != n:
            raise GraphfuseError(f"{self.path}: {key}: expected a list of {n} booleans, found {len(v)} values")
        return tuple(bool(e) for e in v)


def _node_params(doc, path: str, warnings: list[str]) -> dict:
    """The parameter mapping: the `ros__parameters` block (node-name level ignored) or a flat mapping."""
    if doc is None:
        raise GraphfuseError(f"{path}: expected robot_localization parameters, found an empty file")
    if not isinstance(doc, dict):
        raise GraphfuseError(f"{path}: expected a mapping of parameters, found {_describe(doc)}")
    if "ros__parameters" in doc:
        blocks = {"(top level)": doc["ros__parameters"]}
    else:
        blocks = {str(k): v["ros__parameters"] for k, v in doc.items()
                  if isinstance(v, dict) and "ros__parameters" in v}
    if not blocks:
        return doc                         # ROS 1 style: parameters at the top level
    for name, block in blocks.items():
        if not isinstance(block, dict):
            raise GraphfuseError(f"{path}: {name}.ros__parameters: expected a mapping, found {_describe(block)}")

    def is_filter(block):
        return any(k in _TOP_KEYS or _SENSOR_RE.match(str(k)) for k in block)

    chosen = [n for n, b in blocks.items() if is_filter(b)]
    if not chosen:
        raise GraphfuseError(f"{path}: expected a node with robot_localization filter parameters (frequency, odom0, "
                             f"imu0, ...), found only nodes {', '.join(blocks)}")
    if len(chosen) > 1:
        raise GraphfuseError(f"{path}: expected one robot_localization filter node, found {len(chosen)}: "
                             f"{', '.join(chosen)}")
    for n in blocks:
        if n != chosen[0]:
            warnings.append(f"{path}: node '{n}' has no filter parameters; ignored (using '{chosen[0]}')")
    return blocks[chosen[0]]


def _flatten(params: dict, prefix: str = "") -> dict:
    """ROS 2 allows nested parameter namespaces; join them with '.' so unknown ones are reported by full name."""
    out = {}
    for k, v in params.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and key != "qos_overrides":
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def load_rl_params(path: str | Path) -> RlParams:
    """Read and validate a robot_localization parameter file (see the module docstring)."""
    return parse_rl_params(load_yaml(path, "parameter file"), str(path))


def parse_rl_params(doc, where: str = "<parameters>") -> RlParams:
    """Validate an already-loaded YAML document (a dict) into RlParams."""
    warnings: list[str] = []
    params = _flatten(_node_params(doc, where, warnings))
    r = _Reader(where, params)

    frequency = r.number("frequency", DEFAULT_FREQUENCY, minimum=0.0, strict_min=True)
    out = RlParams(
        path=where,
        frequency=frequency,
        sensor_timeout=r.number("sensor_timeout", 1.0 / frequency, minimum=0.0, strict_min=True),
        two_d_mode=r.boolean("two_d_mode", False),
        map_frame=r.string("map_frame", "map"),
        odom_frame=r.string("odom_frame", "odom"),
        base_link_frame=r.string("base_link_frame", "base_link"),
        publish_tf=r.boolean("publish_tf", True),
        predict_to_current_time=r.boolean("predict_to_current_time", False),
        smooth_lagged_data=r.boolean("smooth_lagged_data", False),
        history_length=r.number("history_length", 0.0, minimum=0.0),
        dynamic_process_noise_covariance=r.boolean("dynamic_process_noise_covariance", False),
        process_noise_covariance=r.covariance("process_noise_covariance", DEFAULT_PROCESS_NOISE_DIAG),
        initial_estimate_covariance=r.covariance("initial_estimate_covariance", DEFAULT_INITIAL_COV_DIAG),
        initial_state=r.vector("initial_state", (N_STATE,)) if "initial_state" in params else np.zeros(N_STATE),
        gravitational_acceleration=r.number("gravitational_acceleration", GRAVITY),
        warnings=warnings,
    )
    out.world_frame = r.string("world_frame", out.odom_frame)
    frames = {"map_frame": out.map_frame, "odom_frame": out.odom_frame, "base_link_frame": out.base_link_frame}
    if len(set(frames.values())) != 3:
        raise GraphfuseError(f"{where}: map_frame, odom_frame, base_link_frame: expected three different frame names, "
                             f"found {', '.join(f'{k}={v}' for k, v in frames.items())}")
    if out.world_frame not in (out.map_frame, out.odom_frame):
        raise GraphfuseError(f"{where}: world_frame: expected the map_frame '{out.map_frame}' or the odom_frame "
                             f"'{out.odom_frame}', found '{out.world_frame}'")
    if out.smooth_lagged_data and out.history_length <= 0:
        warnings.append(f"{where}: smooth_lagged_data is true but history_length is 0: lagged data cannot be "
                        f"smoothed (robot_localization behaves the same)")

    # Sensors: kind + index, read in robot_localization's order (0, 1, ... until the first gap).
    present: dict[str, set[int]] = {k: set() for k in SENSOR_KINDS}
    used_keys: set[str] = set()
    for key in params:
        m = _SENSOR_RE.match(str(key))
        if m:
            present[m.group(1)].add(int(m.group(2)))
    for kind in SENSOR_KINDS:
        i = 0
        while f"{kind}{i}" in params:
            out.sensors.append(_read_sensor(r, kind, i, two_d=out.two_d_mode, warnings=warnings))
            used_keys.update({f"{kind}{i}"} | {f"{kind}{i}_{suffix}" for suffix in _SENSOR_SUFFIXES})
            i += 1
        for j in sorted(present[kind]):
            if j >= i and f"{kind}{j}" in params:
                warnings.append(f"{where}: {kind}{j}: not read, because {kind}{i} is missing (robot_localization "
                                f"reads {kind}0, {kind}1, ... up to the first gap)")
                used_keys.update(k for k in params if re.match(rf"^{kind}{j}(_|$)", str(k)))
    if not out.sensors:
        warnings.append(f"{where}: no sensors configured (odom0, imu0, pose0 or twist0): the filter only predicts")

    for key in params:
        k = str(key)
        if k in _TOP_KEYS or k in _SILENT_KEYS or k in used_keys:
            continue
        if k in _UNIMPLEMENTED_KEYS:
            warnings.append(f"{where}: {k}: a robot_localization parameter that graphfuse does not implement; ignored")
            continue
        m = _SENSOR_RE.match(k)
        if m and m.group(3) and m.group(3) not in _SENSOR_SUFFIXES:
            warnings.append(f"{where}: unknown key '{k}' (a sensor parameter must end in one of "
                            f"{', '.join(sorted(_SENSOR_SUFFIXES))}); ignored")
        elif m and f"{m.group(1)}{m.group(2)}" not in params:
            warnings.append(f"{where}: {k}: sensor {m.group(1)}{m.group(2)} has no topic; ignored")
        else:
            warnings.append(f"{where}: unknown key '{k}'; ignored")
    _duplicate_fusion_warnings(out)
    return out


def _read_sensor(r: _Reader, kind: str, i: int, two_d: bool, warnings: list[str]) -> SensorParams:
    name = f"{kind}{i}"
    topic = r.string(name, "")
    key = f"{name}_config"
    config = r.bools(key, N_STATE) if key in r.params else (False,) * N_STATE
    if key not in r.params:
        warnings.append(f"{r.path}: {key}: missing; the sensor fuses nothing (robot_localization's default)")
    ignored = [STATE_NAMES[j] for j in range(N_STATE) if config[j] and j not in KIND_VARIABLES[kind]]
    if ignored:
        warnings.append(f"{r.path}: {key}: {', '.join(ignored)} set to true but a {kind} message does not carry "
                        f"{'it' if len(ignored) == 1 else 'them'}; ignored")
    s = SensorParams(
        name=name, kind=kind, topic=topic, config=config,
        differential=r.boolean(f"{name}_differential", False),
        relative=r.boolean(f"{name}_relative", False),
        queue_size=r.integer(f"{name}_queue_size", DEFAULT_QUEUE_SIZE, minimum=1),
        pose_rejection_threshold=r.threshold(f"{name}_pose_rejection_threshold"),
        twist_rejection_threshold=r.threshold(f"{name}_twist_rejection_threshold"),
        linear_acceleration_rejection_threshold=r.threshold(f"{name}_linear_acceleration_rejection_threshold"),
        remove_gravitational_acceleration=r.boolean(f"{name}_remove_gravitational_acceleration", False),
    )
    if kind == "imu" and f"{name}_angular_velocity_rejection_threshold" in r.params:
        # robot_localization's documented spelling for an IMU's angular-velocity gate.
        s.twist_rejection_threshold = r.threshold(f"{name}_angular_velocity_rejection_threshold")
    if s.differential and s.relative:
        warnings.append(f"{r.path}: {name}: both _differential and _relative are true; _differential wins "
                        f"(as in robot_localization)")
        s.relative = False
    if kind != "imu" and f"{name}_remove_gravitational_acceleration" in r.params:
        warnings.append(f"{r.path}: {name}_remove_gravitational_acceleration: only IMUs have it; ignored")
    if kind not in ("odom", "pose", "imu") and (s.differential or s.relative):
        warnings.append(f"{r.path}: {name}: _differential/_relative only apply to pose data; ignored")
    if two_d:
        dropped = [STATE_NAMES[j] for j in (2, 3, 4, 8, 9, 10, 14) if config[j] and j in KIND_VARIABLES[kind]]
        if dropped:
            warnings.append(f"{r.path}: {key}: two_d_mode is true, so {', '.join(dropped)} "
                            f"{'is' if len(dropped) == 1 else 'are'} not fused")
    return s


def _duplicate_fusion_warnings(p: RlParams) -> None:
    """robot_localization's classic mistake: the same physical quantity fused twice (e.g. odometry pose AND
    velocity, which are the same wheel evidence), or absolute pose from two sources without differential."""
    for s in p.sensors:
        f = set(s.fused)
        if s.kind == "odom" and not s.differential and f & {"x", "y", "yaw"} and f & {"vx", "vy", "vyaw"}:
            p.warnings.append(f"{p.path}: {s.name}: fuses both pose ({', '.join(sorted(f & {'x', 'y', 'yaw'}))}) and "
                              f"velocity ({', '.join(sorted(f & {'vx', 'vy', 'vyaw'}))}) from the same odometry: "
                              f"the same wheel evidence is counted twice (duplicated evidence)")
    for var in ("x", "y", "z", "roll", "pitch", "yaw"):
        absolute = [s.name for s in p.sensors if var in s.fused and not s.differential]
        if len(absolute) > 1:
            p.warnings.append(f"{p.path}: {var} is fused absolutely from {', '.join(absolute)}: unless they agree "
                              f"exactly the estimate jumps between them; make all but one _differential")
