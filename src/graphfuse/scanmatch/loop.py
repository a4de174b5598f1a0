"""Loop-closure candidates (Mahalanobis gate on the current estimate) and their verification by scan matching.

Plain functions on planar poses (x, y, yaw) in the world frame and their world-frame 3x3 covariances
(x, y, yaw); they know nothing of GTSAM or bags. The smoother calls them every few keyframes.

- `candidates`: past keyframes j that the newest keyframe k could overlap: the position difference, against
  its uncertainty (Sigma_k + Sigma_j, ignoring their positive correlation, which only widens the gate) plus
  the overlap radius, passes a chi-square gate. At most `max_candidates`, nearest in Mahalanobis distance.
- `relative_prediction`: the estimate's relative pose j -> k and its first-order covariance.
- `verify`: an ICP result is accepted as a closure only if it converged, fits (inlier fraction, RMSE) and
  agrees with the prediction within a chi-square gate; a degenerate one (corridor) only if
  `allow_degenerate`, and then it closes only the observable directions (its covariance is inflated along
  the other).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from graphfuse.scanmatch.icp import IcpResult, between


@dataclass
class LoopParams:
    every: int = 10                 # keyframes between two closure searches (bounds the per-keyframe cost)
    min_separation: int = 150       # keyframes: a candidate must be at least this much older than k
    overlap_radius: float = 1.0     # m: how far apart two poses may be and still see the same walls
    gate: float = 0.99              # chi-square probability of the candidate gate (2 dof, position)
    max_candidates: int = 2
    min_fitness: float = 0.7        # fraction of source points with a correspondence
    max_rmse: float = 0.05          # m
    agreement_gate: float = 0.999   # chi-square probability: ICP vs the predicted relative pose (3 dof)
    allow_degenerate: bool = True   # a degenerate match still closes the observable directions (its
                                    # covariance is inflated along the unobservable one)


def candidates(k_pose: np.ndarray, k_cov: np.ndarray, poses: np.ndarray, covs: np.ndarray,
               params: LoopParams | None = None) -> list[tuple[int, float]]:
    """Indices into `poses` (M, 3) of closure candidates for `k_pose`, with their squared Mahalanobis
    distance, nearest first. `covs` (M, 3, 3) and `k_cov` are world-frame (x, y, yaw) covariances."""
    p = params or LoopParams()
    if len(poses) == 0:
        return []
    d = poses[:, :2] - k_pose[:2]
    S = covs[:, :2, :2] + k_cov[:2, :2] + np.eye(2) * p.overlap_radius ** 2
    d2 = np.einsum("ni,ni->n", d, np.linalg.solve(S, d[:, :, None])[:, :, 0])
    ok = np.flatnonzero(d2 < chi2.ppf(p.gate, 2))
    order = ok[np.argsort(d2[ok])][: p.max_candidates]
    return [(int(i), float(d2[i])) for i in order]


def relative_prediction(pose_j, cov_j, pose_k, cov_k) -> tuple[np.ndarray, np.ndarray]:
    """Relative pose of k in j's frame and its covariance over (x, y, theta) from the two world-frame
    covariances (first order, cross-covariance ignored: conservative for poses linked by one path)."""
    rel = between(pose_j, pose_k)
    c, s = np.cos(pose_j[2]), np.sin(pose_j[2])
    Rt = np.array([[c, s], [-s, c]])
    dp = np.asarray(pose_k[:2]) - np.asarray(pose_j[:2])
    dRt = np.array([[-s, c], [-c, -s]])             # d(R_j^T)/d yaw_j
    Jj = np.zeros((3, 3))
    Jj[:2, :2] = -Rt
    Jj[:2, 2] = dRt @ dp
    Jj[2, 2] = -1.0
    Jk = np.zeros((3, 3))
    Jk[:2, :2] = Rt
    Jk[2, 2] = 1.0
    return rel, Jj @ cov_j @ Jj.T + Jk @ cov_k @ Jk.T


def verify(result: IcpResult, predicted: np.ndarray, predicted_cov: np.ndarray,
           params: LoopParams | None = None) -> tuple[bool, str, float]:
    """(accepted, reason, chi2 of the ICP result against the prediction)."""
    p = params or LoopParams()
    if not result.converged:
        return False, f"ICP did not converge in {result.iterations} iterations", np.nan
    if result.degenerate and not p.allow_degenerate:
        return False, f"degenerate scan ({result.describe_degeneracy()})", np.nan
    if result.fitness < p.min_fitness:
        return False, f"fitness {result.fitness:.2f} < {p.min_fitness:.2f}", np.nan
    if result.rmse > p.max_rmse:
        return False, f"rmse {result.rmse:.3f} m > {p.max_rmse:.3f} m", np.nan
    e = result.pose - predicted
    e[2] = np.arctan2(np.sin(e[2]), np.cos(e[2]))
    m2 = float(e @ np.linalg.solve(predicted_cov + result.cov, e))
    if m2 > chi2.ppf(p.agreement_gate, 3):
        return False, f"disagrees with the estimate (chi2 {m2:.1f} > {chi2.ppf(p.agreement_gate, 3):.1f})", m2
    return True, f"fitness {result.fitness:.2f}, rmse {result.rmse:.3f} m, chi2 {m2:.1f}", m2
