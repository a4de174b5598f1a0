"""Online IMU-to-wheel time offset td, one scalar state in the graph (`[time_offset]`, off by default).

Clocks. The keyframe states X(k), V(k), B(k) live on the IMU's clock: the IMU factors chain them over the IMU
stamps. td > 0 when the IMU stamps are late relative to the odometry (the checker's "IMU stamps are +X ms
relative to the odometry"): odometry time t is IMU-clock time t + td.

Re-stamping. A wheel factor integrates the odometry over (t_{k-1} - td0, t_k - td0], td0 the estimate when the
factor was made (`TimeOffset.td0`, 0 at the start): that is the motion between the IMU-clock times t_{k-1} + d and
t_k + d, d = td - td0 the part of the offset the data shift has not removed. When the estimate has moved from td0
by more than time_offset.restamp_step (and 2 sigma), td0 takes the estimate and every wheel factor made with
another td0 is measured again over its shifted interval and replaced (as OpenVINS and VINS re-stamp a measurement
with the current offset), so d stays within a few ms of 0 where the model below is exact to first order.

Model. Shifting both ends of the step by d changes its increment by d times the change of the body twist over the
step, g / dt. The wheel factor on X(k-1), X(k), td has the residual

    r = Log(z^-1 X(k-1)^-1 X(k) Exp(s g)),   s = d / dt

in the components the plain wheel factor fuses (same noise model, same robust kernel), where g is the step's
twist change as the IMU measures it: the mean yaw rate's change from the step before, and the body velocity's
change over the step (the preintegration's dR, dV from the state at k-1). td is seen where the twist changes
(turn onsets, accelerations), as in the checker's cross-correlation, and only there: a component whose change is
within the IMU's noise (twist_change_p) is left out of g, and a step with none left, or at rest, keeps the plain
factor (still re-stamped). g is data, so the residual is linear in td and the poses' Jacobians are the between
factor's; a noisy g taken as exact shrinks d's estimate towards 0 (errors in variables), which re-stamping, whose
fixed point is d = 0, leaves without effect.

Why not the graph's own twist. The model before took the twist from the poses, P_k(d) = X(k) Exp(s
Log(X(k-1)^-1 X(k))), on X(k-2), X(k-1), X(k), td. Measured (nominal bags, td = 0): on the straight at constant
speed, where td is not seen, the shifted factors fit the estimated twist's noise and td drifted to -10 to -40 ms
with a sigma shrinking to 4 ms (at t = 17 s before the in-place turn, all 10 seeds of straight_turn_straight
negative, mean -19 ms); leaving such steps and components out still left a bias that grew with the accelerometer
noise (on a straight with perfect wheels, batch, 8 seeds: -3, -10 and -23 ms against the noise-free run at half,
once and twice the noise): a parameter multiplying estimated states is biased at the MAP (the Neyman-Scott
problem). Its Jacobian also needed every pose relinearized at 3e-4 rad (5-40x the plain smoother's cost). With g as
data: on loop, -0.4 to -3.6 ms over 5 nominal seeds with a sigma of 1.0 ms (iSAM2), where the old model with the
same steps left out erred by -1.5 to -4.8 ms on 7 seeds' +100 ms bags; noise-free bags read -0.3 (loop) and -0.6 ms
(straight_turn_straight; `benchmarks/bench_time_offset.py --noise-free --seeds 1`). What is left, about -2 ms on
loop, the noise-free bag does not show; probably (not shown) the step's IMU noise, which is both in g and in the
graph's increment of the same step.

IMU integration. The preintegration holds each IMU sample until the next (imu.integration = "forward") or takes
the value between two samples (the default, "midpoint"): the forward hold lags a ramp in rate by half a sample
period, which read as td = +4.1 ms on the noise-free straight_turn_straight bag and +4.6 ms on loop.

Solvers. One key D = Symbol('d', 0), a 1-vector, with a prior N(0, prior_sigma) at the start (after a failure
reset: the last estimate, same sigma). iSAM2: td's relinearization threshold is its own (seconds), the rest the
solver's. Fixed-lag: D is re-stamped with every keyframe's time, so it never leaves the window; a factor already
marginalised cannot be replaced, so it does not re-stamp. Batch has no estimate while it collects: its wheel
factors start plain, take their g from the first solution (its states at k-1), and are re-stamped between solves
(RESTAMP_ROUNDS in backends.py).

Honesty of td's sigma (`consistency_*`). The estimates of a consistent estimator given ever more data form a
martingale: the estimate moves from an earlier one with variance sigma_then^2 - sigma_now^2. Each keyframe the move
over the last consistency_window seconds is checked against that (plus a floor for the re-stamping steps); td counts
as settled (an OK diagnostic) when its sigma is below settle_sigma and a whole informed window passed, a violation
after that is a WARN, and the final diagnostic says when the sigma is not to be trusted. With the old model the
estimate before the in-place turn of straight_turn_straight was often 5-20 sigma off; with g as data (the time_offset
study at `3a98c98`, 10 seeds of straight_turn_straight and loop), no nominal run has a violation and td settles at
16.1-18.3 s; the +100 ms bags have 0-63 before the re-stamps bring d near 0 (the first-order model far from it),
and 2 of 20 have one keyframe each after settling.

Output clock (`output_clock = "odom"`): the logged pose of keyframe k (stamped t_k) is the pose at IMU-clock
t_k + td, X(k) Exp(td/dt xi_k), and its angular rate the gyro at t_k + td; the covariance is X(k)'s (the shift
moves it by a second-order amount). "imu": X(k) as estimated, on the IMU's clock.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V, X
from scipy.stats import chi2

from graphfuse.estimate_log import OK, WARN
from graphfuse.smoother.factors import LOOSE

D = gtsam.Symbol("d", 0).key()


def _ad(T: gtsam.Pose3) -> np.ndarray:
    return np.asarray(T.AdjointMap())


def shifted_residual(Bp: gtsam.Pose3, C: gtsam.Pose3, td: float, z: gtsam.Pose3, g: np.ndarray, dt: float,
                     jacobians: bool = False, td0: float = 0.0):
    """The residual above (6, Pose3 tangent order), r = Log(z^-1 X(k-1)^-1 X(k) Exp(s g)), s = (td - td0) / dt,
    for the step's twist change g (6, per step) and, with `jacobians`, its derivatives with respect to right
    perturbations of Bp = X(k-1), C = X(k) (6x6 each) and to td (6x1)."""
    s = (td - td0) / dt
    E = gtsam.Pose3.Expmap(s * g)
    M = Bp.between(C).compose(E)
    err = z.between(M)
    r = np.asarray(gtsam.Pose3.Logmap(err))
    if not jacobians:
        return r
    Lr = np.asarray(gtsam.Pose3.LogmapDerivative(err))
    HB = -Lr @ _ad(M.inverse())
    HC = Lr @ _ad(E.inverse())
    Hd = (Lr @ np.asarray(gtsam.Pose3.ExpmapDerivative(s * g)) @ g / dt).reshape(6, 1)
    return r, HB, HC, Hd


def shifted_pose(prev: gtsam.Pose3, pose: gtsam.Pose3, td: float, dt: float) -> gtsam.Pose3:
    """The pose at t_k + td: X(k) Exp(td/dt Log(X(k-1)^-1 X(k)))."""
    return pose.compose(gtsam.Pose3.Expmap((td / dt) * gtsam.Pose3.Logmap(prev.between(pose))))


def shifted_wheel_factor(k: int, z: gtsam.Pose3, noise, g: np.ndarray, dt: float,
                         td0: float = 0.0) -> gtsam.CustomFactor:
    """The wheel factor of keyframe step X(k-1) -> X(k), its data shifted by td0 and its twist change g, with the
    time offset (keys X(k-1), X(k), D)."""
    keys = [X(k - 1), X(k), D]
    g = np.asarray(g, float)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        Bp, C = values.atPose3(keys[0]), values.atPose3(keys[1])
        td = float(values.atVector(D)[0])
        if H is None:
            return shifted_residual(Bp, C, td, z, g, dt, td0=td0)
        r, HB, HC, Hd = shifted_residual(Bp, C, td, z, g, dt, jacobians=True, td0=td0)
        H[0], H[1], H[2] = HB, HC, Hd
        return r

    return gtsam.CustomFactor(noise, keys, error)


def threshold_map(cfg: dict) -> gtsam.ISAM2ThresholdMap:
    """iSAM2 relinearization thresholds per key type: td's own (seconds), the solver's for x, v, b."""
    thr = cfg["solver"]["relinearize_threshold"]
    m = gtsam.ISAM2ThresholdMap()
    for c, n in (("x", 6), ("v", 3), ("b", 6)):
        m.insert((c, np.full(n, thr)))
    m.insert(("d", np.array([cfg["time_offset"]["relinearize_threshold"]])))
    return m


MIN_MOTION_M, MIN_MOTION_RAD = 0.001, 0.001   # per keyframe step: below both, the plain wheel factor (at rest)


@dataclass
class WheelRecord:
    """What it takes to rebuild one shifted wheel factor: its step, `measure(td0)` (the step's plain factor from
    the data shifted by td0; None when they do not cover the interval), and what it was built with."""
    k: int
    measure: object
    td0: float
    z: gtsam.Pose3
    noise: object
    g: np.ndarray | None = None      # the step's twist change where td is seen (6, per step); None: plain factor
    imu: tuple | None = None         # (yaw rate change, Rot3 dR, dV, dt) of the step's preintegration, or None


class TimeOffset:
    """The td state's bookkeeping: the segment start, the newest online poses (for the factor's innovation and
    the output clock), the data shift td0 and the factors measured again when it moves, the estimate and sigma
    per keyframe, and the settle / bound diagnostics."""

    def __init__(self, cfg: dict, dt: float, source: str, imu_density: tuple[float, float] = (0.0, 0.0)):
        self.c, self.dt, self.source = cfg["time_offset"], dt, source
        self.gyro_density, self.acc_density = imu_density      # of the preintegration (for the twist-change test)
        self.gravity = np.array([0.0, 0.0, -cfg["imu"]["gravity"]])
        # a yaw rate or body velocity changing by more within one step is not a ground rover's (the step gate's bounds)
        self.max_change = np.array([cfg["failure"]["step_max_yaw_rate"], *[cfg["failure"]["step_max_speed"]] * 2])
        self.imu_prev: tuple | None = None                       # (k, mean yaw rate) of the last step
        p = self.c["twist_change_p"]
        self.change_gate = chi2.ppf(1.0 - p, 1) if p > 0 else None    # once: the test runs on every step
        self.value, self.sigma = 0.0, self.c["prior_sigma"]
        self.td0 = 0.0
        self.poses: dict[int, gtsam.Pose3] = {}
        self.pending: list[tuple] = []               # factors of the coming update: (position, WheelRecord)
        self.live: dict[int, WheelRecord] = {}       # factor index -> its record
        self.refresh_graph, self.refresh_remove, self.refresh_meta = gtsam.NonlinearFactorGraph(), [], []
        self.t_ns: list[int] = []
        self.values: list[float] = []
        self.sigmas: list[float] = []
        self.settled_at: float | None = None
        self.bound_hits = 0
        self.times: list[float] = []                 # the keyframe times of values / sigmas (consistency window)
        self.window_start = 0                        # index of the newest time at least a window before the newest
        self.inconsistent = 0                        # keyframes whose estimate moved more than its sigma allowed
        self.inconsistent_after_settle = 0
        self.max_z = 0.0
        self.consistent_since: float | None = None
        self.regressed = False
        self.restamps: list[dict] = []
        self.remeasured = 0
        self.was_moving = False

    # -- graph ------------------------------------------------------------------------------------------
    def segment(self, k: int, values: gtsam.Values, graph: gtsam.NonlinearFactorGraph, stamps: dict, t: float):
        """A new segment at keyframe k (start or reset): D with its prior, around the last estimate."""
        self.poses, self.pending, self.live = {}, [], {}
        self.imu_prev = None
        self.regressed = False          # batch: the factors' twist changes taken from a solution
        self.refresh_graph, self.refresh_remove, self.refresh_meta = gtsam.NonlinearFactorGraph(), [], []
        values.insert(D, np.array([self.value]))
        graph.add(gtsam.PriorFactorVector(D, np.array([self.value]),
                                          gtsam.noiseModel.Isotropic.Sigma(1, self.c["prior_sigma"])))
        stamps[D] = t

    def shift(self) -> float:
        """td0: the wheel data of a new factor are integrated over the keyframe interval minus this."""
        return self.td0

    def _factor(self, r: WheelRecord):
        if r.g is None:
            return gtsam.BetweenFactorPose3(X(r.k - 1), X(r.k), r.z, r.noise)
        return shifted_wheel_factor(r.k, r.z, r.noise, r.g, self.dt, r.td0)

    def imu_step(self, s) -> tuple | None:
        """The step's preintegration as the twist change needs it: (mean yaw rate's change from the step before,
        rad/s; dR; dV; dt). None without the IMU on both steps. Called on every step (it keeps the last)."""
        prev, self.imu_prev = self.imu_prev, None
        if s.pim is None or s.imu_rejected or s.dt <= 0:
            return None
        dR = s.pim.deltaRij()
        rate = float(np.asarray(gtsam.Rot3.Logmap(dR))[2]) / s.dt
        self.imu_prev = (s.k, rate)
        if prev is None or prev[0] != s.k - 1:
            return None
        return rate - prev[1], dR, np.asarray(s.pim.deltaVij()), s.dt

    def regressor(self, imu: tuple | None, R0: gtsam.Rot3, v0: np.ndarray, noise) -> np.ndarray | None:
        """The step's twist change g (6, Pose3 tangent order, per step) as the IMU sees it, from the state at k-1
        (R0, v0 in the world): the mean yaw rate's change from the step before, and the body velocity's change
        over the step, dR^T (u0 + R0^T g dt + dV) - u0 (u0 = R0^T v0). Only the components the wheel factor fuses
        (yaw, x, y) and, with twist_change_p > 0, only those whose change is beyond the IMU's noise (chi-square
        1 dof at that tail probability). None where td is not seen: no IMU view of the step, or no change."""
        if imu is None:
            return None
        d_rate, dR, dV, dt = imu
        u0 = np.asarray(R0.unrotate(np.asarray(v0, float)))
        du = np.asarray(dR.unrotate(u0 + np.asarray(R0.unrotate(self.gravity * dt)) + dV)) - u0
        if np.any(np.abs([d_rate, du[0], du[1]]) > self.max_change) or not np.all(np.isfinite(du)):
            return None
        x = np.array([d_rate, du[0] / dt, du[1] / dt])                    # rad/s, m/s^2
        sigma = np.array([self.gyro_density * np.sqrt(2.0 / dt), *[self.acc_density / np.sqrt(dt)] * 2])
        model = noise.noise() if isinstance(noise, gtsam.noiseModel.Robust) else noise
        keep = np.diag(np.asarray(model.covariance()))[2:5] < 0.25 * LOOSE ** 2     # fused: yaw, x, y
        if self.change_gate is not None:
            keep &= np.square(x / sigma) > self.change_gate
        if not keep.any():
            return None
        g = np.zeros(6)
        g[2:5] = np.where(keep, np.array([d_rate, du[0], du[1]]) * dt, 0.0)     # rad, m per step
        return g

    def wrap(self, s, plain: gtsam.BetweenFactorPose3, measure=None):
        """The wheel factor of step s: with td where its twist changes (`regressor`), else the plain one (the caller
        adds it to s.graph next). `measure(td0)` rebuilds the step's plain factor from the data shifted by td0."""
        k = s.k
        imu = self.imu_step(s)
        z = plain.measured()
        moving = (np.linalg.norm(np.asarray(z.translation())) > MIN_MOTION_M or abs(z.rotation().yaw()) > MIN_MOTION_RAD)
        moving, self.was_moving = moving or self.was_moving, moving     # a start from rest is evidence
        if not moving:          # at rest td is unobservable: a shifted factor would only fit the twist's noise
            return plain
        # Where the twist does not change (a straight at constant speed, a steady turn) td is not seen either: the
        # plain factor, still measured again when the data shift moves. Batch has no estimate to take the body
        # velocity from yet: its factors get their twist change from its first solution (restamp_solution).
        g = self.regressor(imu, s.nav_prev.pose().rotation(), s.nav_prev.velocity(), plain.noiseModel()) \
            if s.online else None
        r = WheelRecord(k, measure, self.td0, z, plain.noiseModel(), g, imu)
        self.pending.append((s.graph.size(), r))
        return self._factor(r)

    def imu_rejected(self, s) -> None:
        """The step gate rejected step s's IMU interval (after its wheel factor was made): that factor becomes the
        plain one, and the next step's yaw rate change is not taken against this interval's."""
        self.imu_prev = None
        for pos, r in self.pending:
            if r.k == s.k:
                had, r.g, r.imu = r.g is not None, None, None      # batch takes g later from r.imu: not this one
                if had:
                    s.graph.replace(pos, self._factor(r))

    def probe(self, k: int, values: gtsam.Values) -> None:
        """Complete a probe (X(k-1), X(k) inserted) for the shifted factor's residual at insertion."""
        values.insert(D, np.array([self.value]))

    def _replace(self, idx: int, r: WheelRecord) -> None:
        self.refresh_graph.add(self._factor(r))
        self.refresh_meta.append(r)
        self.refresh_remove.append(idx)
        del self.live[idx]

    def take_refresh(self, graph: gtsam.NonlinearFactorGraph) -> list[int]:
        """Before an update: the rebuilt factors go into `graph` (appended), the indices they replace returned."""
        remove, base = self.refresh_remove, graph.size()
        self.pending += [(base + i, r) for i, r in enumerate(self.refresh_meta)]
        graph.push_back(self.refresh_graph)
        self.refresh_graph, self.refresh_remove, self.refresh_meta = gtsam.NonlinearFactorGraph(), [], []
        return remove

    # -- after each update ------------------------------------------------------------------------------
    def solved(self, k: int, pose: gtsam.Pose3, value: float | None, new_indices=None) -> None:
        self.poses[k] = pose
        self.poses.pop(k - 3, None)
        if value is not None:
            self.value = float(value)
        for pos, r in self.pending:
            if new_indices is not None and pos < len(new_indices):
                self.live[new_indices[pos]] = r
        self.pending = []

    def remeasure(self, td0: float) -> list[tuple[int, WheelRecord]]:
        """Every live wheel factor made with another shift than td0, measured again with it (its record updated);
        a factor whose shifted interval leaves the data stays as it is."""
        out = []
        for idx, r in list(self.live.items()):
            if abs(r.td0 - td0) <= self.c["restamp_step"]:
                continue
            plain = r.measure(td0) if r.measure is not None else None
            if plain is None:
                continue
            r.z, r.noise, r.td0 = plain.measured(), plain.noiseModel(), td0
            out.append((idx, r))
        return out

    def _restamped(self, ts: float, moved: float, n: int, diagnose) -> None:
        self.remeasured += n
        self.restamps.append({"t_s": float(ts), "td0_s": self.td0, "factors": n})
        diagnose(ts, OK, self.source, f"time offset re-stamp at t={ts:.2f} s: wheel data shifted by "
                 f"{self.td0 * 1e3:+.1f} ms (estimate moved {moved * 1e3:+.1f} ms), {n} wheel factors measured again")

    def restamp(self, ts: float, diagnose, can_replace: bool) -> None:
        """td0 takes the estimate when it moved by more than restamp_step and 2 sigma; the factors made with
        another td0 are measured again and replaced in the next update (a solver that can replace factors)."""
        c = self.c
        moved = self.value - self.td0
        if abs(moved) <= max(c["restamp_step"], 2.0 * self.sigma) or abs(self.value) > c["max"] or not can_replace:
            return
        self.td0 = self.value
        swaps = self.remeasure(self.td0)
        for idx, r in swaps:
            self._replace(idx, r)
        self._restamped(ts, moved, len(swaps), diagnose)

    def restamp_solution(self, solution: gtsam.Values, ts: float, diagnose) -> list[tuple[int, object]]:
        """Batch, after a solve: each factor's twist change taken from the solution's states (the first time),
        and td0 the solution's estimate when it moved by more than restamp_step (the factors made with another
        shift measured again). The factors to put in place of the old ones (the backend solves again); [] when
        nothing changed."""
        td = float(solution.atVector(D)[0])
        changed: dict[int, WheelRecord] = {}
        if not self.regressed:
            self.regressed = True
            for idx, r in self.live.items():
                g = self.regressor(r.imu, solution.atPose3(X(r.k - 1)).rotation(), solution.atVector(V(r.k - 1)),
                                   r.noise)
                if g is not None:
                    r.g = g
                    changed[idx] = r
        moved = td - self.td0
        if abs(moved) > self.c["restamp_step"] and abs(td) <= self.c["max"]:
            self.td0 = self.value = td
            swaps = self.remeasure(td)
            changed.update(swaps)
            self._restamped(ts, moved, len(swaps), diagnose)
        return [(idx, self._factor(r)) for idx, r in changed.items()]

    def record(self, t_ns: int, ts: float, sigma: float | None, diagnose) -> None:
        if sigma is not None and np.isfinite(sigma):
            self.sigma = float(sigma)
        self.t_ns.append(int(t_ns))
        self.times.append(float(ts))
        self.values.append(self.value)
        self.sigmas.append(self.sigma)
        c = self.c
        if abs(self.value) > c["max"]:
            self.bound_hits += 1
            if self.bound_hits in (1, 10, 100, 1000):
                diagnose(ts, WARN, self.source, f"time offset estimate {self.value * 1e3:+.1f} ms is beyond "
                         f"time_offset.max {c['max'] * 1e3:.0f} ms at t={ts:.2f} s: the first-order model does not "
                         f"hold that far; check the IMU and odometry clocks ({self.bound_hits} keyframes so far)")
            return
        z, d, allowed = self.consistency(ts)
        if z > c["consistency_z"]:
            self.inconsistent += 1
            self.max_z = max(self.max_z, z)
            self.consistent_since = None
            if self.settled_at is not None and self.inconsistent_after_settle == 0:
                diagnose(ts, WARN, self.source, f"time offset moved {d * 1e3:+.1f} ms in the "
                         f"{c['consistency_window']:g} s to t={ts:.2f} s after it settled, where its sigma allowed "
                         f"{allowed * 1e3:.1f} ms (z = {z:.1f}): its sigma is not honest on this run, or the offset "
                         f"is not identifiable here (e.g. a skid-steer robot's wheel yaw rate)")
            if self.settled_at is not None:
                self.inconsistent_after_settle += 1
            return
        if self.consistent_since is None and self.window_informed():
            self.consistent_since = ts
        if (self.settled_at is None and self.sigma < c["settle_sigma"] and self.consistent_since is not None
                and ts - self.consistent_since >= c["consistency_window"]):
            self.settled_at = ts
            diagnose(ts, OK, self.source, f"time offset settled at t={ts:.2f} s: IMU stamps "
                     f"{self.value * 1e3:+.1f} +- {self.sigma * 1e3:.1f} ms relative to the odometry (sigma below "
                     f"{c['settle_sigma'] * 1e3:g} ms, and for {c['consistency_window']:g} s the estimate moved no "
                     f"more than its sigma allowed)")

    def window_informed(self) -> bool:
        """The consistency window starts where td was already seen (sigma below 2 settle_sigma): before the first
        motion the estimate cannot move, and a window of it says nothing."""
        return bool(self.times) and self.sigmas[self.window_start] < 2.0 * self.c["settle_sigma"] \
            and self.times[self.window_start] <= self.times[-1] - self.c["consistency_window"]

    def consistency(self, ts: float) -> tuple[float, float, float]:
        """z of the estimate's move over the last consistency_window seconds against what its own sigma allowed.
        A posterior mean given more data moves from the earlier one with variance sigma_then^2 - sigma_now^2 (the
        estimates of a consistent estimator form a martingale), plus consistency_floor^2 for the re-stamping and
        linearization steps. Returns (z, move, allowed); z = 0 until the window is filled. Called once per recorded
        keyframe (the window's start only moves forward)."""
        c, t = self.c, self.times
        while self.window_start + 1 < len(t) and t[self.window_start + 1] <= ts - c["consistency_window"]:
            self.window_start += 1
        j = self.window_start
        if t[j] > ts - c["consistency_window"]:
            return 0.0, 0.0, 0.0
        d = self.value - self.values[j]
        allowed = float(np.sqrt(max(self.sigmas[j] ** 2 - self.sigma ** 2, 0.0) + c["consistency_floor"] ** 2))
        return abs(d) / allowed, d, allowed

    def verdict(self) -> str:
        """Empty when the estimate settled and stayed within its sigma; else why its sigma is not to be trusted."""
        c = self.c
        if self.settled_at is None:
            if not self.inconsistent:
                return (f"not settled: its sigma never fell below {c['settle_sigma'] * 1e3:g} ms for "
                        f"{c['consistency_window']:g} s (too little motion to see it)")
            return (f"not settled: on {self.inconsistent} keyframes it moved more than its own sigma allowed over "
                    f"{c['consistency_window']:g} s (z up to {self.max_z:.1f}); the sigma is not honest and the offset "
                    f"may not be identifiable on this run")
        if self.inconsistent_after_settle:
            return (f"after it settled it moved more than its sigma allowed on {self.inconsistent_after_settle} "
                    f"keyframes (z up to {self.max_z:.1f}): read the sigma with care")
        return ""

    def output(self, prev: gtsam.Pose3 | None, pose: gtsam.Pose3, td: float | None = None) -> gtsam.Pose3:
        """The logged pose: on the odometry's clock (output_clock = "odom") or as estimated."""
        if self.c["output_clock"] != "odom" or prev is None:
            return pose
        return shifted_pose(prev, pose, self.value if td is None else td, self.dt)

    def meta(self, final: float | None, final_sigma: float | None) -> dict:
        v = self.value if final is None else float(final)
        sg = self.sigma if final_sigma is None else float(final_sigma)
        return {"final_s": v, "sigma_s": sg, "prior_sigma_s": self.c["prior_sigma"],
                "settled_at_s": self.settled_at, "bound_hits": self.bound_hits,
                "inconsistent_keyframes": self.inconsistent, "inconsistent_after_settle": self.inconsistent_after_settle,
                "max_consistency_z": self.max_z,
                "shifted_factors": sum(r.g is not None for r in self.live.values()),
                "steady_twist_factors": sum(r.g is None for r in self.live.values()),
                "data_shift_s": self.td0, "restamps": self.restamps, "remeasured_factors": self.remeasured,
                "output_clock": self.c["output_clock"],
                "series": {"t_ns": self.t_ns, "offset_s": self.values, "sigma_s": self.sigmas}}
