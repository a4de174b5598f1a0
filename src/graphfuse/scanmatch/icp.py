"""2D point-to-line ICP with its covariance and a degeneracy test, as plain functions on point arrays.

Conventions
- A relative pose is (x, y, theta): the pose of the *source* scan's frame in the *target* scan's frame, so a
  source point p maps to the target frame as R(theta) p + t (same convention as the wheel increment of
  graphfuse.smoother.inputs.integrate_twist: "(dx, dy, dth) in the frame of X(k-1)").
- The covariance is over those additive parameters (x, y, theta): c * sigma^2 * H^-1 with H the
  point-to-line Gauss-Newton Hessian at the solution, sigma^2 the residual variance (sum w r^2 / (n - 3)) and
  c = `covariance_scale` calibrated against Monte-Carlo re-matching.
- Degeneracy: the eigenvalues of H with the rotation column scaled by the scan's RMS radius (so that all
  three directions are in metres). A direction whose eigenvalue is below `degenerate_ratio` times the
  largest one carries no information: the Gauss-Newton step is projected off it (the solution stays at the
  initial guess along it) and the reported covariance is inflated to `degenerate_sigma` along it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import small_gicp
from scipy.spatial import cKDTree


@dataclass
class IcpParams:
    max_correspondence: float = 0.5      # m: pairs farther apart are not correspondences
    coarse_correspondence: float = 0.0   # m: > 0 runs a first, loose pass with this gate (large initial errors)
    max_iterations: int = 40
    tol_translation: float = 1e-5        # m: step size at convergence
    tol_rotation: float = 1e-6           # rad
    normal_neighbours: int = 10          # target points used to fit each local line
    max_line_spread: float = 0.3         # reject a normal whose neighbourhood is not line-like (eig ratio)
    huber_k: float = 1.345               # in robust sigmas (MAD of the residuals)
    min_sigma: float = 1e-3              # m: floor of the residual sigma (a perfect match is not infinitely sure)
    # sigma^2 H^-1 treats the residuals as independent, but neighbouring residuals share a fitted normal:
    # Monte-Carlo re-matching (tests/test_scanmatch.py) gives a NEES about 1.4x the Hessian's; calibrated here.
    covariance_scale: float = 1.4
    degenerate_ratio: float = 1e-2       # eigenvalue ratio below which a direction is unobservable
    degenerate_sigma: float = 10.0       # m (or rad * RMS radius): reported sigma along an unobservable direction
    min_points: int = 20


@dataclass
class ScanPoints:
    """A scan as points in its own frame, with the target-side structures (KD-tree, normals) built once."""
    points: np.ndarray                   # (N, 2)
    normals: np.ndarray | None = None    # (N, 2); NaN where no line could be fitted
    tree: small_gicp.KdTree | None = None   # None for an empty scan (small_gicp cannot index one)

    def __len__(self):
        return int(self.points.shape[0])


@dataclass
class IcpResult:
    pose: np.ndarray                     # (3,) x, y, theta of source in target frame
    cov: np.ndarray                      # (3, 3) over (x, y, theta), degenerate directions inflated
    hessian: np.ndarray                  # (3, 3) Sum w J'J at the solution (unscaled)
    sigma: float                         # residual sigma, m
    fitness: float                       # fraction of source points with an accepted correspondence
    rmse: float                          # m, over accepted correspondences
    n_inliers: int
    iterations: int
    converged: bool
    eigenvalues: np.ndarray              # (3,) of the radius-scaled Hessian, ascending
    eigenvectors: np.ndarray             # (3, 3) columns, in (x, y, theta * radius) coordinates
    degenerate: bool
    degenerate_directions: list = field(default_factory=list)  # unit vectors in (x, y, theta) parameters

    def describe_degeneracy(self) -> str:
        parts = []
        for d in self.degenerate_directions:
            if np.hypot(d[0], d[1]) >= abs(d[2]):
                ang = np.degrees(np.arctan2(d[1], d[0]))
                parts.append(f"translation along {ang:+.0f} deg in the scan frame")
            else:
                parts.append("rotation")
        return "; ".join(parts)


def scan_points(ranges, angle_min: float, angle_increment: float, range_min: float = 0.0,
                range_max: float = np.inf, base_T_laser: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) points of the valid beams; in the base frame if `base_T_laser` (4x4, planar mount) is given."""
    r = np.asarray(ranges, float)
    a = angle_min + angle_increment * np.arange(r.size)
    ok = np.isfinite(r) & (r >= max(range_min, 1e-6)) & (r < range_max)
    pts = np.stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])], axis=1)
    if base_T_laser is not None:
        pts = pts @ base_T_laser[:2, :2].T + base_T_laser[:2, 3]
    return pts


def prepare(points: np.ndarray, params: IcpParams | None = None) -> ScanPoints:
    """Build the KD-tree and the local line normals (PCA of the k nearest neighbours) of a target scan."""
    p = params or IcpParams()
    pts = np.asarray(points, float).reshape(-1, 2)
    tree = small_gicp.KdTree(np.column_stack([pts, np.zeros(len(pts))])) if len(pts) else None
    if len(pts) < 3:                          # nothing to fit a line to: no usable correspondences
        return ScanPoints(pts, normals=np.full((len(pts), 2), np.nan), tree=tree)
    k = min(p.normal_neighbours, len(pts))
    _, idx = cKDTree(pts).query(pts, k=k)
    nb = pts[idx]                                            # (N, k, 2)
    centroid = nb.mean(axis=1)
    d = nb - centroid[:, None, :]
    C = np.einsum("nki,nkj->nij", d, d) / k
    w, v = np.linalg.eigh(C)                                 # ascending: v[:, :, 0] is the normal
    normals = v[:, :, 0].copy()
    # a blob (corner, pole, clutter) has no single line: its point-to-line residual would be meaningless
    spread = w[:, 0] / np.maximum(w[:, 1], 1e-12)
    normals[spread > p.max_line_spread] = np.nan
    return ScanPoints(pts, normals=normals, tree=tree)


def _rot(th):
    c, s = np.cos(th), np.sin(th)
    return np.array([[c, -s], [s, c]])


def _radius(points: np.ndarray) -> float:
    return float(max(np.sqrt(np.mean(np.sum(points ** 2, axis=1))), 0.1))


class _Correspondences:
    """Nearest target point within the gate of each transformed source point, through small_gicp's KD-tree
    (exact nearest neighbour, like scipy's cKDTree, at a fraction of its per-query overhead)."""

    def __init__(self, src: np.ndarray, tgt: ScanPoints, gate: float):
        self.src, self.tgt = src, tgt
        self.gate2 = gate ** 2          # the comparison cKDTree(distance_upper_bound=gate) makes: d^2 < gate^2
        self.q3 = np.zeros((len(src), 3))   # small_gicp's points are 3D: the scan plane at z = 0
        self.nan = np.full((len(src), 2), np.nan)

    def __call__(self, pose: np.ndarray):
        """(transformed source points q, target indices j, their normals n, mask of accepted pairs)."""
        R = _rot(pose[2])
        q = self.src @ R.T + pose[:2]
        if self.tgt.tree is None:
            return q, np.zeros(len(q), np.intp), self.nan, np.zeros(len(q), bool)
        self.q3[:, :2] = q
        j, d2 = self.tgt.tree.batch_knn_search(self.q3, 1)
        j = j[:, 0].astype(np.intp)
        n = self.tgt.normals[j]
        ok = (d2[:, 0] < self.gate2) & np.isfinite(n[:, 0])
        return q, j, n, ok


def _median(a: np.ndarray) -> float:
    """np.median of a 1-D array, without its generic-axis overhead (same arithmetic: the mean of the two
    middle elements of an even count)."""
    m = a.size
    h = m // 2
    if m % 2:
        return float(np.partition(a, h)[h])
    part = np.partition(a, (h - 1, h))
    return float((part[h - 1] + part[h]) / 2.0)


def _linear_system(src, q, j, n, ok, tgt: ScanPoints, pose, p: IcpParams):
    """Weighted point-to-line residuals, Jacobian (x, y, theta), Hessian and gradient."""
    sel = np.flatnonzero(ok)
    qi, ni, pi = q[sel], n[sel], src[sel]
    # anchored at the nearest target point: the fit's centroid was tried and was biased at wall ends/corners
    r = np.einsum("ij,ij->i", ni, qi - tgt.points[j[sel]])
    # d(R p)/d theta = perp(R p): rotate the rotated source point by 90 degrees
    Rp = pi @ _rot(pose[2]).T
    J = np.empty((sel.size, 3))
    J[:, :2] = ni
    J[:, 2] = ni[:, 0] * -Rp[:, 1] + ni[:, 1] * Rp[:, 0]
    a = np.abs(r)
    mad = 1.4826 * _median(a) if r.size else 0.0
    scale = max(mad, p.min_sigma)
    a /= scale
    w = np.where(a <= p.huber_k, 1.0, p.huber_k / np.maximum(a, 1e-12))
    Jw = J * w[:, None]
    H = Jw.T @ J
    g = Jw.T @ r
    return r, w, J, H, g


def _scaled_eig(H: np.ndarray, radius: float):
    S = np.diag([1.0, 1.0, 1.0 / radius])          # theta * radius is a length: all directions in metres
    Hs = S @ H @ S
    lam, vec = np.linalg.eigh(Hs)
    return lam, vec, S


def _gauss_newton(src: np.ndarray, target: ScanPoints, pose: np.ndarray, gate: float, tol_translation: float,
                  tol_rotation: float, radius: float, p: IcpParams):
    """Iterate correspondences + one Gauss-Newton step until the step is below the tolerances.
    Returns (pose, iterations, converged, the correspondence search at this gate)."""
    correspond = _Correspondences(src, target, gate)
    converged = False
    it = 0
    for it in range(1, p.max_iterations + 1):
        q, j, n, ok = correspond(pose)
        if ok.sum() < p.min_points:
            break
        r, w, J, H, g = _linear_system(src, q, j, n, ok, target, pose, p)
        lam, vec, S = _scaled_eig(H, radius)
        bad = lam < p.degenerate_ratio * max(lam[-1], 1e-12)
        # solution remapping: step only along the observable eigen-directions (the rest stays at the guess)
        gs = vec.T @ (S @ g)
        step_s = -np.where(bad, 0.0, gs / np.where(bad, 1.0, lam))
        step = S @ (vec @ step_s)
        pose += step
        pose[2] = np.arctan2(np.sin(pose[2]), np.cos(pose[2]))
        if np.hypot(step[0], step[1]) < tol_translation and abs(step[2]) < tol_rotation:
            converged = True
            break
    return pose, it, converged, correspond


def icp(source: np.ndarray | ScanPoints, target: ScanPoints, initial=(0.0, 0.0, 0.0),
        params: IcpParams | None = None) -> IcpResult:
    """Align `source` points to the prepared `target`, starting from `initial` (x, y, theta)."""
    p = params or IcpParams()
    src = source.points if isinstance(source, ScanPoints) else np.asarray(source, float)
    pose = np.asarray(initial, float).copy()
    radius = _radius(src) if len(src) else 1.0
    if p.coarse_correspondence > 0:
        # a loose gate first pulls a far-off guess into the basin; the fine gate then rejects the outliers.
        # Only its pose is used, so it ends at its last step (no covariance at its solution).
        first, _, _, _ = _gauss_newton(src, target, pose.copy(), p.coarse_correspondence, 1e-3, 1e-3, radius, p)
        if np.all(np.isfinite(first)):
            pose = first
    pose, it, converged, correspond = _gauss_newton(src, target, pose, p.max_correspondence, p.tol_translation,
                                                    p.tol_rotation, radius, p)
    q, j, n, ok = correspond(pose)
    n_in = int(ok.sum())
    if n_in < max(p.min_points, 4):
        nan3 = np.full((3, 3), np.nan)
        return IcpResult(pose, nan3, nan3, np.nan, n_in / max(len(src), 1), np.nan, n_in, it, False,
                         np.full(3, np.nan), nan3, True, [])
    r, w, J, H, g = _linear_system(src, q, j, n, ok, target, pose, p)
    sigma = max(float(np.sqrt(np.sum(w * r * r) / max(np.sum(w) - 3.0, 1.0))), p.min_sigma)
    cov, lam, vec, bad, dirs = hessian_covariance(H, sigma, radius, p)
    return IcpResult(pose, cov, H, sigma, n_in / len(src), float(np.sqrt(np.mean(r * r))), n_in, it, converged,
                     lam, vec, bool(bad.any()), dirs)


def hessian_covariance(H: np.ndarray, sigma: float, radius: float, params: IcpParams | None = None):
    """sigma^2 H^-1, with every unobservable eigen-direction given `degenerate_sigma` instead of a false
    (tiny or negative) variance. Returns (cov, eigenvalues, eigenvectors, degenerate mask, directions)."""
    p = params or IcpParams()
    lam, vec, S = _scaled_eig(H, radius)
    bad = lam < p.degenerate_ratio * max(lam[-1], 1e-12)
    info = np.where(bad, 1.0 / p.degenerate_sigma ** 2, lam / (p.covariance_scale * sigma ** 2))
    cov_s = vec @ np.diag(1.0 / info) @ vec.T
    cov = S @ cov_s @ S
    dirs = []
    for i in np.flatnonzero(bad):
        d = S @ vec[:, i]
        dirs.append(d / np.linalg.norm(d))
    return cov, lam, vec, bad, dirs


def match(source_points: np.ndarray, target_points: np.ndarray, initial=(0.0, 0.0, 0.0),
          params: IcpParams | None = None) -> IcpResult:
    """One-shot convenience: prepare the target and run ICP."""
    return icp(source_points, prepare(target_points, params), initial, params)


def compose(a, b) -> np.ndarray:
    """SE(2) a * b on (x, y, theta)."""
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1],
                     np.arctan2(np.sin(a[2] + b[2]), np.cos(a[2] + b[2]))])


def inverse(a) -> np.ndarray:
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([-c * a[0] - s * a[1], s * a[0] - c * a[1], -a[2]])


def between(a, b) -> np.ndarray:
    """a^-1 * b: pose b in the frame of pose a."""
    return compose(inverse(a), b)


def monte_carlo_covariance(ranges_src, ranges_tgt, angles, initial, noise_sigma: float, n: int,
                           rng: np.random.Generator, params: IcpParams | None = None,
                           base_T_laser: np.ndarray | None = None):
    """Re-match `n` times with fresh range noise N(0, noise_sigma^2) added to both (noise-free) scans.
    Returns (sample covariance of the n results (x, y, theta), mean predicted covariance, results (n, 3))."""
    a0, inc = float(angles[0]), float(angles[1] - angles[0])
    out, covs = [], []
    for _ in range(n):
        rs = np.asarray(ranges_src, float) + rng.standard_normal(len(ranges_src)) * noise_sigma
        rt = np.asarray(ranges_tgt, float) + rng.standard_normal(len(ranges_tgt)) * noise_sigma
        res = match(scan_points(rs, a0, inc, base_T_laser=base_T_laser),
                    scan_points(rt, a0, inc, base_T_laser=base_T_laser), initial, params)
        out.append(res.pose)
        covs.append(res.cov)
    out = np.array(out)
    d = out - out.mean(axis=0)
    d[:, 2] = np.arctan2(np.sin(d[:, 2]), np.cos(d[:, 2]))
    return d.T @ d / (n - 1), np.mean(covs, axis=0), out
