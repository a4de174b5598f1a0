"""Online IMU-to-wheel time offset td, one scalar state in the graph (`[time_offset]`, off by default).

Clocks. The keyframe states X(k), V(k), B(k) live on the IMU's clock: the IMU factors chain them over the IMU
stamps. td > 0 when the IMU stamps are late relative to the odometry (the checker's "IMU stamps are +X ms
relative to the odometry"), so the wheel increment integrated over the stamped interval [t_{k-1}, t_k] is the
motion between the IMU-clock times t_{k-1} + td and t_k + td.

Model. The pose at t_k + td is extrapolated from X(k) with the twist of the keyframe's own interval, taken from
the graph itself: P_k(td) = X(k) Exp(s xi_k), xi_k = Log(X(k-1)^-1 X(k)), s = td / dt (dt: the keyframe
interval). The wheel factor on X(k-2), X(k-1), X(k), td then has the residual

    r = Log(z^-1 P_{k-1}^-1 P_k) = Log(z^-1 Exp(-s xi_{k-1}) (X(k-1)^-1 X(k)) Exp(s xi_k))

in the components the plain wheel factor fuses (same noise model, same robust kernel). To first order it is the
plain residual minus s (xi_k - xi_{k-1}): td is seen where the twist changes (turn onsets, accelerations), as in
the checker's cross-correlation. The twist is the graph's (jointly estimated from the IMU and the wheels), not a
gyro sample handed in as data: a noisy regressor taken as exact would bias td towards 0 (errors in variables;
with the sim's gyro a ~10-sample mean still carries 6 mrad/s of noise per keyframe against turn onsets of
0.1 rad/s per keyframe). The first factor of a segment (no X(k-2)) is the plain between factor.

Solvers. One key D = Symbol('d', 0), a 1-vector, with a prior N(0, prior_sigma) at the start (after a failure
reset: the last estimate, same sigma). iSAM2: the relinearization threshold is per key type, td's own
(time_offset.relinearize_threshold, in s; the others keep solver.relinearize_threshold). Fixed-lag: D is
re-stamped with every keyframe's time, so it never leaves the window (the marginalised keyframes' information on td
stays in the marginal factor on the window). Batch: one more variable.

Output clock (`output_clock = "odom"`): the logged pose of keyframe k (stamped t_k) is the pose at IMU-clock
t_k + td, X(k) Exp(s xi_k), and its angular rate the gyro at t_k + td; the covariance is X(k)'s (the shift moves
it by a second-order amount). "imu": X(k) as estimated, on the IMU's clock.
"""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from graphfuse.estimate_log import OK, WARN

D = gtsam.Symbol("d", 0).key()


def _ad(T: gtsam.Pose3) -> np.ndarray:
    return np.asarray(T.AdjointMap())


def shifted_residual(A: gtsam.Pose3, Bp: gtsam.Pose3, C: gtsam.Pose3, td: float, z: gtsam.Pose3, dt: float,
                     jacobians: bool = False):
    """The residual above (6, Pose3 tangent order) and, with `jacobians`, its derivatives with respect to right
    perturbations of A = X(k-2), Bp = X(k-1), C = X(k) (6x6 each) and to td (6x1)."""
    s = td / dt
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


def twist_residual(Bp: gtsam.Pose3, C: gtsam.Pose3, td: float, z: gtsam.Pose3, dt: float, xa: np.ndarray,
                   xb: np.ndarray, jacobians: bool = False):
    """The same residual with the intervals' relative motions xa = Log(X(k-2)^-1 X(k-1)), xb = Log(X(k-1)^-1 X(k))
    given as data (the smoother's latest estimates, see TimeOffset.refresh): keys X(k-1), X(k), td."""
    s = td / dt
    D2 = Bp.between(C)
    E1, E2 = gtsam.Pose3.Expmap(-s * xa), gtsam.Pose3.Expmap(s * xb)
    D2E2 = D2.compose(E2)
    err = z.between(E1.compose(D2E2))
    r = np.asarray(gtsam.Pose3.Logmap(err))
    if not jacobians:
        return r
    Lr = np.asarray(gtsam.Pose3.LogmapDerivative(err))
    dM_dD2 = _ad(E2.inverse())
    dM_ds = -_ad(D2E2.inverse()) @ np.asarray(gtsam.Pose3.ExpmapDerivative(-s * xa)) @ xa \
        + np.asarray(gtsam.Pose3.ExpmapDerivative(s * xb)) @ xb
    return r, Lr @ (-dM_dD2 @ _ad(D2.inverse())), Lr @ dM_dD2, (Lr @ dM_ds / dt).reshape(6, 1)


def twist_wheel_factor(k: int, z: gtsam.Pose3, noise, dt: float, xa, xb) -> gtsam.CustomFactor:
    """The wheel factor with td and the twists as data (keys X(k-1), X(k), D)."""
    keys = [X(k - 1), X(k), D]
    xa, xb = np.asarray(xa, float).copy(), np.asarray(xb, float).copy()

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        Bp, C = values.atPose3(keys[0]), values.atPose3(keys[1])
        td = float(values.atVector(D)[0])
        if H is None:
            return twist_residual(Bp, C, td, z, dt, xa, xb)
        r, HB, HC, Hd = twist_residual(Bp, C, td, z, dt, xa, xb, jacobians=True)
        H[0], H[1], H[2] = HB, HC, Hd
        return r

    return gtsam.CustomFactor(noise, keys, error)


def shifted_pose(prev: gtsam.Pose3, pose: gtsam.Pose3, td: float, dt: float) -> gtsam.Pose3:
    """The pose at t_k + td: X(k) Exp(td/dt Log(X(k-1)^-1 X(k)))."""
    return pose.compose(gtsam.Pose3.Expmap((td / dt) * gtsam.Pose3.Logmap(prev.between(pose))))


def shifted_wheel_factor(k: int, z: gtsam.Pose3, noise, dt: float) -> gtsam.CustomFactor:
    """The wheel factor of keyframe step X(k-1) -> X(k) with the time offset (keys X(k-2), X(k-1), X(k), D)."""
    keys = [X(k - 2), X(k - 1), X(k), D]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H) -> np.ndarray:
        A, Bp, C = (values.atPose3(kk) for kk in keys[:3])
        td = float(values.atVector(D)[0])
        if H is None:
            return shifted_residual(A, Bp, C, td, z, dt)
        r, HA, HB, HC, Hd = shifted_residual(A, Bp, C, td, z, dt, jacobians=True)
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
REFRESH_AFTER = 3     # keyframes after which a twist-data factor is rebuilt with the smoothed twists


class TimeOffset:
    """The td state's bookkeeping: the segment start, the newest online poses (for the factor's innovation and
    the output clock), the twist estimates and the factor refresh, the estimate and sigma per keyframe, and the
    settle / bound diagnostics.

    iSAM2 and fixed-lag linearize a new factor once, at the variables' linearization points, and relinearize a
    pose only when it moved by more than solver.relinearize_threshold (0.1): with the twists as functions of the
    poses (shifted_wheel_factor), td's Jacobian would stay the one at the initial guess, the IMU prediction, whose
    noise is the residual's own, and td came out biased (-13 ms on a nominal drive, -4 ms on a +100 ms one;
    relinearizing every pose every keyframe fixed it at 10x the cost). So these solvers take the twists as data
    (twist_wheel_factor): at insertion the previous interval's smoothed twist and the newest interval's IMU
    prediction, and REFRESH_AFTER keyframes later the factor is replaced (removed and added again, same
    measurement) by one with both intervals' smoothed twists, whose errors are uncorrelated with the residual.
    Batch Levenberg-Marquardt relinearizes everything every iteration: it uses shifted_wheel_factor."""

    def __init__(self, cfg: dict, dt: float, source: str, twist_data: bool = False):
        self.c, self.dt, self.source, self.twist_data = cfg["time_offset"], dt, source, twist_data
        self.lag = cfg["solver"]["lag"] if cfg["solver"]["kind"] == "fixed_lag" else np.inf
        self.value, self.sigma = 0.0, self.c["prior_sigma"]
        self.k0 = 0
        self.poses: dict[int, gtsam.Pose3] = {}
        self.xi: dict[int, np.ndarray] = {}          # interval j: Log(X(j-1)^-1 X(j)), latest estimate
        self.pending: list[tuple] = []               # this step's twist factors: (k, position, z, noise)
        self.live: dict[int, list] = {}              # step k -> [(factor index, z, noise)] to refresh
        self.refresh_graph, self.refresh_remove = gtsam.NonlinearFactorGraph(), []
        self.t_ns: list[int] = []
        self.values: list[float] = []
        self.sigmas: list[float] = []
        self.settled_at: float | None = None
        self.bound_hits = 0
        self.factors = 0
        self.refreshed = 0
        self.was_moving = False

    # -- graph ------------------------------------------------------------------------------------------
    def segment(self, k: int, values: gtsam.Values, graph: gtsam.NonlinearFactorGraph, stamps: dict, t: float):
        """A new segment at keyframe k (start or reset): D with its prior, around the last estimate."""
        self.k0 = k
        self.poses, self.xi, self.pending, self.live = {}, {}, [], {}
        self.refresh_graph, self.refresh_remove = gtsam.NonlinearFactorGraph(), []
        values.insert(D, np.array([self.value]))
        graph.add(gtsam.PriorFactorVector(D, np.array([self.value]),
                                          gtsam.noiseModel.Isotropic.Sigma(1, self.c["prior_sigma"])))
        stamps[D] = t

    def usable(self, k: int) -> bool:
        return k - 2 >= self.k0 and (k - 2) in self.poses and (not self.twist_data or (k - 1) in self.xi)

    def wrap(self, s, plain: gtsam.BetweenFactorPose3):
        """The wheel factor of step s with td when X(k-2) is in the segment, else the plain one (the caller adds
        it to s.graph next)."""
        k = s.k
        if not self.usable(k):
            return plain
        z = plain.measured()
        moving = (np.linalg.norm(np.asarray(z.translation())) > MIN_MOTION_M or abs(z.rotation().yaw()) > MIN_MOTION_RAD)
        moving, self.was_moving = moving or self.was_moving, moving     # a start from rest is evidence
        if not moving:          # at rest td is unobservable: a shifted factor would only fit the twist's noise
            return plain
        self.factors += 1
        z, noise = plain.measured(), plain.noiseModel()
        if not self.twist_data:
            return shifted_wheel_factor(k, z, noise, self.dt)
        newest = s.pred.pose() if s.pred is not None else s.nav_prev.pose().compose(z)
        xb = np.asarray(gtsam.Pose3.Logmap(s.nav_prev.pose().between(newest)))
        self.pending.append((k, s.graph.size(), z, noise))
        return twist_wheel_factor(k, z, noise, self.dt, self.xi[k - 1], xb)

    def probe(self, k: int, values: gtsam.Values) -> None:
        """Complete a probe (X(k-1), X(k) inserted) for the shifted factor's residual at insertion."""
        if not self.twist_data:
            values.insert(X(k - 2), self.poses[k - 2])
        values.insert(D, np.array([self.value]))

    def take_refresh(self, graph: gtsam.NonlinearFactorGraph) -> list[int]:
        """Before an update: the refreshed factors go into `graph` (appended), the indices they replace returned."""
        remove = self.refresh_remove
        graph.push_back(self.refresh_graph)
        self.refresh_graph, self.refresh_remove = gtsam.NonlinearFactorGraph(), []
        return remove

    # -- after each update ------------------------------------------------------------------------------
    def solved(self, k: int, pose: gtsam.Pose3, value: float | None, backend=None, new_indices=None) -> None:
        self.poses[k] = pose
        self.poses.pop(k - 3, None)
        if value is not None:
            self.value = float(value)
        if not self.twist_data or backend is None:
            self.pending = []
            return
        if new_indices:
            for kk, pos, z, noise in self.pending:
                if pos < len(new_indices):
                    self.live.setdefault(kk, []).append((new_indices[pos], z, noise))
        self.pending = []
        lo = max(self.k0 + 1, k - REFRESH_AFTER)
        prev = backend.pose(lo - 1)
        for j in range(lo, k + 1):
            cur = backend.pose(j) if j < k else pose
            self.xi[j] = np.asarray(gtsam.Pose3.Logmap(prev.between(cur)))
            prev = cur
        for j in [j for j in self.xi if j < k - REFRESH_AFTER - 2]:
            del self.xi[j]
        j = k - REFRESH_AFTER
        old = self.live.pop(j, [])
        if old and (j - 1) in self.xi and (REFRESH_AFTER + 2) * self.dt < self.lag:
            for idx, z, noise in old:
                self.refresh_graph.add(twist_wheel_factor(j, z, noise, self.dt, self.xi[j - 1], self.xi[j]))
                self.refresh_remove.append(idx)
                self.refreshed += 1
        for kk in [kk for kk in self.live if kk < j]:
            del self.live[kk]

    def record(self, t_ns: int, ts: float, sigma: float | None, diagnose) -> None:
        if sigma is not None and np.isfinite(sigma):
            self.sigma = float(sigma)
        self.t_ns.append(int(t_ns))
        self.values.append(self.value)
        self.sigmas.append(self.sigma)
        c = self.c
        if abs(self.value) > c["max"]:
            self.bound_hits += 1
            if self.bound_hits in (1, 10, 100, 1000):
                diagnose(ts, WARN, self.source, f"time offset estimate {self.value * 1e3:+.1f} ms is beyond "
                         f"time_offset.max {c['max'] * 1e3:.0f} ms at t={ts:.2f} s: the first-order model does not "
                         f"hold that far; check the IMU and odometry clocks ({self.bound_hits} keyframes so far)")
        elif self.settled_at is None and self.sigma < c["settle_sigma"]:
            self.settled_at = ts
            diagnose(ts, OK, self.source, f"time offset settled at t={ts:.2f} s: IMU stamps "
                     f"{self.value * 1e3:+.1f} +- {self.sigma * 1e3:.1f} ms relative to the odometry")

    def output(self, prev: gtsam.Pose3 | None, pose: gtsam.Pose3, td: float | None = None) -> gtsam.Pose3:
        """The logged pose: on the odometry's clock (output_clock = "odom") or as estimated."""
        if self.c["output_clock"] != "odom" or prev is None:
            return pose
        return shifted_pose(prev, pose, self.value if td is None else td, self.dt)

    def meta(self, final: float | None, final_sigma: float | None) -> dict:
        v = self.value if final is None else float(final)
        sg = self.sigma if final_sigma is None else float(final_sigma)
        return {"final_s": v, "sigma_s": sg, "prior_sigma_s": self.c["prior_sigma"],
                "settled_at_s": self.settled_at, "bound_hits": self.bound_hits, "shifted_factors": self.factors,
                "refreshed_factors": self.refreshed, "factor": "twist-data" if self.twist_data else "poses",
                "output_clock": self.c["output_clock"],
                "series": {"t_ns": self.t_ns, "offset_s": self.values, "sigma_s": self.sigmas}}
