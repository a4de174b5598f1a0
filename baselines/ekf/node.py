"""The run loop around the filter maths: robot_localization's RosFilter, offline, as a streaming estimator.

Streaming (graphfuse.streaming): `start(static)`, `push(topic, rows)` in receive order, `belief(t)`, `finish()`.
The batch `run(inputs)` is that loop with every topic pushed whole: one code path, the same log bitwise as a
push per message (tests/test_streaming.py).

- Measurements are prepared per topic chunk (the rows pushed since the last preparation; a batch run is one
  chunk per topic), vectorised: taken in the message's frame, moved into base_link (twist, IMU) or the world
  frame (pose) through the static TF tree, split into robot_localization's parts (odom -> pose + twist; IMU ->
  orientation + angular velocity + linear acceleration), checked (NaN/inf, negative variance, invalid
  quaternion, physical limits, stamps going backwards, a jumped clock: skipped with a diagnostic), restricted to
  the configured variables, forced to 2D when two_d_mode is set, and given the variance floor. Every check is
  per message and causal: what a check carries (the newest stamp for "backwards", the first pose for relative
  mode, the previous pose for differential mode) comes from earlier chunks; the clock-jump test compares a
  stamp's lag with the median lag of the topic's messages received so far (a batch run: the whole topic's, as
  graphfuse.recording.clock_jumps). The preparation's diagnostics are said at finish, sensor by sensor.
- A cycle runs every 1/frequency seconds of bag time from the first receive time: at cycle time tc every
  message received by tc is queued, and the queued ones stamped <= tc are processed in stamp order (each:
  predict to its stamp, gate, correct); with no measurement for sensor_timeout (or with predict_to_current_time)
  the filter predicts to tc (prediction only, growing covariance) and says so in the diagnostics.
- Everything lands in an EstimateLog: the state after every cycle that moved the filter time, every innovation
  with S, K and NIS, and the diagnostics. belief(t) is the newest of those states after the cycles up to t.

Speed: the per-message work in Python is kept small: the queue is merged vectorised (`queue_order`'s keys) when
a preparation adds rows, each part's H structure is analysed once (MeasurementModel), and transforms and checks
are applied per chunk. The logged states go into preallocated arrays (StateBuffer, written in place), the
processed events are kept as slices of the queue, and the innovation log is assembled at finish with one
concatenate per buffer. What is left is the filter maths itself (about 70% of a run: numpy's per-call cost on
15x15 arrays; benchmarks/bench_ekf.py --profile shows it, --numba measures the compiled-kernel option).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from baselines.ekf.filter import N_BASE, Ekf, MeasurementModel
from graphfuse import progress
from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import (
    ERROR,
    OK,
    WARN,
    DiagnosticRecorder,
    EstimateLog,
    InnovationTable,
    StateTable,
)
from graphfuse.io.messages import IMU, ODOM, POSE_COV, TWIST_COV
from graphfuse.limits import PHYSICAL, beyond
from graphfuse.reasons import (
    CLOCK_JUMP,
    NOT_PSD,
    BAD_QUATERNION,
    NEGATIVE_VARIANCE,
    NONFINITE,
    STAMP_BACKWARDS,
)
from graphfuse.recording import CLOCK_JUMP_S, Recording, Topic
from graphfuse.sensor_health import ALARM, QUARANTINE, READMIT, HealthConfig, SensorHealth
from graphfuse.streaming import STATIC_TOPICS, Belief, check_push, static_part
from graphfuse.io.rl_params import KIND_VARIABLES, STATE_NAMES, RlParams, SensorParams
from graphfuse.topics import ROLES, resolve_topic
from graphfuse.transforms import TfTree, matrix_to_rpy, quat_to_matrix, rpy_to_matrix

KIND_TYPES = {"odom": ODOM, "imu": IMU, "pose": POSE_COV, "twist": TWIST_COV}
TWO_D_ROWS = (2, 3, 4, 8, 9, 10, 14)      # z roll pitch vz vroll vpitch az: forced to 0 in two_d_mode
TWO_D_VARIANCE = 1e-6                     # robot_localization's forceTwoD variance
VARIANCE_FLOOR = 1e-9                     # robot_localization's minimum measurement variance


@dataclass
class EkfConfig:
    params: RlParams
    static_tf: list = field(default_factory=list)       # [(parent, child, T_parent_child)]
    gyro_bias: bool = False
    imu_variance_scale: float = 1.0
    gyro_bias_sigma0: float = 0.05                      # rad/s, prior sigma of each gyro-bias component
    gyro_bias_random_walk: float = 1e-4                 # rad/s/sqrt(s)
    record_gain: bool = True
    # Physical limits: a configured measurement beyond them is skipped with a diagnostic (no real rover or IMU
    # reports it; one 1e30 sample would otherwise carry the state to 1e51 m).
    max_position: float = PHYSICAL.max_position         # m, pose x y z (graphfuse.limits: why these values)
    max_speed: float = PHYSICAL.max_speed               # m/s, twist vx vy vz
    max_angular_rate: float = PHYSICAL.max_angular_rate  # rad/s
    max_acceleration: float = PHYSICAL.max_acceleration  # m/s^2
    max_gyro_bias: float = PHYSICAL.max_gyro_bias        # rad/s: a bias estimate beyond it is an ERROR (not a drift)
    discover: bool = False          # no config was given: the default sensor set on the bag's own topics and frames
    guard: HealthConfig = field(default_factory=HealthConfig)   # the sensor-health monitor (graphfuse.sensor_health)


@dataclass
class Part:
    """One measurement stream in robot_localization's sense, e.g. odom0_twist. Its rows are the topic's messages
    in the order they were pushed (row i = the topic's message i), prepared chunk by chunk: z, R per row, and
    for accelerations whose gravity comes from the filter's orientation, the per-row flag."""
    name: str
    topic: str
    kind: str                    # "pose" | "twist" | "accel"
    rows: np.ndarray             # state indices measured (sorted)
    H: np.ndarray                # (k, n)
    angle_rows: np.ndarray | None
    threshold: float
    rank: tuple[int, int] = (0, 0)           # (sensor index, block): the batch order of parts, whatever arrives first
    z: list = field(default_factory=list)    # per row (k,)
    R: list = field(default_factory=list)    # per row (k, k)
    gravity_rows: np.ndarray | None = None   # accel rows needing gravity from the state (no IMU orientation)
    gravity: float = 0.0
    needs_gravity: list | None = None        # per row: its gravity comes from the state
    forced: tuple[int, ...] = ()             # state rows added by two_d_mode (z = 0 pseudo-measurements)
    raw: list | None = None                  # per row, the sensor's raw base-frame values for the health monitor

    @property
    def variables(self) -> tuple[str, ...]:
        return tuple(STATE_NAMES[i] for i in self.rows)

    @property
    def measured(self) -> np.ndarray:
        """Positions in `rows` of what the sensor really measures (not two_d_mode's forced rows)."""
        return np.array([i for i, r in enumerate(self.rows) if r not in self.forced], int)


@dataclass
class SensorStream:
    """What one configured sensor has been given so far and what its causal checks carry from chunk to chunk."""
    index: int
    sensor: SensorParams
    msgtype: str | None = None               # None: the topic was never pushed (absent at finish)
    chunks: list = field(default_factory=list)      # pushed, not yet prepared
    n_rows: int = 0                          # rows prepared so far (the next chunk's first global row)
    first_stamp: int | None = None
    disabled: bool = False                   # wrong message type: said once, never fused
    lags: np.ndarray = field(default_factory=lambda: np.zeros(0))   # stamp - recv, s, of the rows prepared
    bar: int = int(np.iinfo(np.int64).min)   # newest stamp so far (backwards check), jumped clocks left out
    relative: tuple | None = None            # (inv(T_first), R used for the covariance) once the first pose came
    previous: tuple | None = None            # (T, C, stamp) of the last usable pose (differential mode)
    frames: set = field(default_factory=set)
    slots: dict = field(default_factory=dict)   # diagnostics of the preparation, in the batch order (see _Slot)


@dataclass
class _Slot:
    """One preparation diagnostic of a sensor: skipped messages of one (part, reason) (`idx`, `stamps` of the
    first four, `count`, `last`), or one fixed line (`line`: (t or None for the run's start, level, message))."""
    source: str
    reason: str = ""
    topic: str = ""
    count: int = 0
    last: int = -1
    idx: list = field(default_factory=list)
    stamps: list = field(default_factory=list)
    line: tuple | None = None


class StateBuffer:
    """The logged states (t, x, P) in preallocated arrays: the cycle loop writes row `n` in place (no per-cycle
    copy, list or final stack of 15x15 arrays); `reserve` grows the arrays (doubling) before a run of cycles."""

    def __init__(self, dim: int):
        self.t = np.zeros(0, np.int64)
        self.x = np.zeros((0, dim))
        self.P = np.zeros((0, dim, dim))
        self.n = 0

    def reserve(self, extra: int) -> None:
        """Room for `extra` more rows (a cycle logs at most one state)."""
        need = self.n + extra
        if need <= len(self.t):
            return
        cap = max(need, 2 * len(self.t))
        for name in ("t", "x", "P"):
            old = getattr(self, name)
            new = np.empty((cap,) + old.shape[1:], old.dtype)
            new[:self.n] = old[:self.n]
            setattr(self, name, new)


# ------------------------------------------------------------------------------------------------------------
# Vectorised geometry
def _block_rotate(C: np.ndarray, Rm: np.ndarray) -> np.ndarray:
    """C' = B C B' with B = blockdiag(R, R) for (M,6,6) covariances; R (3,3) or (M,3,3)."""
    m = C.shape[0]
    B = np.zeros((m, 6, 6))
    B[:, :3, :3] = Rm
    B[:, 3:, 3:] = Rm
    return B @ C @ np.swapaxes(B, 1, 2)


def _quat_ok(q: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(q, axis=1)
    return np.isfinite(n) & (n > 1e-6)


def queue_order(recv, stamp, part, row, t_start: int, period: int) -> tuple[np.ndarray, np.ndarray]:
    """robot_localization's queue, worked out from the messages: at cycle time tc = t_start + m period (m >= 1)
    every message received by tc joins the queue and the queued ones stamped <= tc are processed in stamp order,
    ties in receive order. So a message is processed at the first cycle with tc >= max(receive time, stamp).
    Returns each message's cycle and the processing order (cycle, stamp, receive time, stamp, part, row)."""
    cycle = np.maximum(1, -(-(np.maximum(recv, stamp) - t_start) // period))           # ceil(due / period), >= 1
    return cycle, np.lexsort((row, part, stamp, recv, stamp, cycle))


DEFAULT_CONFIG_NAME = "sim_rover.yaml"      # baselines/ekf/configs/: what `load_config(None)` reads


# ------------------------------------------------------------------------------------------------------------
def discover_inputs(cfg: EkfConfig, inputs: Recording, name: str) -> tuple[EkfConfig, str, list[str]]:
    """Without a config: each default sensor whose topic the bag lacks takes the bag's topic of its role (the one
    resolver; several candidates stop with their names), and the frames come from the wheel odometry's header
    (frame_id -> child_frame_id) as the bag names them. Returns the config, one line saying what is used, and a
    warning per default sensor the bag has no topic for."""
    p = cfg.params
    roles = {"odom": "odom", "imu": "imu"}
    sensors, said, missing = [], [], []
    for s in p.sensors:
        if s.topic in inputs.topics or s.kind not in roles:
            sensors.append(s)
            said.append(f"{s.name} {s.topic}")
            continue
        topic = resolve_topic(inputs, roles[s.kind], where=name, option=f"--config (a robot_localization YAML "
                              f"naming {s.name})", required=False)
        if topic is None:
            said.append(f"{s.name} none (no {ROLES[roles[s.kind]]} in the bag)")
            missing.append(f"{s.name}: the bag has no {ROLES[roles[s.kind]]} topic: running without it")
            continue
        sensors.append(dataclasses.replace(s, topic=topic))
        said.append(f"{s.name} {topic}")
    frames = {}
    wheel = next((inputs[s.topic] for s in sensors if s.kind == "odom" and len(inputs[s.topic])), None)
    if wheel is not None:
        parent, child = str(wheel.frame_id[0]), str(wheel["child_frame_id"][0])
        if child and child != p.base_link_frame:
            frames["base_link_frame"] = child
        if parent and parent != p.odom_frame:
            frames["odom_frame"] = parent
            if p.world_frame == p.odom_frame:
                frames["world_frame"] = parent
    params = dataclasses.replace(p, sensors=sensors, **frames)
    line = (f"no --config: the default sensor set (configs/{DEFAULT_CONFIG_NAME}) on the bag's topics: "
            f"{', '.join(said)}; frames {params.world_frame} -> {params.base_link_frame}")
    return dataclasses.replace(cfg, params=params, discover=False), line, missing


# ------------------------------------------------------------------------------------------------------------
class RosFilter:
    """robot_localization's node, offline, as a streaming estimator (graphfuse.streaming): `start(static)`, then
    `push(topic, rows)` in receive order, `belief(t)` at any time, `finish()` for the EstimateLog. `run(inputs)`
    is that loop over a whole recording. One instance per run (it holds that run's filter and diagnostics)."""

    def __init__(self, config: EkfConfig, estimator_name: str, warnings=(), notes=()):
        self.warnings = list(warnings)     # said before the run, e.g. a default sensor the bag has no topic for
        self.notes = list(notes)           # the log's meta["notes"], e.g. which topics sensor discovery took
        self.cfg = config
        self.p = config.params
        self.name = estimator_name
        self.n = N_BASE + (3 if config.gyro_bias else 0)
        self.diag = DiagnosticRecorder()     # the cycle loop's diagnostics (preparation ones live in the slots)
        self.parts: list[Part] = []
        self._part_index: dict[str, int] = {}
        self.absent: list[str] = []          # configured sensors whose topic the bag lacks
        self.health: SensorHealth | None = None
        self._started = False

    # ---------------------------------------------------------------- preparation
    def _tf(self, tree: TfTree, target: str, frames: np.ndarray, what: str) -> dict[str, np.ndarray]:
        out = {}
        for f in np.unique(frames):
            f = str(f)
            if f == "":
                raise GraphfuseError(f"{what}: messages have an empty frame_id; cannot place them relative to "
                                     f"'{target}'")
            out[f] = tree.lookup(target, f)      # raises, naming both frames, when there is no transform
        return out

    def _per_row(self, frames: np.ndarray, tfs: dict[str, np.ndarray]) -> np.ndarray:
        if len(tfs) == 1:
            return np.broadcast_to(next(iter(tfs.values())), (len(frames), 4, 4))
        return np.stack([tfs[str(f)] for f in frames])

    def _slot(self, key: tuple, source: str, reason: str = "") -> _Slot:
        slots = self._ss.slots
        if key not in slots:
            slots[key] = _Slot(source, reason)
        return slots[key]

    def _bad(self, topic: Topic, part: str, mask: np.ndarray, reason: str) -> None:
        """Skipped messages of the chunk being prepared, kept per (part, reason); `_prep_diagnostics` says the
        first few one by one, then one line with the count (not one per message)."""
        slot = self._slot(("bad", part, reason), part, reason)
        slot.topic = topic.name
        idx = np.flatnonzero(mask)
        if not idx.size:
            return
        for i in idx[:max(0, 4 - len(slot.idx))].tolist():
            slot.idx.append(i + self._off)
            slot.stamps.append(int(topic.stamp[i]))
        slot.count += int(idx.size)
        slot.last = int(idx[-1]) + self._off

    def _prep_diagnostics(self, t_start: int) -> list[tuple]:
        """The preparation's diagnostic rows, sensor by sensor in the configured order, each sensor's in the order
        its checks run (the order the vectorised batch preparation said them in)."""
        rows = []
        for ss in self._streams:
            for slot in ss.slots.values():
                name = slot.topic
                if slot.line is not None:
                    t, level, msg = slot.line
                    rows.append((t_start if t is None else t, level, slot.source, msg))
                    continue
                for i, t in zip(slot.idx[:3], slot.stamps[:3]):
                    rows.append((t, WARN, slot.source, f"{name}: message {i} skipped: {slot.reason}"))
                if slot.count > 3:
                    rows.append((slot.stamps[3], WARN, slot.source, f"{name}: {slot.count - 3} more messages skipped "
                                 f"({slot.count} in all, up to message {slot.last}): {slot.reason}"))
        return rows

    def _backwards(self, topic: Topic, ignore: np.ndarray) -> np.ndarray:
        """Rows whose stamp is older than a stamp already received on the topic (robot_localization ignores them);
        the `ignore` rows (a jumped clock) neither count as backwards nor set the bar for the others. The bar is
        carried from the topic's earlier chunks (causal: only stamps received before count)."""
        order = np.argsort(topic.recv, kind="stable")
        s = topic.stamp[order]
        bar = np.where(ignore[order], np.iinfo(np.int64).min, s)
        prev_max = np.maximum.accumulate(np.concatenate([[self._ss.bar], bar[:-1]]))
        bad = np.zeros(len(topic), bool)
        bad[order] = s < prev_max
        if len(bar):
            self._ss.bar = int(max(prev_max[-1], bar[-1]))
        return bad

    def _clock_jumps(self, topic: Topic) -> np.ndarray:
        """Per message: a header stamp more than CLOCK_JUMP_S from the median stamp-to-receive lag of the topic's
        messages received so far, this chunk's included (graphfuse.recording.clock_jumps is the same test against
        the whole topic's median, which is what a batch run, one chunk, sees)."""
        lag = (topic.stamp - topic.recv).astype(np.float64) * 1e-9
        self._ss.lags = lag if not self._ss.lags.size else np.concatenate([self._ss.lags, lag])
        return np.abs(lag - np.median(self._ss.lags)) > CLOCK_JUMP_S

    def _make_part(self, s: SensorParams, topic: Topic, kind: str, block_rows: tuple[int, ...],
                   zb: np.ndarray, Cb: np.ndarray, ok: np.ndarray, threshold: float, suffix: str,
                   bias_rot: np.ndarray | None = None, needs_gravity: np.ndarray | None = None, block: int = 0,
                   raw: np.ndarray | None = None) -> None:
        """Select the configured rows of one 6-D (or 3-D) block, add the 2D rows, check and floor the values; the
        chunk's rows join the part (made at the sensor's first chunk: its H, e.g. the gyro-bias mounting, is the
        first message's) and its usable rows join the filter's queue."""
        p = self.p
        cfg_rows = [r for r in block_rows if s.config[r] and r in KIND_VARIABLES[s.kind]]
        forced = [r for r in block_rows if p.two_d_mode and r in TWO_D_ROWS]
        if p.two_d_mode:
            cfg_rows = [r for r in cfg_rows if r not in TWO_D_ROWS]
        if not cfg_rows:
            return                                   # nothing configured from this part
        rows = np.array(sorted(set(cfg_rows) | set(forced)))
        local = np.array([block_rows.index(r) for r in rows])
        z = zb[:, local].copy()
        R = Cb[:, local][:, :, local].copy()
        name = f"{s.name}_{suffix}"
        # Checks on what is actually fused (the configured rows only; forced rows are replaced below).
        cfg_local = np.array([i for i, r in enumerate(rows) if r in cfg_rows])
        var = R[:, cfg_local, cfg_local]
        finite = np.all(np.isfinite(z[:, cfg_local]), 1) & np.all(np.isfinite(R[:, cfg_local][:, :, cfg_local]), (1, 2))
        self._bad(topic, name, ok & ~finite, f"{NONFINITE} in the value or its covariance")
        ok = ok & finite
        neg = np.any(var < 0, 1)
        self._bad(topic, name, ok & neg, NEGATIVE_VARIANCE)
        ok = ok & ~neg
        Rc = R[:, cfg_local][:, :, cfg_local]
        with np.errstate(invalid="ignore"):
            sym = 0.5 * (Rc + np.swapaxes(Rc, 1, 2))
            low = np.linalg.eigvalsh(np.where(np.isfinite(sym), sym, 0.0))[:, 0] if len(Rc) else np.zeros(0)
        not_psd = ok & (low < -1e-9 * np.maximum(np.abs(sym).max(axis=(1, 2)), 1e-300) if len(Rc) else ok)
        self._bad(topic, name, not_psd, NOT_PSD)
        ok = ok & ~not_psd
        for lo, hi, limit, what, unit in ((0, 2, self.cfg.max_position, "position", "m"),
                                          (6, 8, self.cfg.max_speed, "velocity", "m/s"),
                                          (9, 11, self.cfg.max_angular_rate, "angular rate", "rad/s"),
                                          (12, 14, self.cfg.max_acceleration, "acceleration", "m/s^2")):
            cols = [i for i, r in enumerate(rows) if r in cfg_rows and lo <= r <= hi]
            if cols:
                with np.errstate(invalid="ignore"):
                    over = ok & np.any(np.abs(z[:, cols]) > limit, 1)
                self._bad(topic, name, over, beyond(what, limit, unit))
                ok = ok & ~over
        scale = self.cfg.imu_variance_scale if s.kind == "imu" else 1.0
        R *= scale
        for i, r in enumerate(rows):
            if r in forced:
                z[:, i] = 0.0
                R[:, i, :] = 0.0
                R[:, :, i] = 0.0
                R[:, i, i] = TWO_D_VARIANCE
        d = np.arange(len(rows))
        R[:, d, d] = np.maximum(R[:, d, d], VARIANCE_FLOOR)
        z[~ok] = 0.0
        R[~ok] = np.eye(len(rows))
        H = np.zeros((len(rows), self.n))
        H[d, rows] = 1.0
        if bias_rot is not None and self.cfg.gyro_bias:
            for i, r in enumerate(rows):
                if r in cfg_rows and 9 <= r <= 11:
                    H[i, N_BASE:N_BASE + 3] = bias_rot[r - 9]     # w_meas_base = w + R_base_imu b
        angle = np.array([i for i, r in enumerate(rows) if 3 <= r <= 5]) if kind == "pose" else np.zeros(0, int)
        k = self._part_index.get(name)
        if k is None:
            grows = None
            if needs_gravity is not None:
                grows = np.array([i for i, r in enumerate(rows) if r in cfg_rows and r >= 12])
            k = self._part_index[name] = len(self.parts)
            self.parts.append(Part(name, topic.name, kind, rows, H, angle if angle.size else None, threshold,
                                   (self._ss.index, block), gravity_rows=grows, gravity=p.gravitational_acceleration,
                                   needs_gravity=[] if needs_gravity is not None else None,
                                   forced=tuple(r for r in forced if r not in cfg_rows)))
        part = self.parts[k]
        part.z.extend(z)
        part.R.extend(R)
        if part.needs_gravity is not None:
            part.needs_gravity.extend(needs_gravity.tolist() if needs_gravity is not None else [False] * len(z))
        if raw is not None and self.health is not None:
            if part.raw is None:
                part.raw = []
            part.raw.extend(raw)
        idx = np.flatnonzero(ok)
        self._new.append((k, idx + self._off, topic.stamp[idx], topic.recv[idx]))

    def _pose_block(self, topic: Topic, s: SensorParams, tree: TfTree, position, quat, cov, ok):
        """Pose measurements as (x y z roll pitch yaw) of base_link in the world frame (+ covariance)."""
        p = self.p
        m = len(topic)
        qok = _quat_ok(quat)
        if any(s.config[3:6]):       # orientation fused: a message without one cannot be used for it
            self._bad(topic, f"{s.name}_pose", ok & ~qok, BAD_QUATERNION)
            ok = ok & qok
        # robot_localization ("Handle bad (empty) quaternions") substitutes the identity; with the orientation not
        # fused, the position still is (drivers send an all-zero quaternion when they have no orientation)
        q = np.where((ok & qok)[:, None], quat, [0.0, 0.0, 0.0, 1.0])
        T = np.zeros((m, 4, 4))
        T[:, :3, :3] = quat_to_matrix(q)
        T[:, :3, 3] = np.where(np.isfinite(position), position, 0.0)
        T[:, 3, 3] = 1.0
        T_world_frame = self._per_row(topic.frame_id, self._tf(tree, p.world_frame, topic.frame_id,
                                                               f"{s.name} ({topic.name})"))
        child = topic.data.get("child_frame_id")
        if child is not None and len(child):
            T_child_base = self._per_row(child, {k: np.linalg.inv(v) for k, v in
                                                 self._tf(tree, p.base_link_frame, child, f"{s.name} child").items()})
            T = T_world_frame @ T @ T_child_base
        else:
            T = T_world_frame @ T
        C = _block_rotate(cov, T_world_frame[:, :3, :3])
        return T, C, ok

    def _prepare(self) -> None:
        """Prepare every configured sensor's rows pushed since the last call (one chunk per sensor; a batch run
        is one chunk holding the whole topic), in the configured sensor order."""
        for ss in self._streams:
            if ss.chunks and not ss.disabled:
                chunk = Topic.concat(ss.chunks)
                ss.chunks = []
                if len(chunk):
                    self._prepare_chunk(ss, chunk)

    def _prepare_chunk(self, ss: SensorStream, topic: Topic) -> None:
        """Per message of one chunk of a sensor's topic: clock-jump and backwards-stamp checks, then the parts."""
        p, s, tree = self.p, ss.sensor, self._tree
        self._ss, self._off = ss, ss.n_rows
        if ss.first_stamp is None:
            ss.first_stamp = int(topic.stamp[0])
        jumped = self._clock_jumps(topic)
        self._bad(topic, s.name, jumped, CLOCK_JUMP)
        ok = ~self._backwards(topic, jumped) & ~jumped
        self._bad(topic, s.name, ~ok & ~jumped, STAMP_BACKWARDS)
        d = topic.data
        if s.kind in ("odom", "pose") and any(s.config[0:6]):
            T, C, pok = self._pose_block(topic, s, tree, d["position"], d["orientation"], d["pose_covariance"], ok)
            self._pose_part(s, topic, T, C, pok)
        if s.kind in ("odom", "twist") and any(s.config[6:12]):
            frames = d["child_frame_id"] if s.kind == "odom" else topic.frame_id
            Tb = self._per_row(frames, self._tf(tree, p.base_link_frame, frames, f"{s.name} ({topic.name})"))
            Rb, tb = Tb[:, :3, :3], Tb[:, :3, 3]
            w = np.einsum("mij,mj->mi", Rb, d["angular"])
            v = np.einsum("mij,mj->mi", Rb, d["linear"]) + np.cross(tb, w)   # v_base = R v_s + t x w
            zb = np.concatenate([v, w], 1)
            Cb = _block_rotate(d["twist_covariance"], Rb)
            self._make_part(s, topic, "twist", tuple(range(6, 12)), zb, Cb, ok.copy(),
                            s.twist_rejection_threshold, "twist", block=1, raw=zb[:, [0, 5]])
        if s.kind == "imu":
            self._imu_parts(s, topic, tree, ok)
        ss.n_rows += len(topic)

    def _pose_part(self, s, topic, T, C, ok):
        ss = self._ss
        if s.differential:
            # Consecutive poses -> body-frame velocity (robot_localization's differential mode, as a twist); the
            # first usable pose of a chunk pairs with the last one of the chunks before.
            m = len(topic)
            idx = np.flatnonzero(ok)
            zb = np.zeros((m, 6))
            Cb = np.tile(np.eye(6), (m, 1, 1))
            dok = np.zeros(m, bool)
            stamp = topic.stamp
            if ss.previous is not None and idx.size:
                Tp, Cp, sp = ss.previous
                T, C, stamp = np.concatenate([Tp[None], T]), np.concatenate([Cp[None], C]), \
                    np.concatenate([[sp], stamp])
                idx, shift = np.concatenate([[0], idx + 1]), 1
            else:
                shift = 0
            if idx.size >= 2:
                a, b = idx[:-1], idx[1:]
                dt = (stamp[b] - stamp[a]) * 1e-9
                good = dt > 0
                a, b, dt = a[good], b[good], dt[good]
                D = np.linalg.inv(T[a]) @ T[b]
                zb[b - shift, :3] = D[:, :3, 3] / dt[:, None]
                zb[b - shift, 3:] = matrix_to_rpy(D[:, :3, :3]) / dt[:, None]
                Cb[b - shift] = _block_rotate(C[a] + C[b], np.swapaxes(T[a][:, :3, :3], 1, 2)) / (dt * dt)[:, None, None]
                dok[b - shift] = True
            if idx.size:
                ss.previous = (T[idx[-1]].copy(), C[idx[-1]].copy(), int(stamp[idx[-1]]))
            cfg = SensorParams(s.name, "odom", s.topic, tuple([False] * 6 + list(s.config[0:6]) + [False] * 3))
            self._make_part(cfg, topic, "twist", tuple(range(6, 12)), zb, Cb, dok, s.pose_rejection_threshold,
                            "pose_differential")
            return
        if s.relative:
            if ss.relative is None:
                first = np.flatnonzero(ok)
                if first.size:
                    inv_first = np.linalg.inv(T[first[0]])
                    T = inv_first @ T
                    ss.relative = (inv_first, T[first[0]][:3, :3].T)
            else:
                T = ss.relative[0] @ T
            if ss.relative is not None:
                C = _block_rotate(C, np.broadcast_to(ss.relative[1], (len(topic), 3, 3)))
        zb = np.concatenate([T[:, :3, 3], matrix_to_rpy(T[:, :3, :3])], 1)
        self._make_part(s, topic, "pose", tuple(range(0, 6)), zb, C, ok.copy(), s.pose_rejection_threshold, "pose")

    def _imu_parts(self, s: SensorParams, topic: Topic, tree: TfTree, ok: np.ndarray) -> None:
        p = self.p
        d = topic.data
        m = len(topic)
        tfs = self._tf(tree, p.base_link_frame, topic.frame_id, f"{s.name} ({topic.name})")
        Tb = self._per_row(topic.frame_id, tfs)
        Rb = Tb[:, :3, :3]                                         # R_base_imu
        has_ori = np.abs(d["orientation_covariance"][:, 0, 0] + 1.0) > 1e-9   # REP-145: -1 = not provided
        qok = _quat_ok(d["orientation"])
        R_world_imu = np.tile(np.eye(3), (m, 1, 1))
        use = has_ori & qok
        if use.any():
            R_world_imu[use] = quat_to_matrix(d["orientation"][use])
        if any(s.config[3:6]):
            ook = ok & has_ori
            self._bad(topic, f"{s.name}_pose", ook & ~qok, BAD_QUATERNION)
            ook &= qok
            Rwb = R_world_imu @ np.swapaxes(Rb, 1, 2)              # R_world_base = R_world_imu R_imu_base
            zb = np.concatenate([np.zeros((m, 3)), matrix_to_rpy(Rwb)], 1)
            Cb = np.zeros((m, 6, 6))
            Cb[:, 3:, 3:] = Rb @ d["orientation_covariance"] @ np.swapaxes(Rb, 1, 2)
            self._make_part(s, topic, "pose", tuple(range(0, 6)), zb, Cb, ook, s.pose_rejection_threshold, "pose")
        if any(s.config[9:12]):
            zb = np.concatenate([np.zeros((m, 3)), np.einsum("mij,mj->mi", Rb, d["angular_velocity"])], 1)
            Cb = np.zeros((m, 6, 6))
            Cb[:, 3:, 3:] = Rb @ d["angular_velocity_covariance"] @ np.swapaxes(Rb, 1, 2)
            slot = self._slot(("frames",), s.name)
            self._ss.frames.update(tfs)
            if len(self._ss.frames) > 1 and slot.line is None:
                slot.line = (self._ss.first_stamp, WARN, f"{topic.name}: several frame_ids; the gyro-bias state uses "
                             f"the first one's mounting")
            raw = np.concatenate([zb[:, 3:], np.einsum("mij,mj->mi", Rb, d["linear_acceleration"])], 1)
            self._make_part(s, topic, "twist", tuple(range(6, 12)), zb, Cb, ok.copy(), s.twist_rejection_threshold,
                            "twist", bias_rot=Rb[0], block=1, raw=raw)
        if any(s.config[12:15]):
            acc = d["linear_acceleration"].copy()
            need = None
            if s.remove_gravitational_acceleration:
                # Specific force includes +g up: subtract g rotated into the IMU frame (IMU orientation when given);
                # the rest (`need`) take gravity from the filter's orientation at update time
                g_imu = np.einsum("mji,j->mi", R_world_imu, [0.0, 0.0, p.gravitational_acceleration])
                acc[use] -= g_imu[use]
                need = ~use
            zb = np.einsum("mij,mj->mi", Rb, acc)
            Cb = Rb @ d["linear_acceleration_covariance"] @ np.swapaxes(Rb, 1, 2)
            self._make_part(s, topic, "accel", (12, 13, 14), zb, Cb, ok.copy(),
                            s.linear_acceleration_rejection_threshold, "acceleration", needs_gravity=need, block=2)

    # ---------------------------------------------------------------- replay
    def _schedule(self, t_start: int, period: int) -> tuple[np.ndarray, int]:
        """The order in which the cycle loop processes the usable measurements of `self.parts` (each with stamp,
        recv, ok arrays), all known up front (tests/test_ekf_maths.py checks `queue_order` against a heap queue).
        Returns the rows (cycle, stamp, part, row) in that order and the last cycle."""
        cols = [[], [], [], []]     # recv, stamp, part, row
        for k, part in enumerate(self.parts):
            idx = np.flatnonzero(part.ok)
            cols[0].append(part.recv[idx])
            cols[1].append(part.stamp[idx])
            cols[2].append(np.full(idx.size, k, np.int64))
            cols[3].append(idx.astype(np.int64))
        recv, stamp, part, row = (np.concatenate(c).astype(np.int64) if c else np.zeros(0, np.int64) for c in cols)
        cycle, order = queue_order(recv, stamp, part, row, t_start, period)
        end = int(recv.max()) if recv.size else t_start
        last = max((end - t_start) // period + 1, int(cycle.max()) if cycle.size else 1, 1)
        return np.stack([cycle[order], stamp[order], part[order], row[order]], 1), last

    def start(self, static: Recording) -> None:
        """What is known before the first message: the static TF tree (the recording's /tf_static and the
        configured static transforms) and the time of the static topics (the cycle grid starts at the first
        receive time of anything, static topics included, as `Recording.start_ns`)."""
        p, cfg = self.p, self.cfg
        self._tree = static.static_tf()
        for parent, child, T in cfg.static_tf:
            self._tree.add(parent, child, T)
        firsts = [int(t.recv.min()) for n, t in static.topics.items() if n in STATIC_TOPICS and len(t)]
        self._first_recv = min(firsts) if firsts else None
        self._streams = [SensorStream(i, s) for i, s in enumerate(p.sensors)]
        if cfg.guard.enabled:
            # the first wheel odometry and the first IMU are the redundant pair the raw tests compare
            topics = [s.topic for s in p.sensors]
            wheel = next((s.topic for s in p.sensors if s.kind == "odom"), None)
            imu = next((s.topic for s in p.sensors if s.kind == "imu"), None)
            self.health = SensorHealth(cfg.guard, wheel, imu, [t for t in topics if t not in (wheel, imu)])
            self._health_said = 0
        self._by_topic: dict[str, list[SensorStream]] = {}
        for ss in self._streams:
            self._by_topic.setdefault(ss.sensor.topic, []).append(ss)
        self._last_recv: dict[str, int] = {}
        self._new: list[tuple] = []
        self._pending: list[list] = [[] for _ in range(6)]   # cycle, stamp, recv, rank, part, row: the queue, in order
        self._j = 0
        self._max_cycle, self._max_recv = 1, None
        self._t_start = None
        self._m = 0                                     # cycles run so far
        self._asked = None                              # the latest belief time
        self.ekf = Ekf(p.process_noise_covariance, p.initial_estimate_covariance, p.initial_state,
                       gyro_bias=cfg.gyro_bias, gyro_bias_P0=cfg.gyro_bias_sigma0 ** 2,
                       gyro_bias_Q=cfg.gyro_bias_random_walk ** 2,
                       dynamic_process_noise=p.dynamic_process_noise_covariance)
        self._period = int(round(1e9 / p.frequency))
        self._timeout = int(round(p.sensor_timeout * 1e9))
        self._events: list[np.ndarray] = []             # processed (cycle, stamp, part, row), in order, per run
        self._rec: list[list] = []                      # per part: [y, S, K, nis, accepted] lists
        self._initialized = False
        self._t_filter = self._t_logged = None
        self._n_bad, self._bias_said, self._in_timeout = 0, False, False
        self._lag_warned: set[str] = set()
        self._states = StateBuffer(self.n)
        self._started = True

    def push(self, name: str, rows: Topic) -> None:
        """The next message(s) of topic `name`, queued (prepared and fused at the cycles that take them).

        Receive times may not go backwards within a topic, and may not fall at or before a cycle already run
        (that cycle would have taken them): both are a GraphfuseError naming the topic. Pushing no rows declares
        the topic (an empty topic is not an absent one). Ground-truth and static topics are refused."""
        if not self._started:
            raise GraphfuseError(f"{self.name}: push({name!r}) before start()")
        check_push(self.name, name, rows, self._last_recv.get(name), self._closed_ns())
        if len(rows):
            r0 = int(rows.recv.min())
            self._first_recv = r0 if self._first_recv is None else min(self._first_recv, r0)
            self._last_recv[name] = int(rows.recv.max())
        for ss in self._by_topic.get(name, ()):
            if ss.msgtype is None:
                ss.msgtype = rows.msgtype
            if len(rows):
                ss.chunks.append(rows)

    def _closed_ns(self) -> int | None:
        """The time of the last cycle run (None before the first)."""
        return None if self._t_start is None or self._m == 0 else self._t_start + self._m * self._period

    def _sensor_problems(self, final: bool) -> None:
        """A configured sensor whose topic is of the wrong type (said when first pushed), or absent (said at
        finish): an ERROR in its preparation diagnostics, and it is not fused."""
        for ss in self._streams:
            s = ss.sensor
            if ss.msgtype is None:
                if final and not ss.slots:
                    self._ss = ss
                    self._slot(("absent",), s.name).line = (None, ERROR, f"{s.name}: topic {s.topic} is not in the "
                                                                         f"input; the sensor is not fused")
                    self.absent.append(f"{s.name} ({s.topic})")
            elif ss.msgtype != KIND_TYPES[s.kind] and not ss.disabled:
                ss.disabled, ss.chunks, self._ss = True, [], ss
                self._slot(("type",), s.name).line = (None, ERROR, f"{s.name}: topic {s.topic} is {ss.msgtype}, "
                                                      f"expected {KIND_TYPES[s.kind]}; the sensor is not fused")

    def _take_new(self) -> None:
        """Prepare what was pushed and merge its usable rows into the queue: row (part k, i) is processed at the
        first cycle tc = t_start + m period (m >= 1) with tc >= max(receive time, stamp), and within a cycle in
        stamp order, ties in receive order (robot_localization: at each cycle every message received by then joins
        the queue, and the queued ones stamped <= tc are processed)."""
        if self._t_start is None:
            if self._first_recv is None:
                return
            self._t_start = self._first_recv
        self._sensor_problems(final=False)
        self._prepare()
        if not self._new:
            return
        cols = [[], [], [], [], []]         # recv, stamp, part rank, part, row
        for k, idx, stamp, recv in self._new:
            cols[0].append(recv)
            cols[1].append(stamp)
            cols[2].append(np.full(idx.size, self.parts[k].rank[0] * 8 + self.parts[k].rank[1], np.int64))
            cols[3].append(np.full(idx.size, k, np.int64))
            cols[4].append(idx.astype(np.int64))
        self._new = []
        recv, stamp, rank, part, row = (np.concatenate(c).astype(np.int64) for c in cols)
        if recv.size:
            self._max_recv = int(recv.max()) if self._max_recv is None else max(self._max_recv, int(recv.max()))
        while len(self._rec) < len(self.parts):
            self._rec.append([[], [], [], [], []])
        cycle = np.maximum(1, -(-(np.maximum(recv, stamp) - self._t_start) // self._period))     # ceil, >= 1
        if cycle.size:
            self._max_cycle = max(self._max_cycle, int(cycle.max()))
        j = self._j
        C, St, Rv, Rk, Pt, Rw = (np.concatenate([np.asarray(old[j:], np.int64), new]) for old, new in
                                 zip(self._pending, (cycle, stamp, recv, rank, part, row)))
        order = np.lexsort((Rw, Rk, St, Rv, St, C))      # cycle, stamp, then receive order (recv, stamp, part, row)
        self._pending = [c[order].tolist() for c in (C, St, Rv, Rk, Pt, Rw)]
        self._j = 0

    def _run_cycles(self, m_end: int, total: int | None = None) -> None:
        """Cycles m = (last run) + 1 ... m_end at tc = t_start + m period: the queued measurements due at the
        cycle, each predicted to its stamp and fused (or, older than the filter, fused without predicting), then,
        with no measurement for sensor_timeout (or predict_to_current_time), a prediction to tc; the state is
        logged when the filter time moved."""
        p, cfg, ekf = self.p, self.cfg, self.ekf
        parts = self.parts
        H_ = [part.H for part in parts]
        model_ = [MeasurementModel.of(part.H) for part in parts]
        angle_ = [part.angle_rows for part in parts]
        thr_ = [part.threshold for part in parts]
        gravity_ = [part.gravity_rows is not None for part in parts]
        record_gain = cfg.record_gain
        rec = self._rec
        states = self._states
        states.reserve(max(0, m_end - self._m))
        st_t, st_x, st_P, ns = states.t, states.x, states.P, states.n
        max_position = cfg.max_position
        isfinite = math.isfinite
        update = ekf.update
        initialized, t_filter, t_logged = self._initialized, self._t_filter, self._t_logged
        n_bad, bias_said, in_timeout, lag_warned = self._n_bad, self._bias_said, self._in_timeout, self._lag_warned
        ev_cycle, ev_stamp, _, _, ev_part, ev_row = self._pending
        j0 = j = self._j
        n_ev = len(ev_cycle)
        t_start, period, timeout = self._t_start, self._period, self._timeout
        health = self.health
        measured_ = [None if len(part.measured) == len(part.rows) else part.measured for part in parts]
        for m in range(self._m + 1, m_end + 1):
            if total and m % 500 == 0:
                progress.tick(m, total)
            tc = t_start + m * period
            while j < n_ev and ev_cycle[j] == m:
                stamp, k, i = ev_stamp[j], ev_part[j], ev_row[j]
                j += 1
                part = parts[k]
                z, R = part.z[i], part.R[i]
                quarantined = False
                if health is not None:
                    self._health_input(part, i, stamp)
                    health.advance(stamp)
                    quarantined = not health.admitted(part.topic)
                if not initialized:
                    ekf.initialize(z, part.rows, R)
                    initialized, t_filter = True, stamp
                    self.diag.add(stamp, OK, "filter", f"initialized from {part.name} ({', '.join(part.variables)})")
                    continue
                if stamp > t_filter:
                    ekf.predict((stamp - t_filter) * 1e-9)
                    t_filter = stamp
                elif stamp < t_filter and part.name not in lag_warned:
                    lag_warned.add(part.name)
                    self.diag.add(stamp, WARN, part.name, f"{part.topic}: measurement older than the filter state "
                                  f"by {(t_filter - stamp) * 1e-9:.3f} s fused without predicting (as "
                                  f"robot_localization without smooth_lagged_data); further ones not reported")
                if gravity_[k] and part.needs_gravity[i]:
                    z = z.copy()
                    Rwb = rpy_to_matrix(*ekf.x[3:6])
                    z[part.gravity_rows] -= (Rwb.T @ [0.0, 0.0, part.gravity])[part.rows[part.gravity_rows] - 12]
                # a quarantined sensor's innovation is still computed (threshold 0: never fused) for the monitor
                u = update(z, H_[k], R, angle_[k], 0.0 if quarantined else thr_[k], model_[k])
                if health is not None:
                    mi = measured_[k]       # the monitor tests what the sensor measured (as the log's NIS)
                    nis_m = u.nis if mi is None else float(u.y[mi] @ np.linalg.solve(u.S[np.ix_(mi, mi)], u.y[mi]))
                    health.innovation(part.topic, stamp, nis_m, len(part.rows) if mi is None else len(mi))
                if in_timeout:
                    in_timeout = False
                    self.diag.add(stamp, OK, "filter", f"measurements resumed ({part.name}) after a sensor timeout")
                r = rec[k]
                r[0].append(u.y)
                r[1].append(u.S)
                r[2].append(u.K if record_gain else None)
                r[3].append(u.nis)
                r[4].append(u.accepted)
                if not u.accepted and not quarantined:
                    why = ("innovation covariance is singular" if math.isnan(u.nis) else
                           "innovation covariance is not positive definite" if u.nis < 0 else
                           f"Mahalanobis distance {math.sqrt(u.nis):.2f} >= threshold {thr_[k]:g}")
                    self.diag.add(stamp, WARN, part.name, f"{part.topic}: measurement rejected: {why}")
            if health is not None:
                health.advance(tc)
                self._health_diagnostics()
            if initialized:
                late = tc - t_filter
                if late >= timeout or (p.predict_to_current_time and late > 0):
                    if late >= timeout and not in_timeout:
                        in_timeout = True
                        self.diag.add(tc, WARN, "filter", f"sensor timeout: no measurement for {late * 1e-9:.3f} s "
                                      f"(sensor_timeout {p.sensor_timeout:g} s); predicting only")
                    ekf.predict(late * 1e-9)
                    t_filter = tc
                if t_logged is None or t_filter > t_logged:
                    x_now = ekf.x
                    px, py, pz = x_now[0:3].tolist()
                    # x.x finite: every entry is (the exact test below only when it is not, e.g. on overflow)
                    if not ((isfinite(x_now.dot(x_now)) or np.isfinite(x_now).all())
                            and abs(px) <= max_position and abs(py) <= max_position and abs(pz) <= max_position):
                        # a state check per cycle: a non-finite or absurd state is never logged; the filter goes
                        # back to the last logged one (its covariance inflated by the time since) and says so
                        n_bad += 1
                        if n_bad <= 3 or n_bad in (10, 100, 1000):
                            self.diag.add(tc, ERROR, "filter", f"state not finite or beyond max_position "
                                          f"{max_position:g} m at {t_filter * 1e-9:.3f} s: restored the last good "
                                          f"state ({n_bad} so far)")
                        if not ns:
                            continue
                        ekf.x, ekf.P = st_x[ns - 1].copy(), st_P[ns - 1].copy()
                        ekf.predict((t_filter - t_logged) * 1e-9)
                        if not np.isfinite(ekf.x).all():
                            continue
                    if cfg.gyro_bias and not bias_said and np.abs(ekf.x[N_BASE:]).max() > cfg.max_gyro_bias:
                        # no MEMS gyro drifts this far: the bias state is absorbing a disagreement between the
                        # sensors (an odometry yaw-rate scale, a mount) and the yaw it gives is not to be trusted
                        bias_said = True
                        self.diag.add(tc, ERROR, "filter", f"gyro bias estimate "
                                      f"{np.round(ekf.x[N_BASE:], 3).tolist()} rad/s at {t_filter * 1e-9:.3f} s is "
                                      f"{beyond('', cfg.max_gyro_bias, 'rad/s').strip()}: the gyro and the other yaw "
                                      f"sources disagree (`graphfuse check` compares their yaw rates)")
                    st_x[ns] = ekf.x
                    st_P[ns] = ekf.P
                    st_t[ns] = t_filter
                    ns += 1
                    t_logged = t_filter
        states.n = ns
        if j > j0:      # the rows processed are the queue's, in its order: one array per run of cycles
            self._events.append(np.array([ev_cycle[j0:j], ev_stamp[j0:j], ev_part[j0:j], ev_row[j0:j]], np.int64).T)
        self._m = max(self._m, m_end)
        self._j = j
        self._initialized, self._t_filter, self._t_logged = initialized, t_filter, t_logged
        self._n_bad, self._bias_said, self._in_timeout = n_bad, bias_said, in_timeout

    def _health_input(self, part: Part, i: int, stamp: int) -> None:
        """The monitor's view of one processed message: raw base-frame rows for its redundancy tests."""
        h = self.health
        if part.raw is None:
            h.seen(part.topic, stamp)
        elif part.topic == h.imu:
            h.imu_row(stamp, part.raw[i])
        elif part.topic == h.wheel:
            raw = part.raw[i]
            h.wheel_row(stamp, raw[0], raw[1])

    def _health_diagnostics(self) -> None:
        """The monitor's new events as diagnostics: quarantine and alarm WARN, re-admission OK."""
        events = self.health.events
        for e in events[self._health_said:]:
            level = OK if e.action == READMIT else WARN
            what = {QUARANTINE: "not fused until it passes again", ALARM: "still fused", READMIT: "fused again"}
            self.diag.add(e.t_ns, level, e.sensor, f"health: {e.message} ({what[e.action]})")
        self._health_said = len(events)

    def belief(self, t_ns: int) -> Belief | None:
        """The filter's belief after every cycle at or before t (tc <= t): the newest state of its log, pose
        (x y z roll pitch yaw) and its covariance block in the world frame, stamped with the filter time (the
        newest fused stamp, or the cycle it predicted to). None before the first measurement initialised it.

        The newest logged state, rather than the filter's x at that instant: a measurement fused without moving
        the filter time (same stamp as the last one, or late) enters the belief at the next cycle that moves it,
        as it enters the log; so the log holds every belief a controller was given. Asking for a time before an
        earlier belief's is a GraphfuseError."""
        t_ns = int(t_ns)
        if self._asked is not None and t_ns < self._asked:
            raise GraphfuseError(f"{self.name}: belief({t_ns}) is before the belief already given at {self._asked}")
        self._asked = t_ns
        self._take_new()
        if self._t_start is None:
            return None
        m_end = (t_ns - self._t_start) // self._period
        if m_end > self._m:
            self._run_cycles(m_end)
        st = self._states
        if not st.n:
            return None
        return Belief(int(st.t[st.n - 1]), self.p.world_frame, st.x[st.n - 1, 0:6].copy(),
                      st.P[st.n - 1, 0:6, 0:6].copy())

    def finish(self) -> EstimateLog:
        """Run the cycles until every message pushed is received and processed (robot_localization's loop on the
        whole bag), then the EstimateLog: the same as the batch run of the same messages."""
        self._take_new()
        self._sensor_problems(final=True)
        if self._t_start is None:
            self._t_start = self._first_recv if self._first_recv is not None else 0
        end = self._max_recv if self._max_recv is not None else self._t_start
        last = max((end - self._t_start) // self._period + 1, self._max_cycle, 1)
        if last > self._m:
            self._run_cycles(last, total=last)
        p, t_start = self.p, self._t_start
        head = [(t_start, WARN, "config", w) for w in p.warnings]
        head += [(t_start, WARN, w.split(":", 1)[0], w) for w in self.warnings]
        if p.smooth_lagged_data:
            head.append((t_start, WARN, "config", "smooth_lagged_data is not implemented: late measurements are "
                                                  "fused at the current state without rewinding"))
        run_rows = self.diag.rows
        self.diag = DiagnosticRecorder()
        for row in head + self._prep_diagnostics(t_start):
            self.diag.add(*row)
        self.diag.rows.extend(run_rows)
        # parts in the batch order (configured sensor, then pose / twist / acceleration), whatever came first
        order = sorted(range(len(self.parts)), key=lambda k: self.parts[k].rank)
        new_index = np.empty(len(order), np.int64)
        new_index[order] = np.arange(len(order))
        self.parts = [self.parts[k] for k in order]
        rec = [self._rec[k] if k < len(self._rec) else [[], [], [], [], []] for k in order]
        events = np.concatenate(self._events) if self._events else np.zeros((0, 4), np.int64)
        if len(events):
            events[:, 2] = new_index[events[:, 2]]
        st = self._states
        cols = [[r[c] for r in rec] for c in range(5)]      # per part: y, S, K, NIS, accepted
        return self._log(st.t[:st.n], st.x[:st.n], st.P[:st.n], events[1:], *cols)

    def run(self, inputs: Recording) -> EstimateLog:
        """The batch run: the streaming loop over a whole recording (start, every topic pushed, finish)."""
        self.start(static_part(inputs))
        for name in sorted(inputs.topics):
            if name not in STATIC_TOPICS:
                self.push(name, inputs.topics[name])
        return self.finish()

    def _log(self, st_t, x, P, events, rec_y, rec_S, rec_K, rec_nis, rec_acc) -> EstimateLog:
        p = self.p
        m = len(st_t)
        if self.cfg.gyro_bias:
            bias = np.full((m, 6), np.nan)
            bias[:, 3:] = x[:, N_BASE:]
            bias_cov = np.full((m, 6, 6), np.nan)
            bias_cov[:, 3:, 3:] = P[:, N_BASE:, N_BASE:]
        else:
            bias, bias_cov = np.full((m, 6), np.nan), np.full((m, 6, 6), np.nan)
        states = StateTable(np.array(st_t, np.int64), x[:, 0:6].copy(), P[:, 0:6, 0:6].copy(), x[:, 6:12].copy(),
                            P[:, 6:12, 6:12].copy(), bias, bias_cov)
        # Innovations: row j is events[j]; each part's rows are filled from its buffers at once. The log keeps
        # what the sensor measured: two_d_mode's forced zero rows are fused (as robot_localization does) but
        # left out of y, S and NIS, whose degrees of freedom would otherwise be wrong (gating used all rows).
        M = len(events)
        ev_part = events[:, 2] if M else np.zeros(0, np.int64)
        used = [k for k, ys in enumerate(rec_y) if len(ys)]
        kmax = max((len(self.parts[k].measured) for k in used), default=1)
        y = np.full((M, kmax), np.nan)
        S = np.full((M, kmax, kmax), np.nan)
        K = np.full((M, self.n, kmax), np.nan) if self.cfg.record_gain else None
        dim = np.zeros(M, np.int64)
        nis = np.zeros(M)
        acc = np.zeros(M, bool)
        for k in used:
            j = np.flatnonzero(ev_part == k)
            mi = self.parts[k].measured
            kk = len(mi)
            nk, kp = len(j), len(self.parts[k].rows)
            # one concatenate per buffer (cheaper than np.asarray on a list of small arrays), then the measured rows
            yk = np.concatenate(rec_y[k]).reshape(nk, kp)[:, mi]
            Sk = np.concatenate(rec_S[k]).reshape(nk, kp, kp)[:, mi][:, :, mi]
            y[j, :kk] = yk
            S[j, :kk, :kk] = Sk
            dim[j] = kk
            nis[j] = np.einsum("mi,mi->m", yk, np.linalg.solve(Sk, yk[..., None])[..., 0]) if kk else 0.0
            acc_k = np.asarray(rec_acc[k], bool)
            acc[j] = acc_k
            if K is not None and acc_k.any():      # rejected measurements have no gain: their rows stay NaN
                gains = rec_K[k] if acc_k.all() else [g for g, a in zip(rec_K[k], acc_k.tolist()) if a]
                K[j[acc_k], :, :kk] = np.concatenate(gains).reshape(len(gains), self.n, kp)[:, :, mi]
        topics = np.array([part.topic for part in self.parts] or [""], dtype=str)
        var_names = np.array([",".join(np.array(part.variables)[part.measured]) for part in self.parts] or [""],
                             dtype=str)
        table = InnovationTable(events[:, 1].astype(np.int64) if M else np.zeros(0, np.int64),
                                topics[ev_part], var_names[ev_part], y, S, dim, nis, acc, K)
        meta = {"config": p.path, "state_names": list(STATE_NAMES) + (["bgx", "bgy", "bgz"] if self.cfg.gyro_bias
                                                                      else []),
                "parts": {part.name: {"topic": part.topic, "variables": list(part.variables),
                                      "threshold": part.threshold if math.isfinite(part.threshold) else None}
                          for part in self.parts},
                "frequency": p.frequency, "two_d_mode": p.two_d_mode,
                "imu_variance_scale": self.cfg.imu_variance_scale, "gyro_bias": self.cfg.gyro_bias,
                "absent_sensors": self.absent}
        if self.notes:
            meta["notes"] = list(self.notes)
        if self.health is not None:
            meta["health"] = self.health.summary(int(st_t[-1]) if len(st_t) else None)
        return EstimateLog(self.name, p.world_frame, p.base_link_frame, states, table, self.diag.build(),
                           None, meta)
