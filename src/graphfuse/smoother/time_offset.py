"""Online IMU-to-wheel time offset td, one scalar state in the graph (`[time_offset]`, off by default).

Clocks. The keyframe states X(k), V(k), B(k) live on the IMU's clock: the IMU factors chain them over the IMU
stamps. td > 0 when the IMU stamps are late relative to the odometry (the checker's "IMU stamps are +X ms
relative to the odometry"): odometry time t is IMU-clock time t + td.

Re-stamping. A wheel factor integrates the odometry over (t_{k-1} - td0, t_k - td0], td0 the estimate when the
factor was made (`TimeOffset.td0`, 0 at the start): that is the motion between the IMU-clock times t_{k-1} + d and
t_k + d, d = td - td0 the part of the offset the data shift has not removed. When the estimate has moved from td0
by more than time_offset.restamp_step (and 2 sigma), td0 takes the estimate and every wheel factor made with
another td0 is measured again over its shifted interval and replaced (as OpenVINS and VINS re-stamp a measurement
with the current offset), so d stays within a few ms of 0 where the model below is exact to first order. Without
re-stamping, the model had to carry all of a 100 ms offset (one keyframe interval) and td came out 4-8 % short:
the twist of the interval before the keyframe stands for the motion after it.

Model. The pose at t_k + d is extrapolated from X(k) with the twist of the keyframe's own interval, taken from
the graph itself: P_k(d) = X(k) Exp(s xi_k), xi_k = Log(X(k-1)^-1 X(k)), s = d / dt (dt: the keyframe
interval). The wheel factor on X(k-2), X(k-1), X(k), td then has the residual

    r = Log(z^-1 P_{k-1}^-1 P_k) = Log(z^-1 Exp(-s xi_{k-1}) (X(k-1)^-1 X(k)) Exp(s xi_k))

in the components the plain wheel factor fuses (same noise model, same robust kernel). To first order it is the
plain residual minus s (xi_k - xi_{k-1}): td is seen where the twist changes (turn onsets, accelerations), as in
the checker's cross-correlation. The twist is the graph's (jointly estimated from the IMU and the wheels), not a
gyro sample handed in as data: a noisy regressor taken as exact would bias td towards 0 (errors in variables).
The first factor of a segment (no X(k-2)) is the plain between factor; so is a step at rest (td unobservable).

Linearization. td's Jacobian is the poses' twist change at their linearization points, so those points must be
the current estimate, not the IMU prediction a new pose starts from: iSAM2 relinearizes a pose that moved by more
than time_offset.pose_relinearize_threshold (fine), every time_offset.relinearize_skip updates, and in the update
that carries re-measured factors. Measured on straight_turn_straight at +100 ms (seed 1 unless said): the solver's
own 0.1 gives td 44-73 ms with a sigma of 0.6 ms, 3e-3 a sigma of 0.4-1 ms around estimates off by up to 14 ms;
checking every 20 updates, 79 ms; every 1 or 5, the batch solution. Holding the poses older than a few seconds at
their linearization point (noRelinKeys), and the fixed-lag smoother's marginal, both gave a sigma of 1 ms around
estimates 10-25 ms off. The twists as data (the estimate's, a factor rebuilt 3 keyframes after it was made) moved
td by 96.1 ms between the nominal and the +100 ms bag, where these factors move it by 99.8-100.1 ms. td needs the
whole graph at the current estimate. That is the cost: each relinearization check re-eliminates the graph from the
oldest moved pose, and each moved pose relinearizes its Python factors, so the update cost grows with the run.

Solvers. One key D = Symbol('d', 0), a 1-vector, with a prior N(0, prior_sigma) at the start (after a failure
reset: the last estimate, same sigma). iSAM2: td's relinearization threshold is its own (seconds). Fixed-lag: D
is re-stamped with every keyframe's time, so it never leaves the window; a factor already marginalised cannot be
replaced. Batch (no online estimate): td0 stays 0, the first-order model carries the whole offset.

Honesty of td's sigma (`consistency_*`). The estimates of a consistent estimator given ever more data form a
martingale: the estimate moves from an earlier one with variance sigma_then^2 - sigma_now^2. Each keyframe the move
over the last consistency_window seconds is checked against that (plus a floor for the re-stamping steps); td counts
as settled (an OK diagnostic) when its sigma is below settle_sigma and a whole informed window passed, a violation
after that is a WARN, and the final diagnostic says when the sigma is not to be trusted. Replayed on the 10-seed
straight_turn_straight study (its saved series, run at `15b3772`; z > 4): the estimate between the straight's start
and the turn is often off by 5-20 sigma (nominal seed 10: -41 +- 3.6 ms at t = 17 s, 0 after the in-place turn), so
td settles at 16-31 s and 8 of the 20 runs are flagged for a move after an early settle; the final sigmas match the
spread over seeds (2.7 ms against 3.0-3.1 ms).

Output clock (`output_clock = "odom"`): the logged pose of keyframe k (stamped t_k) is the pose at IMU-clock
t_k + td, X(k) Exp(td/dt xi_k), and its angular rate the gyro at t_k + td; the covariance is X(k)'s (the shift
moves it by a second-order amount). "imu": X(k) as estimated, on the IMU's clock.
"""
from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from graphfuse.estimate_log import OK, WARN

D = gtsam.Symbol("d", 0).key()


def _ad(T: gtsam.Pose3) -> np.ndarray:
    return np.asarray(T.AdjointMap())


def shifted_residual(A: gtsam.Pose3, Bp: gtsam.Pose3, C: gtsam.Pose3, td: float, z: gtsam.Pose3, dt: float,
                     jacobians: bool = False, td0: float = 0.0):
    """The residual above (6, Pose3 tangent order) for wheel data shifted by td0 (d = td - td0) and, with
    `jacobians`, its derivatives with respect to right perturbations of A = X(k-2), Bp = X(k-1), C = X(k) (6x6
    each) and to td (6x1)."""
    s = (td - td0) / dt
    D1, D2 = A.between(Bp), Bp.between(C)
    xi1, xi2 = gtsam.Pose3.Logmap(D1), gtsam.Pose3.Logmap(D2)
    E1, E2 = gtsam.Pose3.Expmap(-s * xi1), gtsam.Pose3.Expmap(s * xi2)
    D2E2 = D2.compose(E2)
    M = E1.compose(D2E2)
    err = z.between(M)
    r = np.asarray(gtsam.Pose3.Logmap(err))
    if not jacobians:
        return r
    Lr = np.asarray(gtsam.Pose3.LogmapDerivative(err))
    G1 = _ad(D2E2.inverse()) @ np.asarray(gtsam.Pose3.ExpmapDerivative(-s * xi1))   # dM / d(-s xi1)
    G2 = np.asarray(gtsam.Pose3.ExpmapDerivative(s * xi2))                           # dM / d(s xi2)
    L1, L2 = np.asarray(gtsam.Pose3.LogmapDerivative(D1)), np.asarray(gtsam.Pose3.LogmapDerivative(D2))
    dM_dD1 = -s * G1 @ L1
    dM_dD2 = _ad(E2.inverse()) + s * G2 @ L2
    dM_ds = -G1 @ xi1 + G2 @ xi2
    HA = Lr @ (dM_dD1 @ -_ad(D1.inverse()))
    HB = Lr @ (dM_dD1 - dM_dD2 @ _ad(D2.inverse()))
    HC = Lr @ dM_dD2
    Hd = (Lr @ dM_ds / dt).reshape(6, 1)
    return r, HA, HB, HC, Hd


def shifted_pose(prev: gtsam.Pose3, pose: gtsam.Pose3, td: float, dt: float) -> gtsam.Pose3:
    """The pose at t_k + td: X(k) Exp(td/dt Log(X(k-1)^-1 X(k)))."""
    return pose.compose(gtsam.Pose3.Expmap((td / dt) * gtsam.Pose3.Logmap(prev.between(pose))))


def shifted_wheel_factor(k: int, z: gtsam.Pose3, noise, dt: float, td0: float = 0.0) -> gtsam.CustomFactor:
    """The wheel factor of keyframe step X(k-1) -> X(k), its data shifted by td0, with the time offset (keys
    X(k-2), X(k-1), X(k), D)."""
    keys = [X(k - 2), X(k - 1), X(k), D]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        A, Bp, C = (values.atPose3(kk) for kk in keys[:3])
        td = float(values.atVector(D)[0])
        if H is None:
            return shifted_residual(A, Bp, C, td, z, dt, td0=td0)
        r, HA, HB, HC, Hd = shifted_residual(A, Bp, C, td, z, dt, jacobians=True, td0=td0)
        H[0], H[1], H[2], H[3] = HA, HB, HC, Hd
        return r

    return gtsam.CustomFactor(noise, keys, error)


def threshold_map(cfg: dict) -> gtsam.ISAM2ThresholdMap:
    """iSAM2 relinearization thresholds per key type: td's own (seconds), the solver's for x, v, b."""
    thr = cfg["solver"]["relinearize_threshold"]
    m = gtsam.ISAM2ThresholdMap()
    pr = cfg["time_offset"]["pose_relinearize_threshold"]
    m.insert(("x", np.array([pr] * 3 + [10.0 * pr] * 3)))     # rad, m: td's Jacobian is the poses' twist
    for c, n in (("v", 3), ("b", 6)):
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


class TimeOffset:
    """The td state's bookkeeping: the segment start, the newest online poses (for the factor's innovation and
    the output clock), the data shift td0 and the factors measured again when it moves, the estimate and sigma
    per keyframe, and the settle / bound diagnostics."""

    def __init__(self, cfg: dict, dt: float, source: str):
        self.c, self.dt, self.source = cfg["time_offset"], dt, source
        self.value, self.sigma = 0.0, self.c["prior_sigma"]
        self.td0 = 0.0
        self.k0 = 0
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
        self.factors = 0
        self.restamps: list[dict] = []
        self.remeasured = 0
        self.was_moving = False

    # -- graph ------------------------------------------------------------------------------------------
    def segment(self, k: int, values: gtsam.Values, graph: gtsam.NonlinearFactorGraph, stamps: dict, t: float):
        """A new segment at keyframe k (start or reset): D with its prior, around the last estimate."""
        self.k0 = k
        self.poses, self.pending, self.live = {}, [], {}
        self.refresh_graph, self.refresh_remove, self.refresh_meta = gtsam.NonlinearFactorGraph(), [], []
        values.insert(D, np.array([self.value]))
        graph.add(gtsam.PriorFactorVector(D, np.array([self.value]),
                                          gtsam.noiseModel.Isotropic.Sigma(1, self.c["prior_sigma"])))
        stamps[D] = t

    def shift(self) -> float:
        """td0: the wheel data of a new factor are integrated over the keyframe interval minus this."""
        return self.td0

    def usable(self, k: int) -> bool:
        return k - 2 >= self.k0 and (k - 2) in self.poses

    def _factor(self, r: WheelRecord):
        return shifted_wheel_factor(r.k, r.z, r.noise, self.dt, r.td0)

    def wrap(self, s, plain: gtsam.BetweenFactorPose3, measure=None):
        """The wheel factor of step s with td when X(k-2) is in the segment, else the plain one (the caller adds
        it to s.graph next). `measure(td0)` rebuilds the step's plain factor from the data shifted by td0."""
        k = s.k
        if not self.usable(k):
            return plain
        z = plain.measured()
        moving = (np.linalg.norm(np.asarray(z.translation())) > MIN_MOTION_M or abs(z.rotation().yaw()) > MIN_MOTION_RAD)
        moving, self.was_moving = moving or self.was_moving, moving     # a start from rest is evidence
        if not moving:          # at rest td is unobservable: a shifted factor would only fit the twist's noise
            return plain
        self.factors += 1
        r = WheelRecord(k, measure, self.td0, z, plain.noiseModel())
        self.pending.append((s.graph.size(), r))
        return self._factor(r)

    def probe(self, k: int, values: gtsam.Values) -> None:
        """Complete a probe (X(k-1), X(k) inserted) for the shifted factor's residual at insertion."""
        values.insert(X(k - 2), self.poses[k - 2])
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

    def restamp(self, ts: float, diagnose, can_replace: bool) -> None:
        """td0 takes the estimate when it moved by more than restamp_step and 2 sigma; the factors made with
        another td0 are measured again and replaced in the next update (a solver that can replace factors)."""
        c = self.c
        moved = self.value - self.td0
        if abs(moved) <= max(c["restamp_step"], 2.0 * self.sigma) or abs(self.value) > c["max"] or not can_replace:
            return
        self.td0 = self.value
        n = 0
        for idx, r in list(self.live.items()):
            if abs(r.td0 - self.td0) <= c["restamp_step"]:
                continue
            plain = r.measure(self.td0) if r.measure is not None else None
            if plain is None:           # the shifted interval leaves the data: keep the factor as it is
                continue
            r.z, r.noise, r.td0 = plain.measured(), plain.noiseModel(), self.td0
            self._replace(idx, r)
            n += 1
        self.remeasured += n
        self.restamps.append({"t_s": float(ts), "td0_s": self.td0, "factors": n})
        diagnose(ts, OK, self.source, f"time offset re-stamp at t={ts:.2f} s: wheel data shifted by "
                 f"{self.td0 * 1e3:+.1f} ms (estimate moved {moved * 1e3:+.1f} ms), {n} wheel factors measured again")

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
                "max_consistency_z": self.max_z, "shifted_factors": self.factors,
                "data_shift_s": self.td0, "restamps": self.restamps, "remeasured_factors": self.remeasured,
                "output_clock": self.c["output_clock"],
                "series": {"t_ns": self.t_ns, "offset_s": self.values, "sigma_s": self.sigmas}}
