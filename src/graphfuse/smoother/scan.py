"""The smoother's laser side: one scan per keyframe, consecutive scan matching and loop-closure search.

The ICP maths, its covariance and degeneracy test, and the candidate/verification rules are plain functions
in graphfuse.scanmatch; this module only ties them to keyframes (which scan belongs to which keyframe, the
planar estimate and world-frame covariance remembered per keyframe). The factors themselves are built in
estimator.py, in plain sight.
"""
from __future__ import annotations

import time

import numpy as np

from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import OK, WARN
from graphfuse.recording import Recording
from graphfuse.scanmatch.icp import IcpParams, IcpResult, between, icp, prepare
from graphfuse.scanmatch.loop import LoopParams, candidates, relative_prediction, verify
from graphfuse.scanmatch.topic import scan_points_of, scan_topic_name
from graphfuse.transforms import TfTree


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

    def __init__(self, inputs: Recording, cfg: dict, base: str, tf: TfTree, t0: int, diag: list):
        sc = cfg["scan"]
        try:
            self.name = scan_topic_name(inputs, sc["topic"])
        except GraphfuseError as e:
            raise GraphfuseError(f"[scan] enabled but {e}") from None
        self.topic = inputs[self.name]
        frames = sorted(set(self.topic.frame_id.tolist()))
        self.base_T_laser = tf.lookup(base, frames[0])     # raises naming the frames: never silently identity
        if abs(self.base_T_laser[2, 0]) > 1e-6 or abs(self.base_T_laser[2, 1]) > 1e-6:
            diag.append((t0, WARN, self.name, "laser is tilted relative to the base: scans projected flat"))
        order = np.argsort(self.topic.stamp, kind="stable")
        self.order = order
        self.t = (self.topic.stamp[order] - t0) * 1e-9
        self.max_offset = sc["max_offset"]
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

    def step(self, dlog, t_ns: int, res: IcpResult, i: int, k: int, sigma: float) -> None:
        if res.degenerate:
            self.total += 1
            if self.run == 0:
                dlog.add(t_ns, WARN, self.source,
                         f"degenerate scan match X({i})->X({k}): {res.describe_degeneracy()} unobservable "
                         f"(Hessian eigenvalue ratio {res.eigenvalues[0] / res.eigenvalues[-1]:.1e}); "
                         f"covariance inflated to sigma {sigma:g} along it")
            self.run += 1
        elif self.run:
            dlog.add(t_ns, OK, self.source, f"scan matching well conditioned again at X({k}) after "
                                            f"{self.run} degenerate matches")
            self.run = 0


def planar(pose) -> np.ndarray:
    """(x, y, yaw) of a gtsam.Pose3."""
    t = np.asarray(pose.translation())
    return np.array([t[0], t[1], pose.rotation().yaw()])


__all__ = ["KeyframeScans", "DegeneracyReport", "icp_params", "loop_params", "planar", "between"]
