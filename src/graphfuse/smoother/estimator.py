"""The rover smoother: one keyframe at a time, factors from wheels and IMU, solved by iSAM2, a fixed-lag
smoother or (offline) batch Levenberg-Marquardt.

Online estimate = the newest keyframe right after its update (causal: it uses only data stamped up to the
keyframe). Smoothed estimate = every keyframe in the final solution (iSAM2, batch) or each keyframe as it
leaves the fixed-lag window. Marginals are converted from GTSAM's body tangent space to the EstimateLog's
world frame (graphfuse.transforms.body_to_world_pose_covariance).

The graph's innovation: each new wheel factor's residual at insertion, evaluated at the IMU prediction of
the new keyframe, with S = the wheel factor's covariance + the preintegration covariance (yaw, x, y): the
previous keyframe's own uncertainty cancels to first order in a relative measurement; the bias uncertainty
over one keyframe interval is neglected.

With `[scan] enabled` (estimator `smoother-scan`): a scan-match BetweenFactorPose3(X(k-N), X(k)) from 2D ICP
(graphfuse.scanmatch) every N keyframes; its innovation is the ICP increment minus the wheel increment over
the same interval, S = both covariances. A degenerate scan (corridor) keeps its inflated covariance along the
unobservable direction and a diagnostic says so. With `[loop_closure] enabled` (iSAM2 only): every `every`
keyframes, past keyframes inside a Mahalanobis gate of the current estimate are verified by ICP (fitness,
RMSE, agreement with the prediction); an accepted one becomes a Cauchy-robust BetweenFactorPose3(X(j), X(k))
(yaw, x, y) plus a Gaussian same-floor factor (relative roll, pitch, z); after the update a closure whose
residual still fails a chi-square test is removed (iSAM2 removeFactorIndices). Every accepted, rejected and
removed closure is a diagnostic.
"""
from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X
from scipy.stats import chi2

from graphfuse.estimate_log import (OK, WARN, DiagnosticRecorder, EstimateLog, InnovationRecorder,
                                    StateTable)
from graphfuse.recording import Recording
from graphfuse.smoother import factors
from graphfuse.smoother.config import load_smoother_config
from graphfuse.smoother.inputs import (detect_topics, imu_samples, imu_stream, integrate_twist,
                                       wheel_stream)
from graphfuse.smoother.scan import DegeneracyReport, KeyframeScans, between, loop_params, planar
from graphfuse.transforms import body_to_world_pose_covariance, matrix_to_rpy, parse_static_tf

COVERED = 0.9   # fraction of a keyframe interval a sensor must cover for its factor to be added
INJECTED_COV3 = np.diag([0.01, 0.01, 0.005]) ** 2   # a confident-looking closure, for injected (test) ones


class Isam2Backend:
    """iSAM2 with QR. `gtsam_s` accumulates the time spent inside gtsam (update, estimate, marginals) and
    `update_s` each keyframe's update + estimate latency, for the benchmark's glue-vs-solver ratio."""

    def __init__(self, cfg):
        self.isam = gtsam.ISAM2(self._params(cfg))
        self.gtsam_s = 0.0
        self.update_s: list[float] = []

    @staticmethod
    def _params(cfg):
        s = cfg["solver"]
        p = gtsam.ISAM2Params()
        p.setFactorization("QR")            # Cholesky refuses the weakly excited bias directions (notes)
        p.setRelinearizeThreshold(s["relinearize_threshold"])
        p.relinearizeSkip = s["relinearize_skip"]
        return p

    def _timed(self, fn, *args):
        t = time.perf_counter()
        out = fn(*args)
        self.gtsam_s += time.perf_counter() - t
        return out

    def update(self, graph, values, stamps, remove=()):
        t = time.perf_counter()
        res = self._timed(self.isam.update, graph, values, list(remove))
        self.update_s.append(time.perf_counter() - t)
        return list(res.getNewFactorsIndices())

    def refine(self, n):
        """Extra iterations after a large correction (a loop closure), relinearizing what moved."""
        for _ in range(n):
            self._timed(self.isam.update, gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, None, None, True)

    def planar_trajectory(self, n):
        est = self._timed(self.isam.calculateEstimate)
        return np.array([planar(est.atPose3(X(k))) for k in range(n)])

    def pose(self, k):
        return self._timed(self.isam.calculateEstimatePose3, X(k))

    def velocity(self, k):
        return self._timed(self.isam.calculateEstimateVector, V(k))

    def bias(self, k):
        return self._timed(self.isam.calculateEstimateConstantBias, B(k))

    def marginal(self, key):
        return self._timed(self.isam.marginalCovariance, key)

    def smoothed(self, n):
        est = self._timed(self.isam.calculateEstimate)
        return [(est.atPose3(X(k)), est.atVector(V(k)), est.atConstantBias(B(k)),
                 self.marginal(X(k)), self.marginal(B(k))) for k in range(n)]


class FixedLagBackend(Isam2Backend):
    def __init__(self, cfg):
        self.isam = gtsam.IncrementalFixedLagSmoother(cfg["solver"]["lag"], self._params(cfg))
        self.lag = cfg["solver"]["lag"]
        self.dt = 1.0 / cfg["keyframes"]["rate"]
        self.gtsam_s = 0.0
        self.update_s: list[float] = []
        self.stamps: dict[int, float] = {}
        self.leaving: dict[int, tuple] = {}
        self.next_out = 0

    def update(self, graph, values, stamps, remove=()):
        t = time.perf_counter()
        self._timed(self.isam.update, graph, values, stamps, list(remove))
        self.update_s.append(time.perf_counter() - t)
        # One estimate of the whole (bounded) window per update: the typed single-key getters of the
        # fixed-lag smoother recompute it on every call.
        self.est = self._timed(self.isam.calculateEstimate)
        for key, ts in stamps.items():
            if gtsam.Symbol(key).chr() == ord("x"):
                self.stamps[gtsam.Symbol(key).index()] = ts
        # Record each keyframe just before an update marginalises it (keys older than about newest - lag go;
        # one keyframe of margin because the boundary is inclusive): its fixed-lag smoothed estimate.
        newest = max(self.stamps.values())
        while self.next_out in self.stamps and self.stamps[self.next_out] < newest + 2 * self.dt - self.lag:
            k = self.next_out
            self.leaving[k] = (self.pose(k), self.velocity(k), self.bias(k), self.marginal(X(k)), self.marginal(B(k)))
            del self.stamps[k]
            self.next_out += 1
        return []

    def pose(self, k):
        return self.est.atPose3(X(k))

    def velocity(self, k):
        return self.est.atVector(V(k))

    def bias(self, k):
        return self.est.atConstantBias(B(k))

    def smoothed(self, n):
        out = [self.leaving[k] for k in range(min(self.next_out, n))]
        for k in range(self.next_out, n):
            out.append((self.pose(k), self.velocity(k), self.bias(k), self.marginal(X(k)), self.marginal(B(k))))
        return out


class BatchBackend:
    """Offline reference: collect everything, solve once with Levenberg-Marquardt."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.gtsam_s = 0.0
        self.update_s: list[float] = []

    def update(self, graph, values, stamps, remove=()):
        first = self.graph.size()
        self.graph.push_back(graph)
        self.values.insert(values)
        return list(range(first, self.graph.size()))

    # While collecting, the "estimate" is the initial guess (dead reckoning); batch has no online estimate.
    def pose(self, k):
        return self.values.atPose3(X(k))

    def velocity(self, k):
        return self.values.atVector(V(k))

    def bias(self, k):
        return self.values.atConstantBias(B(k))

    def marginal(self, key):
        return None

    def smoothed(self, n):
        t = time.perf_counter()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        params.setLinearSolverType("MULTIFRONTAL_QR")   # Cholesky meets the same weak bias directions as iSAM2
        result = gtsam.LevenbergMarquardtOptimizer(self.graph, self.values, params).optimize()
        # gtsam.Marginals factorizes with Cholesky, which refuses the weak bias directions on long runs:
        # eliminate the graph once at the batch solution in a QR iSAM2 and read the marginals from it.
        marg = gtsam.ISAM2(Isam2Backend._params(self.cfg))
        marg.update(self.graph, result)
        out = [(result.atPose3(X(k)), result.atVector(V(k)), result.atConstantBias(B(k)),
                marg.marginalCovariance(X(k)), marg.marginalCovariance(B(k))) for k in range(n)]
        self.gtsam_s += time.perf_counter() - t
        return out


BACKENDS = {"isam2": Isam2Backend, "fixed_lag": FixedLagBackend, "batch": BatchBackend}


def _latency_summary(update_s: list[float]) -> dict:
    """Per-keyframe update latency: median, p99, max, and the medians of the first and last 10% (flatness)."""
    if not update_s:
        return {}
    a = np.asarray(update_s) * 1e3
    tenth = max(1, a.size // 10)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "first_10pct_median": float(np.median(a[:tenth])), "last_10pct_median": float(np.median(a[-tenth:])),
            "n": int(a.size)}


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


def run_smoother(inputs: Recording, cfg: dict, name: str = "smoother") -> EstimateLog:
    wall0 = time.perf_counter()
    diag = []
    tf = inputs.static_tf()
    for text in cfg.get("_static_tf", []):
        parent, child, T = parse_static_tf(text)
        tf.add(parent, child, T)
    odom_name, imu_name, notes = detect_topics(inputs, cfg["topics"]["odom"], cfg["topics"]["imu"])
    firsts = [int(inputs[n].stamp.min()) for n in (odom_name, imu_name) if n and len(inputs[n])]
    t0 = min(firsts)
    wheel = wheel_stream(inputs, odom_name, cfg["wheel"], t0, diag) if odom_name else None
    base = wheel.child if wheel else "base_link"
    imu = imu_stream(inputs, imu_name, cfg["imu"], base, tf, t0, diag) if imu_name else None
    streams = [s for s in (wheel, imu) if s is not None and s.t.size]
    t_start = max(s.t[0] for s in streams)
    t_end = max(s.t[-1] for s in streams)
    dt = 1.0 / cfg["keyframes"]["rate"]
    n_kf = int(np.floor((t_end - t_start) / dt + 1e-9)) + 1
    params = factors.imu_params(imu, cfg) if imu else None
    backend = BACKENDS[cfg["solver"]["kind"]](cfg)
    states, innov, dlog = StateCollector(), InnovationRecorder(), DiagnosticRecorder()
    for t_ns, level, src, msg in diag:
        dlog.add(t_ns, level, src, msg)
    for n in notes:
        dlog.add(t0, OK, name, n)
    stamp_ns = lambda ts: t0 + int(round(ts * 1e9))  # noqa: E731
    R_bi = imu.body_T_imu[:3, :3] if imu else np.eye(3)
    sc, lc = cfg["scan"], cfg["loop_closure"]
    scan_diag = []
    scans = KeyframeScans(inputs, cfg, base, tf, t0, scan_diag) if sc["enabled"] else None
    for t_ns, level, src, msg in scan_diag:
        dlog.add(t_ns, level, src, msg)
    lc_on = scans is not None and lc["enabled"]
    if lc_on and cfg["solver"]["kind"] != "isam2":
        dlog.add(t0, WARN, name, f"loop closures need iSAM2 (solver {cfg['solver']['kind']} marginalises old "
                                 f"keyframes or has no online marginals): loop closure off")
        lc_on = False
    lp = loop_params(lc, cfg["keyframes"]["rate"])
    injected: dict[int, list] = {}
    for j, k, rel in cfg.get("_injected_closures", []):      # tests: wrong closures that skip verification
        injected.setdefault(int(k), []).append((int(j), np.asarray(rel, float)))
    degeneracy = DegeneracyReport(scans.name) if scans else None
    closures: list[dict] = []
    scan_stats = {"factors": 0, "failed": 0, "degenerate": 0}
    last_closure_k = -10 ** 9
    min_gap = int(round(lc["min_interval"] * cfg["keyframes"]["rate"]))

    def omega_body(t_kf, bias):
        if imu is not None:
            i = max(np.searchsorted(imu.t, t_kf, side="right") - 1, 0)
            return R_bi @ (imu.gyro[i] - np.asarray(bias.gyroscope()))
        if wheel is not None:
            j = min(np.searchsorted(wheel.t, t_kf), wheel.t.size - 1)
            return np.array([0.0, 0.0, wheel.twist[j, 2]])
        return np.zeros(3)

    # Keyframe 0: priors. The initial velocity comes from the wheels when they are there.
    v0 = np.zeros(3)
    if wheel is not None:
        j = min(np.searchsorted(wheel.t, t_start), wheel.t.size - 1)
        v0 = np.array([wheel.twist[j, 0], wheel.twist[j, 1], 0.0])
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3())
    values.insert(V(0), v0)
    values.insert(B(0), gtsam.imuBias.ConstantBias())
    backend.update(factors.priors(cfg, v0), values, {X(0): t_start, V(0): t_start, B(0): t_start})
    nav_prev = gtsam.NavState(backend.pose(0), backend.velocity(0))
    bias_prev = backend.bias(0)
    every = cfg["solver"]["marginals_every"]
    last_cov = (None, None)
    cov_v = np.zeros((3, 3))          # world-frame velocity marginal of the newest keyframe

    def log_online(k, t_kf):
        nonlocal last_cov, cov_v
        if k % every == 0 or k == n_kf - 1:
            last_cov = (backend.marginal(X(k)), backend.marginal(B(k)))
            mv = backend.marginal(V(k))
            cov_v = np.zeros((3, 3)) if mv is None else np.asarray(mv)
        states.add(stamp_ns(t_kf), nav_prev.pose(), nav_prev.velocity(), bias_prev, *last_cov,
                   omega_body(t_kf, bias_prev))
        if scans is not None:          # the candidate gate needs each keyframe's estimate and world covariance
            R = nav_prev.pose().rotation().matrix()
            cw = np.full((6, 6), np.nan) if last_cov[0] is None else \
                body_to_world_pose_covariance(R, matrix_to_rpy(R), np.asarray(last_cov[0]))
            scans.remember(k, planar(nav_prev.pose()), cw)

    def add_closure(j, k, t_kf, rel, cov3, kind, why):
        """One loop closure: Cauchy-robust (yaw, x, y) factor + Gaussian same-floor factor, inserted and
        refined; then the scan part is checked against its own covariance and removed from iSAM2 if it still
        disagrees (a wrong closure the kernel only down-weighted)."""
        nonlocal nav_prev, bias_prev
        t_up = time.perf_counter()
        before = backend.planar_trajectory(k + 1) if lc["record_trajectories"] else None
        cov6 = factors.scan_covariance6(rel, cov3, lc["min_sigma_xy"], lc["min_sigma_yaw"])
        f = factors.closure_factor(j, k, rel, cov6, lc["cauchy_k"])
        g = gtsam.NonlinearFactorGraph()
        g.add(f)
        g.add(factors.same_floor_factor(j, k, lc["same_floor_roll_pitch_sigma"], lc["same_floor_z_sigma"]))
        idx = backend.update(g, gtsam.Values(), {})[:1]     # only the scan part can be a wrong association
        backend.refine(lc["extra_iterations"])
        probe = gtsam.Values()
        probe.insert(X(j), backend.pose(j))
        probe.insert(X(k), backend.pose(k))
        e = np.asarray(f.unwhitenedError(probe))[[2, 3, 4]]
        c2 = float(e @ np.linalg.solve(cov6[2:5, 2:5], e))
        gate = chi2.ppf(lc["post_gate"], 3)
        removed = c2 > gate
        if removed:
            backend.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), {}, remove=idx)
            backend.refine(lc["extra_iterations"])
            dlog.add(stamp_ns(t_kf), WARN, scans.name,
                     f"loop closure X({j})-X({k}) ({kind}) removed after the update: residual chi2 {c2:.1f} > "
                     f"{gate:.1f} (the Cauchy kernel down-weighted it; removed from iSAM2)")
        else:
            dlog.add(stamp_ns(t_kf), OK, scans.name, f"loop closure accepted X({j})-X({k}) ({kind}): {why}; "
                                                    f"residual chi2 after the update {c2:.1f}")
        nav_prev = gtsam.NavState(backend.pose(k), backend.velocity(k))
        bias_prev = backend.bias(k)
        traj = backend.planar_trajectory(k + 1)
        for i in scans.pose2:                  # old keyframes moved: the next gate uses where they are now
            scans.pose2[i] = traj[i]
        entry = {"t": stamp_ns(t_kf), "j": j, "k": k, "kind": kind, "accepted": True, "removed": bool(removed),
                 "chi2_after": c2, "reason": why, "update_s": time.perf_counter() - t_up}
        if before is not None:
            ts = [stamp_ns(t_start + i * dt) for i in range(k + 1)]
            entry["before"] = [[t, *p] for t, p in zip(ts, before.tolist())]
            entry["after"] = [[t, *p] for t, p in zip(ts, traj.tolist())]
        closures.append(entry)
        return not removed

    if scans is not None:
        scans.attach(0, t_start)
    log_online(0, t_start)
    imu_was, wheel_was = imu is not None, wheel is not None
    gap_start = {"imu": None, "wheel": None}
    for k in range(1, n_kf):
        a, b = t_start + (k - 1) * dt, t_start + k * dt
        graph = gtsam.NonlinearFactorGraph()
        pred, pim = None, None
        samples, imu_cov = imu_samples(imu, a, b, cfg["imu"]["timeout"]) if imu else ([], 0.0)
        imu_ok = imu_cov >= COVERED * dt
        if imu_ok:
            pim = gtsam.PreintegratedCombinedMeasurements(params, bias_prev)
            for gyro, acc, h in samples:
                pim.integrateMeasurement(acc, gyro, h)
            graph.add(factors.imu_factor(k, pim))
            pred = pim.predict(nav_prev, bias_prev)
        else:
            for f in factors.imu_missing_factors(k, dt, cfg):
                graph.add(f)
        if wheel is not None:
            delta, P, wheel_cov = integrate_twist(wheel, a, b, cfg["wheel"]["timeout"])
        else:
            delta, P, wheel_cov = None, None, 0.0
        wheel_ok = wheel_cov >= COVERED * dt
        if wheel_ok:
            cov6 = factors.wheel_covariance6(delta, P, cfg)
            wf = factors.wheel_factor(k, delta, cov6, cfg)
            graph.add(wf)
            guess = pred.pose() if pred is not None else nav_prev.pose().compose(wf.measured())
            if pred is not None and cfg["solver"]["kind"] != "batch":   # batch has no insertion-time estimate
                probe = gtsam.Values()
                probe.insert(X(k - 1), nav_prev.pose())
                probe.insert(X(k), pred.pose())
                e = np.asarray(wf.unwhitenedError(probe))[[2, 3, 4]]
                # S: wheel noise + preintegration noise + the previous velocity's uncertainty over dt (body xy)
                R_prev = nav_prev.pose().rotation().matrix()
                S = cov6[2:5, 2:5] + np.asarray(pim.preintMeasCov())[np.ix_([2, 3, 4], [2, 3, 4])]
                S[1:, 1:] += dt * dt * (R_prev.T @ cov_v @ R_prev)[:2, :2]
                innov.add(stamp_ns(b), odom_name, ("yaw", "x", "y"), e, S, True)
        else:
            graph.add(factors.planar_only_factor(k, cfg))
            guess = pred.pose() if pred is not None else nav_prev.pose()
        if pred is not None:
            v_guess = pred.velocity()
        elif wheel_ok:
            v_guess = guess.rotation().matrix() @ np.array([delta[0] / dt, delta[1] / dt, 0.0])
        else:
            v_guess = nav_prev.velocity()
        n_every = sc["every"]
        if scans is not None and scans.attach(k, b) and k % n_every == 0 and (k - n_every) in scans.points:
            i = k - n_every
            res = scans.match(i, k, between(scans.pose2[i], planar(guess)))
            if np.all(np.isfinite(res.cov)) and res.fitness >= sc["min_fitness"]:
                cov6_s = factors.scan_covariance6(res.pose, res.cov, sc["min_sigma_xy"], sc["min_sigma_yaw"])
                graph.add(factors.scan_factor(i, k, res.pose, cov6_s))
                scan_stats["factors"] += 1
                if not res.degenerate and cfg["solver"]["kind"] == "batch":
                    # batch starts from the initial values: chain the (tighter) scan increments, not dead reckoning
                    guess = backend.pose(i).compose(factors.planar_pose3(res.pose))
                scan_stats["degenerate"] += int(res.degenerate)
                degeneracy.step(dlog, stamp_ns(b), res, i, k, sc["degenerate_sigma"])
                if wheel is not None and cfg["solver"]["kind"] != "batch":
                    # innovation: the ICP increment minus the wheel increment over the same interval
                    wd, wP, wcov = integrate_twist(wheel, b - n_every * dt, b, cfg["wheel"]["timeout"])
                    if wcov >= COVERED * n_every * dt:
                        e = res.pose - wd
                        e[2] = np.arctan2(np.sin(e[2]), np.cos(e[2]))
                        S = res.cov + wP + np.diag([sc["min_sigma_xy"] ** 2] * 2 + [sc["min_sigma_yaw"] ** 2])
                        innov.add(stamp_ns(b), scans.name, ("x", "y", "yaw"), e, S, True)
            else:
                scan_stats["failed"] += 1
                if scan_stats["failed"] in (1, 10, 100, 1000):
                    dlog.add(stamp_ns(b), WARN, scans.name, f"scan match X({i})->X({k}) not used (fitness "
                             f"{res.fitness:.2f}, {res.n_inliers} inliers); {scan_stats['failed']} so far")
        for sensor, ok, was in (("imu", imu_ok, imu_was), ("wheel", wheel_ok, wheel_was)):
            topic = imu_name if sensor == "imu" else odom_name
            if topic is None:
                continue
            if was and not ok:
                gap_start[sensor] = a
                other = "wheel factors alone" if sensor == "imu" else "IMU factors alone"
                dlog.add(stamp_ns(a), WARN, topic, f"{sensor} data missing from t={a:.2f} s: {other}")
            elif ok and not was and gap_start[sensor] is not None:
                dlog.add(stamp_ns(b), OK, topic, f"{sensor} data back after {b - gap_start[sensor]:.2f} s"
                         + (": bias re-estimated from here" if sensor == "imu" else ""))
        imu_was, wheel_was = imu_ok, wheel_ok
        values = gtsam.Values()
        values.insert(X(k), guess)
        values.insert(V(k), np.asarray(v_guess))
        values.insert(B(k), bias_prev)
        backend.update(graph, values, {X(k): b, V(k): b, B(k): b})
        nav_prev = gtsam.NavState(backend.pose(k), backend.velocity(k))
        bias_prev = backend.bias(k)
        log_online(k, b)
        # loop closures: bounded to one search every `every` keyframes, one closure per `min_interval`
        if lc_on and k in scans.points and k % lp.every == 0 and k - last_closure_k >= min_gap:
            for j, res, ok, why, m2, pred in scans.closure_search(k, lp):
                if ok:
                    if add_closure(j, k, b, res.pose, res.cov, "verified", why):
                        last_closure_k = k
                else:
                    dlog.add(stamp_ns(b), OK, scans.name, f"loop closure candidate X({j})-X({k}) rejected: {why}")
                    closures.append({"t": stamp_ns(b), "j": j, "k": k, "kind": "verified", "accepted": False,
                                     "removed": False, "reason": why})
        if lc_on:
            for j, rel in injected.get(k, []):
                add_closure(j, k, b, rel, INJECTED_COV3, "injected", "injected by the caller, verification bypassed")
    smoothed = StateCollector()
    for k, (pose, vel, bias, cx, cb) in enumerate(backend.smoothed(n_kf)):
        t_kf = t_start + k * dt
        smoothed.add(stamp_ns(t_kf), pose, vel, bias, cx, cb, omega_body(t_kf, bias))
    smoothed_table = smoothed.build()
    online = states.build() if cfg["solver"]["kind"] != "batch" else smoothed_table
    meta = {"solver": cfg["solver"]["kind"], "keyframes": n_kf, "odom_topic": odom_name, "imu_topic": imu_name,
            "wall_s": time.perf_counter() - wall0, "gtsam_s": backend.gtsam_s, "update_s": float(sum(backend.update_s)),
            "config": cfg.get("_path"),
            "update_latency_ms": _latency_summary(backend.update_s),
            "imu_noise_density": [imu.gyro_density, imu.acc_density] if imu else None,
            "online_is_causal": cfg["solver"]["kind"] != "batch", "notes": notes}
    if scans is not None:
        meta["scan"] = {**scan_stats, "topic": scans.name, "matches": scans.n_matches, "match_s": scans.match_s,
                        "keyframes_without_scan": scans.n_missing, "extra_iterations": lc["extra_iterations"]}
        meta["closures"] = closures
    return EstimateLog(name, wheel.frame if wheel else "odom", base, online, innov.build(), dlog.build(),
                       smoothed_table, meta)


class SmootherEstimator:
    """Registry entry: `load_config(path, static_tf=(), **dotted_overrides)` then `run(inputs, config)`."""

    def __init__(self, name: str, solver: str, defaults: dict | None = None):
        self.name, self.solver, self.defaults = name, solver, dict(defaults or {})

    def load_config(self, path: str | None = None, static_tf=(), **options):
        options.setdefault("solver.kind", self.solver)
        for key, value in self.defaults.items():       # e.g. smoother-scan: scan + loop closure on
            options.setdefault(key, value)
        cfg = load_smoother_config(path, **options)
        cfg["_static_tf"] = list(static_tf)
        return cfg

    def run(self, inputs: Recording, config) -> EstimateLog:
        return run_smoother(inputs, config, self.name)
