"""Solvers behind one small protocol: iSAM2, the incremental fixed-lag smoother, and batch Levenberg-Marquardt.

Each backend declares what it can do, so nothing outside this module reads the solver kind:
- `online`: it has an estimate of the newest keyframe right after each update (iSAM2, fixed-lag); batch only
  solves at the end, and its "estimate" while collecting is the initial guess (dead reckoning);
- `removes_factors`: a factor can be taken out again (iSAM2: a loop closure judged wrong);
- `keeps_past`: old keyframes stay in the graph (loop closures need them; the fixed-lag window drops them).

A backend holds one *segment* of keyframes starting at `k0`: after a failure the smoother starts a new one
(estimator.py), so `smoothed(k1)` returns keyframes k0 .. k1-1.

`gtsam_s` accumulates the time spent inside gtsam (updates, estimates, marginals) and `update_s` each
keyframe's update latency, for the benchmark's glue-vs-solver ratio.

What is computed per keyframe is only what the smoother uses (costs measured on `long_run`, benchmarks/bench_smoother.py):
the newest keyframe's X, V, B by the typed single-key estimates (no whole-trajectory estimate), and their
covariances from one joint marginal (`joint_marginal`), not one marginal call per variable; the fixed-lag
window is never estimated whole. The first marginal after an update pays for the separator marginals down the
Bayes tree (cached until the next update), so the joint call saves little (~14% on iSAM2, nothing on fixed-lag).
Old keyframes' covariances (iSAM2's smoothed pass, a keyframe leaving the fixed-lag window) stay per-key
marginals: a joint marginal of an old keyframe does not reuse those caches (27 s instead of 1 s for iSAM2's pass
on long_run; a fixed-lag p90 of 2.9 ms instead of 0.5 ms), and a pass of our own down the tree, linearizing and
eliminating again, was no cheaper than the cached per-key calls (about 0.2 ms per keyframe).
"""
from __future__ import annotations

import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X


def isam2_params(cfg: dict) -> gtsam.ISAM2Params:
    s = cfg["solver"]
    p = gtsam.ISAM2Params()
    p.setFactorization("QR")            # Cholesky refuses the weakly excited bias directions (notes)
    if cfg.get("time_offset", {}).get("enabled"):
        from graphfuse.smoother.time_offset import threshold_map
        p.setRelinearizeThreshold(threshold_map(cfg))      # td's own threshold, in seconds
    else:
        p.setRelinearizeThreshold(s["relinearize_threshold"])
    p.relinearizeSkip = s["relinearize_skip"]
    return p


class Isam2Backend:
    online, removes_factors, keeps_past = True, True, True

    def __init__(self, cfg: dict, k0: int = 0):
        self.isam = gtsam.ISAM2(isam2_params(cfg))
        self.k0 = k0
        self.gtsam_s = 0.0
        self.update_s: list[float] = []

    def _timed(self, fn, *args):
        t = time.perf_counter()
        out = fn(*args)
        self.gtsam_s += time.perf_counter() - t
        return out

    def update(self, graph, values, stamps, remove=(), relinearize=False) -> list[int]:
        """Add factors and new variables (stamps: key -> seconds); returns the new factors' indices. `relinearize`:
        check every variable's delta in this update, whatever relinearizeSkip says."""
        t = time.perf_counter()
        res = self.last_result = self._timed(self.isam.update, graph, values, list(remove), None, None, None,
                                             relinearize)
        self.update_s.append(time.perf_counter() - t)
        return list(res.getNewFactorsIndices())

    def refine(self, n: int) -> None:
        """Extra iterations after a large correction (a loop closure), relinearizing what moved."""
        for _ in range(n):
            self._timed(self.isam.update, gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, None, None, True)

    def estimate(self) -> gtsam.Values:
        return self._timed(self.isam.calculateEstimate)

    def pose(self, k):
        return self._timed(self.isam.calculateEstimatePose3, X(k))

    def velocity(self, k):
        return self._timed(self.isam.calculateEstimateVector, V(k))

    def bias(self, k):
        return self._timed(self.isam.calculateEstimateConstantBias, B(k))

    def vector(self, key):
        return self._timed(self.isam.calculateEstimateVector, key)

    def marginal(self, key):
        return self._timed(self.isam.marginalCovariance, key)

    def joint_marginal(self, keys, dims) -> list[np.ndarray]:
        """The marginal covariance blocks of `keys` (of sizes `dims`) from one joint marginal: e.g. the newest
        keyframe's X, V, B, which sit together in the Bayes tree's root clique."""
        J = self._timed(self.isam.jointMarginalCovariance, list(keys)).fullMatrix()
        ends = np.cumsum(dims)
        return [J[e - d:e, e - d:e] for e, d in zip(ends, dims)]

    def smoothed(self, k1: int) -> list[tuple]:
        # per key, not joint: marginalCovariance reuses the cached separator marginals (module doc)
        est = self.estimate()
        return [(est.atPose3(X(k)), est.atVector(V(k)), est.atConstantBias(B(k)),
                 self.marginal(X(k)), self.marginal(B(k))) for k in range(self.k0, k1)]


class FixedLagBackend(Isam2Backend):
    online, removes_factors, keeps_past = True, False, False

    def __init__(self, cfg: dict, k0: int = 0):
        self.smoother = gtsam.IncrementalFixedLagSmoother(cfg["solver"]["lag"], isam2_params(cfg))
        # the smoother's own iSAM2 (a live reference): its typed single-key estimates read one key, where the
        # fixed-lag smoother's compute the whole window's estimate on every call
        self.isam = self.smoother.getISAM2()
        self.k0 = k0
        self.lag = cfg["solver"]["lag"]
        self.dt = 1.0 / cfg["keyframes"]["rate"]
        self.gtsam_s = 0.0
        self.update_s: list[float] = []
        self.stamps: dict[int, float] = {}
        self.leaving: dict[int, tuple] = {}
        self.next_out = k0

    def update(self, graph, values, stamps, remove=(), relinearize=False) -> list[int]:
        t = time.perf_counter()
        self._timed(self.smoother.update, graph, values, stamps, list(remove))
        self.update_s.append(time.perf_counter() - t)
        self.last_result = self.smoother.getISAM2Result()
        new_indices = list(self.last_result.getNewFactorsIndices())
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
        return new_indices

    def refine(self, n: int) -> None:
        pass

    def smoothed(self, k1: int) -> list[tuple]:
        out = [self.leaving[k] for k in range(self.k0, min(self.next_out, k1))]
        for k in range(max(self.next_out, self.k0), k1):
            out.append((self.pose(k), self.velocity(k), self.bias(k), self.marginal(X(k)), self.marginal(B(k))))
        return out


RESTAMP_ROUNDS = 5     # batch solves again after re-stamping at most this many times


class BatchBackend:
    """Offline reference: collect everything, solve once with Levenberg-Marquardt."""
    online, removes_factors, keeps_past = False, False, True

    def __init__(self, cfg: dict, k0: int = 0):
        self.cfg = cfg
        self.k0 = k0
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.gtsam_s = 0.0
        self.update_s: list[float] = []
        self.restamp = None      # solution -> [(factor index, factor)] to replace before solving again, or []

    def update(self, graph, values, stamps, remove=(), relinearize=False) -> list[int]:
        for i in remove:                # replaced by another factor (the time offset's re-measured wheel factors)
            self.graph.remove(i)
        first = self.graph.size()
        self.graph.push_back(graph)
        self.values.insert(values)
        return list(range(first, self.graph.size()))

    def refine(self, n: int) -> None:
        pass

    def estimate(self) -> gtsam.Values:
        return self.values

    # While collecting, the "estimate" is the initial guess (dead reckoning); batch has no online estimate.
    def pose(self, k):
        return self.values.atPose3(X(k))

    def velocity(self, k):
        return self.values.atVector(V(k))

    def bias(self, k):
        return self.values.atConstantBias(B(k))

    def vector(self, key):
        sol = getattr(self, "solution", None)
        return (sol if sol is not None else self.values).atVector(key)

    def marginal(self, key):
        marg = getattr(self, "solution_marginals", None)     # after smoothed(): e.g. the time offset's
        return marg.marginalCovariance(key) if marg is not None else None

    def smoothed(self, k1: int) -> list[tuple]:
        t = time.perf_counter()
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        params.setLinearSolverType("MULTIFRONTAL_QR")   # Cholesky meets the same weak bias directions as iSAM2
        result = gtsam.LevenbergMarquardtOptimizer(self.graph, self.values, params).optimize()
        for _ in range(RESTAMP_ROUNDS if self.restamp is not None else 0):
            swaps = self.restamp(result)      # the time offset's wheel data shifted by the solution's estimate
            if not swaps:
                break
            for i, factor in swaps:
                self.graph.replace(i, factor)
            result = gtsam.LevenbergMarquardtOptimizer(self.graph, result, params).optimize()
        # gtsam.Marginals factorizes with Cholesky, which refuses the weak bias directions on long runs:
        # eliminate the graph once at the batch solution in a QR iSAM2 and read the marginals from it.
        marg = gtsam.ISAM2(isam2_params(self.cfg))
        marg.update(self.graph, result)
        out = [(result.atPose3(X(k)), result.atVector(V(k)), result.atConstantBias(B(k)),
                marg.marginalCovariance(X(k)), marg.marginalCovariance(B(k))) for k in range(self.k0, k1)]
        self.solution, self.solution_marginals = result, marg
        self.gtsam_s += time.perf_counter() - t
        return out


BACKENDS = {"isam2": Isam2Backend, "fixed_lag": FixedLagBackend, "batch": BatchBackend}


def latency_summary(update_s: list[float]) -> dict:
    """Per-keyframe latency: median, p99, max, the medians of the first and last 10% and of each tenth of the run
    in order (flatness)."""
    if not update_s:
        return {}
    a = np.asarray(update_s) * 1e3
    tenth = max(1, a.size // 10)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "first_10pct_median": float(np.median(a[:tenth])), "last_10pct_median": float(np.median(a[-tenth:])),
            "tenths_median": [float(np.median(part)) for part in np.array_split(a, min(10, a.size))],
            "tenths_p99": [float(np.percentile(part, 99)) for part in np.array_split(a, min(10, a.size))],
            "n": int(a.size)}
