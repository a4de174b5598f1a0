"""Factor sources: each turns one kind of evidence into factors for the keyframe step X(k-1) -> X(k).

A source's `step(s)` reads the interval (s.a, s.b], adds factors to `s.graph`, may propose the initial guess
of the new keyframe, and records innovations and diagnostics on the step. Sources run in a fixed order
(estimator.py): IMU preintegration first (its prediction is what the others' innovations are measured
against), then wheel odometry, standstill, IMU orientation, ground, scan match. Post-update sources (loop
closures) have `after_update(smoother, k)` instead.

Innovations use the state *before* the update: the IMU prediction of the new keyframe (or the previous
keyframe composed with the wheel increment), with S = the measurement's covariance + the prediction's.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from scipy.stats import chi2

from graphfuse.estimate_log import ERROR, OK, WARN, DiagnosticRecorder
from graphfuse.smoother import factors
from graphfuse.smoother.inputs import (ImuStream, WheelStream, imu_samples, integrate_twist, pose_increment,
                                       twist_samples, vertical_travel)
from graphfuse.transforms import matrix_to_rpy, wrap_angle

COVERED = 0.9   # fraction of a keyframe interval a sensor must cover for its factor to be added


@dataclass
class Step:
    """One keyframe step: what the sources see and what they leave for the backend."""
    k: int
    a: float
    b: float
    nav_prev: gtsam.NavState
    bias_prev: gtsam.imuBias.ConstantBias
    cov_prev_world: np.ndarray            # 6x6 (x y z roll pitch yaw) of the previous keyframe, world frame
    cov_v_world: np.ndarray               # 3x3 velocity marginal of the previous keyframe
    online: bool = True                   # the backend estimates as it goes (else innovations mean nothing)
    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    pim: object = None
    pred: gtsam.NavState | None = None    # IMU prediction of the new keyframe
    pose_guess: gtsam.Pose3 | None = None
    vel_guess: np.ndarray | None = None
    wheel: tuple | None = None            # (delta, P, cov6) of the wheel increment when fused
    still: bool = False
    imu_rejected: bool = False
    quarantined: frozenset = frozenset()  # sensors (topics) the health monitor keeps out of this step
    innovations: list = field(default_factory=list)   # (sensor, variables, e, S)
    diagnostics: DiagnosticRecorder = field(default_factory=DiagnosticRecorder)   # t in s; the estimator stamps them

    @property
    def dt(self) -> float:
        return self.b - self.a

    def guess(self) -> gtsam.Pose3:
        if self.pose_guess is not None:
            return self.pose_guess
        return self.pred.pose() if self.pred is not None else self.nav_prev.pose()


class RateLimited:
    """Diagnostics that may repeat every keyframe are said the 1st, 10th, 100th, ... time, with the count."""

    def __init__(self):
        self.n: dict[str, int] = {}

    def __call__(self, s: Step, level: int, source: str, key: str, message: str) -> None:
        n = self.n[key] = self.n.get(key, 0) + 1
        if n in (1, 10, 100, 1000, 10000):
            s.diagnostics.add(s.b, level, source, message + (f" ({n} so far)" if n > 1 else ""))


class ImuPreintegration:
    """CombinedImuFactor over the interval from GTSAM's preintegration; while the IMU is missing, a velocity
    and a bias random walk keep V(k) and B(k) determined. The step gate: when the wheels reject the IMU's
    prediction beyond the chi-square tail `failure.step_gate`, that IMU interval is not fused (an impossible
    IMU burst must not enter the graph)."""

    def __init__(self, imu: ImuStream | None, params, cfg: dict, topic: str | None):
        self.imu, self.params, self.cfg, self.topic = imu, params, cfg, topic
        self.was_ok, self.gap_start = imu is not None, None
        self.rejections = 0

    def step(self, s: Step) -> None:
        out = self.topic in s.quarantined
        samples, covered = imu_samples(self.imu, s.a, s.b, self.cfg["imu"]["timeout"],
                                        self.cfg["imu"]["integration"]) if self.imu and not out \
            else ([], 0.0)
        ok = covered >= COVERED * s.dt
        if ok:
            pim = gtsam.PreintegratedCombinedMeasurements(self.params, s.bias_prev)
            for gyro, acc, h in samples:
                pim.integrateMeasurement(acc, gyro, h)
            s.pim, s.pred = pim, pim.predict(s.nav_prev, s.bias_prev)
            if not (np.all(np.isfinite(s.pred.pose().matrix())) and np.all(np.isfinite(s.pred.velocity()))):
                s.pim = s.pred = None
                ok = False
                s.imu_rejected = True
                s.diagnostics.add(s.b, ERROR, self.topic, f"IMU interval {s.a:.2f}-{s.b:.2f} s predicts a "
                                      f"non-finite state: not fused")
        if self.topic is not None:
            if self.was_ok and not ok and not s.imu_rejected:
                self.gap_start = s.a
                why = "quarantined by the health monitor" if out else "missing"
                s.diagnostics.add(s.a, WARN, self.topic, f"imu data {why} from t={s.a:.2f} s: wheel factors alone")
            elif ok and not self.was_ok and self.gap_start is not None:
                s.diagnostics.add(s.b, OK, self.topic, f"imu data back after {s.b - self.gap_start:.2f} s: bias "
                                                           f"re-estimated from here")
                self.gap_start = None
            self.was_ok = ok or s.imu_rejected

    def commit(self, s: Step) -> None:
        """After the other sources: the IMU factor, unless the step gate rejected the interval."""
        if s.pim is not None and not s.imu_rejected:
            s.graph.add(factors.imu_factor(s.k, s.pim))
            return
        for f in factors.imu_missing_factors(s.k, s.dt, self.cfg):
            s.graph.add(f)

    def reject(self, s: Step, nis: float, gate: float, yaw_off: float, xy_off: float) -> None:
        self.rejections += 1
        s.imu_rejected = True
        s.pred = None
        if self.rejections in (1, 10, 100, 1000):
            s.diagnostics.add(s.b, ERROR, self.topic,
                                  f"failure test 'step': keyframe step X({s.k - 1})->X({s.k}) at t={s.b:.2f} s: the "
                                  f"wheels reject the IMU prediction (NIS {nis:.3g} > {gate:.1f}; off by {yaw_off:.3g} "
                                  f"rad, {xy_off:.3g} m in {s.dt:.2f} s): this IMU interval is not fused "
                                  f"({self.rejections} so far)")


class WheelOdometry:
    """Wheel between factor from the integrated twist (the components the selection fuses; the others carry no
    information), and, when the selection fuses the odometry pose, a second one from the pose increment."""

    def __init__(self, wheel: WheelStream, selection, cfg: dict, topic: str, gate_p: float):
        self.w, self.sel, self.cfg, self.topic = wheel, selection, cfg, topic
        self.fused = {n: n in selection.twist for n in ("vx", "vy", "vyaw")}
        self.vz = "vz" in selection.twist
        # the step gate's chi-square quantile per dimension (1-3 fused components), computed once
        self.gate = {n: chi2.ppf(1.0 - gate_p, n) if gate_p > 0 else np.inf for n in (1, 2, 3)}
        self.was_ok, self.gap_start = True, None
        self.say = RateLimited()
        self.td = None          # the time offset state (time_offset.py), when estimated: the estimator sets it

    def _innovation(self, s: Step, wf, cov6, imu: ImuPreintegration | None) -> None:
        """The wheel factor's residual at the IMU prediction (an innovation, online) and the step gate on it. Batch
        runs the gate on the rotation alone: the prediction's rotation over one step is the gyro's whatever the
        estimate it starts from, and an impossible interval must not reach its graph either."""
        if s.pred is None:
            return
        probe = gtsam.Values()
        probe.insert(X(s.k - 1), s.nav_prev.pose())
        probe.insert(X(s.k), s.pred.pose())
        if self.td is not None and isinstance(wf, gtsam.CustomFactor):    # with td: td (and X(k-2)) as estimated
            self.td.probe(s.k, probe)
        idx = [i for i, n in ((2, "yaw"), (3, "x"), (4, "y")) if cov6[i, i] < factors.LOOSE ** 2]
        if not idx:
            return
        e = np.asarray(wf.unwhitenedError(probe))[idx]
        # S: wheel noise + preintegration noise + the previous velocity's uncertainty over dt (body xy)
        R_prev = s.nav_prev.pose().rotation().matrix()
        S = cov6[np.ix_(idx, idx)] + np.asarray(s.pim.preintMeasCov())[np.ix_(idx, idx)]
        Sv = s.dt * s.dt * (R_prev.T @ s.cov_v_world @ R_prev)
        for r, i in enumerate(idx):
            for c, j in enumerate(idx):
                if i >= 3 and j >= 3:
                    S[r, c] += Sv[i - 3, j - 3]
        names = tuple({2: "yaw", 3: "x", 4: "y"}[i] for i in idx)
        nis = float(e @ np.linalg.solve(S, e))
        f = self.cfg["failure"]
        if imu is not None and f["step_gate"] > 0:
            gate = self.gate[len(idx)]
            # Real wheels claim too little noise (skid steer, slip): a chi-square rejection alone would reject
            # honest IMU data. Only a step that is also physically impossible is kept out of the graph.
            yaw_off = abs(e[names.index("yaw")]) if "yaw" in names else 0.0
            xy_off = float(np.hypot(*[e[names.index(n)] if n in names else 0.0 for n in ("x", "y")]))
            if not s.online:        # batch predicts from dead reckoning: its velocity, so the translation, drifts
                xy_off = 0.0
            if nis > gate and (yaw_off > f["step_max_yaw_rate"] * s.dt or xy_off > f["step_max_speed"] * s.dt):
                imu.reject(s, nis, gate, yaw_off, xy_off)
                if s.online:
                    s.innovations.append((self.topic, names, e, S, False))
                return
        if s.online:
            s.innovations.append((self.topic, names, e, S, True))

    def step(self, s: Step, imu: ImuPreintegration | None = None) -> None:
        timeout = self.cfg["wheel"]["timeout"]
        yaw_rate = None
        if not self.fused["vyaw"]:        # skid steer: the wheels' yaw rate is not evidence; bend by the IMU's
            yaw_rate = (wrap_angle(s.pred.pose().rotation().yaw() - s.nav_prev.pose().rotation().yaw()) / s.dt
                        if s.pred is not None else 0.0)
        shift = self.td.shift() if self.td is not None else 0.0      # the time offset's re-stamping (time_offset.py)
        delta, P, covered = integrate_twist(self.w, s.a - shift, s.b - shift, timeout, yaw_rate)
        out = self.topic in s.quarantined
        ok = covered >= COVERED * s.dt and any(self.fused.values()) and not out
        if ok:
            wf, s.wheel = self._twist_factor(s.k, s.a - shift, s.b - shift, yaw_rate, (delta, P, covered))
            measured = wf.measured()
            if self.td is not None:
                wf = self.td.wrap(s, wf, lambda td0, k=s.k, a=s.a, b=s.b:
                                  self._twist_factor(k, a - td0, b - td0, yaw_rate)[0])
            s.graph.add(wf)
            self._innovation(s, wf, s.wheel[2], imu)        # batch: the step gate only (no insertion estimate)
            if self.td is not None and s.imu_rejected:       # the gate's impossible IMU interval: no td from it
                self.td.imu_rejected(s)
            if s.pred is None:
                s.pose_guess = s.nav_prev.pose().compose(measured)
        if self.sel.pose and not out:
            self._pose_increment(s, P if ok else None, shift)
        if self.was_ok and not ok and self.topic:
            self.gap_start = s.a
            why = "quarantined by the health monitor" if out else "missing"
            s.diagnostics.add(s.a, WARN, self.topic, f"wheel data {why} from t={s.a:.2f} s: IMU factors alone")
        elif ok and not self.was_ok and self.gap_start is not None:
            s.diagnostics.add(s.b, OK, self.topic, f"wheel data back after {s.b - self.gap_start:.2f} s")
            self.gap_start = None
        self.was_ok = ok

    def _twist_factor(self, k: int, a: float, b: float, yaw_rate, integrated=None):
        """The plain wheel factor of keyframe step k from the twists over (a, b], and (delta, P, cov6, has vz);
        (None, None) when they cover less than COVERED of it. `integrated`: integrate_twist's result, if known."""
        timeout = self.cfg["wheel"]["timeout"]
        delta, P, covered = integrated if integrated is not None else integrate_twist(self.w, a, b, timeout, yaw_rate)
        if covered < COVERED * (b - a):
            return None, None
        if not self.fused["vx"]:
            delta[0] = 0.0
        if not self.fused["vy"]:
            delta[1] = 0.0
        dz, z_var = 0.0, None
        if self.vz:
            dz, z_var, zc = vertical_travel(self.w, a, b, timeout)
            z_var = z_var if zc >= COVERED * (b - a) else None
        fused = tuple(n for n, v in (("x", "vx"), ("y", "vy"), ("yaw", "vyaw")) if self.fused[v])
        cov6 = factors.wheel_covariance6(delta, P, self.cfg, fused, z_var)
        return factors.wheel_factor(k, delta, dz, cov6, self.cfg), (delta, P, cov6, z_var is not None)

    def _pose_increment(self, s: Step, P_twist, shift: float) -> None:
        wf = self._pose_factor(s.k, s.a - shift, s.b - shift, P_twist, s)
        if wf is None:
            return
        measured = wf.measured()
        if self.td is not None:
            wf = self.td.wrap(s, wf, lambda td0, k=s.k, a=s.a, b=s.b: self._pose_factor(k, a - td0, b - td0, P_twist))
        s.graph.add(wf)
        if s.pose_guess is None and s.pred is None:
            s.pose_guess = s.nav_prev.pose().compose(measured)

    def _pose_factor(self, k: int, a: float, b: float, P_twist, s: Step | None = None):
        """The odometry pose increment's factor of keyframe step k over [a, b] (None when not bracketed)."""
        inc = pose_increment(self.w, a, b, self.cfg["wheel"]["timeout"])
        if inc is None:
            return None
        delta, P = inc
        if P is None:           # a driver that reports a constant pose covariance: per-step noise from the twist
            P = P_twist if P_twist is not None else np.diag(np.square(self.cfg["wheel"]["default_sigmas"])) * (b - a) ** 2
            if s is not None:
                self.say(s, OK, self.topic, "pose-cov", "odometry pose covariance does not grow: the pose increment "
                                                        "takes the twist-propagated covariance")
        fused = tuple(n for n in ("x", "y", "yaw") if n in self.sel.pose)
        cov6 = factors.wheel_covariance6(delta, P, self.cfg, fused)
        return factors.wheel_factor(k, delta, 0.0, cov6, self.cfg)


class Standstill:
    """Zero-velocity and no-rotation factors while the rover stands: the wheels report no motion and the IMU's
    spread over the interval is at the noise level (a rover carried or sliding moves the IMU)."""

    def __init__(self, wheel: WheelStream | None, imu: ImuStream | None, cfg: dict, name: str):
        self.w, self.imu, self.c, self.name = wheel, imu, cfg["standstill"], name
        self.since: float | None = None
        self.count = 0

    def is_still(self, a: float, b: float) -> bool:
        c, votes = self.c, []
        if self.w is not None:
            j = twist_samples(self.w, a, b)
            if j.size:
                tw = self.w.twist[j]
                votes.append(bool(np.all(np.hypot(tw[:, 0], tw[:, 1]) <= c["max_speed"])
                                  and np.all(np.abs(tw[:, 2]) <= c["max_yaw_rate"])))
                if not votes[-1]:           # the wheels say it moves: the IMU's vote cannot change that
                    return False
        if self.imu is not None:
            lo, hi = np.searchsorted(self.imu.t, (a, b), side="right")      # samples in (a, b], no full scan
            if hi - lo >= 3:
                votes.append(bool(np.max(np.std(self.imu.gyro[lo:hi], axis=0)) <= c["max_gyro_std"]
                                  and np.max(np.std(self.imu.acc[lo:hi], axis=0)) <= c["max_accel_std"]))
        return bool(votes) and all(votes)

    def step(self, s: Step) -> None:
        if not self.c["enabled"]:
            return
        s.still = self.is_still(s.a, s.b)
        if s.still:
            s.graph.add(factors.zero_velocity_factor(s.k, self.c["velocity_sigma"]))
            # no rotation either: what makes the gyro bias observable when the wheels' yaw is not fused
            s.graph.add(factors.no_rotation_factor(s.k, self.c["rotation_sigma"]))
            if s.pred is not None and s.online:
                e = -np.asarray(s.pred.velocity())
                S = np.eye(3) * self.c["velocity_sigma"] ** 2 + s.cov_v_world \
                    + np.asarray(s.pim.preintMeasCov())[6:9, 6:9]
                s.innovations.append((self.name, ("vx", "vy", "vz"), e, S, True))
            s.vel_guess = np.zeros(3)
            if self.since is None:
                self.since = s.a
                self.count += 1
        elif self.since is not None:
            if s.a - self.since >= 1.0:
                s.diagnostics.add(s.a, OK, self.name, f"standstill {self.since:.1f}-{s.a:.1f} s: zero-velocity "
                                                          f"factors held velocity and bias")
            self.since = None


class ImuOrientation:
    """The IMU's own orientation (REP-145: when the message has one): roll/pitch as an attitude factor and yaw
    as a Huber-robust rotation prior, through the mount rotation of the static TF, with the message's variances
    floored; or, differential, the relative rotation between keyframes."""

    def __init__(self, imu: ImuStream, selection, cfg: dict, topic: str):
        self.imu, self.sel, self.c, self.topic = imu, selection, cfg["imu"], topic
        self.timeout = max(cfg["imu"]["timeout"], 2.5 * float(np.median(np.diff(imu.t))) if imu.t.size > 1 else 0.1)
        self.R_bi = imu.body_T_imu[:3, :3]
        self.R_first = None
        self.prev: tuple | None = None
        self.say = RateLimited()
        self.used = 0

    def base_orientation(self, ts: float):
        """(R_world_base, variances roll pitch yaw) at ts, slerped between the bracketing messages, or None."""
        t, ok = self.imu.t, self.imu.orientation_ok
        i = int(np.searchsorted(t, ts, side="right"))
        if i < 1 or i >= t.size or not (ok[i - 1] and ok[i]) or t[i] - t[i - 1] > self.timeout:
            return None
        q0, q1 = self.imu.orientation[i - 1], self.imu.orientation[i]
        R0 = gtsam.Rot3.Quaternion(q0[3], q0[0], q0[1], q0[2])
        R1 = gtsam.Rot3.Quaternion(q1[3], q1[0], q1[1], q1[2])
        f = (ts - t[i - 1]) / (t[i] - t[i - 1])
        R_wi = R0.slerp(f, R1).matrix()
        R_wb = R_wi @ self.R_bi.T            # world <- imu <- base
        if self.R_first is None:
            self.R_first = R_wb
        if self.sel.relative:
            R_wb = self.R_first.T @ R_wb
        return R_wb, np.maximum(self.imu.orientation_var[i], 0.0)

    def initial_rotation(self, ts: float) -> np.ndarray | None:
        m = self.base_orientation(ts)
        if m is None:
            return None
        R = m[0]
        if "yaw" not in self.sel.orientation or self.sel.differential:
            roll, pitch, _ = matrix_to_rpy(R[None])[0]
            return gtsam.Rot3.Ypr(0.0, pitch, roll).matrix()
        return R

    def step(self, s: Step) -> None:
        m = self.base_orientation(s.b) if self.topic not in s.quarantined else None
        if m is None:
            self.say(s, WARN, self.topic, "none", f"no IMU orientation at t={s.b:.2f} s (messages missing or "
                                                   f"without orientation): no orientation factor")
            self.prev = None
            return
        R_wb, var = m
        sig_rp = max(float(np.sqrt(max(var[0], var[1]))), self.c["orientation_min_sigma"])
        sig_y = max(float(np.sqrt(var[2])), self.c["yaw_min_sigma"])
        ori = self.sel.orientation
        if self.sel.differential:
            if self.prev is not None:
                R_rel = self.prev.T @ R_wb
                sig = np.sqrt(2.0) * np.array([sig_rp if "roll" in ori else factors.LOOSE,
                                               sig_rp if "pitch" in ori else factors.LOOSE,
                                               sig_y if "yaw" in ori else factors.LOOSE])
                s.graph.add(factors.rotation_between_factor(s.k, R_rel, sig))
            self.prev = R_wb
            self.used += 1
            return
        guess = s.guess().rotation().matrix()
        rpy_m, rpy_g = matrix_to_rpy(R_wb[None])[0], matrix_to_rpy(guess[None])[0]
        names, idx, R = [], [], []
        if ori & {"roll", "pitch"}:
            s.graph.add(factors.attitude_factor(s.k, R_wb, sig_rp))
            names += ["roll", "pitch"]
            idx += [3, 4]
            R += [sig_rp ** 2] * 2
        if "yaw" in ori:
            s.graph.add(factors.yaw_factor(s.k, R_wb, sig_y, self.c["yaw_robust_k"]))
            names.append("yaw")
            idx.append(5)
            R.append(sig_y ** 2)
        if idx and s.online:
            e = np.array([wrap_angle(rpy_m[i - 3] - rpy_g[i - 3]) for i in idx])
            S = np.diag(R) + s.cov_prev_world[np.ix_(idx, idx)]
            if s.pim is not None:
                S += np.asarray(s.pim.preintMeasCov())[np.ix_([i - 3 for i in idx], [i - 3 for i in idx])]
            s.innovations.append((self.topic, tuple(names), e, S, True))
        self.used += int(bool(idx))


class Ground:
    """The ground rover's constraint between consecutive keyframes: relative roll/pitch (tight in two_d_mode, a
    random walk on 3D ground), no motion along the body z unless the odometry's vz is fused, and with
    two_d_mode an absolute level factor."""

    def __init__(self, cfg: dict, two_d_mode: bool):
        self.g, self.two_d = cfg["ground"], two_d_mode

    def step(self, s: Step) -> None:
        g = self.g
        rp = g["roll_pitch_sigma"] if self.two_d else g["tilt_random_walk"] * np.sqrt(s.dt)
        z_fused = s.wheel is not None and s.wheel[3]
        s.graph.add(factors.ground_factor(s.k, rp, None if z_fused else g["vertical_sigma"]))
        if self.two_d:
            s.graph.add(factors.attitude_factor(s.k, np.eye(3), g["level_sigma"]))
