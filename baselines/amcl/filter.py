"""AMCL maths: Monte Carlo localization with KLD-sampling and random-particle recovery, vectorised over particles.

Particles X are (N, 3) poses (x, y, yaw) in the map frame; weights are kept as log-weights `logw` (N,) so the
product form of the laser model cannot underflow. Every step is one function, its equation in the docstring;
no Python loop runs per particle. References: Thrun, Burgard, Fox, Probabilistic Robotics (2005), tables 5.6
(sample_motion_model_odometry), 6.3 (likelihood_field_range_finder_model), 8.2 (Augmented_MCL), 8.4
(KLD_Sampling_MCL), 4.4 (low-variance sampler); and nav2_amcl's choices where it departs from the book.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from baselines.amcl.map import LikelihoodField, OccupancyMap, pad_far

TWO_PI = 2.0 * np.pi


def angle_diff(a, b):
    """a - b wrapped to [-pi, pi)."""
    return (np.asarray(a) - b + np.pi) % TWO_PI - np.pi


# ------------------------------------------------------------------------------------------- motion model
def sample_motion_model_odometry(X: np.ndarray, odom_prev, odom_now, alpha, rng: np.random.Generator) -> np.ndarray:
    """Differential-drive odometry motion model (nav2 DifferentialMotionModel).

    From odometry poses u0 = (x0, y0, t0) -> u1 = (x1, y1, t1):
        d_trans = |(x1 - x0, y1 - y0)|,  d_rot1 = atan2(y1 - y0, x1 - x0) - t0  (0 if d_trans < 1 cm),
        d_rot2 = (t1 - t0) - d_rot1;
    rotation noise is taken from the smaller of d_rot1 and d_rot1 - pi so that driving backwards is not a half turn:
        r1 = min(|d_rot1|, |d_rot1 - pi|),  r2 = min(|d_rot2|, |d_rot2 - pi|);
        rot1_hat  = d_rot1  - N(0, alpha1 r1^2 + alpha2 d_trans^2)
        trans_hat = d_trans - N(0, alpha3 d_trans^2 + alpha4 (r1^2 + r2^2))
        rot2_hat  = d_rot2  - N(0, alpha1 r2^2 + alpha2 d_trans^2)
        x' = x + trans_hat cos(yaw + rot1_hat),  y' = y + trans_hat sin(yaw + rot1_hat),
        yaw' = yaw + rot1_hat + rot2_hat.
    alpha = (alpha1, alpha2, alpha3, alpha4)."""
    a1, a2, a3, a4 = alpha
    dx, dy = odom_now[0] - odom_prev[0], odom_now[1] - odom_prev[1]
    d_trans = math.hypot(dx, dy)
    d_rot1 = 0.0 if d_trans < 0.01 else float(angle_diff(math.atan2(dy, dx), odom_prev[2]))
    d_rot2 = float(angle_diff(angle_diff(odom_now[2], odom_prev[2]), d_rot1))
    r1 = min(abs(d_rot1), abs(float(angle_diff(d_rot1, np.pi))))
    r2 = min(abs(d_rot2), abs(float(angle_diff(d_rot2, np.pi))))
    e = rng.standard_normal((3, X.shape[0]))
    rot1 = d_rot1 - e[0] * math.sqrt(a1 * r1 * r1 + a2 * d_trans * d_trans)
    trans = d_trans - e[1] * math.sqrt(a3 * d_trans * d_trans + a4 * (r1 * r1 + r2 * r2))
    rot2 = d_rot2 - e[2] * math.sqrt(a1 * r2 * r2 + a2 * d_trans * d_trans)
    heading = X[:, 2] + rot1
    out = np.empty_like(X)
    out[:, 0] = X[:, 0] + trans * np.cos(heading)
    out[:, 1] = X[:, 1] + trans * np.sin(heading)
    out[:, 2] = angle_diff(heading + rot2, 0.0)
    return out


# ------------------------------------------------------------------------------------------- laser model
def likelihood_table(omap: OccupancyMap, model: str, z_hit: float, z_rand: float, sigma_hit: float,
                     max_dist: float, range_max: float) -> LikelihoodField:
    """Per-cell beam term of the likelihood-field model, from the capped distance field d:
        pz(d) = z_hit exp(-d^2 / (2 sigma_hit^2)) + z_rand / range_max;
    "likelihood_field" (nav2's default) stores pz^3 (combined as p = 1 + sum pz^3, a deliberately flattened
    score); "likelihood_field_prob" stores log pz (combined as log p = sum log pz, the book's product)."""
    d = omap.distance_field(max_dist)
    pz = lambda dd: z_hit * np.exp(-dd * dd / (2.0 * sigma_hit * sigma_hit)) + z_rand / range_max  # noqa: E731
    f = (lambda dd: pz(dd) ** 3) if model == "likelihood_field" else (lambda dd: np.log(pz(dd)))  # noqa: E731
    table = pad_far(f(d), float(f(np.float64(max_dist))))
    H, W = table.shape
    return LikelihoodField(np.ascontiguousarray(table), W, H, omap.resolution, omap.origin)


def select_beams(ranges: np.ndarray, angle_min: float, angle_increment: float, max_beams: int,
                 range_min: float, range_max: float) -> tuple[np.ndarray, np.ndarray]:
    """nav2's beam subsampling: every step-th beam, step = max(1, (B - 1) // (max_beams - 1)); beams that are
    NaN/inf, shorter than range_min or at/over range_max (no return) are left out.
    Returns (range, bearing) of the kept beams in the laser frame."""
    B = ranges.shape[0]
    step = max(1, (B - 1) // (max_beams - 1))
    idx = np.arange(0, B, step)
    r = ranges[idx].astype(np.float64)
    ok = np.isfinite(r) & (r >= range_min) & (r < range_max)
    return r[ok], angle_min + angle_increment * idx[ok]


def beam_endpoints_base(r: np.ndarray, bearing: np.ndarray, laser_pose) -> np.ndarray:
    """Beam endpoints in base_link: e = t_laser + R(yaw_laser) [r cos(b), r sin(b)]; (M, 2)."""
    lx, ly, lyaw = laser_pose
    return np.stack([lx + r * np.cos(lyaw + bearing), ly + r * np.sin(lyaw + bearing)], axis=1)


def laser_log_likelihood(Xg: np.ndarray, endpoints_base: np.ndarray, field: LikelihoodField, model: str) -> np.ndarray:
    """log p(z | x) of every particle for the likelihood-field model.

    Endpoint of beam k for particle i, in padded grid cells: g_ik = (gx_i, gy_i) + R(yaw_i) e_k / resolution;
    cell = floor(g_ik), clipped into the padded table (off-map endpoints read the far ring);
        likelihood_field:      p_i = 1 + sum_k pz(d(cell_ik))^3          -> returns log p_i
        likelihood_field_prob: log p_i = sum_k log pz(d(cell_ik))."""
    n = Xg.shape[0]
    if endpoints_base.shape[0] == 0:
        return np.zeros(n)
    e = (endpoints_base / field.resolution).astype(np.float32)
    c = np.cos(Xg[:, 2]).astype(np.float32)[:, None]
    s = np.sin(Xg[:, 2]).astype(np.float32)[:, None]
    gx = Xg[:, 0].astype(np.float32)[:, None] + (c * e[:, 0] - s * e[:, 1])
    gy = Xg[:, 1].astype(np.float32)[:, None] + (s * e[:, 0] + c * e[:, 1])
    # float -> int truncates toward zero; everything below 1 is off-map and lands on the far ring after the clip.
    ix = np.clip(gx, 0, field.width - 1).astype(np.int32)
    iy = np.clip(gy, 0, field.height - 1).astype(np.int32)
    vals = np.take(field.table, iy * field.width + ix)
    total = vals.sum(axis=1)
    return np.log1p(total) if model == "likelihood_field" else total


# ------------------------------------------------------------------------------------------- weights
def normalise(logw: np.ndarray) -> np.ndarray:
    """w_i = exp(logw_i - max) / sum_j exp(logw_j - max)."""
    w = np.exp(logw - logw.max())
    return w / w.sum()


def logsumexp(a: np.ndarray) -> float:
    m = float(a.max())
    return m + math.log(float(np.exp(a - m).sum()))


def measurement_update(logw: np.ndarray, loglik: np.ndarray) -> tuple[np.ndarray, float]:
    """Bayes: w_i <- w_i p(z | x_i). Returns the new log-weights (normalised: logsumexp = 0) and
    log w_avg = log sum_i w_i p(z | x_i) (w normalised before), the expected measurement likelihood
    that Augmented_MCL smooths into w_slow and w_fast."""
    prior = logw - logsumexp(logw)
    post = prior + loglik
    log_wavg = logsumexp(post)
    return post - log_wavg, log_wavg


def effective_sample_size(logw: np.ndarray) -> float:
    """ESS = 1 / sum_i w_i^2 (w normalised)."""
    w = normalise(logw)
    return float(1.0 / np.sum(w * w))


def smooth_log(log_prev: float | None, log_new: float, alpha: float) -> float:
    """Exponential average in log space: w <- w + alpha (w_new - w), i.e. log((1-alpha) w + alpha w_new);
    the first value initialises it (nav2: w_slow == 0 -> w_slow = w_avg)."""
    if log_prev is None or alpha >= 1.0:
        return log_new
    if alpha <= 0.0:
        return log_prev
    return float(np.logaddexp(math.log1p(-alpha) + log_prev, math.log(alpha) + log_new))


def random_particle_probability(log_w_fast: float | None, log_w_slow: float | None) -> float:
    """Augmented_MCL: p_random = max(0, 1 - w_fast / w_slow)."""
    if log_w_fast is None or log_w_slow is None:
        return 0.0
    return max(0.0, 1.0 - math.exp(min(0.0, log_w_fast - log_w_slow)))


# ------------------------------------------------------------------------------------------- resampling
def low_variance_resample(w: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Low-variance (systematic) sampler: one r ~ U[0, 1/n); u_m = r + m / n, m = 0..n-1;
    index_m = the smallest i with sum_{j<=i} w_j > u_m. Returns n indices (sorted)."""
    cdf = np.cumsum(w)
    cdf[-1] = 1.0                     # guard against round-off leaving u_m > cdf[-1]
    u = (rng.random() + np.arange(n)) / n
    return np.searchsorted(cdf, u, side="right").clip(0, w.size - 1)


def histogram_keys(X: np.ndarray, bin_xy: float, bin_yaw: float) -> np.ndarray:
    """KLD histogram bin of each pose: (floor(x / bin_xy), floor(y / bin_xy), floor(yaw / bin_yaw)) as one int64."""
    ix = np.floor(X[:, 0] / bin_xy).astype(np.int64)
    iy = np.floor(X[:, 1] / bin_xy).astype(np.int64)
    ia = np.floor((X[:, 2] % TWO_PI) / bin_yaw).astype(np.int64)
    return ((ix + (1 << 20)) << 32) | ((iy + (1 << 20)) << 10) | ia


def kld_bound(k: np.ndarray, pf_err: float, pf_z: float, min_n: int, max_n: int) -> np.ndarray:
    """Fox's KLD bound on the sample count for k occupied bins (Wilson-Hilferty chi-square approximation):
        n(k) = (k - 1) / (2 eps) (1 - 2 / (9 (k - 1)) + sqrt(2 / (9 (k - 1))) z)^3,  eps = pf_err, z = pf_z;
    clipped to [min_particles, max_particles] (k <= 1: min_particles)."""
    k = np.asarray(k, np.float64)
    km1 = np.maximum(k - 1.0, 1.0)
    b = 2.0 / (9.0 * km1)
    n = np.ceil(km1 / (2.0 * pf_err) * (1.0 - b + np.sqrt(b) * pf_z) ** 3)
    n = np.where(k <= 1, min_n, n)
    return np.clip(n, min_n, max_n).astype(np.int64)


def kld_sample_count(keys_in_draw_order: np.ndarray, pf_err: float, pf_z: float, min_n: int, max_n: int) -> int:
    """KLD-sampling's stopping rule, vectorised: samples are taken in order until
    n >= n(k(n)), k(n) = the number of distinct bins among the first n samples (and n >= min_particles).
    k(n) for all n at once from each bin's first occurrence."""
    m = keys_in_draw_order.size
    _, first = np.unique(keys_in_draw_order, return_index=True)
    first.sort()
    n = np.arange(1, m + 1)
    k = np.searchsorted(first, n, side="left")          # bins first seen among samples 0..n-1
    ok = (n >= kld_bound(k, pf_err, pf_z, min_n, max_n)) & (n >= min_n)
    hit = np.flatnonzero(ok)
    return int(n[hit[0]]) if hit.size else int(min(m, max_n))


def uniform_free_poses(n: int, omap: OccupancyMap, free_idx: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Poses uniform over the map's free space: a free cell uniformly, a uniform point in it, yaw ~ U[-pi, pi)."""
    cells = free_idx[rng.integers(0, free_idx.size, n)]
    H, W = omap.shape
    jy, ix = np.divmod(cells, W)
    u = rng.random((n, 3))
    gx = (ix + u[:, 0]) * omap.resolution
    gy = (jy + u[:, 1]) * omap.resolution
    ox, oy, oyaw = omap.origin
    c, s = math.cos(oyaw), math.sin(oyaw)
    return np.stack([ox + c * gx - s * gy, oy + s * gx + c * gy, angle_diff(oyaw + (u[:, 2] * TWO_PI - np.pi), 0.0)],
                    axis=1)


def gaussian_poses(n: int, mean, cov: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """n poses ~ N(mean, cov) (3x3), yaw wrapped."""
    L = np.linalg.cholesky(np.asarray(cov, float) + 1e-12 * np.eye(3))
    X = np.asarray(mean, float) + rng.standard_normal((n, 3)) @ L.T
    X[:, 2] = angle_diff(X[:, 2], 0.0)
    return X


@dataclass
class ResampleResult:
    X: np.ndarray
    n_random: int
    n_kld: int


def resample(X: np.ndarray, logw: np.ndarray, p: "AmclParamsLike", p_random: float, omap: OccupancyMap,
             free_idx: np.ndarray, rng: np.random.Generator) -> ResampleResult:
    """KLD-sampling with random-particle recovery (Augmented_MCL + KLD_Sampling_MCL), vectorised:
    1. the sample count: a low-variance draw of max_particles, in random order, each sample replaced by a
       uniform free-space pose with probability p_random; n = KLD-sampling's stopping count on it;
    2. the new set: a low-variance draw of exactly n, then the same random replacement."""
    w = normalise(logw)
    m = p.max_particles
    cand = X[low_variance_resample(w, m, rng)]
    cand = cand[rng.permutation(m)]                # systematic draws come out ordered; KLD needs draw order
    if p_random > 0:
        rnd = rng.random(m) < p_random
        cand[rnd] = uniform_free_poses(int(rnd.sum()), omap, free_idx, rng)
    n = kld_sample_count(histogram_keys(cand, p.kld_bin_xy, p.kld_bin_yaw), p.pf_err, p.pf_z,
                         p.min_particles, p.max_particles)
    out = X[low_variance_resample(w, n, rng)]
    n_random = 0
    if p_random > 0:
        rnd = rng.random(n) < p_random
        n_random = int(rnd.sum())
        out[rnd] = uniform_free_poses(n_random, omap, free_idx, rng)
    return ResampleResult(out, n_random, n)


# ------------------------------------------------------------------------------------------- estimate
def weighted_mean_cov(X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean (yaw: circular mean atan2(sum w sin, sum w cos)) and the full 3x3 covariance
    C = sum_i w_i d_i d_i^T / (1 - sum w_i^2), d_i = (x_i - mx, y_i - my, wrap(yaw_i - myaw)) (unbiased weights)."""
    w = w / w.sum()
    mx, my = float(w @ X[:, 0]), float(w @ X[:, 1])
    myaw = math.atan2(float(w @ np.sin(X[:, 2])), float(w @ np.cos(X[:, 2])))
    d = np.stack([X[:, 0] - mx, X[:, 1] - my, angle_diff(X[:, 2], myaw)], axis=1)
    denom = max(1.0 - float(w @ w), 1e-12)
    C = (d * w[:, None]).T @ d / denom
    return np.array([mx, my, myaw]), 0.5 * (C + C.T)


def best_cluster(X: np.ndarray, w: np.ndarray, bin_xy: float, bin_yaw: float) -> np.ndarray:
    """nav2's pose estimate comes from the heaviest cluster: particles whose histogram bins are connected
    (26-neighbourhood in x, y, yaw; yaw wraps). Returns a boolean mask of that cluster's particles."""
    from scipy import ndimage

    ix = np.floor(X[:, 0] / bin_xy).astype(np.int64)
    iy = np.floor(X[:, 1] / bin_xy).astype(np.int64)
    na = max(1, int(round(TWO_PI / bin_yaw)))
    ia = np.floor((X[:, 2] % TWO_PI) / (TWO_PI / na)).astype(np.int64) % na
    ix -= ix.min() - 1
    iy -= iy.min() - 1
    shape = (int(ix.max()) + 2, int(iy.max()) + 2, na)
    if shape[0] * shape[1] * na > 4_000_000:           # absurdly spread set: no clustering, all particles
        return np.ones(X.shape[0], bool)
    occ = np.zeros(shape, bool)
    occ[ix, iy, ia] = True
    labels, nlab = ndimage.label(occ, structure=np.ones((3, 3, 3), bool))
    if nlab > 1 and na > 2:
        # Yaw wraps: join labels that touch across the 0 / 2 pi seam (a few pairs; a tiny union-find).
        a, b = labels[:, :, 0], ndimage.maximum_filter(labels[:, :, -1], size=3, mode="constant")
        a2, b2 = labels[:, :, -1], ndimage.maximum_filter(labels[:, :, 0], size=3, mode="constant")
        pairs = np.unique(np.concatenate([np.stack([a[(a > 0) & (b > 0)], b[(a > 0) & (b > 0)]], 1),
                                          np.stack([a2[(a2 > 0) & (b2 > 0)], b2[(a2 > 0) & (b2 > 0)]], 1)]), axis=0)
        parent = np.arange(nlab + 1)

        def root(u):
            while parent[u] != u:
                u = parent[u]
            return u
        for u, v in pairs.tolist():
            ru, rv = root(u), root(v)
            if ru != rv:
                parent[max(ru, rv)] = min(ru, rv)
        roots = np.array([root(u) for u in range(nlab + 1)])
        labels = roots[labels]
    lab = labels[ix, iy, ia]
    weight = np.bincount(lab, weights=w)
    return lab == int(np.argmax(weight))


class AmclParamsLike:   # typing aid only: the attributes resample() reads
    max_particles: int
    min_particles: int
    pf_err: float
    pf_z: float
    kld_bin_xy: float
    kld_bin_yaw: float
