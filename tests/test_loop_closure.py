"""Loop-closure candidates and verification as plain functions (the smoother integration is tested in
tests/test_loop_closure_smoother.py)."""
from __future__ import annotations

import numpy as np
from test_scanmatch import pts, ranges_at, world

from graphfuse.scanmatch.icp import IcpParams, between, compose, icp, prepare
from graphfuse.scanmatch.loop import LoopParams, candidates, relative_prediction, verify


def test_candidates_gate_on_position_and_its_uncertainty():
    poses = np.array([[0.0, 0.0, 0.0], [0.8, 0.0, 1.0], [5.0, 0.0, 0.0], [2.5, 0.0, 0.0]])
    covs = np.tile(np.diag([1e-4, 1e-4, 1e-4]), (4, 1, 1))
    k = np.array([0.1, 0.1, 0.0])
    tight = candidates(k, np.diag([1e-4, 1e-4, 1e-4]), poses, covs, LoopParams(overlap_radius=1.0))
    assert [i for i, _ in tight] == [0, 1]                  # nearest first, the far ones gated out
    # a very uncertain current pose widens the gate to the 2.5 m one (at most max_candidates kept)
    loose = candidates(k, np.diag([4.0, 4.0, 0.1]), poses, covs, LoopParams(max_candidates=3))
    assert [i for i, _ in loose] == [0, 1, 3]
    assert candidates(k, np.eye(3), poses[:0], covs[:0]) == []


def test_relative_prediction_covariance_matches_sampling():
    rng = np.random.default_rng(8)
    pj, pk = np.array([1.0, 2.0, 0.7]), np.array([3.0, 1.0, -0.4])
    Cj, Ck = np.diag([0.01, 0.02, 0.003]), np.diag([0.03, 0.01, 0.002])
    rel, C = relative_prediction(pj, Cj, pk, Ck)
    assert np.allclose(rel, between(pj, pk))
    a = pj + rng.multivariate_normal(np.zeros(3), Cj, size=20000)
    b = pk + rng.multivariate_normal(np.zeros(3), Ck, size=20000)
    c, sn = np.cos(a[:, 2]), np.sin(a[:, 2])
    d = b[:, :2] - a[:, :2]
    s = np.column_stack([c * d[:, 0] + sn * d[:, 1], -sn * d[:, 0] + c * d[:, 1], b[:, 2] - a[:, 2]])
    assert np.allclose(np.cov(s.T), C, rtol=0.05, atol=1e-3)   # first order: 2nd-order terms ~1e-3


def _pair(W, pa, pb, rng):
    return pts(ranges_at(W, pb, rng, 0.01)), prepare(pts(ranges_at(W, pa, rng, 0.01)))


def test_verify_accepts_a_true_revisit_and_rejects_a_wrong_place():
    rng = np.random.default_rng(9)
    W = world("loop")
    params = IcpParams(max_correspondence=1.0, coarse_correspondence=1.5)
    lp = LoopParams()
    pa = np.array([0.3, -1.0, 0.05])
    pb = compose(pa, [0.25, 0.15, 0.08])                      # the same place one lap later
    drift = np.array([0.12, -0.08, 0.03])                     # what the estimate believes, off by the drift
    pred = compose(between(pa, pb), drift)
    C = np.diag([0.1, 0.1, 0.05]) ** 2
    src, tgt = _pair(W, pa, pb, rng)
    res = icp(src, tgt, pred, params)
    ok, why, m2 = verify(res, pred, C, lp)
    assert ok, why
    assert np.hypot(*(res.pose - between(pa, pb))[:2]) < 0.01
    # a wrong candidate: a place 4 m away along the same wall believed to be this one
    pw = np.array([4.5, -1.0, 0.05])
    src, tgt = _pair(W, pw, pb, rng)
    res = icp(src, tgt, pred, params)
    ok, why, _ = verify(res, pred, C, lp)
    assert not ok, f"wrong place accepted: {why} (fitness {res.fitness:.2f}, rmse {res.rmse:.3f})"


def test_degenerate_corridor_closures_close_only_the_observable_directions():
    rng = np.random.default_rng(10)
    W = world("corridor")
    pa, pb = np.array([5.0, 0.0, 0.0]), np.array([5.3, 0.05, 0.02])
    src, tgt = _pair(W, pa, pb, rng)
    pred = between(pa, pb) + [0.4, 0.0, 0.0]             # the estimate is 40 cm off along the corridor
    res = icp(src, tgt, pred, IcpParams())
    ok, why, _ = verify(res, pred, np.diag([0.5, 0.05, 0.02]) ** 2, LoopParams(allow_degenerate=False))
    assert not ok and "degenerate" in why
    ok, why, _ = verify(res, pred, np.diag([0.5, 0.05, 0.02]) ** 2, LoopParams())
    assert ok, why
    # accepted, but it claims nothing along the corridor: sigma there stays at the inflated value
    assert np.sqrt(res.cov[0, 0]) > 1.0 and np.sqrt(res.cov[1, 1]) < 0.01
    assert abs(res.pose[1] - between(pa, pb)[1]) < 0.01
