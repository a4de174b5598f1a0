"""The rover smoother: one keyframe at a time, each factor source contributes, the backend solves.

    for k in keyframes:
        step = Step(k, previous state)
        for source in sources: source.step(step)     # IMU preintegration, wheels, standstill, orientation,
        backend.update(step.graph, new X(k) V(k) B(k)) #   ground, scan match: factors, guesses, innovations
        check the new state; on failure reset       # health.py
        log the newest keyframe (online, causal)
        for source in post_update: source.after_update(k)   # loop closures

Online estimate = the newest keyframe right after its update (causal: it uses only data stamped up to the
keyframe). Smoothed estimate = every keyframe in the final solution (iSAM2, batch) or each keyframe as it
leaves the fixed-lag window. Marginals are converted from GTSAM's body tangent space to the EstimateLog's
world frame (graphfuse.transforms.body_to_world_pose_covariance).

What is fused comes from a SensorSelection (selection.py): robot_localization's YAML when one is given, else the
smoother's defaults. The graph's innovations: each new wheel factor's residual at insertion, evaluated at the IMU
prediction of the new keyframe, with S = the wheel factor's covariance + the preintegration covariance (yaw, x,
y) + the previous velocity's uncertainty over the interval; the IMU orientation against the prediction; the
standstill's zero velocity against the predicted velocity; scan increments against the wheel increment.

Failure detection (health.py), after every update: non-finite values, a speed beyond `failure.max_speed`, a
bias beyond its bound, or a solver exception. On failure: an ERROR diagnostic naming the test, the keyframe and
the values; a new segment starts at that keyframe from the last good state with inflated priors (a new backend:
the failed one holds the bad factors); the reset is counted in the log's meta. Before the update, the step gate
(sources.ImuPreintegration) keeps an IMU interval the wheels reject out of the graph.
"""
from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from graphfuse import progress
from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import (ERROR, OK, WARN, DiagnosticRecorder, EstimateLog, InnovationRecorder,
                                    StateTable)
from graphfuse.recording import Recording
from graphfuse.sensor_health import READMIT, SensorHealth
from graphfuse.io.rl_params import load_rl_params
from graphfuse.smoother import factors, health
from graphfuse.smoother.backends import BACKENDS, latency_summary
from graphfuse.config import load_toml
from graphfuse.smoother.config import load_smoother_config
from graphfuse.smoother.inputs import detect_topics, imu_stream, wheel_stream
from graphfuse.smoother.scan import KeyframeScans, LoopClosure, ScanMatch, planar
from graphfuse.smoother.selection import default_selection, selection_from_rl
from graphfuse.smoother.sources import Ground, ImuOrientation, ImuPreintegration, Standstill, Step, WheelOdometry
from graphfuse.smoother.time_offset import D as TD_KEY, TimeOffset
from graphfuse.transforms import body_to_world_pose_covariance, matrix_to_rpy, parse_static_tf

GRAVITY_WINDOW_S = 2.0    # at most this long a still start is averaged for the initial roll/pitch
GAP_PERIODS = 2.5         # a sensor gap is at least this many of its own message periods


class StateCollector:
    """Per keyframe the raw GTSAM results; `build()` converts them all at once (vectorised) into a
    StateTable: world-frame pose covariance, body-frame twist, bias [acc, gyro] as GTSAM orders it."""

    def __init__(self):
        self.t, self.T, self.v, self.b, self.cx, self.cb, self.w = [], [], [], [], [], [], []

    def add(self, t_ns, pose: gtsam.Pose3, vel, bias, cov_x, cov_b, omega_body):
        self.t.append(t_ns)
        self.T.append(pose.matrix())
        self.v.append(np.asarray(vel, float))
        self.b.append(np.asarray(bias.vector(), float))
        self.cx.append(np.full((6, 6), np.nan) if cov_x is None else np.asarray(cov_x))
        self.cb.append(np.full((6, 6), np.nan) if cov_b is None else np.asarray(cov_b))
        self.w.append(np.asarray(omega_body, float))

    def build(self) -> StateTable:
        n = len(self.t)
        if n == 0:
            return StateTable.empty()
        T = np.stack(self.T)
        R = T[:, :3, :3]
        rpy = matrix_to_rpy(R)
        twist = np.concatenate([np.einsum("nji,nj->ni", R, np.stack(self.v)), np.stack(self.w)], axis=1)
        return StateTable(np.array(self.t, np.int64), np.concatenate([T[:, :3, 3], rpy], axis=1),
                          body_to_world_pose_covariance(R, rpy, np.stack(self.cx)), twist,
                          np.full((n, 6, 6), np.nan), np.stack(self.b), np.stack(self.cb))


class RoverSmoother:
    """One run of the smoother over a Recording (inputs only: truth is split off before)."""

    def __init__(self, inputs: Recording, cfg: dict, name: str = "smoother", extra_sources=()):
        self.wall0 = time.perf_counter()
        self.cfg, self.name = cfg, name
        # the input streams' diagnostics (wheel_stream, imu_stream) apart from the run's: the streaming form
        # (smoother/streaming.py) builds the streams again at finish from every message and replaces them
        self.sdlog, self.dlog, self.innov = DiagnosticRecorder(), DiagnosticRecorder(), InnovationRecorder()
        self.sel = cfg.get("_selection") or default_selection(cfg)
        tf = inputs.static_tf()
        for text in cfg.get("_static_tf", []):
            parent, child, T = parse_static_tf(text)
            tf.add(parent, child, T)
        want_odom = self.sel.wheel.topic if self.sel.wheel else None
        want_imu = self.sel.imu.topic if self.sel.imu else None
        self.odom_name, self.imu_name, notes = detect_topics(inputs, want_odom or "", want_imu or "",
                                                             use_odom=self.sel.wheel is not None,
                                                             use_imu=self.sel.imu is not None)
        self.notes = [f"sensor selection from {self.sel.source}"] + notes + list(self.sel.notes)
        firsts = [int(inputs[n].stamp.min()) for n in (self.odom_name, self.imu_name) if n and len(inputs[n])]
        if not firsts:
            raise GraphfuseError("the selected odometry and IMU topics hold no messages")
        self.t0 = min(firsts)
        wcfg, icfg = dict(cfg["wheel"]), dict(cfg["imu"])
        if self.sel.sensor_timeout is not None:      # robot_localization's sensor_timeout, for both sensors
            wcfg["timeout"] = icfg["timeout"] = max(self.sel.sensor_timeout, 1e-3)
        cfg = self.cfg = {**cfg, "wheel": wcfg, "imu": icfg}
        self.wheel = wheel_stream(inputs, self.odom_name, wcfg, self.t0, self.sdlog) if self.odom_name else None
        if self.wheel is not None and self.wheel.t.size < 2:
            self.sdlog.add(self.t0, ERROR, self.odom_name, "no usable odometry message: running without the wheels")
            self.wheel = None
        self.base = self.sel.base_frame or (self.wheel.child if self.wheel else "base_link")
        self.imu = imu_stream(inputs, self.imu_name, icfg, self.base, tf, self.t0, self.sdlog) if self.imu_name else None
        for stream, c, what in ((self.wheel, wcfg, "wheel"), (self.imu, icfg, "imu")):
            # a gap is a gap only when it is longer than the sensor's own rhythm: robot_localization's
            # sensor_timeout (one filter period) would split a 10 Hz odometry into pieces
            if stream is not None and stream.t.size > 2:
                rhythm = GAP_PERIODS * float(np.median(np.diff(stream.t)))
                if rhythm > c["timeout"]:
                    self.notes.append(f"{what} timeout {c['timeout']:g} s is shorter than {GAP_PERIODS:g} message "
                                      f"periods of its topic: gaps are counted from {rhythm:.3f} s")
                    c["timeout"] = rhythm
        if self.imu is not None and self.sel.imu is not None:
            if not self.sel.imu.accel:
                self.imu.acc_density = 1e3            # not selected: the preintegration carries the gyro only
            if not self.sel.imu.gyro:
                self.imu.gyro_density = 1e3
        streams = [st for st in (self.wheel, self.imu) if st is not None and st.t.size]
        if not streams:
            raise GraphfuseError("no usable odometry or IMU message to fuse")
        self.t_start = max(st.t[0] for st in streams)
        t_end = max(st.t[-1] for st in streams)
        self.dt = 1.0 / cfg["keyframes"]["rate"]
        self.n_kf = int(np.floor((t_end - self.t_start) / self.dt + 1e-9)) + 1
        self.Backend = BACKENDS[cfg["solver"]["kind"]]
        self.backend = None
        self.R_bi = self.imu.body_T_imu[:3, :3] if self.imu else np.eye(3)
        self._sources(inputs, tf, extra_sources)
        self.health = SensorHealth(cfg["_guard"], self.odom_name if self.wheel else None,
                                   self.imu_name if self.imu else None, origin_ns=self.stamp_ns(self.t_start),
                                   scan=self.scans.name if self.scans is not None else None) \
            if cfg["_guard"].enabled else None

    # -- set-up -----------------------------------------------------------------------------------------------
    def _sources(self, inputs, tf, extra_sources) -> None:
        cfg = self.cfg
        params = factors.imu_params(self.imu, cfg) if self.imu else None
        self.imu_source = ImuPreintegration(self.imu, params, cfg, self.imu_name)
        self.wheel_source = (WheelOdometry(self.wheel, self.sel.wheel, cfg, self.odom_name, cfg["failure"]["step_gate"])
                             if self.wheel is not None else None)
        self.standstill = Standstill(self.wheel, self.imu, cfg, self.name)
        self.time_offset = None
        if cfg["time_offset"]["enabled"]:
            if self.wheel_source is not None and self.imu is not None:
                self.time_offset = self.wheel_source.td = TimeOffset(
                    cfg, self.dt, self.name, (self.imu.gyro_density, self.imu.acc_density))
                self.notes.append(f"IMU-to-odometry time offset estimated online (prior sigma "
                                  f"{cfg['time_offset']['prior_sigma'] * 1e3:g} ms; poses logged on the "
                                  f"{cfg['time_offset']['output_clock']} clock)")
            else:
                self.dlog.add(self.t0, WARN, self.name, "time_offset.enabled needs both the wheels and the IMU: "
                              "no time offset state")
        self.orientation = None
        if self.imu is not None and self.imu.orientation is not None and self.sel.imu.orientation:
            self.orientation = ImuOrientation(self.imu, self.sel.imu, cfg, self.imu_name)
            mode = "differential" if self.sel.imu.differential else "absolute"
            self.notes.append(f"IMU orientation fused ({mode}): {', '.join(sorted(self.sel.imu.orientation))}")
        elif self.imu is not None and self.sel.imu.orientation and not self.sel.imu.orientation_auto:
            self.dlog.add(self.t0, WARN, self.imu_name, f"{self.sel.imu.key}_config fuses orientation but the "
                          f"messages carry none (REP-145 orientation_covariance[0] = -1): not fused")
        self.ground = Ground(cfg, self.sel.two_d_mode)
        self.scans = self.scan_source = self.loop = None
        self.post = []
        if cfg["scan"]["enabled"]:
            self.scans = KeyframeScans(inputs, cfg, self.base, tf, self.t0, self.dlog)
            self.notes.append(f"using scan topic {self.scans.name}: the scan nearest each keyframe within "
                              f"{self.scans.max_offset * 1e3:.0f} ms")
            self.scan_source = ScanMatch(self.scans, cfg, self.wheel, self)
            if cfg["loop_closure"]["enabled"]:
                if self.Backend.removes_factors and self.Backend.keeps_past and self.Backend.online:
                    self.loop = LoopClosure(self.scans, cfg, self)
                    self.post.append(self.loop)
                else:
                    self.dlog.add(self.t0, WARN, self.name, f"loop closures need a backend that keeps old keyframes, "
                                  f"estimates online and removes factors (iSAM2); solver {cfg['solver']['kind']} "
                                  f"does not: loop closure off")
        self.post.extend(extra_sources)      # e.g. tests: closures injected as a post-update source
        for n in self.notes:
            self.dlog.add(self.t0, OK, self.name, n)

    def stamp_ns(self, ts: float) -> int:
        return self.t0 + int(round(ts * 1e9))

    def keyframe_time(self, k: int) -> float:
        return self.t_start + k * self.dt

    def diagnose(self, ts: float, level: int, source: str | None, message: str) -> None:
        self.dlog.add(self.stamp_ns(ts), level, source or self.name, message)

    def omega_body(self, t_kf: float, bias) -> np.ndarray:
        if self.imu is not None:
            i = max(np.searchsorted(self.imu.t, t_kf, side="right") - 1, 0)
            return self.R_bi @ (self.imu.gyro[i] - np.asarray(bias.gyroscope()))
        if self.wheel is not None:
            j = min(np.searchsorted(self.wheel.t, t_kf), self.wheel.t.size - 1)
            return np.array([0.0, 0.0, self.wheel.twist[j, 2]])
        return np.zeros(3)

    def initial_rotation(self) -> tuple[np.ndarray, str]:
        """Roll/pitch (and yaw, when the absolute IMU yaw is fused) of the first keyframe: from the IMU's own
        orientation when fused, else from gravity averaged over the first still window, else level."""
        if self.orientation is not None:
            R = self.orientation.initial_rotation(self.t_start)
            if R is not None:
                return R, "from the IMU orientation"
        imu = self.imu
        if imu is not None and imu.acc_density < 1e3:
            b = self.t_start
            while b < self.t_start + GRAVITY_WINDOW_S and self.standstill.is_still(b, b + self.dt):
                b += self.dt
            if b - self.t_start >= 0.2:
                i = (imu.t >= self.t_start) & (imu.t <= b)
                up = self.R_bi @ np.mean(imu.acc[i], axis=0)      # specific force at rest = +g along up
                tilt = float(np.degrees(np.arccos(np.clip(up[2] / np.linalg.norm(up), -1.0, 1.0))))
                if tilt > self.cfg["failure"]["max_initial_tilt_deg"]:
                    self.diagnose(self.t_start, ERROR, self.imu_name,
                                  f"gravity at rest points {tilt:.0f} deg away from the base's up axis (accelerometer "
                                  f"mean {np.round(up, 2).tolist()} m/s^2 in {self.base}): a ground rover is not "
                                  f"tilted that much; the IMU mount (static TF) or an axis sign is wrong; starting "
                                  f"level")
                    return np.eye(3), "level (gravity implausible)"
                roll, pitch = np.arctan2(up[1], up[2]), np.arctan2(-up[0], np.hypot(up[1], up[2]))
                return gtsam.Rot3.Ypr(0.0, pitch, roll).matrix(), \
                    f"from gravity over the first {b - self.t_start:.1f} s still"
        return np.eye(3), "level (no IMU orientation, no still start to read gravity from)"

    # -- segments ---------------------------------------------------------------------------------------------
    def start_segment(self, k: int, pose: gtsam.Pose3, vel: np.ndarray, bias, rot_sigmas, pos_sigma: float,
                      vel_sigma: float, bias_sigmas) -> None:
        if self.backend is not None:
            self.gtsam_s += self.backend.gtsam_s
            self.update_s += self.backend.update_s
        self.backend = self.Backend(self.cfg, k)
        t = self.keyframe_time(k)
        values = gtsam.Values()
        values.insert(X(k), pose)
        values.insert(V(k), np.asarray(vel, float))
        values.insert(B(k), bias)
        graph = factors.priors(k, pose, vel, bias, rot_sigmas, pos_sigma, vel_sigma, bias_sigmas)
        stamps = {X(k): t, V(k): t, B(k): t}
        if self.time_offset is not None:
            self.time_offset.segment(k, values, graph, stamps, t)
            if not self.backend.online:     # batch: re-stamped between its solves (time_offset.py)
                self.backend.restamp = lambda sol: self.time_offset.restamp_solution(
                    sol, self.keyframe_time(self.n_kf - 1), self.diagnose)
        self.backend.update(graph, values, stamps)
        if self.scans is not None:
            self.scans.forget_before(k)
        self.seg_online = []

    def reload_newest(self, k: int) -> None:
        self.nav = gtsam.NavState(self.backend.pose(k), self.backend.velocity(k))
        self.bias = self.backend.bias(k)
        if self.time_offset is not None:
            self.time_offset.solved(k, self.nav.pose(), self.backend.vector(TD_KEY)[0])

    def planar_trajectory(self, k1: int) -> np.ndarray:
        est = self.backend.estimate()
        return np.array([planar(est.atPose3(X(k))) for k in range(self.backend.k0, k1)])

    def harvest(self, k1: int, trusted: bool) -> None:
        """The finished segment's smoothed states (keyframes k0 .. k1-1); its online ones if the backend's
        solution is not to be trusted (it failed after taking the bad factors in)."""
        if k1 <= self.backend.k0:
            return
        if trusted:
            try:
                seg = self.backend.smoothed(k1)
                if all(health.finite(p, v, b) for p, v, b, _, _ in seg):
                    self.smoothed_parts.extend(seg)
                    return
            except RuntimeError:
                pass
        self.smoothed_parts.extend(self.seg_online)

    def reset(self, k: int, s: Step, test: str, message: str, trusted: bool) -> None:
        """Failure at keyframe k: a new segment from the last good keyframe, with inflated priors."""
        f = self.cfg["failure"]
        self.harvest(k, trusted)
        pose = self.nav.pose()
        if s.wheel is not None:
            pose = pose.compose(factors.planar_pose3(s.wheel[0]))
        R = pose.rotation().matrix()
        vel = np.zeros(3) if s.still else np.asarray(self.nav.velocity())
        bias = self.bias if health.bias_ok(self.bias, f) else gtsam.imuBias.ConstantBias()
        ic = self.cfg["imu"]
        bias_sig = np.array([ic["initial_accel_bias_sigma"]] * 3 + [ic["initial_gyro_bias_sigma"]] * 3)
        self.resets.append({"t": self.stamp_ns(s.b), "k": k, "test": test, "message": message})
        n = len(self.resets)
        self.consecutive = self.consecutive + 1 if self.last_reset_k == k - 1 else 1
        self.last_reset_k = k
        if n <= 3 or n in (10, 100, 1000, 10000):
            self.diagnose(s.b, ERROR, self.name, f"failure test '{test}' at keyframe X({k}), t={s.b:.2f} s: {message}; "
                                                 f"reset {n}: re-initialised from the last good keyframe X({k - 1}) "
                                                 f"with inflated priors")
        if self.consecutive == f["max_consecutive_resets"] and self.imu_source.imu is not None:
            # the same failure on every keyframe: the IMU cannot be fused as given (sign, mount, units)
            self.imu_source.imu = None
            self.diagnose(s.b, ERROR, self.imu_name, f"{self.consecutive} consecutive resets (last: '{test}'): the "
                                                     f"IMU is not fused from t={s.b:.2f} s on; wheels and the other "
                                                     f"sources carry the estimate")
            self.imu_disabled_at = self.stamp_ns(s.b)
        self.start_segment(k, gtsam.Pose3(gtsam.Rot3(R), pose.translation()), vel, bias,
                           [f["reset_rotation_sigma"]] * 3, f["reset_position_sigma"], f["reset_velocity_sigma"],
                           bias_sig)
        self.reload_newest(k)

    # -- the keyframe loop ------------------------------------------------------------------------------------
    def run(self) -> EstimateLog:
        self.begin()
        self.first_keyframe()
        for k in range(1, self.n_kf):
            if k % 50 == 0:
                progress.tick(k, self.n_kf)
            self.advance(k)
        return self.end()

    def begin(self) -> None:
        """Before the first keyframe: the collectors and the run's counters."""
        self.states, self.smoothed_parts, self.resets = StateCollector(), [], []
        self.consecutive, self.last_reset_k, self.imu_disabled_at = 0, -2, None
        self.gtsam_s, self.update_s, self.keyframe_s = 0.0, [], []
        self.every = self.cfg["solver"]["marginals_every"]
        self.last_cov, self.cov_world, self.cov_v = (None, None), np.full((6, 6), np.nan), np.zeros((3, 3))

    def advance(self, k: int) -> None:
        """Keyframe k: the sources' step, the update, the online state logged, the post-update sources."""
        t = time.perf_counter()
        s = self.step(k)
        self.solve(s)
        self.log_online(k, s.b)
        for src in self.post:      # loop closures: they need keyframe k's logged estimate and covariance
            src.after_update(k, s.b)
        self.keyframe_s.append(time.perf_counter() - t)

    def end(self) -> EstimateLog:
        """After the last keyframe: the final segment's smoothed states, then the log."""
        t = time.perf_counter()
        self.harvest(self.n_kf, trusted=True)
        self.smoothed_s = time.perf_counter() - t      # the final segment's smoothed states and covariances
        return self.log()

    def first_keyframe(self) -> None:
        pr, ic = self.cfg["prior"], self.cfg["imu"]
        R0, how = self.initial_rotation()
        v0 = np.zeros(3)
        if self.wheel is not None:
            j = min(np.searchsorted(self.wheel.t, self.t_start), self.wheel.t.size - 1)
            v0 = R0 @ np.array([self.wheel.twist[j, 0], self.wheel.twist[j, 1], 0.0])
        absolute_yaw = (self.orientation is not None and "yaw" in self.sel.imu.orientation
                        and not self.sel.imu.differential)
        yaw_sigma = 1.0 if absolute_yaw else pr["yaw_sigma"]   # the IMU's yaw factors decide, not the prior
        # a level guess is only a guess: a loose prior lets gravity in the preintegration set roll and pitch
        # (when the accelerometer is fused; without it the level assumption is all there is)
        gravity_seen = self.imu is not None and self.imu.acc_density < 1e3
        rp = pr["unknown_tilt_sigma"] if how.startswith("level") and gravity_seen else pr["roll_pitch_sigma"]
        self.diagnose(self.t_start, OK, self.name, f"initial roll/pitch {how}: "
                      f"{np.degrees(matrix_to_rpy(R0[None])[0][:2]).round(2).tolist()} deg (sigma {rp:g} rad)")
        self.start_segment(0, gtsam.Pose3(gtsam.Rot3(R0), np.zeros(3)), v0, gtsam.imuBias.ConstantBias(),
                           [rp, rp, yaw_sigma], pr["position_sigma"],
                           pr["velocity_sigma"],
                           [ic["initial_accel_bias_sigma"]] * 3 + [ic["initial_gyro_bias_sigma"]] * 3)
        self.reload_newest(0)
        if self.scans is not None:
            self.scans.attach(0, self.t_start)
        self.log_online(0, self.t_start)

    def step(self, k: int) -> Step:
        """The sources' contributions to X(k-1) -> X(k)."""
        a, b = self.keyframe_time(k - 1), self.keyframe_time(k)
        s = Step(k, a, b, self.nav, self.bias, self.cov_world, self.cov_v, online=self.backend.online)
        if self.health is not None:
            s.quarantined = self.health_step(a, b)
        self.imu_source.step(s)
        if self.wheel_source is not None:
            self.wheel_source.step(s, self.imu_source)
        self.imu_source.commit(s)
        self.standstill.step(s)
        if self.orientation is not None:
            self.orientation.step(s)
        self.ground.step(s)
        if self.scan_source is not None:
            self.scan_source.step(s)
        for sensor, names, e, S, accepted in s.innovations:
            self.innov.add(self.stamp_ns(b), sensor, names, e, S, accepted)
            if self.health is not None:
                e = np.asarray(e, float)
                self.health.innovation(sensor, self.stamp_ns(b), float(e @ np.linalg.solve(np.asarray(S), e)), e.size)
        for ts, level, src, msg in s.diagnostics:
            self.diagnose(ts, level, src, msg)
        return s

    def health_step(self, a: float, b: float) -> frozenset:
        """The monitor fed the raw samples stamped in (a, b] (base frame) and run to b: the sensors it keeps out
        of this keyframe step, its new events said as diagnostics."""
        h, n_said = self.health, len(self.health.events)
        if self.wheel is not None:
            lo, hi = np.searchsorted(self.wheel.t, (a, b), side="right")
            if hi > lo:
                h.wheel_rows(self.stamp_ns(0.0) + np.round(self.wheel.t[lo:hi] * 1e9).astype(np.int64),
                             self.wheel.twist[lo:hi, 0], self.wheel.twist[lo:hi, 2])
        if self.imu is not None:
            lo, hi = np.searchsorted(self.imu.t, (a, b), side="right")
            if hi > lo:
                h.imu_rows(self.stamp_ns(0.0) + np.round(self.imu.t[lo:hi] * 1e9).astype(np.int64),
                           self.imu.gyro[lo:hi] @ self.R_bi.T, self.imu.acc[lo:hi] @ self.R_bi.T)
        h.advance(self.stamp_ns(b))
        for e in h.events[n_said:]:
            what = {READMIT: "fused again"}.get(e.action, "still fused" if e.action == "alarm" else
                                                "not fused until it passes again")
            self.dlog.add(e.t_ns, OK if e.action == READMIT else WARN, e.sensor, f"health: {e.message} ({what})")
        return frozenset(n for n in h.sensors if not h.admitted(n))

    def solve(self, s: Step) -> None:
        """Add the step to the backend and check the result; reset on failure."""
        k = s.k
        guess = s.guess()
        if s.vel_guess is not None:
            v_guess = s.vel_guess
        elif s.pred is not None:
            v_guess = np.asarray(s.pred.velocity())
        elif s.wheel is not None:
            d = s.wheel[0]
            v_guess = guess.rotation().matrix() @ np.array([d[0] / s.dt, d[1] / s.dt, 0.0])
        else:
            v_guess = np.asarray(self.nav.velocity())
        values = gtsam.Values()
        values.insert(X(k), guess)
        values.insert(V(k), np.asarray(v_guess, float))
        values.insert(B(k), self.bias)
        stamps, remove = {X(k): s.b, V(k): s.b, B(k): s.b}, []
        if self.time_offset is not None:
            stamps[TD_KEY] = s.b          # fixed-lag: re-stamped every keyframe, never marginalised
            remove = self.time_offset.take_refresh(s.graph)     # wheel factors measured again (time_offset.py)
        try:
            # re-measured factors: relinearize now, or they meet td's linearization point of before the re-stamp
            new_indices = self.backend.update(s.graph, values, stamps, remove, relinearize=bool(remove))
            pose, vel, bias = self.backend.pose(k), self.backend.velocity(k), self.backend.bias(k)
            td = self.backend.vector(TD_KEY)[0] if self.time_offset is not None else None
        except RuntimeError as e:      # e.g. IndeterminateLinearSystem on absurd input: never a traceback
            self.reset(k, s, "solver", f"gtsam raised {str(e).splitlines()[0][:200]}", trusted=False)
            return
        # batch's "estimate" is the initial guess (dead reckoning): only a non-finite one is a failure there
        failed = health.check(pose, vel, bias, self.cfg["failure"]) if self.backend.online else \
            (None if health.finite(pose, vel, bias) else ("finite", "non-finite initial guess"))
        if failed is not None:
            self.reset(k, s, *failed, trusted=False)
            return
        self.nav, self.bias = gtsam.NavState(pose, vel), bias
        if self.time_offset is not None:
            self.time_offset.solved(k, pose, td, new_indices)

    def log_online(self, k: int, t_kf: float) -> None:
        if self.backend.online and (k % self.every == 0 or k == self.n_kf - 1 or k == self.backend.k0):
            # one joint marginal of the newest keyframe (and td): its variables share the root clique
            td = (TD_KEY,) if self.time_offset is not None else ()
            cx, cv, cb, *ctd = self.backend.joint_marginal([X(k), V(k), B(k), *td], (6, 3, 6) + (1,) * len(td))
            self.last_cov, self.cov_v = (cx, cb), cv
            R = self.nav.pose().rotation().matrix()
            self.cov_world = body_to_world_pose_covariance(R, matrix_to_rpy(R), np.asarray(cx))
            if ctd:
                self.td_sigma = float(np.sqrt(ctd[0][0, 0]))
        entry = (self.nav.pose(), self.nav.velocity(), self.bias, *self.last_cov)
        self.seg_online.append(entry)
        to = self.time_offset
        if to is None:
            self.states.add(self.stamp_ns(t_kf), *entry, self.omega_body(t_kf, self.bias))
        else:                           # the pose at t_kf on the odometry's clock (time_offset.output_clock)
            to.record(self.stamp_ns(t_kf), t_kf, getattr(self, "td_sigma", None), self.diagnose)
            to.restamp(t_kf, self.diagnose, self.backend.removes_factors)
            shifted = to.output(to.poses.get(k - 1) if k > self.backend.k0 else None, self.nav.pose())
            t_w = t_kf + (to.value if to.c["output_clock"] == "odom" else 0.0)
            self.states.add(self.stamp_ns(t_kf), shifted, *entry[1:], self.omega_body(t_w, self.bias))
        if self.scans is not None:     # the candidate gate needs each keyframe's estimate and world covariance
            self.scans.remember(k, planar(self.nav.pose()), self.cov_world)

    def log(self) -> EstimateLog:
        cfg = self.cfg
        self.gtsam_s += self.backend.gtsam_s
        self.update_s += self.backend.update_s
        smoothed, failing = StateCollector(), []
        to, td_final, td_sigma = self.time_offset, None, None
        if to is not None:
            try:
                td_final = float(self.backend.vector(TD_KEY)[0])
                m = self.backend.marginal(TD_KEY)
                td_sigma = float(np.sqrt(np.asarray(m)[0, 0])) if m is not None else None
            except RuntimeError:
                pass
        for k, (pose, vel, bias, cx, cb) in enumerate(self.smoothed_parts):
            t_kf = self.keyframe_time(k)
            if to is None:
                smoothed.add(self.stamp_ns(t_kf), pose, vel, bias, cx, cb, self.omega_body(t_kf, bias))
            else:
                td = to.value if td_final is None else td_final
                prev = self.smoothed_parts[k - 1][0] if k > 0 else None
                t_w = t_kf + (td if to.c["output_clock"] == "odom" else 0.0)
                smoothed.add(self.stamp_ns(t_kf), to.output(prev, pose, td), vel, bias, cx, cb,
                             self.omega_body(t_w, bias))
            if not self.backend.online:     # batch solves at the end: its failure tests can only run here
                failed = health.check(pose, vel, bias, cfg["failure"])
                if failed is not None:
                    failing.append((k, t_kf, *failed))
        if failing:
            k, t_kf, test, message = failing[0]
            self.diagnose(t_kf, ERROR, self.name, f"the batch solution fails test '{test}' at {len(failing)} of "
                                                  f"{len(self.smoothed_parts)} keyframes, first X({k}) at "
                                                  f"t={t_kf:.2f} s: {message} (batch has no online estimate to "
                                                  f"reset from: the solution is reported as it is)")
        smoothed_table = smoothed.build()
        online = self.states.build() if self.backend.online else smoothed_table
        # run timings are kept apart from the estimate (EstimateLog.save leaves them out: same input, same bytes)
        timing = {"wall_s": time.perf_counter() - self.wall0, "gtsam_s": self.gtsam_s,
                  "update_s": float(sum(self.update_s)), "update_latency_ms": latency_summary(self.update_s),
                  "keyframe_latency_ms": latency_summary(self.keyframe_s),
                  "smoothed_s": getattr(self, "smoothed_s", 0.0)}
        meta = {"solver": cfg["solver"]["kind"], "keyframes": self.n_kf, "odom_topic": self.odom_name,
                "imu_topic": self.imu_name, "config": cfg.get("_path"), "timing": timing,
                "imu_noise_density": [self.imu.gyro_density, self.imu.acc_density] if self.imu else None,
                "online_is_causal": self.backend.online, "notes": self.notes,
                "selection": cfg.get("_selection_source", self.sel.source),
                "two_d_mode": self.sel.two_d_mode,
                "resets": len(self.resets), "failures": self.resets, "imu_disabled_at": self.imu_disabled_at,
                "imu_steps_rejected": self.imu_source.rejections, "batch_keyframes_failing": len(failing),
                "standstills": self.standstill.count,
                "orientation_factors": self.orientation.used if self.orientation else 0}
        if self.health is not None:
            meta["health"] = self.health.summary(self.stamp_ns(self.keyframe_time(self.n_kf - 1)))
        if to is not None:
            meta["time_offset"] = to.meta(td_final, td_sigma)
            tdm = meta["time_offset"]
            sig = tdm["sigma_s"]
            trust = to.verdict() if self.backend.online else ""      # batch: no online estimate to judge
            self.diagnose(self.keyframe_time(self.n_kf - 1),
                          OK if abs(tdm["final_s"]) <= to.c["max"] and not trust else WARN,
                          self.name, f"time offset: IMU stamps {tdm['final_s'] * 1e3:+.1f} +- {sig * 1e3:.1f} ms "
                          f"relative to the odometry (final estimate; prior sigma {to.c['prior_sigma'] * 1e3:g} ms)"
                          + (f"; {trust}" if trust else ""))
        if self.scan_source is not None and self.scan_source.stats["factors"] == 0:
            self.dlog.add(self.t0, WARN, self.scans.name, f"{self.scans.name} gave no scan factor: "
                          f"{self.scans.n_missing} keyframes had no scan within {self.scans.max_offset * 1e3:.0f} ms, "
                          f"{self.scan_source.stats['failed']} matches failed; the estimate is wheels and IMU only")
        if self.scans is not None:
            meta["scan"] = {**self.scan_source.stats, "topic": self.scans.name, "matches": self.scans.n_matches,
                            "keyframes_without_scan": self.scans.n_missing,
                            "extra_iterations": cfg["loop_closure"]["extra_iterations"]}
            meta["closures"] = self.loop.closures if self.loop else []
            timing["scan_match_s"] = self.scans.match_s
            timing["closure_update_s"] = self.loop.update_s if self.loop else []
        diagnostics = DiagnosticRecorder()
        diagnostics.rows = self.sdlog.rows + self.dlog.rows
        return EstimateLog(self.name, self.wheel.frame if self.wheel else "odom", self.base, online,
                           self.innov.build(), diagnostics.build(), smoothed_table, meta)


def streams(cfg: dict) -> bool:
    """The configuration has a streaming form (smoother/streaming.py): an online solver without scan matching."""
    return cfg["solver"]["kind"] != "batch" and not cfg["scan"]["enabled"]


def run_smoother(inputs: Recording, cfg: dict, name: str = "smoother", extra_sources=()) -> EstimateLog:
    """The batch run: for iSAM2 and fixed-lag without scans the streaming loop with every topic pushed whole
    (smoother/streaming.py: the keyframe loop over the whole recording, the same log); else the keyframe loop."""
    if streams(cfg):
        from graphfuse.smoother.streaming import SmootherStream
        return SmootherStream(cfg, name, extra_sources).run(inputs)
    return RoverSmoother(inputs, cfg, name, extra_sources).run()


class SmootherEstimator:
    """Registry entry: `load_config(path, static_tf=(), **dotted_overrides)` then `run(inputs, config)`.

    `path` is the smoother's TOML, or robot_localization's parameter YAML directly (the measurements it selects
    are fused; the smoother's own settings keep their defaults)."""

    def __init__(self, name: str, solver: str, defaults: dict | None = None):
        self.name, self.solver, self.defaults = name, solver, dict(defaults or {})

    def load_config(self, path: str | None = None, static_tf=(), **options):
        for key, value in self.defaults.items():       # e.g. smoother-scan: scan + loop closure on
            options.setdefault(key, value)
        yaml_path = None
        if path is not None and str(path).lower().endswith((".yaml", ".yml")):
            yaml_path, path = str(path), None
        cfg = load_smoother_config(path, **options)     # validates [solver] kind like every other key
        asked = options.get("solver.kind", (load_toml(path).get("solver") or {}).get("kind") if path else None)
        if asked is not None and asked != self.solver:
            raise GraphfuseError(f"{path or 'options'}: solver.kind: the estimator '{self.name}' is the "
                                 f"{self.solver} solver, found '{asked}' (run the estimator of that solver instead)")
        cfg["solver"]["kind"] = self.solver
        if not yaml_path and cfg["sensors"]["robot_localization"]:
            from pathlib import Path
            yaml_path = str(Path(path).parent / cfg["sensors"]["robot_localization"]) if path else \
                cfg["sensors"]["robot_localization"]
        if yaml_path:
            cfg["_selection"] = selection_from_rl(load_rl_params(yaml_path))
        cfg["_static_tf"] = list(static_tf)
        return cfg

    def run(self, inputs: Recording, config, extra_sources=()) -> EstimateLog:
        return run_smoother(inputs, config, self.name, extra_sources)

    def no_stream(self) -> str:
        """Why this estimator's default configuration has no streaming form ("" when it has one; see stream)."""
        cfg = self.load_config(None)
        return ("" if streams(cfg) else "it solves once over the whole recording" if cfg["solver"]["kind"] == "batch"
                else "scan matching has none yet (its scans and loop closures are set up over the whole recording)")

    def stream(self, static: Recording, config=None, extra_sources=()):
        """A started streaming smoother (graphfuse.streaming; smoother/streaming.py): push messages, ask
        belief(t), finish(). smoother-batch has none (it solves once over the whole recording); smoother-scan
        has none yet (its scans and loop closures are set up over the whole recording)."""
        from graphfuse.smoother.streaming import SmootherStream
        cfg = self.load_config(None) if config is None else config
        if cfg["solver"]["kind"] == "batch":
            raise GraphfuseError(f"{self.name} solves once over the whole recording: no streaming form")
        s = SmootherStream(cfg, self.name, extra_sources)
        s.start(static)
        return s
