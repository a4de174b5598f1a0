"""Scenario files (TOML): world, route, rover, sensors, slip episodes, seed — validated with clear errors.

Units: SI; angles in scenario files are degrees only where the key says so (`angle_deg`, `mount_rpy_deg`).
Noise densities are continuous-time (per sqrt(Hz)): the per-sample sigma is density * sqrt(rate).

Optional realism, every part off by default (an old scenario simulates exactly as before):
- `[[world.ground.ramp]]`: smooth ramps, so truth is 3D (z, roll, pitch) and the IMU and wheels see it
  (graphfuse.sim.terrain);
- `[sensors.imu.orientation]`: the IMU reports its orientation in an ENU world, as an AHRS does;
- `[rover.skid_steer]`: the encoder-derived yaw rate is scaled and noisy while the driver's covariance
  says otherwise.

A scenario gives either a route (`[[route.segment]]`, driven open loop by graphfuse.sim.simulate) or a mission
(`[mission] goals = [[x, y], ...]`, driven closed loop by graphfuse.sim.closed_loop.drive_mission: a controller
steers to each goal in turn on an estimator's belief, or on the truth). Goals must lie inside the world's walls and
leave room for the rover's footprint (a circle of `footprint_radius`) clear of every wall, polygon and pole.
"""
from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np

from graphfuse.config import B, ConfigError, F, I, L, S, V, load_toml, validate
from graphfuse.sim.kidnap import KIDNAP
from graphfuse.sim.terrain import MAX_SLOPE

WORLD_M = 1000.0          # m: walls, polygons and landmarks lie within this of the origin (the map is rasterised)
MAX_ROUTE_S = 7200.0      # s: a route longer than 2 h at the physics rate would not fit in memory

SEGMENT = {
    "kind": S(choices=("hold", "straight", "arc", "turn")),
    "duration": F(0.0, min=0.0, max=3600.0, help="hold: seconds"),
    "distance": F(0.0, min=0.0, max=1e5, help="straight: metres (forward)"),
    "speed": F(0.5, min=0.01, max=5.0, help="straight/arc: cruise speed m/s"),
    "radius": F(1.0, min=0.05, help="arc: radius m"),
    "angle_deg": F(0.0, min=-3600.0, max=3600.0, help="arc/turn: heading change, left positive"),
    "angular_speed": F(0.5, min=0.01, max=6.0, help="turn: cruise yaw rate rad/s"),
}

RAMP = {
    "direction_deg": F(0.0, min=-360.0, max=360.0,
                       help="horizontal direction the ground rises along (for rise > 0), degrees from map x"),
    "start": F(help="m along the direction from the map origin where the ramp begins"),
    "end": F(help="m along the direction where it ends (> start)"),
    "rise": F(min=-100.0, max=100.0, help="height change from start to end, m"),
}

IMU_ORIENTATION = {
    "enabled": B(False, help="report the orientation of imu_link in an ENU world (an AHRS / magnetometer IMU)"),
    "roll_pitch_noise": F(0.005, min=0.0, max=1.0, help="white noise sigma on roll and pitch, rad"),
    "yaw_noise": F(0.01, min=0.0, max=1.0, help="white noise sigma on yaw, rad"),
    "yaw_drift_rate": F(0.0, min=-0.1, max=0.1, help="linear yaw drift, rad/s"),
    "yaw_drift_random_walk": F(0.0, min=0.0, max=0.1, help="random-walk yaw drift, rad/sqrt(s)"),
    "yaw_offset_deg": F(0.0, min=-360.0, max=360.0, help="constant yaw of the map in the IMU's world, degrees"),
}

SKID_STEER = {
    "enabled": B(False, help="skid-steer rover: the encoders' yaw rate is far from the true one"),
    "yaw_rate_scale": F(0.6, min=0.05, max=5.0, help="encoder-derived yaw rate / true yaw rate"),
    "yaw_rate_noise": F(0.0, min=0.0, max=5.0,
                        help="white noise on the reported yaw rate while the wheels turn, rad/s"),
    "reported_yaw_rate_sigma": F(0.05, min=1e-6, max=10.0,
                                 help="yaw rate sigma the driver writes in twist_covariance, rad/s"),
}

MISSION = {
    "goals": L([], help="[[x, y], ...] map-frame goals, visited in order"),
    "tolerance_m": F(0.25, min=0.01, max=100.0, help="a goal is truly reached within this distance"),
    "arrival_m": F(0.1, min=0.005, max=100.0,
                   help="the controller's goal check: it believes it arrived when its believed distance is within "
                        "this (<= tolerance_m; the rover is still moving when it crosses it, so at tolerance_m a "
                        "perfect estimator would be scored on the boundary)"),
    "time_limit_s": F(120.0, min=1.0, max=MAX_ROUTE_S, help="the run ends after this long, s (hold included)"),
    "initial_hold_s": F(2.0, min=0.0, max=3600.0, help="s stationary before the controller starts"),
    "control_rate_hz": F(20.0, min=1.0, max=1000.0, help="controller rate; must divide physics.rate"),
    "max_speed": F(0.8, min=0.01, max=5.0, help="forward speed limit, m/s"),
    "max_yaw_rate": F(1.0, min=0.01, max=6.0, help="yaw rate limit, rad/s"),
    "lookahead_m": F(0.6, min=0.05, max=100.0, help="pure pursuit lookahead along the leg to the goal, m"),
    "max_accel": F(0.5, min=0.01, max=20.0, help="the drive's forward acceleration limit, m/s^2"),
    "max_angular_accel": F(1.0, min=0.01, max=50.0, help="the drive's yaw acceleration limit, rad/s^2"),
    "footprint_radius": F(0.3, min=0.01, max=10.0, help="the rover's footprint (a circle) for collisions, m"),
}

MOUNT = {"mount_xyz": V(3, [0.0, 0.0, 0.0]), "mount_rpy_deg": V(3, [0.0, 0.0, 0.0])}

SCHEMA = {
    "name": S(),
    "description": S(""),
    "seed": I(0, min=0),
    "start_time": F(1_700_000_000.0, min=1.0, max=4e9, help="bag clock at t=0, seconds (bounded so that "
                                                             "nanosecond stamps fit int64)"),
    "world": {
        "walls": L([], help="[[x1, y1, x2, y2], ...] line segments"),
        "polygons": L([], help="[[[x, y], ...], ...] closed polygons"),
        "landmarks": L([], help="[[x, y], ...] poles seen by the laser"),
        "landmark_radius": F(0.05, min=0.001),
        "ground": {"ramp": [RAMP]},
    },
    "route": {
        "initial_hold": F(0.0, min=0.0, max=3600.0, help="seconds stationary before the segments"),
        "repeat": I(1, min=1, max=1000),
        "max_accel": F(0.5, min=0.01, max=20.0),
        "max_angular_accel": F(1.0, min=0.01, max=50.0),
        "segment": [SEGMENT],
    },
    "rover": {
        "wheel_base": F(0.5, min=0.05, max=5.0),
        "wheel_radius": F(0.1, min=0.01, max=2.0),
        "ticks_per_rev": I(4096, min=1, max=10_000_000),
        "initial_pose": V(3, [0.0, 0.0, 0.0], help="x, y, yaw(rad) in map"),
        "skid_steer": SKID_STEER,
    },
    "sensors": {
        "wheel": {
            "rate": F(50.0, min=1.0, max=1000.0),
            "distance_noise": F(0.003, min=0.0, max=1.0,
                                help="wheel travel error sigma per sqrt(m) travelled (var = k^2 |d|)"),
            "delay": F(0.005, min=0.0, max=5.0), "delay_jitter": F(0.0, min=0.0, max=1.0),
            "publish_tf": B(False, help="the wheel driver also publishes /tf odom->base_link"),
        },
        "imu": {
            "rate": F(100.0, min=1.0, max=1000.0),
            "gyro_noise_density": F(0.002, min=0.0, max=1.0),
            "accel_noise_density": F(0.02, min=0.0, max=10.0),
            "gyro_bias": V(3, [0.0, 0.0, 0.0], min=-1.0, max=1.0),
            "accel_bias": V(3, [0.0, 0.0, 0.0], min=-5.0, max=5.0),
            "gyro_bias_random_walk": F(0.0, min=0.0, max=0.1),
            "accel_bias_random_walk": F(0.0, min=0.0, max=1.0),
            "delay": F(0.002, min=0.0, max=5.0), "delay_jitter": F(0.0, min=0.0, max=1.0),
            "orientation": IMU_ORIENTATION,
            **MOUNT,
        },
        "laser": {
            "enabled": B(True),
            "rate": F(10.0, min=0.1, max=100.0),
            "beams": I(360, min=2, max=10000),
            "fov_deg": F(360.0, min=1.0, max=360.0),
            "range_min": F(0.1, min=0.0), "range_max": F(20.0, min=0.1, max=1000.0),
            "range_noise": F(0.01, min=0.0, max=1.0),
            "delay": F(0.02, min=0.0, max=5.0), "delay_jitter": F(0.0, min=0.0, max=1.0),
            **MOUNT,
        },
        "truth": {"rate": F(100.0, min=1.0, max=1000.0), "bias_rate": F(10.0, min=0.1, max=1000.0)},
    },
    "slip": [{"start": F(min=0.0), "end": F(min=0.0),
              "left": F(1.0, min=0.0, max=10.0, help="wheel rotation / ground travel"),
              "right": F(1.0, min=0.0, max=10.0)}],
    "physics": {"rate": F(1000.0, min=1000.0, max=100000.0), "gravity": F(9.81, min=0.0, max=30.0)},
    "kidnap": [KIDNAP],
    "mission": MISSION,
    "faults": L([], help="faults applied after simulation (same parameters as `graphfuse fault`)"),
}


def _merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_scenario(path: str | Path, overrides: dict | None = None) -> dict:
    """Read and validate a scenario file; `overrides` (nested dict) is merged in before validation."""
    path = Path(path)
    doc = load_toml(path)
    if overrides:
        doc = _merge(doc, overrides)
    sc = validate(doc, SCHEMA, str(path))
    _check_consistency(sc, str(path))
    sc["_file"] = path.name
    return sc


def _check_consistency(sc: dict, where: str) -> None:
    phys = sc["physics"]["rate"]
    for name in ("wheel", "imu", "laser", "truth"):
        for key in ("rate", "bias_rate") if name == "truth" else ("rate",):
            rate = sc["sensors"][name][key]
            ratio = phys / rate
            if abs(ratio - round(ratio)) > 1e-9:
                raise ConfigError(f"{where}: sensors.{name}.{key}: expected a rate that divides physics.rate "
                                  f"({phys:g} Hz), found {rate:g}")
    mission = has_mission(sc)
    if mission:
        _check_mission(sc, where)
    elif sc["mission"] != mission_defaults():
        raise ConfigError(f"{where}: mission.goals: expected at least one [x, y] goal in a [mission], found none")
    elif not sc["route"]["segment"]:
        raise ConfigError(f"{where}: route.segment: expected at least one [[route.segment]] (or a [mission] with "
                          f"goals), found none")
    for i, seg in enumerate(sc["route"]["segment"]):
        k = seg["kind"]
        w = f"{where}: route.segment[{i}]"
        if k == "hold" and seg["duration"] <= 0:
            raise ConfigError(f"{w}.duration: expected > 0 for a hold, found {seg['duration']}")
        if k == "straight" and seg["distance"] <= 0:
            raise ConfigError(f"{w}.distance: expected > 0 for a straight, found {seg['distance']}")
        if k in ("arc", "turn") and seg["angle_deg"] == 0:
            raise ConfigError(f"{w}.angle_deg: expected a non-zero heading change for a {k}, found 0")
    def coordinate(v) -> bool:      # a number inside the world the simulator rasterises
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= WORLD_M
    inside = f"finite and within +-{WORLD_M:g} m"
    for i, w in enumerate(sc["world"]["walls"]):
        if not (isinstance(w, list) and len(w) == 4 and all(coordinate(v) for v in w)):
            raise ConfigError(f"{where}: world.walls[{i}]: expected [x1, y1, x2, y2], {inside}, found {w!r}")
    for i, poly in enumerate(sc["world"]["polygons"]):
        if not (isinstance(poly, list) and len(poly) >= 3 and all(
                isinstance(p, list) and len(p) == 2 and all(coordinate(v) for v in p) for p in poly)):
            raise ConfigError(f"{where}: world.polygons[{i}]: expected at least 3 [x, y] points, {inside}, found "
                              f"{poly!r}")
    for i, p in enumerate(sc["world"]["landmarks"]):
        if not (isinstance(p, list) and len(p) == 2 and all(coordinate(v) for v in p)):
            raise ConfigError(f"{where}: world.landmarks[{i}]: expected [x, y], {inside}, found {p!r}")
    r = sc["route"]
    est = r["initial_hold"] + r["repeat"] * sum(
        seg["duration"] + seg["distance"] / seg["speed"] + abs(math.radians(seg["angle_deg"])) * (
            seg["radius"] / seg["speed"] if seg["kind"] == "arc" else 1.0 / seg["angular_speed"])
        for seg in r["segment"])
    if est > MAX_ROUTE_S:
        raise ConfigError(f"{where}: route: about {est:.3g} s of driving, more than {MAX_ROUTE_S:g} s (the simulator "
                          f"keeps every physics step in memory); shorten the segments or the repeats")
    for i, s in enumerate(sc["slip"]):
        if s["end"] <= s["start"]:
            raise ConfigError(f"{where}: slip[{i}].end: expected > start ({s['start']}), found {s['end']}")
    for i, r in enumerate(sc["world"]["ground"]["ramp"]):
        w = f"{where}: world.ground.ramp[{i}]"
        if r["end"] <= r["start"]:
            raise ConfigError(f"{w}.end: expected > start ({r['start']}), found {r['end']}")
        slope = 15.0 / 8.0 * abs(r["rise"]) / (r["end"] - r["start"])     # smootherstep's steepest point
        if slope > MAX_SLOPE:
            raise ConfigError(f"{w}.rise: expected a steepest slope 15/8 |rise| / (end - start) <= {MAX_SLOPE:g} "
                              f"(45 degrees), found {slope:.3g}")
    if sc["world"]["ground"]["ramp"] and sc["kidnap"]:
        raise ConfigError(f"{where}: kidnap: expected no [[kidnap]] with world.ground ramps (a kidnap on uneven "
                          f"ground is not modelled), found {len(sc['kidnap'])}")
    laser = sc["sensors"]["laser"]
    if laser["range_max"] <= laser["range_min"]:
        raise ConfigError(f"{where}: sensors.laser.range_max: expected > range_min, found {laser['range_max']}")
    if any(abs(a) > 1e-9 for a in laser["mount_rpy_deg"][:2]):
        raise ConfigError(f"{where}: sensors.laser.mount_rpy_deg: expected roll = pitch = 0 (a tilted 2D laser "
                          f"is not modelled), found {laser['mount_rpy_deg']}")


def mission_defaults() -> dict:
    return {k: f.default for k, f in MISSION.items()}


def has_mission(sc: dict) -> bool:
    """The scenario is a mission (driven closed loop) rather than a route."""
    return bool(sc.get("mission", {}).get("goals"))


def _check_mission(sc: dict, where: str) -> None:
    from graphfuse.sim.world import World

    m, w = sc["mission"], f"{where}: mission"
    if sc["route"]["segment"]:
        raise ConfigError(f"{w}: expected a mission instead of a route, found both [mission] goals and "
                          f"{len(sc['route']['segment'])} [[route.segment]]")
    if m["arrival_m"] > m["tolerance_m"]:
        raise ConfigError(f"{w}.arrival_m: expected <= tolerance_m ({m['tolerance_m']:g}), found {m['arrival_m']:g}")
    ratio = sc["physics"]["rate"] / m["control_rate_hz"]
    if abs(ratio - round(ratio)) > 1e-9:
        raise ConfigError(f"{w}.control_rate_hz: expected a rate that divides physics.rate "
                          f"({sc['physics']['rate']:g} Hz), found {m['control_rate_hz']:g}")
    if sc["world"]["ground"]["ramp"]:
        raise ConfigError(f"{where}: world.ground.ramp: a mission on ramps is not modelled (the closed-loop "
                          f"simulator is planar); found {len(sc['world']['ground']['ramp'])} ramps")
    if sc["kidnap"]:
        raise ConfigError(f"{where}: kidnap: expected no [[kidnap]] in a mission (not modelled in closed loop), "
                          f"found {len(sc['kidnap'])}")
    world = World(sc["world"]["walls"], sc["world"]["polygons"], sc["world"]["landmarks"],
                  sc["world"]["landmark_radius"])
    segs = world.segments
    if len(segs):
        lo = np.minimum(segs[:, :2], segs[:, 2:]).min(axis=0)
        hi = np.maximum(segs[:, :2], segs[:, 2:]).max(axis=0)
    r = m["footprint_radius"]
    places = [(f"{w}.goals[{i}]", g) for i, g in enumerate(m["goals"])]
    for key, g in places:
        if not (isinstance(g, list) and len(g) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and abs(v) <= WORLD_M
                for v in g)):
            raise ConfigError(f"{key}: expected [x, y], finite and within +-{WORLD_M:g} m, found {g!r}")
        if len(segs) and not (lo[0] <= g[0] <= hi[0] and lo[1] <= g[1] <= hi[1]):
            raise ConfigError(f"{key}: expected a goal inside the world's bounds x {lo[0]:g}..{hi[0]:g}, "
                              f"y {lo[1]:g}..{hi[1]:g} m, found {g!r}")
    x0, y0, _ = sc["rover"]["initial_pose"]
    for key, g in places + [(f"{where}: rover.initial_pose", [x0, y0])]:
        pt = np.asarray(g, float)[None, :]
        d, near = world.nearest(pt)
        if world.inside_solid(pt)[0]:
            raise ConfigError(f"{key}: expected a free place for the rover, found {g!r} inside an obstacle "
                              f"(a polygon or pole of the world)")
        if d[0] <= r:
            raise ConfigError(f"{key}: expected a place the rover's footprint (radius {r:g} m, "
                              f"mission.footprint_radius) fits, found {g!r}: {d[0]:.3g} m from the obstacle at "
                              f"[{near[0, 0]:.3g}, {near[0, 1]:.3g}] (inside a wall)")
