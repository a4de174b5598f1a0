"""The scan matcher: accuracy on simulated and real (Intel Research Lab) scans, its covariance against Monte
Carlo re-matching, degeneracy in a featureless corridor, and the scan-match topic an EKF can fuse."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import scenario_path
from scipy.stats import chi2

from graphfuse.io.carmen import read_carmen
from graphfuse.scanmatch.icp import (IcpParams, between, compose, icp, match, monte_carlo_covariance, prepare,
                                     scan_points)
from graphfuse.sim import load_scenario
from graphfuse.sim.world import World

BEAMS = 360
ANGLES = -np.pi + 2 * np.pi / BEAMS * np.arange(BEAMS)
INC = 2 * np.pi / BEAMS


def world(name):
    w = load_scenario(scenario_path(name))["world"]
    return World(w["walls"], w["polygons"], w["landmarks"], w["landmark_radius"])


def ranges_at(W, pose, rng=None, noise=0.0, range_max=20.0):
    r = W.raycast(pose[:2], pose[2] + ANGLES)
    if rng is not None:
        r = r + rng.standard_normal(r.shape) * noise
    return np.where(r > range_max, np.inf, r)


def pts(r):
    return scan_points(r, -np.pi, INC, 0.1, 20.0)


def test_icp_recovers_a_known_motion_within_its_covariance():
    rng = np.random.default_rng(11)
    W = world("loop")
    pa = np.array([0.5, -1.0, 0.3])
    rel = np.array([0.09, -0.01, 0.04])
    res = match(pts(ranges_at(W, compose(pa, rel), rng, 0.01)), pts(ranges_at(W, pa, rng, 0.01)), (0.0, 0.0, 0.0))
    assert res.converged and not res.degenerate
    e = res.pose - rel
    assert np.hypot(e[0], e[1]) < 0.005 and abs(e[2]) < 0.002, e
    assert e @ np.linalg.solve(res.cov, e) < chi2.ppf(0.999, 3)
    assert res.fitness > 0.9


def test_hessian_covariance_agrees_with_monte_carlo_rematching():
    """200 re-matches of one scan pair with fresh 1 cm range noise on both scans. The raw sigma^2 H^-1 is
    within 25% of the Monte-Carlo sigmas (it is optimistic: residuals sharing a fitted normal are not
    independent); with the calibrated covariance_scale the mean NEES lies in its 99% chi-square band."""
    rng = np.random.default_rng(5)
    W = world("loop")
    pa, rel = np.array([6.0, -0.8, 2.0]), np.array([0.08, 0.0, -0.05])
    clean_a, clean_b = ranges_at(W, pa), ranges_at(W, compose(pa, rel))
    n = 200
    raw = IcpParams(covariance_scale=1.0)
    C_mc, C_raw, out = monte_carlo_covariance(clean_b, clean_a, ANGLES, (0.0, 0.0, 0.0), 0.01, n, rng, raw)
    ratio = np.sqrt(np.diag(C_mc) / np.diag(C_raw))
    assert np.all((ratio > 0.8) & (ratio < 1.6)), f"MC / Hessian sigma ratios {ratio}"
    C = C_raw * IcpParams().covariance_scale
    d = out - rel
    nees = np.einsum("ni,ni->n", d, np.linalg.solve(C, d.T).T)
    lo, hi = chi2.ppf([0.005, 0.995], 3 * n) / n
    assert lo < nees.mean() < hi, f"mean NEES {nees.mean():.2f} outside [{lo:.2f}, {hi:.2f}]"
    # point-to-line ICP on noisy scans has a small bias (measured: up to about one single-match sigma, 0.3 mrad
    # in yaw here): bounded, not claimed absent
    bias = (out.mean(axis=0) - rel) / np.sqrt(np.diag(C_mc))
    assert np.all(np.abs(bias) < 1.5), f"bias in single-match sigmas {bias}"


def test_corridor_scan_is_degenerate_along_the_corridor_and_says_so():
    rng = np.random.default_rng(3)
    W = world("corridor")
    pa, rel = np.array([10.0, 0.2, 0.05]), np.array([0.10, 0.01, 0.02])
    guess = np.array([0.05, 0.0, 0.0])          # the odometry guess is 5 cm short along the corridor
    res = match(pts(ranges_at(W, compose(pa, rel), rng, 0.01)), pts(ranges_at(W, pa, rng, 0.01)), guess)
    assert res.degenerate
    (d,) = res.degenerate_directions
    # unobservable: translation along the corridor (world x), seen in the scan frame rotated by yaw 0.05
    axis = np.array([np.cos(-pa[2]), np.sin(-pa[2])])
    assert abs(d[:2] @ axis) > 0.99 and abs(d[2]) < 0.05, d
    assert "translation along" in res.describe_degeneracy()
    across = np.array([-axis[1], axis[0]])
    sig_along, sig_across = np.sqrt(axis @ res.cov[:2, :2] @ axis), np.sqrt(across @ res.cov[:2, :2] @ across)
    assert sig_along > 1.0, f"sigma along the corridor {sig_along:.3f} m: false confidence"
    # across the corridor and in yaw the scan is informative (conditional sigmas from the information matrix)
    info = np.linalg.inv(res.cov)
    assert 1 / np.sqrt(across @ info[:2, :2] @ across) < 0.005 and 1 / np.sqrt(info[2, 2]) < 0.002
    assert sig_across < 0.01, sig_across
    # no invented motion along the unobservable direction: ICP keeps the guess there
    along = (res.pose[:2] - guess[:2]) @ axis
    assert abs(along) < 0.01, along
    assert abs(res.pose[1] - rel[1]) < 0.01 and abs(res.pose[2] - rel[2]) < 0.005


def test_room_scans_are_not_degenerate():
    rng = np.random.default_rng(4)
    W = world("loop")
    for _ in range(10):
        pa = np.array([rng.uniform(-2.0, 8.0), rng.uniform(-1.5, 0.0), rng.uniform(-np.pi, np.pi)])
        res = match(pts(ranges_at(W, compose(pa, [0.08, 0, 0.02]), rng, 0.01)), pts(ranges_at(W, pa, rng, 0.01)))
        assert not res.degenerate, res.eigenvalues


@pytest.fixture(scope="module")
def intel(request):
    from conftest import SHARED_DATA
    path = SHARED_DATA / "carmen" / "intel-corrected.log.gz"
    if not path.exists():
        pytest.skip(f"real data not available: {path} is absent (it lives in ../shared/data)")
    return read_carmen(path)


def test_carmen_reader(intel):
    assert len(intel) == 910 and intel.ranges.shape == (910, 180)
    assert intel.other["ODOM"] == 14541
    assert intel.angle_increment == pytest.approx(np.radians(1.0))
    assert np.all(np.isfinite(intel.pose))


def test_intel_consecutive_match_median_translation_error_under_5cm(intel):
    """Scan i+1 against scan i for all 909 pairs; the reference is the SLAM-corrected pose on each FLASER line.
    The ODOM lines of this log are corrected too, so the initial guess is the reference relative pose plus
    synthetic odometry noise (10 cm, 3 degrees per step; steps are 0.67 m and 22 degrees at the median)."""
    rng = np.random.default_rng(2024)
    p = [scan_points(r, intel.angle_min, intel.angle_increment, 0.01, 50.0) for r in intel.ranges]
    ref = np.array([between(intel.pose[i], intel.pose[i + 1]) for i in range(len(intel) - 1)])
    noise = rng.standard_normal(ref.shape) * [0.10, 0.10, np.radians(3.0)]
    params = IcpParams(coarse_correspondence=1.5)
    err = np.empty(len(ref))
    for i in range(len(ref)):
        res = icp(p[i + 1], prepare(p[i]), ref[i] + noise[i], params)
        e = between(ref[i], res.pose)
        err[i] = np.hypot(e[0], e[1])
    guess_err = np.hypot(noise[:, 0], noise[:, 1])
    assert np.median(err) < 0.05, f"median translation error {np.median(err):.3f} m"
    assert np.median(err) < 0.5 * np.median(guess_err), "ICP does not improve on the odometry guess"
    assert np.mean(err < 0.05) > 0.7


def test_scan_match_topic_on_loop_and_corridor(simulated):
    from graphfuse.scanmatch.topic import scan_match_topic
    rec = simulated("loop")
    topic = scan_match_topic(rec.split_truth()[0])
    assert topic.msgtype == "geometry_msgs/msg/TwistWithCovarianceStamped" and len(topic) > 1000
    truth = rec["/ground_truth/odom"]
    i = np.searchsorted(truth.stamp, topic.stamp)
    # the increment's twist is the average over the previous 0.1 s: compare with truth 0.05 s earlier
    j = np.clip(i - 5, 0, len(truth) - 1)
    ev = topic["linear"][:, 0] - truth["linear"][j, 0]
    ew = topic["angular"][:, 2] - truth["angular"][j, 2]
    assert np.median(np.abs(ev)) < 0.02 and np.median(np.abs(ew)) < 0.02
    sig_vx = np.sqrt(topic["twist_covariance"][:, 0, 0])
    assert np.median(sig_vx) < 0.05
    corridor = scan_match_topic(simulated("corridor").split_truth()[0])
    # along the corridor the scans say nothing: vx must not claim to know it
    assert np.median(np.sqrt(corridor["twist_covariance"][:, 0, 0])) > 10.0


def test_scan_match_topic_memo_gives_the_computed_topic_and_recomputes_for_other_scans(simulated):
    """The memo's topic equals a fresh matching, is the caller's own copy, and a changed scan (or a changed
    setting) is matched again."""
    from graphfuse.scanmatch import topic as T
    rec = simulated("straight_turn_straight").split_truth()[0]
    laser = next(n for n, t in rec.topics.items() if t.msgtype.endswith("LaserScan"))
    T._memo.clear()
    first = T.scan_match_topic(rec)
    fresh = T._increments_topic(rec, "", "base_link", None, "/scan_match/twist", 1e-3, 1e-3)
    again = T.scan_match_topic(rec.copy())
    for t in (fresh, again):
        assert np.array_equal(t.stamp, first.stamp)
        assert all(np.array_equal(t.data[k], first.data[k]) for k in first.data)
    again.data["linear"][:] = 0.0                      # the caller's copy: the memo does not see this
    assert np.array_equal(T.scan_match_topic(rec).data["linear"], first.data["linear"])
    moved = rec.copy()
    moved[laser].data["ranges"][len(moved[laser]) // 2] *= 1.05
    changed = T.scan_match_topic(moved)
    assert not np.array_equal(changed.data["linear"], first.data["linear"])
    looser = T.scan_match_topic(rec, min_sigma_xy=1e-2)
    assert not np.array_equal(looser.data["twist_covariance"], first.data["twist_covariance"])
    assert len(T._memo) <= T.MEMO_SIZE


def test_empty_and_tiny_scans_give_a_failed_match_not_a_crash():
    """small_gicp cannot index an empty cloud: prepare keeps no tree for it, and ICP reports no inliers."""
    rng = np.random.default_rng(8)
    room = pts(ranges_at(world("loop"), np.array([0.5, -1.0, 0.3])))
    for n in (0, 1, 2, 3):
        res = icp(room, prepare(rng.normal(size=(n, 2))))
        assert res.n_inliers == 0 and not res.converged and np.all(np.isnan(res.cov)), n
    res = icp(np.zeros((0, 2)), prepare(room))
    assert res.n_inliers == 0 and res.fitness == 0.0 and not res.converged


def test_a_prepared_scan_survives_pickling():
    """small_gicp's KD-tree does not pickle; ScanPoints rebuilds it, and the match is the same."""
    import pickle
    rng = np.random.default_rng(9)
    W = world("loop")
    pa = np.array([0.5, -1.0, 0.3])
    a, b = pts(ranges_at(W, pa, rng, 0.01)), pts(ranges_at(W, compose(pa, [0.08, 0.0, 0.02]), rng, 0.01))
    target = prepare(a)
    assert np.array_equal(icp(b, pickle.loads(pickle.dumps(target))).pose, icp(b, target).pose)


def _reference_icp(src, tgt_pts, initial, p):
    """The matcher written plainly (scipy cKDTree, np.median, numpy eigh per step), as it was before it was
    made fast: the fast one must find the same correspondences and so the same answer."""
    from scipy.spatial import cKDTree
    tree = cKDTree(tgt_pts)
    _, idx = tree.query(tgt_pts, k=p.normal_neighbours)
    d = tgt_pts[idx] - tgt_pts[idx].mean(axis=1)[:, None, :]
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", d, d) / idx.shape[1])
    normals = v[:, :, 0].copy()
    normals[w[:, 0] / np.maximum(w[:, 1], 1e-12) > p.max_line_spread] = np.nan
    radius = max(np.sqrt(np.mean(np.sum(src ** 2, axis=1))), 0.1)
    S = np.diag([1.0, 1.0, 1.0 / radius])

    def system(pose):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        Rp = src @ np.array([[c, -s], [s, c]]).T
        dist, j = tree.query(Rp + pose[:2], k=1, distance_upper_bound=p.max_correspondence)
        ok = np.isfinite(dist)
        ok[ok] &= np.isfinite(normals[j[ok], 0])
        n, Rp = normals[j[ok]], Rp[ok]
        r = np.einsum("ij,ij->i", n, Rp + pose[:2] - tgt_pts[j[ok]])
        J = np.column_stack([n, n[:, 1] * Rp[:, 0] - n[:, 0] * Rp[:, 1]])
        a = np.abs(r) / max(1.4826 * np.median(np.abs(r)), p.min_sigma)
        wt = np.where(a <= p.huber_k, 1.0, p.huber_k / a)
        return (J * wt[:, None]).T @ J, (J * wt[:, None]).T @ r, int(ok.sum())

    pose = np.asarray(initial, float).copy()
    for it in range(1, p.max_iterations + 1):
        H, g, _ = system(pose)
        lam, vec = np.linalg.eigh(S @ H @ S)
        bad = lam < p.degenerate_ratio * lam[-1]
        step = -S @ vec @ np.where(bad, 0.0, (vec.T @ S @ g) / np.where(bad, 1.0, lam))
        pose += step
        pose[2] = np.arctan2(np.sin(pose[2]), np.cos(pose[2]))
        if np.hypot(step[0], step[1]) < p.tol_translation and abs(step[2]) < p.tol_rotation:
            break
    return pose, it, system(pose)[2]


def test_fast_matcher_agrees_with_the_plain_reference():
    """Ten simulated scan pairs (range noise, so no distance ties): same iterations and inliers, same pose to
    1e-9, as the plainly written matcher."""
    rng = np.random.default_rng(12)
    W = world("loop")
    p = IcpParams()
    for _ in range(10):
        pa = np.array([rng.uniform(-2.0, 8.0), rng.uniform(-1.5, 0.0), rng.uniform(-np.pi, np.pi)])
        rel = np.array([rng.uniform(0.0, 0.15), rng.uniform(-0.03, 0.03), rng.uniform(-0.1, 0.1)])
        a, b = pts(ranges_at(W, pa, rng, 0.01)), pts(ranges_at(W, compose(pa, rel), rng, 0.01))
        res = icp(b, prepare(a), (0.0, 0.0, 0.0), p)
        pose, iterations, n_inliers = _reference_icp(b, a, (0.0, 0.0, 0.0), p)
        assert res.iterations == iterations and res.n_inliers == n_inliers
        assert np.max(np.abs(res.pose - pose)) < 1e-9, res.pose - pose
