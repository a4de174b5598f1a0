"""AMCL-style particle filter baseline (nav2_amcl semantics), registered as the graphfuse estimator `amcl`.

    cfg = AMCL.load_config("my_amcl.yaml", static_tf=["0.2 0 0.3 0 0 0 base_link laser"], max_particles=5000)
    log = AMCL.run(recording_inputs, cfg)

With path None the shipped configs/sim_rover.yaml is used and the map is the bag's /map. Options: any nav2
parameter name (overrides the YAML, e.g. max_particles=5000, global_localization=true), and
  map=<map.yaml>            a map_server YAML + image instead of /map
  scenario=<file.toml>      the map rasterised from a scenario's world (when the bag has no /map)
  map_resolution=<m>        the rasterisation's cell size (default 0.05)
  initial_pose=[x, y, yaw]  the initial pose (mean; covariance from initial_cov_xx/yy/aa)
"""
from __future__ import annotations

from pathlib import Path

from baselines.amcl.map import OccupancyMap
from baselines.amcl.node import AmclConfig, AmclNode, discover_inputs
from baselines.amcl.params import AmclParams, load_params, parse_params
from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import EstimateLog
from graphfuse.recording import Recording
from graphfuse.transforms import parse_static_tf

CONFIGS = Path(__file__).parent / "configs"
DEFAULT_CONFIG = CONFIGS / "sim_rover.yaml"
GLOBAL_CONFIG = CONFIGS / "sim_rover_global.yaml"

EXTRA_OPTIONS = ("map", "scenario", "map_resolution", "initial_pose")


class _Amcl:
    name = "amcl"

    def load_config(self, path: str | None = None, static_tf=(), **options) -> AmclConfig:
        """nav2_amcl parameter YAML (None: the shipped sim_rover.yaml), static transforms as
        "X Y Z YAW PITCH ROLL PARENT CHILD" strings, and options (see the module doc)."""
        src = DEFAULT_CONFIG if path is None else Path(path)
        params = load_params(src)
        overrides = {k: v for k, v in options.items() if k not in EXTRA_OPTIONS}
        known = set(AmclParams.__dataclass_fields__) - {"warnings"}
        for k in overrides:
            if k not in known:
                raise GraphfuseError(f"{self.name}: unknown option '{k}' (known: {', '.join(EXTRA_OPTIONS)} and the "
                                     f"nav2 parameters {', '.join(sorted(known))})")
        if overrides:
            merged = {k: getattr(params, k) for k in known}
            merged.update(overrides)
            params = parse_params(merged, f"{src} + options")
            params.warnings = list(load_params(src).warnings) + params.warnings
        cfg = AmclConfig(params, [parse_static_tf(t) for t in static_tf], source=str(src), discover=path is None)
        res = options.get("map_resolution", 0.05)
        if isinstance(res, bool) or not isinstance(res, (int, float)) or not res > 0:
            raise GraphfuseError(f"{self.name}: option map_resolution: expected a number > 0 (metres), found {res!r}")
        if options.get("map") is not None and options.get("scenario") is not None:
            raise GraphfuseError(f"{self.name}: options map and scenario: give one map source, found both")
        if options.get("map") is not None:
            cfg.omap = OccupancyMap.from_yaml(options["map"])
        elif options.get("scenario") is not None:
            from graphfuse.sim import load_scenario
            cfg.omap = OccupancyMap.from_scenario(load_scenario(options["scenario"]), float(res))
        ip = options.get("initial_pose")
        if ip is not None:
            try:
                ip = tuple(float(v) for v in ip)
            except (TypeError, ValueError):
                ip = ()
            if len(ip) != 3:
                raise GraphfuseError(f"{self.name}: option initial_pose: expected [x, y, yaw], found "
                                     f"{options['initial_pose']!r}")
            cfg.initial_pose = ip
        return cfg

    def run(self, inputs: Recording, config: AmclConfig | None = None) -> EstimateLog:
        """Replay `inputs` through the particle filter (pure: same inputs and config, same log): the streaming
        loop over the whole recording (AmclNode.run)."""
        if config is None:
            config = self.load_config(None)
        found = ""
        if config.discover:
            config, found = discover_inputs(config, inputs, self.name)
        return AmclNode(config, self.name, [found] if found else []).run(inputs)

    def stream(self, static: Recording, config: AmclConfig | None = None) -> AmclNode:
        """A started streaming filter (graphfuse.streaming), belief in the map frame. Without a parameter file the
        odometry and laser topics are found among `static`'s topics (declare them there)."""
        if config is None:
            config = self.load_config(None)
        found = ""
        if config.discover:
            config, found = discover_inputs(config, static, self.name)
        node = AmclNode(config, self.name, [found] if found else [])
        node.start(static)
        return node


AMCL = _Amcl()

__all__ = ["AMCL", "AmclConfig", "AmclParams", "OccupancyMap", "DEFAULT_CONFIG", "GLOBAL_CONFIG"]
