"""The run loop around the filter maths: robot_localization's RosFilter, offline.

- Measurements are prepared per topic, vectorised: taken in the message's frame, moved into base_link (twist,
  IMU) or the world frame (pose) through the static TF tree, split into robot_localization's parts
  (odom -> pose + twist; IMU -> orientation + angular velocity + linear acceleration), checked (NaN/inf,
  negative variance, invalid quaternion, stamps going backwards: skipped with a diagnostic), restricted to the
  configured variables, forced to 2D when two_d_mode is set, and given the variance floor.
- A cycle runs every 1/frequency seconds of bag time: the measurements received by then are processed in stamp
  order (each: predict to its stamp, gate, correct); with no measurement for sensor_timeout the filter predicts
  to the cycle time (prediction only, growing covariance) and says so in the diagnostics.
- Everything lands in an EstimateLog: the state after every cycle that moved the filter time, every innovation
  with S, K and NIS, and the diagnostics.

Speed: the per-message work in Python is kept small. The order in which the cycles process the messages is
worked out before the loop (`_schedule`, vectorised; tests/test_ekf_maths.py checks it against the queue it
replaces), each part's H structure is analysed once (MeasurementModel), transforms are applied per topic
during preparation, and states and innovations go into arrays allocated up front.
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
from graphfuse.recording import Recording, Topic, clock_jumps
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


@dataclass
class Part:
    """One measurement stream in robot_localization's sense, e.g. odom0_twist (all rows prepared)."""
    name: str
    topic: str
    kind: str                    # "pose" | "twist" | "accel"
    rows: np.ndarray             # state indices measured (sorted)
    H: np.ndarray                # (k, n)
    angle_rows: np.ndarray | None
    threshold: float
    stamp: np.ndarray            # (M,) int64 ns
    recv: np.ndarray
    z: np.ndarray                # (M, k)
    R: np.ndarray                # (M, k, k)
    ok: np.ndarray               # (M,) bool
    gravity_rows: np.ndarray | None = None   # accel rows needing gravity from the state (no IMU orientation)
    gravity: float = 0.0
    needs_gravity: np.ndarray | None = None  # (M,) rows whose gravity comes from the state
    forced: tuple[int, ...] = ()             # state rows added by two_d_mode (z = 0 pseudo-measurements)

    @property
    def variables(self) -> tuple[str, ...]:
        return tuple(STATE_NAMES[i] for i in self.rows)

    @property
    def measured(self) -> np.ndarray:
        """Positions in `rows` of what the sensor really measures (not two_d_mode's forced rows)."""
        return np.array([i for i, r in enumerate(self.rows) if r not in self.forced], int)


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
    """Prepare, then replay. One instance per run (holds the diagnostics of that run)."""

    def __init__(self, config: EkfConfig, estimator_name: str, warnings=()):
        self.warnings = list(warnings)     # said before the run, e.g. a default sensor the bag has no topic for
        self.cfg = config
        self.p = config.params
        self.name = estimator_name
        self.n = N_BASE + (3 if config.gyro_bias else 0)
        self.diag = DiagnosticRecorder()
        self.parts: list[Part] = []
        self.absent: list[str] = []          # configured sensors whose topic the bag lacks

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

    def _bad(self, topic: Topic, part: str, mask: np.ndarray, reason: str) -> None:
        """The first few skipped messages one by one, then one line with the count (not one per message)."""
        idx = np.flatnonzero(mask)
        for i in idx[:3]:
            self.diag.add(int(topic.stamp[i]), WARN, part, f"{topic.name}: message {i} skipped: {reason}")
        if idx.size > 3:
            self.diag.add(int(topic.stamp[idx[3]]), WARN, part, f"{topic.name}: {idx.size - 3} more messages "
                          f"skipped ({idx.size} in all, up to message {idx[-1]}): {reason}")

    def _backwards(self, topic: Topic, ignore: np.ndarray) -> np.ndarray:
        """Rows whose stamp is older than a stamp already received on the topic (robot_localization ignores them);
        the `ignore` rows (a jumped clock) neither count as backwards nor set the bar for the others."""
        order = np.argsort(topic.recv, kind="stable")
        s = topic.stamp[order]
        bar = np.where(ignore[order], np.iinfo(np.int64).min, s)
        prev_max = np.maximum.accumulate(np.concatenate([[np.iinfo(np.int64).min], bar[:-1]]))
        bad = np.zeros(len(topic), bool)
        bad[order] = s < prev_max
        return bad

    def _make_part(self, s: SensorParams, topic: Topic, kind: str, block_rows: tuple[int, ...],
                   zb: np.ndarray, Cb: np.ndarray, ok: np.ndarray, threshold: float, suffix: str,
                   bias_rot: np.ndarray | None = None, gravity_rows_block=None) -> None:
        """Select the configured rows of one 6-D (or 3-D) block, add the 2D rows, check and floor the values."""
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
        grows = None
        if gravity_rows_block is not None:
            grows = np.array([i for i, r in enumerate(rows) if r in cfg_rows and r >= 12])
        self.parts.append(Part(name, topic.name, kind, rows, H, angle if angle.size else None, threshold,
                               topic.stamp, topic.recv, z, R, ok, grows, p.gravitational_acceleration,
                               forced=tuple(r for r in forced if r not in cfg_rows)))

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

    def prepare(self, inputs: Recording) -> None:
        p = self.p
        tree = inputs.static_tf()
        for parent, child, T in self.cfg.static_tf:
            tree.add(parent, child, T)
        for s in p.sensors:
            topic = inputs.topics.get(s.topic)
            if topic is None:
                self.diag.add(inputs.start_ns, ERROR, s.name, f"{s.name}: topic {s.topic} is not in the input; "
                              f"the sensor is not fused")
                self.absent.append(f"{s.name} ({s.topic})")
                continue
            if topic.msgtype != KIND_TYPES[s.kind]:
                self.diag.add(inputs.start_ns, ERROR, s.name, f"{s.name}: topic {s.topic} is {topic.msgtype}, "
                              f"expected {KIND_TYPES[s.kind]}; the sensor is not fused")
                continue
            if len(topic) == 0:
                continue
            jumped = clock_jumps(topic)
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
                                s.twist_rejection_threshold, "twist")
            if s.kind == "imu":
                self._imu_parts(s, topic, tree, ok)

    def _pose_part(self, s, topic, T, C, ok):
        if s.differential:
            # Consecutive poses -> body-frame velocity (robot_localization's differential mode, as a twist).
            m = len(topic)
            idx = np.flatnonzero(ok)
            zb = np.zeros((m, 6))
            Cb = np.tile(np.eye(6), (m, 1, 1))
            dok = np.zeros(m, bool)
            if idx.size >= 2:
                a, b = idx[:-1], idx[1:]
                dt = (topic.stamp[b] - topic.stamp[a]) * 1e-9
                good = dt > 0
                a, b, dt = a[good], b[good], dt[good]
                D = np.linalg.inv(T[a]) @ T[b]
                zb[b, :3] = D[:, :3, 3] / dt[:, None]
                zb[b, 3:] = matrix_to_rpy(D[:, :3, :3]) / dt[:, None]
                Cb[b] = _block_rotate(C[a] + C[b], np.swapaxes(T[a][:, :3, :3], 1, 2)) / (dt * dt)[:, None, None]
                dok[b] = True
            cfg = SensorParams(s.name, "odom", s.topic, tuple([False] * 6 + list(s.config[0:6]) + [False] * 3))
            self._make_part(cfg, topic, "twist", tuple(range(6, 12)), zb, Cb, dok, s.pose_rejection_threshold,
                            "pose_differential")
            return
        if s.relative:
            first = np.flatnonzero(ok)
            if first.size:
                T = np.linalg.inv(T[first[0]]) @ T
                C = _block_rotate(C, np.broadcast_to(T[first[0]][:3, :3].T, (len(topic), 3, 3)))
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
            if len(tfs) > 1:
                self.diag.add(int(topic.stamp[0]), WARN, s.name, f"{topic.name}: several frame_ids; the gyro-bias "
                              f"state uses the first one's mounting")
            self._make_part(s, topic, "twist", tuple(range(6, 12)), zb, Cb, ok.copy(), s.twist_rejection_threshold,
                            "twist", bias_rot=Rb[0])
        if any(s.config[12:15]):
            acc = d["linear_acceleration"].copy()
            state_gravity = None
            if s.remove_gravitational_acceleration:
                # Specific force includes +g up: subtract g rotated into the IMU frame (IMU orientation when given).
                g_imu = np.einsum("mji,j->mi", R_world_imu, [0.0, 0.0, p.gravitational_acceleration])
                acc[use] -= g_imu[use]
                if not use.all():
                    state_gravity = True    # the rest take gravity from the filter's orientation at update time
                    need = ~use
                else:
                    need = None
            zb = np.einsum("mij,mj->mi", Rb, acc)
            Cb = Rb @ d["linear_acceleration_covariance"] @ np.swapaxes(Rb, 1, 2)
            n0 = len(self.parts)
            self._make_part(s, topic, "accel", (12, 13, 14), zb, Cb, ok.copy(),
                            s.linear_acceleration_rejection_threshold, "acceleration",
                            gravity_rows_block=state_gravity)
            if state_gravity and len(self.parts) > n0:
                part = self.parts[-1]
                part.needs_gravity = need    # per-row flag
        return

    # ---------------------------------------------------------------- replay
    def _schedule(self, t_start: int, period: int) -> tuple[np.ndarray, int]:
        """The order in which the cycle loop processes the usable measurements, worked out up front.

        robot_localization's loop: at cycle time tc = t_start + m * period (m = 1, 2, ...) every message
        received by tc joins a queue, and the queued messages stamped <= tc are processed in stamp order (ties in
        receive order). So a message is processed at the first cycle with tc >= max(receive time, stamp), and
        within a cycle by (stamp, receive order). Returns the rows (cycle, stamp, part, row) in that order and
        the last cycle (the loop runs until every message is received and processed)."""
        cols = [[], [], [], []]     # recv, stamp, part, row
        for k, part in enumerate(self.parts):
            idx = np.flatnonzero(part.ok)
            cols[0].append(part.recv[idx])
            cols[1].append(part.stamp[idx])
            cols[2].append(np.full(idx.size, k, np.int64))
            cols[3].append(idx.astype(np.int64))
        recv, stamp, part, row = (np.concatenate(c).astype(np.int64) if c else np.zeros(0, np.int64) for c in cols)
        arrival = np.empty(recv.size, np.int64)
        arrival[np.lexsort((row, part, stamp, recv))] = np.arange(recv.size)     # receive order
        due = np.maximum(recv, stamp) - t_start
        cycle = np.maximum(1, -(-due // period))                                   # ceil(due / period), >= 1
        order = np.lexsort((arrival, stamp, cycle))
        end = int(recv.max()) if recv.size else t_start
        last = max((end - t_start) // period + 1, int(cycle.max()) if cycle.size else 1, 1)
        return np.stack([cycle[order], stamp[order], part[order], row[order]], 1), last

    def run(self, inputs: Recording) -> EstimateLog:
        p, cfg = self.p, self.cfg
        t_start = int(inputs.start_ns)
        for w in p.warnings:
            self.diag.add(t_start, WARN, "config", w)
        for w in self.warnings:
            self.diag.add(t_start, WARN, w.split(":", 1)[0], w)
        if p.smooth_lagged_data:
            self.diag.add(t_start, WARN, "config", "smooth_lagged_data is not implemented: late measurements are "
                                                    "fused at the current state without rewinding")
        self.prepare(inputs)
        ekf = Ekf(p.process_noise_covariance, p.initial_estimate_covariance, p.initial_state,
                  gyro_bias=cfg.gyro_bias, gyro_bias_P0=cfg.gyro_bias_sigma0 ** 2,
                  gyro_bias_Q=cfg.gyro_bias_random_walk ** 2,
                  dynamic_process_noise=p.dynamic_process_noise_covariance)
        period = int(round(1e9 / p.frequency))
        timeout = int(round(p.sensor_timeout * 1e9))
        events, last_cycle = self._schedule(t_start, period)

        # Per part, looked up once: the measurement model, and buffers for its innovations (every processed
        # measurement but the first, which initialises the filter, gives one; the schedule says how many).
        parts = self.parts
        n_rec = np.bincount(events[1:, 2], minlength=len(parts)).tolist() if len(events) > 1 else [0] * len(parts)
        dims = [len(part.rows) for part in parts]
        rec_y = [np.empty((m, d)) for m, d in zip(n_rec, dims)]
        rec_S = [np.empty((m, d, d)) for m, d in zip(n_rec, dims)]
        rec_K = [np.empty((m, self.n, d)) if cfg.record_gain else None for m, d in zip(n_rec, dims)]   # accepted rows
        rec_nis = [np.empty(m) for m in n_rec]
        rec_acc = [np.empty(m, bool) for m in n_rec]
        slot = [0] * len(parts)
        H_ = [part.H for part in parts]
        model_ = [MeasurementModel.of(part.H) for part in parts]
        angle_ = [part.angle_rows for part in parts]
        thr_ = [part.threshold for part in parts]
        gravity_ = [part.gravity_rows is not None for part in parts]
        record_gain = cfg.record_gain
        st_t = []
        st_x = np.empty((last_cycle, self.n))
        st_P = np.empty((last_cycle, self.n, self.n))
        update, predict = ekf.update, ekf.predict

        initialized = False
        t_filter = None
        t_logged = None
        n_bad, bias_said = 0, False
        in_timeout = False
        lag_warned: set[int] = set()
        ev_cycle, ev_stamp, ev_part, ev_row = (c.tolist() for c in events.T)
        j, n_ev = 0, len(ev_cycle)
        for m in range(1, last_cycle + 1):
            if m % 500 == 0:
                progress.tick(m, last_cycle)
            tc = t_start + m * period
            while j < n_ev and ev_cycle[j] == m:
                stamp, k, i = ev_stamp[j], ev_part[j], ev_row[j]
                j += 1
                part = parts[k]
                z, R = part.z[i], part.R[i]
                if not initialized:
                    ekf.initialize(z, part.rows, R)
                    initialized, t_filter = True, stamp
                    self.diag.add(stamp, OK, "filter", f"initialized from {part.name} ({', '.join(part.variables)})")
                    continue
                if stamp > t_filter:
                    predict((stamp - t_filter) * 1e-9)
                    t_filter = stamp
                elif stamp < t_filter and k not in lag_warned:
                    lag_warned.add(k)
                    self.diag.add(stamp, WARN, part.name, f"{part.topic}: measurement older than the filter state "
                                  f"by {(t_filter - stamp) * 1e-9:.3f} s fused without predicting (as "
                                  f"robot_localization without smooth_lagged_data); further ones not reported")
                if gravity_[k] and part.needs_gravity[i]:
                    z = z.copy()
                    Rwb = rpy_to_matrix(*ekf.x[3:6])
                    z[part.gravity_rows] -= (Rwb.T @ [0.0, 0.0, part.gravity])[part.rows[part.gravity_rows] - 12]
                u = update(z, H_[k], R, angle_[k], thr_[k], model_[k])
                if in_timeout:
                    in_timeout = False
                    self.diag.add(stamp, OK, "filter", f"measurements resumed ({part.name}) after a sensor timeout")
                s = slot[k]
                slot[k] = s + 1
                rec_y[k][s] = u.y
                rec_S[k][s] = u.S
                rec_nis[k][s] = u.nis
                rec_acc[k][s] = u.accepted
                if record_gain and u.K is not None:
                    rec_K[k][s] = u.K
                if not u.accepted:
                    why = ("innovation covariance is singular" if math.isnan(u.nis) else
                           "innovation covariance is not positive definite" if u.nis < 0 else
                           f"Mahalanobis distance {math.sqrt(u.nis):.2f} >= threshold {thr_[k]:g}")
                    self.diag.add(stamp, WARN, part.name, f"{part.topic}: measurement rejected: {why}")
            if initialized:
                late = tc - t_filter
                if late >= timeout or (p.predict_to_current_time and late > 0):
                    if late >= timeout and not in_timeout:
                        in_timeout = True
                        self.diag.add(tc, WARN, "filter", f"sensor timeout: no measurement for {late * 1e-9:.3f} s "
                                      f"(sensor_timeout {p.sensor_timeout:g} s); predicting only")
                    predict(late * 1e-9)
                    t_filter = tc
                if t_logged is None or t_filter > t_logged:
                    x_now = ekf.x
                    if not (np.isfinite(x_now).all() and np.abs(x_now[0:3]).max() <= cfg.max_position):
                        # a state check per cycle: a non-finite or absurd state is never logged; the filter goes
                        # back to the last logged one (its covariance inflated by the time since) and says so
                        n_bad += 1
                        if n_bad <= 3 or n_bad in (10, 100, 1000):
                            self.diag.add(tc, ERROR, "filter", f"state not finite or beyond max_position "
                                          f"{cfg.max_position:g} m at {t_filter * 1e-9:.3f} s: restored the last good "
                                          f"state ({n_bad} so far)")
                        if not st_t:
                            continue
                        ekf.x, ekf.P = st_x[len(st_t) - 1].copy(), st_P[len(st_t) - 1].copy()
                        predict((t_filter - t_logged) * 1e-9)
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
                    st_x[len(st_t)] = ekf.x
                    st_P[len(st_t)] = ekf.P
                    st_t.append(t_filter)
                    t_logged = t_filter
        # Every processed measurement but the first (which initialised the filter) has one innovation row.
        return self._log(st_t, st_x[:len(st_t)], st_P[:len(st_t)], events[1:], rec_y, rec_S, rec_K, rec_nis,
                         rec_acc)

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
            yk = np.asarray(rec_y[k])[:, mi]
            Sk = np.asarray(rec_S[k])[:, mi][:, :, mi]
            y[j, :kk] = yk
            S[j, :kk, :kk] = Sk
            dim[j] = kk
            nis[j] = np.einsum("mi,mi->m", yk, np.linalg.solve(Sk, yk[..., None])[..., 0]) if kk else 0.0
            acc[j] = rec_acc[k]
            if K is not None:                      # rejected measurements have no gain: their rows stay NaN
                Kk = np.asarray(rec_K[k])[:, :, mi]
                if rec_acc[k].all():
                    K[j, :, :kk] = Kk
                else:
                    K[j[rec_acc[k]], :, :kk] = Kk[rec_acc[k]]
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
        return EstimateLog(self.name, p.world_frame, p.base_link_frame, states, table, self.diag.build(),
                           None, meta)
