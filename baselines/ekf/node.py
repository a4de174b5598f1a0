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
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from baselines.ekf.filter import N_BASE, Ekf
from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import (ERROR, OK, WARN, DiagnosticRecorder, EstimateLog, InnovationTable,
                                    StateTable)
from graphfuse.io.messages import IMU, ODOM, POSE_COV, TWIST_COV
from graphfuse.recording import Recording, Topic
from graphfuse.rl_params import KIND_VARIABLES, STATE_NAMES, RlParams, SensorParams
from graphfuse.transforms import TfTree, matrix_to_rpy, rpy_to_matrix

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

    @property
    def variables(self) -> tuple[str, ...]:
        return tuple(STATE_NAMES[i] for i in self.rows)


# ------------------------------------------------------------------------------------------------------------
# Vectorised geometry
def _quat_matrices(q: np.ndarray) -> np.ndarray:
    """(M,4) [x y z w] -> (M,3,3); callers have already rejected zero-norm quaternions."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def _rpy(Rm: np.ndarray) -> np.ndarray:
    """(M,3,3) -> (M,3) roll pitch yaw."""
    return np.stack([np.arctan2(Rm[:, 2, 1], Rm[:, 2, 2]), np.arcsin(np.clip(-Rm[:, 2, 0], -1, 1)),
                     np.arctan2(Rm[:, 1, 0], Rm[:, 0, 0])], -1)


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


# ------------------------------------------------------------------------------------------------------------
class RosFilter:
    """Prepare, then replay. One instance per run (holds the diagnostics of that run)."""

    def __init__(self, config: EkfConfig, estimator_name: str):
        self.cfg = config
        self.p = config.params
        self.name = estimator_name
        self.n = N_BASE + (3 if config.gyro_bias else 0)
        self.diag = DiagnosticRecorder()
        self.parts: list[Part] = []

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
        for i in np.flatnonzero(mask):
            self.diag.add(int(topic.stamp[i]), WARN, part, f"{topic.name}: message {i} skipped: {reason}")

    def _backwards(self, topic: Topic) -> np.ndarray:
        """Rows whose stamp is older than a stamp already received on the topic (robot_localization ignores them)."""
        order = np.argsort(topic.recv, kind="stable")
        s = topic.stamp[order]
        prev_max = np.maximum.accumulate(np.concatenate([[np.iinfo(np.int64).min], s[:-1]]))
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
        m = len(topic)
        z = zb[:, local].copy()
        R = Cb[:, local][:, :, local].copy()
        name = f"{s.name}_{suffix}"
        # Checks on what is actually fused (the configured rows only; forced rows are replaced below).
        cfg_local = np.array([i for i, r in enumerate(rows) if r in cfg_rows])
        var = R[:, cfg_local, cfg_local]
        finite = np.all(np.isfinite(z[:, cfg_local]), 1) & np.all(np.isfinite(R[:, cfg_local][:, :, cfg_local]), (1, 2))
        self._bad(topic, name, ok & ~finite, "NaN or infinite value or covariance")
        ok = ok & finite
        neg = np.any(var < 0, 1)
        self._bad(topic, name, ok & neg, "negative variance")
        ok = ok & ~neg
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
                               topic.stamp, topic.recv, z, R, ok, grows, p.gravitational_acceleration))

    def _pose_block(self, topic: Topic, s: SensorParams, tree: TfTree, position, quat, cov, ok):
        """Pose measurements as (x y z roll pitch yaw) of base_link in the world frame (+ covariance)."""
        p = self.p
        m = len(topic)
        qok = _quat_ok(quat)
        self._bad(topic, f"{s.name}_pose", ok & ~qok, "invalid (all-zero or non-finite) orientation quaternion")
        ok = ok & qok
        q = np.where(ok[:, None], quat, [0.0, 0.0, 0.0, 1.0])
        T = np.zeros((m, 4, 4))
        T[:, :3, :3] = _quat_matrices(q)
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
                continue
            if topic.msgtype != KIND_TYPES[s.kind]:
                self.diag.add(inputs.start_ns, ERROR, s.name, f"{s.name}: topic {s.topic} is {topic.msgtype}, "
                              f"expected {KIND_TYPES[s.kind]}; the sensor is not fused")
                continue
            if len(topic) == 0:
                continue
            ok = ~self._backwards(topic)
            self._bad(topic, s.name, ~ok, "stamp older than a previous message on this topic (stamps going "
                                          "backwards)")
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
                zb[b, 3:] = _rpy(D[:, :3, :3]) / dt[:, None]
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
        zb = np.concatenate([T[:, :3, 3], _rpy(T[:, :3, :3])], 1)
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
            R_world_imu[use] = _quat_matrices(d["orientation"][use])
        if any(s.config[3:6]):
            ook = ok & has_ori
            self._bad(topic, f"{s.name}_pose", ook & ~qok, "invalid (all-zero or non-finite) orientation quaternion")
            ook &= qok
            Rwb = R_world_imu @ np.swapaxes(Rb, 1, 2)              # R_world_base = R_world_imu R_imu_base
            zb = np.concatenate([np.zeros((m, 3)), _rpy(Rwb)], 1)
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
    def run(self, inputs: Recording) -> EstimateLog:
        p, cfg = self.p, self.cfg
        t_start = inputs.start_ns
        for w in p.warnings:
            self.diag.add(t_start, WARN, "config", w)
        if p.smooth_lagged_data:
            self.diag.add(t_start, WARN, "config", "smooth_lagged_data is not implemented: late measurements are "
                                                    "fused at the current state without rewinding")
        self.prepare(inputs)
        ekf = Ekf(p.process_noise_covariance, p.initial_estimate_covariance, p.initial_state,
                  gyro_bias=cfg.gyro_bias, gyro_bias_P0=cfg.gyro_bias_sigma0 ** 2,
                  gyro_bias_Q=cfg.gyro_bias_random_walk ** 2,
                  dynamic_process_noise=p.dynamic_process_noise_covariance)

        # Arrivals: every usable row, in receive order.
        ev = [(int(part.recv[i]), int(part.stamp[i]), k, int(i))
              for k, part in enumerate(self.parts) for i in np.flatnonzero(part.ok)]
        ev.sort(key=lambda e: (e[0], e[1], e[2], e[3]))
        period = int(round(1e9 / p.frequency))
        timeout = int(round(p.sensor_timeout * 1e9))
        end = max([e[0] for e in ev], default=t_start)

        st_t, st_x, st_P = [], [], []
        inn = []    # (t, part, y, S, K, nis, accepted)
        heap: list = []
        nxt = 0
        initialized = False
        t_filter = None
        t_logged = None
        in_timeout = False
        lag_warned: set[int] = set()
        tc = t_start
        while True:
            tc += period
            while nxt < len(ev) and ev[nxt][0] <= tc:
                r, s_, k, i = ev[nxt]
                heapq.heappush(heap, (s_, nxt, k, i))
                nxt += 1
            while heap and heap[0][0] <= tc:
                stamp, _, k, i = heapq.heappop(heap)
                part = self.parts[k]
                z, R = part.z[i], part.R[i]
                if not initialized:
                    ekf.initialize(z, part.rows, R)
                    initialized, t_filter = True, stamp
                    self.diag.add(stamp, OK, "filter", f"initialized from {part.name} ({', '.join(part.variables)})")
                    continue
                if stamp > t_filter:
                    ekf.predict((stamp - t_filter) * 1e-9)
                    t_filter = stamp
                elif stamp < t_filter and k not in lag_warned:
                    lag_warned.add(k)
                    self.diag.add(stamp, WARN, part.name, f"{part.topic}: measurement older than the filter state "
                                  f"by {(t_filter - stamp) * 1e-9:.3f} s fused without predicting (as "
                                  f"robot_localization without smooth_lagged_data); further ones not reported")
                if part.gravity_rows is not None and part.needs_gravity[i]:
                    z = z.copy()
                    Rwb = rpy_to_matrix(*ekf.x[3:6])
                    z[part.gravity_rows] -= (Rwb.T @ [0.0, 0.0, part.gravity])[part.rows[part.gravity_rows] - 12]
                u = ekf.update(z, part.H, R, part.angle_rows, part.threshold)
                if in_timeout:
                    in_timeout = False
                    self.diag.add(stamp, OK, "filter", f"measurements resumed ({part.name}) after a sensor timeout")
                inn.append((stamp, k, u.y, u.S, u.K if cfg.record_gain else None, u.nis, u.accepted))
                if not u.accepted:
                    why = ("innovation covariance is singular" if math.isnan(u.nis) else
                           f"Mahalanobis distance {math.sqrt(u.nis):.2f} >= threshold {part.threshold:g}")
                    self.diag.add(stamp, WARN, part.name, f"{part.topic}: measurement rejected: {why}")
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
                    st_t.append(t_filter)
                    st_x.append(ekf.x.copy())
                    st_P.append(ekf.P.copy())
                    t_logged = t_filter
            if tc > end and not heap:
                break
        return self._log(st_t, st_x, st_P, inn)

    def _log(self, st_t, st_x, st_P, inn) -> EstimateLog:
        p = self.p
        m = len(st_t)
        x = np.array(st_x).reshape(m, self.n)
        P = np.array(st_P).reshape(m, self.n, self.n)
        if self.cfg.gyro_bias:
            bias = np.full((m, 6), np.nan)
            bias[:, 3:] = x[:, N_BASE:]
            bias_cov = np.full((m, 6, 6), np.nan)
            bias_cov[:, 3:, 3:] = P[:, N_BASE:, N_BASE:]
        else:
            bias, bias_cov = np.full((m, 6), np.nan), np.full((m, 6, 6), np.nan)
        states = StateTable(np.array(st_t, np.int64), x[:, 0:6].copy(), P[:, 0:6, 0:6].copy(), x[:, 6:12].copy(),
                            P[:, 6:12, 6:12].copy(), bias, bias_cov)
        kmax = max((len(self.parts[r[1]].rows) for r in inn), default=1)
        M = len(inn)
        y = np.full((M, kmax), np.nan)
        S = np.full((M, kmax, kmax), np.nan)
        K = np.full((M, self.n, kmax), np.nan) if self.cfg.record_gain else None
        dim = np.zeros(M, np.int64)
        for j, (_, k, yy, SS, KK, _, _) in enumerate(inn):
            kk = yy.size
            y[j, :kk], S[j, :kk, :kk], dim[j] = yy, SS, kk
            if KK is not None and K is not None:
                K[j, :, :kk] = KK
        var_names = [",".join(part.variables) for part in self.parts]
        table = InnovationTable(np.array([r[0] for r in inn], np.int64),
                                np.array([self.parts[r[1]].topic for r in inn], dtype=str),
                                np.array([var_names[r[1]] for r in inn], dtype=str), y, S, dim,
                                np.array([r[5] for r in inn], float), np.array([r[6] for r in inn], bool), K)
        meta = {"config": p.path, "state_names": list(STATE_NAMES) + (["bgx", "bgy", "bgz"] if self.cfg.gyro_bias
                                                                      else []),
                "parts": {part.name: {"topic": part.topic, "variables": list(part.variables),
                                      "threshold": part.threshold if math.isfinite(part.threshold) else None}
                          for part in self.parts},
                "frequency": p.frequency, "two_d_mode": p.two_d_mode,
                "imu_variance_scale": self.cfg.imu_variance_scale, "gyro_bias": self.cfg.gyro_bias}
        return EstimateLog(self.name, p.world_frame, p.base_link_frame, states, table, self.diag.build(),
                           None, meta)
