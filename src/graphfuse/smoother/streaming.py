"""The smoother as a streaming estimator (graphfuse.streaming): keyframes made as the messages arrive.

The batch run is this loop with every topic pushed whole (`push_recording`): nothing is processed before finish(),
so the set-up sees every message and the log is the one the keyframe loop over the whole recording gives.

Streaming, one message at a time, the smoother works as it would on the whole recording, keyframe by keyframe,
each keyframe as soon as what it reads is final:

- **Set-up (at initialisation)**: the RoverSmoother is set up from the messages received so far, once both
  selected topics (odometry, IMU) have two messages (or 1 s of receive time after the first one: a sensor that never
  speaks) and the first keyframe can be made. What the batch set-up takes from the whole recording is taken from
  those messages and then kept: the time origin t0 (the first stamps), the IMU noise densities (the message
  covariances' median, the measured spread, the IMU rate as 1 / the median message period), the gap timeouts
  (GAP_PERIODS x the median message period, when longer than the configured one), the orientation factor's
  timeout, the clock-jump test's median stamp-to-receive lag, the accelerometer's gravity check (its first second),
  the IMU and base frames. These are the only places where a streamed run can differ from the batch run: on a
  recording whose message periods are steady they make the same decisions, but a median over the first messages
  is not the median over all of them in the last bits (e.g. the IMU rate from 1 s of data vs 60 s), and the noise
  density enters every factor: the streamed log then equals the batch one to rounding, not bitwise (the
  simulated drives: online poses within 3e-12 m). The measured spread (imu.noise_from_data) can differ much more:
  a rover standing at the start shows the sensor noise only, the whole recording its driving vibration (test2.bag:
  gyro 0.0007 vs 0.0025, accelerometer 0.0007 vs 0.039 per sqrt(Hz); online poses up to 0.4 m apart). With the
  IMU noise densities configured (imu.gyro_noise_density, imu.accel_noise_density) the streamed run is the batch
  run bitwise on the simulated drives and on test2.bag (`tests/test_smoother_streaming.py`).
- **Keyframe k** (interval (a, b]) is made when each stream is final through b: it holds a message stamped after
  b, or the receive clock (the newest belief time or receive time) is past b, and past the newest message +
  that sensor's gap timeout (a gap is then known), by more than the topic's largest receive lag so far +
  LATE_SLACK_S. A message later than that is too late for the keyframes already made. At least one stream must
  reach b (the batch keyframe count comes from the last stamp).
- The initial roll/pitch reads gravity over the still start (at most GRAVITY_WINDOW_S): the first keyframe waits
  until that window is decided (the rover moves, or the window is full).
- Stamps going backwards within a topic are put in stamp order among the messages received so far.

`belief(t)`: the newest keyframe's logged online state (pose, world-frame covariance, as in the log), propagated
to the newest IMU sample stamped at or before t by the IMU preintegrated since the keyframe (the keyframe's
bias); its covariance grows by the preintegration covariance (rotated to the world frame) and the keyframe's
velocity variance times the elapsed time squared. With no IMU sample since the keyframe (or the IMU not fused),
the keyframe itself. None before the first keyframe.

`finish()`: every message final; the remaining keyframes, the smoothed trajectory, the log. The input streams'
diagnostics (messages dropped and why, covariances replaced) are those of every message, as in the batch run.
"""
from __future__ import annotations

import math

import gtsam
import numpy as np

from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import DiagnosticRecorder, EstimateLog
from graphfuse.recording import Recording, Topic
from graphfuse.smoother.estimator import GRAVITY_WINDOW_S, RoverSmoother
from graphfuse.smoother.inputs import imu_samples, imu_stream, wheel_stream
from graphfuse.streaming import STATIC_TOPICS, Belief, check_push
from graphfuse.transforms import body_to_world_pose_covariance, matrix_to_rpy, parse_static_tf

LATE_SLACK_S = 0.25       # s beyond a topic's largest receive lag before a stream counts as final by the clock
SILENT_SENSOR_S = 1.0     # s of receive time after the first message before set-up goes on without a silent sensor
_NOT_YET = ("hold no messages", "no usable odometry or IMU message")
WHEEL_FIELDS = ("t", "twist", "cov", "vz", "vz_var", "pose", "pose_cov")
IMU_FIELDS = ("t", "gyro", "acc")


class SmootherStream:
    """start(static) / push(name, rows) / belief(t_ns) / finish() over a RoverSmoother (see the module doc)."""

    def __init__(self, cfg: dict, name: str = "smoother", extra_sources=()):
        if cfg["solver"]["kind"] == "batch":
            raise GraphfuseError(f"{name} solves once over the whole recording: no streaming form")
        if cfg["scan"]["enabled"]:
            raise GraphfuseError(f"{name}: scan matching (scan.enabled) has no streaming form yet: the keyframe "
                                 f"scans and loop closures are set up over the whole recording")
        self.cfg, self.name, self.extra = cfg, name, tuple(extra_sources)
        self._started = False

    # -- the contract -------------------------------------------------------------------------------------
    def start(self, static: Recording) -> None:
        """What is known before the first message: the static topics (TF tree) and the metadata; the other topics
        of `static` only declare a name and a type (their rows are not read)."""
        self._static = {n: t for n, t in static.topics.items() if n in STATIC_TOPICS}
        self._declared = {n: t.select(np.zeros(0, np.int64)) for n, t in static.topics.items()
                          if n not in STATIC_TOPICS}
        self._metadata = dict(static.metadata)
        self._chunks: dict[str, list[Topic]] = {}
        self._merged: dict[str, Topic] = {}
        self._last_recv: dict[str, int] = {}
        self._lag: dict[str, int] = {}        # per topic: the largest receive - stamp so far, ns
        self._first_recv: int | None = None
        self._now: int | None = None          # the receive clock: newest belief time or receive time
        self._asked: int | None = None
        self._dirty = False
        self.sm: RoverSmoother | None = None
        self._next_k = 0
        self._tf = Recording(dict(self._static), {}).static_tf()
        for text in self.cfg.get("_static_tf", []):
            parent, child, T = parse_static_tf(text)
            self._tf.add(parent, child, T)
        self._roles = None            # the odometry and IMU topics, once topics are declared or pushed
        self._started = True

    def push(self, name: str, rows: Topic) -> None:
        if not self._started:
            raise GraphfuseError(f"{self.name}: push({name!r}) before start()")
        check_push(self.name, name, rows, self._last_recv.get(name), self._asked)
        if name not in self._chunks:
            self._chunks[name] = []
            self._declared.setdefault(name, rows.select(np.zeros(0, np.int64)))
        if not len(rows):
            return
        recv = np.asarray(rows.recv, np.int64)
        self._last_recv[name] = int(recv.max())
        self._first_recv = int(recv.min()) if self._first_recv is None else min(self._first_recv, int(recv.min()))
        self._now = int(recv.max()) if self._now is None else max(self._now, int(recv.max()))
        lag = int(np.max(recv - np.asarray(rows.stamp, np.int64)))
        self._lag[name] = max(self._lag.get(name, lag), lag)
        self._chunks[name].append(rows)
        self._dirty = True

    def belief(self, t_ns: int) -> Belief | None:
        t_ns = int(t_ns)
        if self._asked is not None and t_ns < self._asked:
            raise GraphfuseError(f"{self.name}: belief({t_ns}) is before the belief already given at {self._asked}")
        self._asked = t_ns
        self._now = t_ns if self._now is None else max(self._now, t_ns)
        self._catch_up()
        sm = self.sm
        if sm is None or self._next_k == 0:
            return None
        return self._propagated(t_ns)

    def finish(self) -> EstimateLog:
        """Every message final: the keyframes left, the smoothed trajectory, the log (the batch run's when every
        topic was pushed whole before)."""
        rec = self._recording()
        if self.sm is None:        # nothing was asked before: the set-up sees every message, as the batch run
            self.sm = RoverSmoother(rec, self.cfg, self.name, self.extra)
            self.sm.begin()
        else:
            self._refresh(rec, final=True)
        sm = self.sm
        sm.n_kf = self._n_kf(sm)
        if self._next_k == 0:
            sm.first_keyframe()
            self._next_k = 1
        from graphfuse import progress
        for k in range(self._next_k, sm.n_kf):
            if k % 50 == 0:
                progress.tick(k, sm.n_kf)
            sm.advance(k)
        self._next_k = sm.n_kf
        return sm.end()

    def run(self, inputs: Recording) -> EstimateLog:
        """The batch run: the streaming loop over a whole recording (start, every topic pushed whole, finish)."""
        from graphfuse.streaming import push_recording
        return push_recording(self, inputs)

    # -- inputs -------------------------------------------------------------------------------------------
    def _recording(self) -> Recording:
        topics = dict(self._static)
        for name, decl in self._declared.items():
            chunks = self._chunks.get(name) or []
            if chunks:
                merged = self._merged.get(name)
                n_old = getattr(merged, "_n_chunks", 0) if merged is not None else 0
                if n_old < len(chunks):
                    merged = Topic.concat(([merged] if merged is not None else []) + chunks[n_old:])
                    merged._n_chunks = len(chunks)
                    self._merged[name] = merged
                topics[name] = merged
            else:
                topics[name] = decl
        return Recording(topics, dict(self._metadata))

    def _refresh(self, rec: Recording | None = None, final: bool = False) -> None:
        """The set-up's streams extended by the messages pushed since (each message cleaned as the batch set-up
        cleans it, with the clock-jump median fixed at the set-up; merged in stamp order); what the set-up
        decided (noise densities, frames, timeouts, which sensors are fused) stays. `final`: every message is
        in: the streams rebuilt from all of them, with their diagnostics (in the batch set-up's order)."""
        sm = self.sm
        if final:
            scratch = DiagnosticRecorder()
            if sm.odom_name:
                w = wheel_stream(rec, sm.odom_name, sm.cfg["wheel"], sm.t0, scratch)
                if sm.wheel is not None:
                    self._take(sm.wheel, w, WHEEL_FIELDS, replace=True)
                else:      # the set-up ran without the wheels: its error says so, after the stream's own lines
                    scratch.rows.extend(r for r in sm.sdlog.rows if r[2] == sm.odom_name and "running without" in r[3])
            if sm.imu_name:
                i = imu_stream(rec, sm.imu_name, sm.cfg["imu"], sm.base, self._tf, sm.t0, scratch)
                if sm.imu is not None and i is not None:
                    self._take(sm.imu, i, self._imu_fields(i), replace=True)
            if sm.imu is not None:
                sm.imu.complete = True
            sm.sdlog = scratch
            self._dirty = False
            return
        scratch = DiagnosticRecorder()        # a stream's diagnostics are said at finish, over every message
        for st, name in ((sm.wheel, sm.odom_name), (sm.imu, sm.imu_name)):
            chunks = self._chunks.get(name) or []
            n = self._consumed.get(name, 0)
            if st is None or n >= len(chunks):
                continue
            one = Recording({name: Topic.concat(chunks[n:])}, {})
            self._consumed[name] = len(chunks)
            if st is sm.wheel:
                self._take(st, wheel_stream(one, name, sm.cfg["wheel"], sm.t0, scratch, self._lag_median[name]),
                           WHEEL_FIELDS)
                continue
            new = imu_stream(one, name, sm.cfg["imu"], sm.base, self._tf, sm.t0, scratch, self._lag_median[name])
            if new is None:      # no usable message in these (they are dropped in the whole stream too, or the
                continue         # chunk's gyro is all zero: rebuilt at finish)
            self._take(st, new, self._imu_fields(new))
        self._dirty = False

    def _imu_fields(self, new) -> tuple:
        imu = self.sm.imu
        if imu.orientation is None:
            return IMU_FIELDS
        if new.orientation is None:         # none of these messages has an orientation: none usable there
            n = new.t.size
            new.orientation, new.orientation_ok, new.orientation_var = (np.full((n, 4), np.nan), np.zeros(n, bool),
                                                                        np.zeros((n, 3)))
        return IMU_FIELDS + ("orientation", "orientation_ok", "orientation_var")

    @staticmethod
    def _take(st, new, fields, replace: bool = False) -> None:
        """Stream `st` gets the rows of `new` (stamp order, ties in receive order as a stable sort of all)."""
        if replace:
            for f in fields:
                setattr(st, f, getattr(new, f))
            return
        if not new.t.size:
            return
        order = None
        if st.t.size and new.t[0] < st.t[-1]:
            order = np.argsort(np.concatenate([st.t, new.t]), kind="stable")
        for f in fields:
            a = np.concatenate([getattr(st, f), getattr(new, f)])
            setattr(st, f, a if order is None else a[order])

    # -- readiness ----------------------------------------------------------------------------------------
    def _clock(self, topic: str) -> float:
        """Stream time (s from t0) through which every message of `topic` has been received, by the clock."""
        if self._now is None:
            return -math.inf
        lag = max(self._lag.get(topic, 0), 0)
        return (self._now - lag - self.sm.t0) * 1e-9 - LATE_SLACK_S

    def _final(self, T: float) -> bool:
        """Every stream final through T (a message stamped after T, or the clock past T and a known gap)."""
        sm = self.sm
        # wheel data shifted by the time offset's td0 (time_offset.py): td0 < 0 needs odometry up to T - td0
        lead = max(0.0, -sm.time_offset.shift()) if sm.time_offset is not None else 0.0
        for st, topic, timeout, Ts in ((sm.wheel, sm.odom_name, sm.cfg["wheel"]["timeout"], T + lead),
                                       (sm.imu, sm.imu_name, self._imu_timeout, T)):
            if st is None:
                continue
            if st.t.size and st.t[-1] > Ts:
                continue
            need = max(Ts, st.t[-1] + timeout) if st.t.size else Ts
            if self._clock(topic) < need:
                return False
        return True

    def _n_kf(self, sm) -> int:
        streams = [st for st in (sm.wheel, sm.imu) if st is not None and st.t.size]
        t_end = max(st.t[-1] for st in streams)
        return int(np.floor((t_end - sm.t_start) / sm.dt + 1e-9)) + 1

    def _may_be_ready(self, k: int) -> bool:
        """Worth taking the new messages in: one of them is stamped after keyframe k, or the clock is past it."""
        sm = self.sm
        T = sm.keyframe_time(k + (1 if sm.every > 1 else 0))
        for name in (sm.odom_name, sm.imu_name):
            ch = self._chunks.get(name)
            if ch and ((int(ch[-1].stamp.max()) - sm.t0) * 1e-9 > T or self._clock(name) >= T):
                return True
        return False

    def _ready(self, k: int) -> bool:
        sm = self.sm
        last = k + 1 if sm.every > 1 else k       # the last keyframe takes marginals: known only at finish
        return last < self._n_kf(sm) and self._final(sm.keyframe_time(k))

    def _initial_ready(self) -> bool:
        """The first keyframe can be made: its time is final, and the still start's gravity window decided."""
        sm = self.sm
        if not self._final(sm.t_start):
            return False
        imu = sm.imu
        if imu is not None and imu.acc_density < 1e3 and sm.orientation is None:
            b = sm.t_start
            while b < sm.t_start + GRAVITY_WINDOW_S:
                if not self._final(b + sm.dt):
                    return False
                if not sm.standstill.is_still(b, b + sm.dt):
                    break
                b += sm.dt
        return True

    def _try_setup(self, rec: Recording) -> bool:
        if self._roles is None:
            self._roles = self._selected(rec)
        silent = [n for n in self._roles if sum(len(c) for c in self._chunks.get(n) or ()) < 2]
        if silent and (self._first_recv is None or self._now < self._first_recv + int(SILENT_SENSOR_S * 1e9)):
            return False
        try:
            sm = RoverSmoother(rec, self.cfg, self.name, self.extra)
        except GraphfuseError as e:
            if any(s in str(e) for s in _NOT_YET):
                return False
            raise
        self.sm = sm
        self._set_timeouts()
        if sm.imu is not None:
            sm.imu.complete = False
        self._consumed = {n: len(self._chunks.get(n) or []) for n in (sm.odom_name, sm.imu_name) if n}
        self._lag_median = {}
        for n in self._consumed:
            t = rec.topics[n]
            lag = (t.stamp - t.recv).astype(np.float64) * 1e-9
            self._lag_median[n] = float(np.median(lag)) if lag.size else 0.0
        if not self._initial_ready():
            self.sm = None
            return False
        sm.begin()
        sm.n_kf = 10 ** 12            # unknown until finish
        self._dirty = False
        return True

    def _set_timeouts(self) -> None:
        sm = self.sm
        t = sm.cfg["imu"]["timeout"]
        self._imu_timeout = max(t, sm.orientation.timeout) if sm.orientation is not None else t

    def _catch_up(self) -> None:
        if self._first_recv is None:
            return
        if self.sm is None:
            rec = self._recording()
            if not self._try_setup(rec):
                return
            sm = self.sm
            sm.first_keyframe()
            self._next_k = 1
        sm = self.sm
        if self._dirty and self._may_be_ready(self._next_k):
            self._refresh()
        while self._ready(self._next_k):
            sm.advance(self._next_k)
            self._next_k += 1

    def _selected(self, rec: Recording) -> tuple:
        """The odometry and IMU topics the smoother may use, declared or pushed (for the set-up's wait on a silent
        sensor): the configured ones, else every topic of the role's type (a declared topic has no rows yet)."""
        from graphfuse.smoother.selection import default_selection
        from graphfuse.topics import ROLES
        sel = self.cfg.get("_selection") or default_selection(self.cfg)
        out = []
        for role, part in (("odom", sel.wheel), ("imu", sel.imu)):
            if part is None:
                continue
            want = part.topic
            names = [n for n, t in rec.topics.items() if t.msgtype == ROLES[role]]
            if want:
                names = [n for n in names if n in (want, "/" + want)] or names
            out += names
        return tuple(out)

    # -- belief -------------------------------------------------------------------------------------------
    def _propagated(self, t_ns: int) -> Belief:
        sm = self.sm
        pose, vel, bias, cx, _cb = sm.seg_online[-1] if sm.seg_online else sm.smoothed_parts[-1]
        t_kf = sm.keyframe_time(self._next_k - 1)
        T = pose.matrix()[None]
        R = T[:, :3, :3]
        rpy = matrix_to_rpy(R)
        cx = np.full((6, 6), np.nan) if cx is None else np.asarray(cx)
        cov = body_to_world_pose_covariance(R, rpy, cx[None])[0]
        xyz_rpy = np.concatenate([T[0, :3, 3], rpy[0]])
        stamp = int(sm.states.t[-1])
        imu = sm.imu_source.imu
        if imu is not None and imu.t.size:
            t_q = (t_ns - sm.t0) * 1e-9
            j = int(np.searchsorted(imu.t, t_q, side="right")) - 1
            if j >= 0 and imu.t[j] > t_kf:
                t_to = float(imu.t[j])
                samples, _ = imu_samples(imu, t_kf, t_to, sm.cfg["imu"]["timeout"], sm.cfg["imu"]["integration"])
                if samples:
                    pim = gtsam.PreintegratedCombinedMeasurements(sm.imu_source.params, bias)
                    for gyro, acc, h in samples:
                        pim.integrateMeasurement(acc, gyro, h)
                    nav = pim.predict(gtsam.NavState(pose, np.asarray(vel, float)), bias)
                    Tn = nav.pose().matrix()[None]
                    rpy_n = matrix_to_rpy(Tn[:, :3, :3])
                    P = np.asarray(pim.preintMeasCov())[0:6, 0:6]
                    grow = body_to_world_pose_covariance(R, rpy, P[None])[0]
                    dt = pim.deltaTij()
                    cov = cov + grow
                    cov[0:3, 0:3] += dt * dt * np.asarray(sm.cov_v)
                    xyz_rpy = np.concatenate([Tn[0, :3, 3], rpy_n[0]])
                    stamp = sm.stamp_ns(t_to)
        return Belief(stamp, sm.wheel.frame if sm.wheel else "odom", xyz_rpy, cov)
