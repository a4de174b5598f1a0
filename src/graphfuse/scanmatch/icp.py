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

import math
from dataclasses import dataclass, field

import numpy as np
import small_gicp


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
    # small_gicp's KD-tree over (x, y, 1): the homogeneous points ICP queries with; None for an empty scan
    tree: small_gicp.KdTree | None = None
    # (N, 5): n_x, n_y, -n.p (zeros where no line), two free columns: r = (n, -n.p) . (q, 1) (_PointToLine)
    lines: np.ndarray | None = None
    has_line: np.ndarray | None = None   # (N,) bool: a normal was fitted

    def __len__(self):
        return int(self.points.shape[0])

    # small_gicp's KD-tree does not pickle: it is rebuilt from the points (a process pool may ship a target)
    def __getstate__(self):
        return {**self.__dict__, "tree": None}

    def __setstate__(self, state):
        self.__dict__.update(state)
        if self.tree is None and len(self.points):
            self.tree = _kd_tree(self.points)


def _kd_tree(pts: np.ndarray) -> small_gicp.KdTree:
    """small_gicp's KD-tree over (x, y, 1), the homogeneous points ICP queries with."""
    ph = np.ones((len(pts), 3))
    ph[:, :2] = pts
    return small_gicp.KdTree(ph)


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
    pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 2))
    n = len(pts)
    tree = _kd_tree(pts) if n else None
    lines = np.zeros((n, 5))
    if n < 3:                                 # nothing to fit a line to: no usable correspondences
        blob = np.ones(n, bool)
    else:
        ph = np.ones((n, 3))
        ph[:, :2] = pts
        idx, _ = tree.batch_knn_search(ph, min(p.normal_neighbours, n))
        dx, dy = pts[:, 0][idx], pts[:, 1][idx]             # (N, k) neighbourhoods
        dx -= dx.mean(axis=1, keepdims=True)
        dy -= dy.mean(axis=1, keepdims=True)
        sxx, sxy, syy = (np.einsum("ij,ij->i", a, b) for a, b in ((dx, dx), (dx, dy), (dy, dy)))
        # closed-form eigen-decomposition of each 2x2 scatter: the line runs along the major axis at angle phi
        half = np.hypot(0.5 * (sxx - syy), sxy)
        mid = 0.5 * (sxx + syy)
        # a blob (corner, pole, clutter) has no single line: its point-to-line residual would be meaningless
        # (eigenvalue ratio of the covariance, scatter / k, with its 1e-12 floor)
        blob = mid - half > p.max_line_spread * np.maximum(mid + half, 1e-12 * idx.shape[1])
        phi = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)
        np.negative(np.sin(phi), out=lines[:, 0])
        np.cos(phi, out=lines[:, 1])
        np.negative(np.einsum("ij,ij->i", lines[:, :2], pts), out=lines[:, 2])
        lines[blob, :3] = 0.0
    normals = lines[:, :2].copy()
    normals[blob] = np.nan
    return ScanPoints(pts, normals=normals, tree=tree, lines=lines, has_line=~blob)


def _radius(points: np.ndarray) -> float:
    return float(max(np.sqrt(np.mean(np.sum(points ** 2, axis=1))), 0.1))


class _PointToLine:
    """The point-to-line system of one source scan against a prepared target, in buffers reused across the
    Gauss-Newton iterations and passes (at ~150 points numpy's per-call overhead, not the
    arithmetic, is the cost).

    Correspondences: the nearest target point of each transformed source point (small_gicp's KD-tree: exact
    nearest neighbour, like scipy's cKDTree, at a fraction of its per-query overhead), accepted within the
    gate and where the target point has a line. One 3x3 product moves both the homogeneous source points
    (p, 1) -> (q, 1) = (R p + t, 1), the KD-tree's queries, and their perpendiculars (perp p, 0) ->
    (perp(R p), 0) = d(R p)/d theta. With l = (n, -n.p) of the target point, the residual is r = l . (q, 1)
    and the rotation column of the Jacobian l . (perp(R p), 0): one einsum gives both. Rows are kept for every
    source point (a rejected pair gets weight 0), which spares gathering the source side."""

    def __init__(self, src: np.ndarray, tgt: ScanPoints):
        m = len(src)
        self.tgt = tgt
        X = np.zeros((m, 2, 3))         # per source point: (p, 1) and (perp p, 0)
        X[:, 0, :2], X[:, 0, 2] = src, 1.0
        X[:, 1, 0], X[:, 1, 1] = -src[:, 1], src[:, 0]
        self.X = X.reshape(-1, 3)
        self.gate2 = np.empty(len(tgt))
        self.Y = np.empty((m, 2, 3))
        self.Yq = self.Y[:, 0]
        self.T = np.eye(3)
        self.G = np.zeros((m, 5))       # per source point: n_x, n_y, -n.p, r, d r / d theta
        self.l, self.rj, self.r = self.G[:, :3], self.G[:, 3:], self.G[:, 3]
        self.Gw = np.empty((m, 5))
        self.g2, self.a, self.w = np.empty(m), np.empty(m), np.empty(m)
        self.ok = np.zeros(m, bool)

    def set_gate(self, gate: float) -> None:
        # accepted: d^2 < gate^2 (the comparison cKDTree(distance_upper_bound=gate) makes) and a line fitted
        if self.tgt.has_line is not None:
            np.copyto(self.gate2, np.where(self.tgt.has_line, gate ** 2, -1.0))

    def correspond(self, x: float, y: float, th: float) -> int:
        """Correspondences and residual rows at pose (x, y, th); returns the number accepted (mask self.ok)."""
        c, s = math.cos(th), math.sin(th)
        T = self.T                      # (row vector) @ T = (R v + t w, w) for v = (vx, vy, w)
        T[0, 0], T[0, 1], T[1, 0], T[1, 1], T[2, 0], T[2, 1] = c, s, -s, c, x, y
        np.matmul(self.X, T, out=self.Y.reshape(-1, 3))
        if self.tgt.tree is None:
            self.ok[:] = False
            return 0
        j, d2 = self.tgt.tree.batch_knn_search(self.Yq, 1)
        j = j.ravel()
        self.tgt.lines.take(j, axis=0, out=self.G, mode="clip")      # (indices are valid: no bounds check)
        np.einsum("ij,ikj->ik", self.l, self.Y, out=self.rj)
        self.gate2.take(j, out=self.g2, mode="clip")
        np.less(d2.ravel(), self.g2, out=self.ok)
        return int(np.count_nonzero(self.ok))

    def huber_weights(self, p: IcpParams) -> np.ndarray:
        """Huber weights on the residuals in robust sigmas (1.4826 MAD of the accepted pairs), 0 where rejected."""
        a, w = self.a, self.w
        np.abs(self.r, out=a)
        b = a[self.ok]
        h = b.size // 2
        if b.size % 2:                          # np.median's arithmetic without its generic-axis overhead
            b.partition(h)
            med = float(b[h])
        else:
            b.partition((h - 1, h))
            med = float((b[h - 1] + b[h]) / 2.0)
        ks = p.huber_k * max(1.4826 * med, p.min_sigma)
        np.maximum(a, ks, out=w)
        np.divide(ks, w, out=w)                 # min(1, k sigma / |r|)
        np.multiply(w, self.ok, out=w)
        return w

    def information(self, w: np.ndarray) -> np.ndarray:
        """G' W G (5x5): the Gauss-Newton Hessian over (x, y, theta) is rows/columns (0, 1, 4), the gradient
        column 3 (_newton_step)."""
        np.multiply(self.G, w[:, None], out=self.Gw)
        return np.dot(self.Gw.T, self.G)


def _scaled_eig(H: np.ndarray, radius: float):
    S = np.diag([1.0, 1.0, 1.0 / radius])          # theta * radius is a length: all directions in metres
    Hs = S @ H @ S
    lam, vec = np.linalg.eigh(Hs)
    return lam, vec, S


def _remapped_step(H: np.ndarray, g: np.ndarray, radius: float, p: IcpParams) -> np.ndarray:
    """Solution remapping: the Gauss-Newton step only along the observable eigen-directions of the
    radius-scaled Hessian (the rest stays at the guess)."""
    lam, vec, S = _scaled_eig(H, radius)
    bad = lam < p.degenerate_ratio * max(lam[-1], 1e-12)
    gs = vec.T @ (S @ g)
    step_s = -np.where(bad, 0.0, gs / np.where(bad, 1.0, lam))
    return S @ (vec @ step_s)


def _hessian_gradient(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, g) over (x, y, theta) from _PointToLine.information."""
    i = [0, 1, 4]
    return M[np.ix_(i, i)], M[i, 3]


def _newton_step(M: np.ndarray, radius: float, p: IcpParams):
    """-H^-1 g in plain floats (a 3x3 in numpy costs more in call overhead than in arithmetic) when no
    direction is near the degeneracy threshold; otherwise the eigen-decomposition's remapped step.
    M: _PointToLine.information."""
    (h00, h01, _, g0, h02), (_, h11, _, g1, h12), _, _, (_, _, _, g2, h22) = M.tolist()
    u = 1.0 / radius                                # scaled: theta * radius, so that all three are lengths
    a02, a12, a22, b2 = h02 * u, h12 * u, h22 * u * u, g2 * u
    # the extreme eigenvalues of the scaled 3x3 (trigonometric closed form for a symmetric matrix)
    q = (h00 + h11 + a22) / 3.0
    p1 = h01 * h01 + a02 * a02 + a12 * a12
    d0, d1, d2 = h00 - q, h11 - q, a22 - q
    pp = math.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0)
    if p1 > 0.0 and pp > 0.0:
        det = (d0 * (d1 * d2 - a12 * a12) - h01 * (h01 * d2 - a12 * a02) + a02 * (h01 * a12 - d1 * a02))
        phi = math.acos(min(max(det / (2.0 * pp ** 3), -1.0), 1.0)) / 3.0
        hi, lo = q + 2.0 * pp * math.cos(phi), q + 2.0 * pp * math.cos(phi + 2.0 * math.pi / 3.0)
    else:
        hi, lo = max(h00, h11, a22), min(h00, h11, a22)
    # near the threshold the closed form (its acos loses digits where eigenvalues meet) must not decide
    if lo < p.degenerate_ratio * max(hi, 1e-12) + 1e-6 * abs(hi):
        H = np.array([[h00, h01, h02], [h01, h11, h12], [h02, h12, h22]])
        return tuple(_remapped_step(H, np.array([g0, g1, g2]), radius, p).tolist())
    # Cholesky solve of the scaled system
    l00 = math.sqrt(h00)
    l10, l20 = h01 / l00, a02 / l00
    l11 = math.sqrt(h11 - l10 * l10)
    l21 = (a12 - l20 * l10) / l11
    l22 = math.sqrt(a22 - l20 * l20 - l21 * l21)
    z0 = g0 / l00
    z1 = (g1 - l10 * z0) / l11
    z2 = (b2 - l20 * z0 - l21 * z1) / l22
    x2 = z2 / l22
    x1 = (z1 - l21 * x2) / l11
    x0 = (z0 - l10 * x1 - l20 * x2) / l00
    return -x0, -x1, -x2 * u


def _gauss_newton(system: _PointToLine, pose: np.ndarray, gate: float, tol_translation: float,
                  tol_rotation: float, radius: float, p: IcpParams):
    """Iterate correspondences + one Gauss-Newton step until the step is below the tolerances.
    Returns (pose, iterations, converged)."""
    system.set_gate(gate)
    x, y, th = (float(v) for v in pose)
    converged = False
    it = 0
    for it in range(1, p.max_iterations + 1):
        if system.correspond(x, y, th) < p.min_points:
            break
        sx, sy, sth = _newton_step(system.information(system.huber_weights(p)), radius, p)
        x, y, th = x + sx, y + sy, th + sth
        th = math.atan2(math.sin(th), math.cos(th))
        if math.hypot(sx, sy) < tol_translation and abs(sth) < tol_rotation:
            converged = True
            break
    return np.array([x, y, th]), it, converged


def icp(source: np.ndarray | ScanPoints, target: ScanPoints, initial=(0.0, 0.0, 0.0),
        params: IcpParams | None = None) -> IcpResult:
    """Align `source` points to the prepared `target`, starting from `initial` (x, y, theta)."""
    p = params or IcpParams()
    src = source.points if isinstance(source, ScanPoints) else np.asarray(source, float)
    pose = np.asarray(initial, float).copy()
    radius = _radius(src) if len(src) else 1.0
    system = _PointToLine(src, target)
    if p.coarse_correspondence > 0:
        # a loose gate first pulls a far-off guess into the basin; the fine gate then rejects the outliers.
        # Only its pose is used, so it ends at its last step (no covariance at its solution).
        first, _, _ = _gauss_newton(system, pose, p.coarse_correspondence, 1e-3, 1e-3, radius, p)
        if np.all(np.isfinite(first)):
            pose = first
    pose, it, converged = _gauss_newton(system, pose, p.max_correspondence, p.tol_translation, p.tol_rotation,
                                        radius, p)
    n_in = system.correspond(*pose.tolist())
    if n_in < max(p.min_points, 4):
        nan3 = np.full((3, 3), np.nan)
        return IcpResult(pose, nan3, nan3, np.nan, n_in / max(len(src), 1), np.nan, n_in, it, False,
                         np.full(3, np.nan), nan3, True, [])
    w = system.huber_weights(p)
    H, _ = _hessian_gradient(system.information(w))
    r, w = system.r[system.ok], w[system.ok]
    sigma = max(float(np.sqrt(np.sum(w * r * r) / max(np.sum(w) - 3.0, 1.0))), p.min_sigma)
    cov, lam, vec, bad, dirs = hessian_covariance(H, sigma, radius, p)
    return IcpResult(pose, cov, H, sigma, n_in / len(src), float(np.sqrt(np.mean(r * r))), n_in, it, converged,
                     lam, vec, bool(bad.any()), dirs)


def hessian_covariance(H: np.ndarray, sigma: float, radius: float, params: IcpParams | None = None):
    """sigma^2 H^-1, with every unobservable eigen-direction given `degenerate_sigma` instead of a false
    (tiny or negative) variance. Returns (cov, eigenvalues, eigenvectors, degenerate mask, directions)."""
    p = params or IcpParams()
    s = np.array([1.0, 1.0, 1.0 / radius])          # S = diag(s): theta * radius is a length
    ss = np.outer(s, s)                             # S X S = X * ss for a diagonal S
    lam, vec = np.linalg.eigh(H * ss)
    bad = lam < p.degenerate_ratio * max(lam[-1], 1e-12)
    info = np.where(bad, 1.0 / p.degenerate_sigma ** 2, lam / (p.covariance_scale * sigma ** 2))
    cov = ((vec / info) @ vec.T) * ss
    dirs = []
    for i in np.flatnonzero(bad):
        d = s * vec[:, i]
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
