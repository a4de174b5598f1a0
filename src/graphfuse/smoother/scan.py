"""The smoother's laser side: one scan per keyframe, consecutive scan matching and loop-closure search.

The ICP maths, its covariance and degeneracy test, and the candidate/verification rules are plain functions
in graphfuse.scanmatch; this module only ties them to keyframes (which scan belongs to which keyframe, the
planar estimate and world-frame covariance remembered per keyframe), and holds the two laser factor sources:
`ScanMatch` (consecutive ICP between keyframes) and `LoopClosure` (after each update: candidates, verification,
insertion, post-update check and removal). `InjectedClosures` adds given closures without verification (tests:
what a wrong closure that slipped through does). The factors themselves are built in factors.py.
"""
from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from scipy.stats import chi2

from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import OK, WARN, DiagnosticRecorder
from graphfuse.recording import Recording
from graphfuse.scanmatch.icp import IcpParams, IcpResult, between, icp, prepare
from graphfuse.scanmatch.loop import LoopParams, candidates, relative_prediction, verify
from graphfuse.scanmatch.topic import scan_points_of
from graphfuse.smoother import factors
from graphfuse.smoother.inputs import integrate_twist
from graphfuse.topics import resolve_topic
from graphfuse.transforms import TfTree, wrap_angle

INJECTED_COV3 = np.diag([0.01, 0.01, 0.005]) ** 2   # a confident-looking closure, for injected (test) ones


def icp_params(sc: dict, **over) -> IcpParams:
    return IcpParams(**{"max_correspondence": sc["max_correspondence"], "degenerate_ratio": sc["degenerate_ratio"],
                        "degenerate_sigma": sc["degenerate_sigma"], "covariance_scale": sc["covariance_scale"],
                        **over})


def loop_params(lc: dict, rate: float) -> LoopParams:
    return LoopParams(every=lc["every"], min_separation=int(round(lc["min_separation"] * rate)),
                      overlap_radius=lc["overlap_radius"], gate=lc["gate"], max_candidates=lc["max_candidates"],
                      min_fitness=lc["min_fitness"], max_rmse=lc["max_rmse"], agreement_gate=lc["agreement_gate"],
                      allow_degenerate=lc["allow_degenerate"])


class KeyframeScans:
    """Scans attached to keyframes (the scan nearest the keyframe time, if within `max_offset`), in the base
    frame; targets (KD-tree + normals) built once per keyframe and kept for loop closures."""

    def __init__(self, inputs: Recording, cfg: dict, base: str, tf: TfTree, t0: int, diag: DiagnosticRecorder):
        sc = cfg["scan"]
        try:
            self.name = resolve_topic(inputs, "scan", sc["topic"], where="smoother",
                                      option='[scan] topic = "..." in the smoother config')
        except GraphfuseError as e:
            raise GraphfuseError(f"[scan] enabled but {e}") from None
        self.topic = inputs[self.name]
        frames = sorted(set(self.topic.frame_id.tolist()))
        self.base_T_laser = tf.lookup(base, frames[0])     # raises naming the frames: never silently identity
        if abs(self.base_T_laser[2, 0]) > 1e-6 or abs(self.base_T_laser[2, 1]) > 1e-6:
            diag.add(t0, WARN, self.name, "laser is tilted relative to the base: scans projected flat")
        order = np.argsort(self.topic.stamp, kind="stable")
        self.order = order
        self.t = (self.topic.stamp[order] - t0) * 1e-9
        self.max_offset = sc["max_offset"] or 0.5 / cfg["keyframes"]["rate"]
        self.params = icp_params(sc)
        self.closure_params = icp_params(sc, max_correspondence=max(sc["max_correspondence"], 1.0),
                                         coarse_correspondence=1.5)
        self.points: dict[int, np.ndarray] = {}
        self._targets: dict = {}
        self.pose2: dict[int, np.ndarray] = {}      # planar estimate (x, y, yaw) per keyframe
        self.cov3: dict[int, np.ndarray] = {}       # world-frame (x, y, yaw) covariance at insertion
        self.match_s = 0.0
        self.n_matches = 0
        self.n_missing = 0

    def attach(self, k: int, t_kf: float) -> bool:
        i = int(np.searchsorted(self.t, t_kf))
        best = min((j for j in (i - 1, i) if 0 <= j < self.t.size), key=lambda j: abs(self.t[j] - t_kf),
                   default=None)
        if best is None or abs(self.t[best] - t_kf) > self.max_offset:
            self.n_missing += 1
            return False
        pts = scan_points_of(self.topic, int(self.order[best]), self.base_T_laser)
        if len(pts) < self.params.min_points:
            self.n_missing += 1
            return False
        self.points[k] = pts
        return True

    def target(self, k: int):
        if k not in self._targets:
            self._targets[k] = prepare(self.points[k], self.params)
        return self._targets[k]

    def match(self, i: int, k: int, guess: np.ndarray, params: IcpParams | None = None) -> IcpResult:
        t = time.perf_counter()
        res = icp(self.points[k], self.target(i), guess, params or self.params)
        self.match_s += time.perf_counter() - t
        self.n_matches += 1
        return res

    def forget_before(self, k0: int) -> None:
        """A new segment (after a reset) starts at k0: older keyframes are not in the graph any more."""
        for d in (self.points, self._targets, self.pose2, self.cov3):
            for j in [j for j in d if j < k0]:
                del d[j]

    def remember(self, k: int, pose2: np.ndarray, pose_cov_world: np.ndarray) -> None:
        """Keep keyframe k's planar estimate (x, y, yaw) and world-frame covariance (6x6, x y z roll pitch
        yaw) as (x, y, yaw) for the candidate gate."""
        idx = [0, 1, 5]
        self.pose2[k] = np.asarray(pose2, float)
        self.cov3[k] = np.asarray(pose_cov_world)[np.ix_(idx, idx)]

    def closure_search(self, k: int, lp: LoopParams):
        """Candidates for keyframe k verified by ICP: [(j, result, accepted, reason, chi2, predicted)], in
        candidate order; stops at the first accepted one (one closure per search bounds the cost)."""
        old = [j for j in self.points if j <= k - lp.min_separation and j in self.pose2]
        if k not in self.pose2 or not old or not np.all(np.isfinite(self.cov3[k])):
            return []
        poses = np.array([self.pose2[j] for j in old])
        covs = np.array([self.cov3[j] for j in old])
        out = []
        for idx, _d2 in candidates(self.pose2[k], self.cov3[k], poses, covs, lp):
            j = old[idx]
            pred, S = relative_prediction(self.pose2[j], self.cov3[j], self.pose2[k], self.cov3[k])
            res = self.match(j, k, pred, self.closure_params)
            ok, why, m2 = verify(res, pred, S, lp)
            out.append((j, res, ok, why, m2, pred))
            if ok:
                break
        return out


class DegeneracyReport:
    """One diagnostic when scan matching turns degenerate and one when it recovers (with the count), rather
    than one per keyframe."""

    def __init__(self, source: str):
        self.source = source
        self.run = 0
        self.total = 0

    def step(self, s, res: IcpResult, i: int, k: int, sigma: float) -> None:
        if res.degenerate:
            self.total += 1
            if self.run == 0:
                s.diagnostics.add(s.b, WARN, self.source,
                         f"degenerate scan match X({i})->X({k}): {res.describe_degeneracy()} unobservable "
                         f"(Hessian eigenvalue ratio {res.eigenvalues[0] / res.eigenvalues[-1]:.1e}); "
                         f"covariance inflated to sigma {sigma:g} along it")
            self.run += 1
        elif self.run:
            s.diagnostics.add(s.b, OK, self.source, f"scan matching well conditioned again at X({k}) after "
                                                        f"{self.run} degenerate matches")
            self.run = 0


MAX_MATCH_SPAN_S = 0.5     # s: a longer laser gap restarts the chain (the wheel guess is too far for ICP)


class ScanMatch:
    """Scan-match BetweenFactorPose3(X(k-N), X(k)) from 2D ICP every N keyframes, started from the step's guess.
    Innovation: the ICP increment minus the wheel increment over the same interval, S = both covariances."""

    def __init__(self, scans: KeyframeScans, cfg: dict, wheel, smoother):
        self.scans, self.cfg, self.sc, self.wheel, self.sm = scans, cfg, cfg["scan"], wheel, smoother
        self.degeneracy = DegeneracyReport(scans.name)
        self.stats = {"factors": 0, "failed": 0, "degenerate": 0}
        self.anchor = 0                      # the keyframe the next match starts from (0 is attached first)
        self.max_span = int(round(MAX_MATCH_SPAN_S * cfg["keyframes"]["rate"]))

    def step(self, s) -> None:
        sc, scans, k, n = self.sc, self.scans, s.k, self.sc["every"]
        # Match against the last keyframe that holds a scan, at least `every` keyframes back: a laser slower than
        # the keyframes (5 Hz against 10 Hz) leaves keyframes without a scan in between.
        if not scans.attach(k, s.b):
            return
        i = self.anchor
        if i is None or i not in scans.points or k - i > max(n, self.max_span):
            self.anchor = k
            return
        if k - i < n:
            return
        self.anchor = k
        res = scans.match(i, k, between(scans.pose2[i], planar(s.guess())))
        if not (np.all(np.isfinite(res.cov)) and res.fitness >= sc["min_fitness"]):
            self.stats["failed"] += 1
            if self.stats["failed"] in (1, 10, 100, 1000):
                s.diagnostics.add(s.b, WARN, scans.name, f"scan match X({i})->X({k}) not used (fitness "
                                      f"{res.fitness:.2f}, {res.n_inliers} inliers); {self.stats['failed']} so far")
            return
        # a degenerate (corridor) match: tight yaw floor plus a term for ICP's turn bias (config.py)
        if self.sm.health is not None:      # the scan's yaw rate, a third witness of the yaw-rate sign test
            self.sm.health.scan_rows(self.sm.stamp_ns(s.b - 0.5 * (k - i) * s.dt), res.pose[2] / ((k - i) * s.dt))
            if scans.name in s.quarantined:
                return
        yaw_floor, per_rad = ((sc["degenerate_min_sigma_yaw"], sc["degenerate_sigma_yaw_per_rad"])
                              if res.degenerate else (sc["min_sigma_yaw"], 0.0))
        cov6 = factors.scan_covariance6(res.pose, res.cov, sc["min_sigma_xy"], yaw_floor, per_rad)
        s.graph.add(factors.scan_factor(i, k, res.pose, cov6))
        self.stats["factors"] += 1
        if not self.sm.backend.online and not res.degenerate:
            # batch starts from the initial values: chain the (tighter) scan increments, not dead reckoning
            s.pose_guess = self.sm.backend.pose(i).compose(factors.planar_pose3(res.pose))
        self.stats["degenerate"] += int(res.degenerate)
        self.degeneracy.step(s, res, i, k, sc["degenerate_sigma"])
        if self.wheel is not None and self.sm.backend.online:
            wd, wP, wcov = integrate_twist(self.wheel, s.b - n * s.dt, s.b, self.cfg["wheel"]["timeout"])
            if wcov >= 0.9 * n * s.dt:
                e = res.pose - wd
                e[2] = wrap_angle(e[2])
                S = res.cov + wP + np.diag([sc["min_sigma_xy"] ** 2] * 2
                                           + [yaw_floor ** 2 + (per_rad * res.pose[2]) ** 2])
                s.innovations.append((scans.name, ("x", "y", "yaw"), e, S, True))


class LoopClosure:
    """After each update, every `every` keyframes: past keyframes inside a Mahalanobis gate of the current
    estimate, verified by ICP, become a Cauchy-robust BetweenFactorPose3(X(j), X(k)) (yaw, x, y) plus a
    Gaussian same-floor factor (relative roll, pitch, z); after the update a closure whose residual still fails
    a chi-square test is removed (the backend must be able to remove factors)."""

    def __init__(self, scans: KeyframeScans, cfg: dict, smoother):
        self.scans, self.lc, self.sm = scans, cfg["loop_closure"], smoother
        self.lp = loop_params(self.lc, cfg["keyframes"]["rate"])
        self.min_gap = int(round(self.lc["min_interval"] * cfg["keyframes"]["rate"]))
        self.last_k = -10 ** 9
        self.closures: list[dict] = []
        self.update_s: list[float] = []     # per accepted closure: update + refinements + check (timing only)

    def after_update(self, k: int, t_kf: float) -> None:
        scans = self.scans
        if not (k in scans.points and k % self.lp.every == 0 and k - self.last_k >= self.min_gap):
            return
        for j, res, ok, why, _m2, _pred in scans.closure_search(k, self.lp):
            if ok:
                if self.add(j, k, t_kf, res.pose, res.cov, "verified", why):
                    self.last_k = k
            else:
                self.sm.diagnose(t_kf, OK, scans.name, f"loop closure candidate X({j})-X({k}) rejected: {why}")
                self.closures.append({"t": self.sm.stamp_ns(t_kf), "j": j, "k": k, "kind": "verified",
                                      "accepted": False, "removed": False, "reason": why})

    def add(self, j, k, t_kf, rel, cov3, kind, why) -> bool:
        """One loop closure: inserted and refined; then the scan part is checked against its own covariance and
        removed if it still disagrees (a wrong closure the kernel only down-weighted)."""
        sm, lc, backend = self.sm, self.lc, self.sm.backend
        t_up = time.perf_counter()
        before = sm.planar_trajectory(k + 1) if lc["record_trajectories"] else None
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
            sm.diagnose(t_kf, WARN, self.scans.name,
                        f"loop closure X({j})-X({k}) ({kind}) removed after the update: residual chi2 {c2:.1f} > "
                        f"{gate:.1f} (the Cauchy kernel down-weighted it; removed from iSAM2)")
        else:
            sm.diagnose(t_kf, OK, self.scans.name, f"loop closure accepted X({j})-X({k}) ({kind}): {why}; "
                                                   f"residual chi2 after the update {c2:.1f}")
        sm.reload_newest(k)
        traj = sm.planar_trajectory(k + 1)
        for i in self.scans.pose2:             # old keyframes moved: the next gate uses where they are now
            self.scans.pose2[i] = traj[i - backend.k0]
        entry = {"t": sm.stamp_ns(t_kf), "j": j, "k": k, "kind": kind, "accepted": True, "removed": bool(removed),
                 "chi2_after": c2, "reason": why}
        self.update_s.append(time.perf_counter() - t_up)
        if before is not None:
            ts = [sm.stamp_ns(sm.keyframe_time(i)) for i in range(backend.k0, k + 1)]
            entry["before"] = [[t, *p] for t, p in zip(ts, before.tolist())]
            entry["after"] = [[t, *p] for t, p in zip(ts, traj.tolist())]
        self.closures.append(entry)
        return not removed


class InjectedClosures:
    """Closures given by the caller, inserted as if verification had passed (tests: a wrong closure that slipped
    through must be down-weighted and removed). `closures`: [(j, k, (x, y, yaw)), ...]."""

    def __init__(self, closures, loop: LoopClosure):
        self.by_k: dict[int, list] = {}
        for j, k, rel in closures:
            self.by_k.setdefault(int(k), []).append((int(j), np.asarray(rel, float)))
        self.loop = loop

    def after_update(self, k: int, t_kf: float) -> None:
        for j, rel in self.by_k.get(k, []):
            self.loop.add(j, k, t_kf, rel, INJECTED_COV3, "injected", "injected by the caller, verification bypassed")


def planar(pose) -> np.ndarray:
    """(x, y, yaw) of a gtsam.Pose3."""
    t = np.asarray(pose.translation())
    return np.array([t[0], t[1], pose.rotation().yaw()])


__all__ = ["KeyframeScans", "DegeneracyReport", "ScanMatch", "LoopClosure", "InjectedClosures", "icp_params",
           "loop_params", "planar", "between"]
