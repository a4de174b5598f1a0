"""Closed-loop missions: the rover drives to its goals on an estimator's belief, and the bag records what happened.

`drive_mission(sc, seed, estimator_stream_factory=None, faults=())` runs a validated mission scenario (a
`[mission]` table, see scenario.py) at the mission's control rate:

1. the messages received by now (receive time <= now, in receive order: time, topic, row) are pushed to the
   StreamingEstimator (graphfuse.streaming); /ground_truth/* never leave the simulator, and /tf_static and /map are
   given to start() with the input metadata only;
2. the belief at now is the pose the controller steers on. An estimator whose world frame is `odom` is anchored at
   the rover's initial pose (the operator's "initial pose" of a real mission: map -> odom is that pose); `map` is
   used as is. With no estimator (the truth-driven run, the upper bound) the controller uses the true pose;
3. the current goal is *reached by belief* when the believed distance is within mission.arrival_m (the
   controller's goal check); it is *truly reached* when the true distance at that moment is within
   mission.tolerance_m (arrival_m <= tolerance_m: the rover crosses the arrival circle still moving, so checking
   at the scoring tolerance itself would score a perfect estimator on the boundary); then the next goal. Before the estimator has
   a belief the rover holds still;
4. pure pursuit on the leg from the previous goal (or the start) to the goal: the lookahead point lies
   lookahead_m along the leg beyond the rover's projection on it (the goal itself near the end); curvature
   2 sin(alpha) / L; forward speed limited by max_speed, by a stopping profile sqrt(a d) towards each goal, by
   the heading error and so that |w| <= max_yaw_rate; a heading error beyond 60 degrees turns on the spot;
5. the causal simulator (graphfuse.sim.stepper) drives one control interval on the command and generates its
   messages; the faults are applied to them (causally, see CAUSAL_FAULTS); they wait for their receive times.

The run ends when the last goal is reached by belief (the rover then stops and rests END_HOLD_S so every sensor
sees it stop), at the mission's time limit, or at a collision (the true footprint touching a wall, polygon or pole;
the interval ends at that physics step). The Recording holds the sensors as the estimator received them, the truth,
/cmd_vel (the commands, geometry_msgs/TwistWithCovarianceStamped in base_link), /closed_loop/belief (the anchored
map-frame belief the controller used, PoseWithCovarianceStamped) and, when an estimator ran, its output topics
from `estimate_log_to_recording(stream.finish())` except its /tf (a second odom -> base_link publisher would be a
competing-TF fault on replay; /odometry/filtered has the same poses). The belief and the estimator's outputs are
marked evaluation-only (Recording.mark_truth): a replay of the bag never feeds them to an estimator. Metadata: the
scenario (with the mission), seed, faults as applied, the estimator, and the NavigationResult.

Same scenario, seed, faults and estimator: the same Recording and the same bag, byte for byte.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

from graphfuse.config import ConfigError
from graphfuse.faults import _DEFAULT_OUTLIER_FIELD, add_spikes, parse_fault_spec
from graphfuse.io.messages import POSE_COV, TWIST_COV
from graphfuse.metrics.navigation import NavigationResult, navigation_result
from graphfuse.recording import INPUT_METADATA_KEYS, TRUTH_PREFIX, Recording, Topic
from graphfuse.sim.scenario import has_mission
from graphfuse.sim.simulate import END_HOLD_S, IMU_TOPIC, SCAN_TOPIC, WHEEL_TOPIC, _scenario_record
from graphfuse.sim.stepper import Interval, Stepper, recording_of
from graphfuse.streaming import StreamingEstimator
from graphfuse.topics import resolve_topic
from graphfuse.transforms import quat_from_rpy, wrap_angle

# Faults that act on each message alone (so on each interval's messages as they are generated) and how.
CAUSAL_FAULTS = ("imu-sign", "time-offset", "dropout", "outliers", "wrong-frame", "covariance", "covariance-scale")
NOT_CAUSAL = {
    "competing-tf": "it publishes a second TF stream at its own rate over the whole recording",
    "wheel-slip": "it re-integrates the odometry pose over the whole recording; use the scenario's [[slip]] "
                  "episodes, which the closed-loop physics models",
}
BELIEF_TOPIC, CMD_TOPIC = "/closed_loop/belief", "/cmd_vel"
TURN_ON_SPOT = math.radians(60.0)
MIN_SPEED = 0.05           # m/s: the creep that still reaches a goal at the end of the stopping profile

StreamFactory = Callable[[], StreamingEstimator]


# ---------------------------------------------------------------------------------------------------------
# Faults, causally
# ---------------------------------------------------------------------------------------------------------
class CausalFaults:
    """The scenario's and the caller's faults, applied to each interval's input messages in order. Each fault's
    topic is resolved once (on the first interval, where every sensor has a message); outliers draw from one
    generator per fault for the whole run with a per-message probability rate / the topic's rate (the batch fault's
    rate x duration / count)."""

    def __init__(self, specs, sc: dict, seed: int, first: dict[str, Topic], static: dict[str, Topic]):
        self.faults, self.effects, self.rngs = [], [], []
        template = Recording({**first, **static})
        rates = {WHEEL_TOPIC: sc["sensors"]["wheel"]["rate"], IMU_TOPIC: sc["sensors"]["imu"]["rate"],
                 SCAN_TOPIC: sc["sensors"]["laser"]["rate"]}
        self.static = static
        for k, spec in enumerate(specs):
            where = f"faults[{k}]"
            f = parse_fault_spec(spec, where=where, seed=int(seed) + k)
            if f.kind in NOT_CAUSAL:
                raise ConfigError(f"{where}: {f.kind}: not applicable in closed loop (not causal: "
                                  f"{NOT_CAUSAL[f.kind]})")
            if f.kind not in CAUSAL_FAULTS:
                raise ConfigError(f"{where}: {f.kind}: not known to be causal; closed loop applies "
                                  f"{', '.join(CAUSAL_FAULTS)}")
            params = dict(f.params)
            if "topic" in params:
                params["topic"] = resolve_topic(template, None, params["topic"], where=f.kind,
                                                option=f"{where}: topic={params['topic']}")
                if params["topic"].startswith(TRUTH_PREFIX):
                    raise ConfigError(f"{where}: {f.kind}: topic {params['topic']} is ground truth")
            f = type(f)(f.kind, params)
            extra = {}
            if f.kind == "outliers":
                t = template.topics[params["topic"]]
                fld = params["field"] or _DEFAULT_OUTLIER_FIELD.get(t.msgtype, "")
                if fld not in t.data or t.data[fld].dtype.kind != "f" or t.data[fld].ndim != 2:
                    raise ConfigError(f"{where}: outliers: topic {t.name} ({t.msgtype}) has no vector field '{fld}'")
                rate = rates.get(t.name)
                if rate is None:
                    raise ConfigError(f"{where}: outliers: topic {t.name} has no known rate in closed loop")
                extra = {"field": fld, "p": min(1.0, params["rate"] / rate)}
                self.rngs.append(np.random.default_rng(params["seed"]))
            else:
                self.rngs.append(None)
            self.faults.append((f, extra))
            self.effects.append({})

    def apply(self, topics: dict[str, Topic]) -> dict[str, Topic]:
        if not self.faults:
            return topics
        inputs = {n: t for n, t in topics.items() if not n.startswith(TRUTH_PREFIX)}
        rec = Recording({**inputs, **self.static})           # the static topics fix the bag start (t = 0)
        for k, (f, extra) in enumerate(self.faults):
            if f.kind == "outliers":
                t = rec.topics[f.params["topic"]] = rec.topics[f.params["topic"]].copy()
                rows = add_spikes(t, extra["field"], f.params["axis"], f.params["size"], extra["p"], self.rngs[k])
                self.effects[k]["spikes"] = self.effects[k].get("spikes", 0) + int(rows.size)
                continue
            rec = f.apply(rec)
            for key, val in rec.metadata["faults"][-1].get("effect", {}).items():
                if isinstance(val, (int, float)) and not isinstance(val, bool):
                    self.effects[k][key] = self.effects[k].get(key, 0) + val
            rec.metadata["faults"] = []
        out = dict(topics)
        out.update({n: rec.topics[n] for n in inputs})
        return out

    def record(self) -> list[dict]:
        return [{**f.spec(), **({"field": extra["field"]} if extra else {}), "applied": "causally per interval",
                 "effect": effect} for (f, extra), effect in zip(self.faults, self.effects)]


# ---------------------------------------------------------------------------------------------------------
# The controller
# ---------------------------------------------------------------------------------------------------------
def pure_pursuit(pose, goal, leg_start, m: dict) -> tuple[float, float]:
    """(v, w) towards `goal` along the leg from `leg_start`, from the pose (x, y, yaw) the controller believes."""
    x, y, yaw = pose
    gx, gy = goal
    d = math.hypot(gx - x, gy - y)
    sx, sy = leg_start
    lx, ly = gx - sx, gy - sy
    leg = math.hypot(lx, ly)
    L = m["lookahead_m"]
    if leg > 1e-9:
        ux, uy = lx / leg, ly / leg
        along = (x - sx) * ux + (y - sy) * uy
        ahead = along + L
        tx, ty = (gx, gy) if ahead >= leg or d <= L else (sx + ahead * ux, sy + ahead * uy)
    else:
        tx, ty = gx, gy
    alpha = float(wrap_angle(math.atan2(ty - y, tx - x) - yaw))
    wmax = m["max_yaw_rate"]
    if abs(alpha) > TURN_ON_SPOT:
        return 0.0, math.copysign(min(wmax, 2.0 * abs(alpha)), alpha)
    Ld = max(math.hypot(tx - x, ty - y), 1e-6)
    kappa = 2.0 * math.sin(alpha) / Ld
    v = min(m["max_speed"], max(MIN_SPEED, math.sqrt(m["max_accel"] * d))) * max(math.cos(alpha), 0.0)
    w = v * kappa
    if abs(w) > wmax:
        v, w = wmax / abs(kappa), math.copysign(wmax, w)
    return v, w


# ---------------------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------------------
class _Pending:
    """Messages generated but not yet received, pushed in receive order (time, topic, row)."""

    def __init__(self):
        self.items: list[tuple[int, str, int, Topic]] = []
        self.rows: dict[str, int] = {}

    def add(self, topics: dict[str, Topic]) -> None:
        for name in sorted(topics):
            if name.startswith(TRUTH_PREFIX):
                continue
            t = topics[name]
            base = self.rows.get(name, 0)
            self.items += [(int(r), name, base + i, t.select([i])) for i, r in enumerate(t.recv.tolist())]
            self.rows[name] = base + len(t)
        self.items.sort(key=lambda it: it[:3])

    def due(self, now_ns: int | None):
        """Pop the messages received by now_ns (all of them with None)."""
        n = len(self.items) if now_ns is None else next(
            (i for i, it in enumerate(self.items) if it[0] > now_ns), len(self.items))
        out, self.items = self.items[:n], self.items[n:]
        return out


def _anchored(belief, x0: float, y0: float, yaw0: float):
    """(x, y, yaw) in map of a Belief; an odom-frame belief is composed with the initial pose."""
    x, y, yaw = float(belief.pose[0]), float(belief.pose[1]), float(belief.pose[5])
    if belief.frame == "odom":
        c, s = math.cos(yaw0), math.sin(yaw0)
        return x0 + c * x - s * y, y0 + s * x + c * y, yaw + yaw0
    return x, y, yaw


class RegistryStream:
    """A registered estimator's streaming form for drive_mission: created when the run starts
    (graphfuse.registry.stream_estimator splits truth off and starts it on what is known before the first
    message), then push / belief / finish pass through."""

    def __init__(self, estimator: str, config):
        self.name, self.config, self._stream = estimator, config, None

    def start(self, static: Recording) -> None:
        from graphfuse import registry
        self._stream = registry.stream_estimator(self.name, static, self.config)

    def push(self, name: str, rows: Topic) -> None:
        self._stream.push(name, rows)

    def belief(self, t_ns: int):
        return self._stream.belief(t_ns)

    def finish(self):
        return self._stream.finish()


def drive_mission(sc: dict, seed: int | None = None, estimator_stream_factory: StreamFactory | None = None,
                  faults=(), estimator_name: str = "") -> tuple[Recording, NavigationResult]:
    """Drive a validated mission scenario closed loop; see the module docstring. `estimator_stream_factory()`
    returns a fresh StreamingEstimator (None: the truth-driven run); `faults` are fault specs (as
    graphfuse.faults.parse_fault_spec takes them) applied after the scenario's own."""
    if not has_mission(sc):
        raise ConfigError(f"scenario {sc.get('name', '?')}: has no [mission] goals to drive (a route scenario is "
                          f"simulated open loop: graphfuse.sim.simulate)")
    seed = sc["seed"] if seed is None else int(seed)
    m = sc["mission"]
    goals = [(float(g[0]), float(g[1])) for g in m["goals"]]
    sim = Stepper(sc, seed)
    static = sim.static_topics()
    first = sim.initial()
    causal = CausalFaults(list(sc.get("faults") or []) + list(faults), sc, seed, first.topics, static)
    stream = estimator_stream_factory() if estimator_stream_factory is not None else None
    name = estimator_name or ("truth" if stream is None else str(getattr(stream, "name", "") or "estimator"))
    meta = {"scenario_name": sc["name"], "scenario_file": sc.get("_file", ""), "seed": seed,
            "scenario": _scenario_record(sc), "faults": [], "generator": "graphfuse.sim.closed_loop",
            "mode": "closed-loop", "estimator": name}
    if stream is not None:
        # what is known before the first message: the static topics, and each sensor topic declared by its first
        # message (name, type, frames: what an estimator without a config discovers its inputs from; not fed)
        declared = {n: t.select(np.arange(min(1, len(t)))) for n, t in first.topics.items()
                    if not n.startswith(TRUTH_PREFIX) and n not in static}
        stream.start(Recording({**static, **declared}, {k: v for k, v in meta.items() if k in INPUT_METADATA_KEYS}))
    parts: dict[str, list[Topic]] = {}
    pending = _Pending()

    def take(interval: Interval) -> None:
        topics = causal.apply(interval.topics)
        for n, t in topics.items():
            parts.setdefault(n, []).append(t)
        pending.add(topics)

    def push(now_ns: int | None) -> None:
        for _recv, topic, _row, rows in pending.due(now_ns):
            if stream is not None:
                stream.push(topic, rows)

    take(first)
    x0, y0, yaw0 = sc["rover"]["initial_pose"]
    steps = int(round(sc["physics"]["rate"] / m["control_rate_hz"]))
    hold_steps = int(round(m["initial_hold_s"] * sc["physics"]["rate"]))
    limit_steps = int(round(m["time_limit_s"] * sc["physics"]["rate"]))
    tol, arrive = m["tolerance_m"], m["arrival_m"]
    current, leg_start = 0, None
    arrivals, beliefs, cmds = [], [], []
    ended, collision = "", None
    path = 0.0
    drive_end = None                  # (time since hold, path) when the last goal was reached by belief
    rest_steps = None                 # physics steps still to rest after stopping
    while True:
        now = int(sim.t_ns(sim.k))
        push(now)
        true = sim.pose()
        if stream is None:
            pose, cov, have = true, np.zeros((6, 6)), True
        else:
            b = stream.belief(now)
            have = b is not None and np.isfinite(b.pose).all()
            pose = _anchored(b, x0, y0, yaw0) if have else None
            cov = np.asarray(b.pose_cov, float) if have else None
        if have:
            beliefs.append((now, pose, cov))
        v_cmd = w_cmd = 0.0
        if sim.k >= hold_steps and current < len(goals) and have:
            if leg_start is None:
                leg_start = (pose[0], pose[1])
            g = goals[current]
            believed = math.hypot(g[0] - pose[0], g[1] - pose[1])
            if believed <= arrive:
                arrivals.append({"index": current, "t_s": sim.t_s, "believed_error_m": believed,
                                 "true_error_m": math.hypot(g[0] - true[0], g[1] - true[1])})
                leg_start, current = g, current + 1
                if current == len(goals):
                    drive_end = (sim.t_s - m["initial_hold_s"], path)
            if current < len(goals):
                v_cmd, w_cmd = pure_pursuit(pose, goals[current], leg_start, m)
        if current == len(goals):
            if rest_steps is None and sim.v == 0.0 and sim.w == 0.0:
                rest_steps = int(round(END_HOLD_S * sc["physics"]["rate"]))
            if rest_steps is not None and rest_steps <= 0:
                ended = "goals"
                break
        if sim.k >= limit_steps:
            ended = "time-limit"
            break
        cmds.append((now, v_cmd, w_cmd))
        n = steps if rest_steps is None else min(steps, rest_steps)
        interval = sim.advance(v_cmd, w_cmd, n)
        path += interval.travelled_m
        if rest_steps is not None:
            rest_steps -= n
        take(interval)
        if interval.collision is not None:
            collision, ended = interval.collision, "collision"
            break
    push(None)                        # the messages still in transit: the estimator's log covers the whole bag
    if drive_end is None:
        drive_end = (sim.t_s - m["initial_hold_s"], path)
    result = navigation_result(name, goals, tol, arrivals, sim.pose()[:2], ended, collision,
                               time_s=drive_end[0], path_length_m=drive_end[1], run_time_s=sim.t_s)
    meta["faults"] = causal.record()
    meta["mission"] = dict(m)
    meta["navigation"] = result.to_dict()
    rec = recording_of(parts, static, meta)
    rec.topics[CMD_TOPIC] = _cmd_topic(cmds)
    rec.topics[BELIEF_TOPIC] = _belief_topic(beliefs)
    evaluation_only = [BELIEF_TOPIC]
    if stream is not None:
        from graphfuse.io.estimate_bag import estimate_log_to_recording
        out = estimate_log_to_recording(stream.finish())
        for n, t in out.topics.items():
            if n in ("/tf", "/tf_static"):
                continue
            if n in rec.topics:
                raise ConfigError(f"closed loop: the estimator's output topic {n} clashes with a simulated topic")
            rec.topics[n] = t
            evaluation_only.append(n)
        meta["estimator_output"] = {k: v for k, v in out.metadata.items()}
    rec.mark_truth(*evaluation_only)
    return rec, result


def _cmd_topic(cmds) -> Topic:
    n = len(cmds)
    st = np.array([c[0] for c in cmds], np.int64).reshape(n)
    lin = np.zeros((n, 3))
    ang = np.zeros((n, 3))
    if n:
        lin[:, 0] = [c[1] for c in cmds]
        ang[:, 2] = [c[2] for c in cmds]
    return Topic(CMD_TOPIC, TWIST_COV, st, st.copy(), np.full(n, "base_link", dtype="<U9"),
                 {"linear": lin, "angular": ang, "twist_covariance": np.zeros((n, 6, 6))})


def _belief_topic(beliefs) -> Topic:
    n = len(beliefs)
    st = np.array([b[0] for b in beliefs], np.int64).reshape(n)
    pose = np.array([b[1] for b in beliefs], float).reshape(n, 3)
    cov = np.array([b[2] for b in beliefs], float).reshape(n, 6, 6)
    z = np.zeros(n)
    return Topic(BELIEF_TOPIC, POSE_COV, st, st.copy(), np.full(n, "map", dtype="<U3"), {
        "position": np.stack([pose[:, 0], pose[:, 1], z], axis=1),
        "orientation": quat_from_rpy(z, z, pose[:, 2]).reshape(n, 4), "pose_covariance": cov})
