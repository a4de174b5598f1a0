"""robot_localization-style EKF baseline: `ekf` (robot_localization's 15-D EKF) and `ekf+bias` (the same with
an IMU gyro-bias state); `ekf+bias-guarded` is ekf+bias with the sensor-health monitor on (graphfuse.sensor_health:
a sensor failing its tests is quarantined, not fused, until it passes again; `guard.*` options). Registered as
graphfuse estimators (entry points in pyproject.toml).

    cfg = EKF.load_config("my_ekf.yaml", static_tf=["0 0 0 0 0 0 base_link imu_link"], imu_variance_scale=10)
    log = EKF.run(recording_inputs, cfg)
"""
from __future__ import annotations

import math
from pathlib import Path

from baselines.ekf.node import DEFAULT_CONFIG_NAME, EkfConfig, RosFilter, discover_inputs
from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import EstimateLog
from graphfuse.recording import Recording
from graphfuse.io.rl_params import load_rl_params
from graphfuse.sensor_health import HealthConfig
from graphfuse.transforms import parse_static_tf

CONFIGS = Path(__file__).parent / "configs"
DEFAULT_CONFIG = CONFIGS / DEFAULT_CONFIG_NAME
DUPLICATED_CONFIG = CONFIGS / "sim_rover_duplicated.yaml"

# option -> (type, check, meaning)
OPTIONS = {
    "imu_variance_scale": "multiply every IMU covariance by this factor (> 0), e.g. 10 for the 'IMU R x10' variant",
    "gyro_bias_sigma0": "ekf+bias: prior sigma of each gyro-bias component, rad/s (> 0)",
    "gyro_bias_random_walk": "ekf+bias: gyro-bias random walk, rad/s/sqrt(s) (>= 0)",
    "record_gain": "keep every Kalman gain in the log (true/false)",
    "max_position": "physical limit on a fused pose position, m (> 0; beyond it the message is skipped)",
    "max_speed": "physical limit on a fused linear velocity, m/s (> 0)",
    "max_angular_rate": "physical limit on a fused angular rate, rad/s (> 0)",
    "max_acceleration": "physical limit on a fused linear acceleration, m/s^2 (> 0)",
    "max_gyro_bias": "ekf+bias: a gyro-bias estimate beyond this is an ERROR diagnostic, rad/s (> 0)",
    **{f"guard.{k}": v for k, v in HealthConfig.HELP.items()},
}


class _Ekf:
    def __init__(self, name: str, gyro_bias: bool, guarded: bool = False):
        self.name = name
        self.gyro_bias = gyro_bias
        self.guarded = guarded

    def load_config(self, path: str | None = None, static_tf=(), **options) -> EkfConfig:
        """robot_localization's parameter YAML (None: the shipped sim_rover.yaml), static transforms as
        "X Y Z YAW PITCH ROLL PARENT CHILD" strings, and the graphfuse-only options in OPTIONS."""
        params = load_rl_params(DEFAULT_CONFIG if path is None else path)
        cfg = EkfConfig(params, [parse_static_tf(t) for t in static_tf], gyro_bias=self.gyro_bias,
                        discover=path is None)
        guard = {"enabled": self.guarded}
        for key, value in options.items():
            if key.startswith("guard."):
                guard[key[len("guard."):]] = value
                continue
            if key not in OPTIONS:
                raise GraphfuseError(f"{self.name}: unknown option '{key}' (known: {', '.join(sorted(OPTIONS))})")
            if key == "record_gain":
                if not isinstance(value, bool):
                    raise GraphfuseError(f"{self.name}: option record_gain: expected true or false, found {value!r}")
                cfg.record_gain = value
                continue
            try:
                v = float(value)
            except (TypeError, ValueError):
                v = math.nan
            if isinstance(value, bool) or not math.isfinite(v) or v < 0 or (v == 0 and key != "gyro_bias_random_walk"):
                raise GraphfuseError(f"{self.name}: option {key}: expected {OPTIONS[key]}, found {value!r}")
            setattr(cfg, key, v)
        cfg.guard = HealthConfig.from_options(guard, self.name)
        return cfg

    def _filter(self, inputs: Recording, config: EkfConfig | None) -> RosFilter:
        if config is None:
            config = self.load_config(None)
        if config.gyro_bias != self.gyro_bias:
            config = EkfConfig(**{**config.__dict__, "gyro_bias": self.gyro_bias})
        found, missing = "", []
        if config.discover:
            config, found, missing = discover_inputs(config, inputs, self.name)
        return RosFilter(config, self.name, missing, [found] if found else [])

    def run(self, inputs: Recording, config: EkfConfig | None = None) -> EstimateLog:
        """Replay `inputs` through the filter (pure: same inputs and config, same log): the streaming loop
        over the whole recording (RosFilter.run)."""
        return self._filter(inputs, config).run(inputs)

    def stream(self, static: Recording, config: EkfConfig | None = None) -> RosFilter:
        """A started streaming filter (graphfuse.streaming): push messages, ask belief(t), finish(). Without a
        config file the default sensors are matched against `static`'s topics (declare the streamed topics there,
        empty or with their first message, for the frames); the static TF tree comes from its /tf_static."""
        f = self._filter(static, config)
        f.start(static)
        return f


EKF = _Ekf("ekf", gyro_bias=False)
EKF_BIAS = _Ekf("ekf+bias", gyro_bias=True)
EKF_BIAS_GUARDED = _Ekf("ekf+bias-guarded", gyro_bias=True, guarded=True)

__all__ = ["EKF", "EKF_BIAS", "EKF_BIAS_GUARDED", "EkfConfig", "DEFAULT_CONFIG", "DUPLICATED_CONFIG"]
