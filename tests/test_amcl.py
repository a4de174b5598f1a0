"""AMCL baseline: the map, the maths, and the acceptance runs (tracking on loop, global localization, kidnapped).

Convergence ("localized"): |e_xy| <= 0.25 m and |e_yaw| <= 0.1 rad, and it stays so for the rest of the window.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest

from baselines.amcl import AMCL, GLOBAL_CONFIG
from baselines.amcl import filter as pf
from baselines.amcl.map import OccupancyMap
from baselines.amcl.params import parse_params
from graphfuse.errors import GraphfuseError
from graphfuse.metrics import evaluate, truth_from_recording
from graphfuse.sim import load_scenario, simulate
from graphfuse.sim.mapping import occupancy_grid_topic, rasterise_world

from conftest import scenario_path

KIDNAP_CONFIG = GLOBAL_CONFIG.parent / "sim_rover_kidnap.yaml"
POS_TOL, YAW_TOL = 0.25, 0.1


@functools.lru_cache(maxsize=4)
def _loop():
    sc = load_scenario(scenario_path("loop"))
    rec = simulate(sc)
    rec.topics["/map"] = occupancy_grid_topic(sc)
    return rec


@functools.lru_cache(maxsize=4)
def _kidnapped():
    sc = load_scenario(scenario_path("kidnapped"))
    return sc, simulate(sc)


@functools.lru_cache(maxsize=16)
def _run(which: str, config: str | None, **options):
    rec = _loop() if which == "loop" else _kidnapped()[1]
    inputs, truth = rec.split_truth()
    return AMCL.run(inputs, AMCL.load_config(config, **options)), inputs, truth


def _errors(log, inputs, truth):
    """(t s from bag start, |e_xy|, e_yaw) at every logged state."""
    tr = truth_from_recording(truth)
    st = log.states
    x = np.interp(st.t, tr.t, tr.pose[:, 0])
    y = np.interp(st.t, tr.t, tr.pose[:, 1])
    yaw = np.interp(st.t, tr.t, np.unwrap(tr.pose[:, 5]))
    e_yaw = (st.pose[:, 5] - yaw + np.pi) % (2 * np.pi) - np.pi
    return (st.t - inputs.start_ns) / 1e9, np.hypot(st.pose[:, 0] - x, st.pose[:, 1] - y), e_yaw


def _localized_from(t, e_xy, e_yaw, t_lo, t_hi):
    """The first time in [t_lo, t_hi) from which the error stays in bounds until t_hi (None: never)."""
    m = (t >= t_lo) & (t < t_hi)
    bad = m & ((e_xy > POS_TOL) | (np.abs(e_yaw) > YAW_TOL))
    idx = np.flatnonzero(bad)
    if not idx.size:
        return float(t[m][0])
    after = np.flatnonzero(m & (np.arange(t.size) > idx[-1]))
    return float(t[after[0]]) if after.size else None


def _driving_start(inputs) -> float:
    odom = inputs["/wheel/odom"]
    k = np.flatnonzero(np.abs(odom["linear"][:, 0]) > 0.01)[0]
    return (odom.stamp[k] - inputs.start_ns) / 1e9


# ----------------------------------------------------------------------------------------------- map
def test_rasterised_walls_sit_on_cell_centres_and_free_space_is_the_room():
    world = {"walls": [[0.0, 0.0, 4.0, 0.0], [4.0, 0.0, 4.0, 3.0], [4.0, 3.0, 0.0, 3.0], [0.0, 3.0, 0.0, 0.0]],
             "polygons": [[[1.0, 1.0], [2.0, 1.0], [2.0, 2.0], [1.0, 2.0]]], "landmarks": [[3.0, 2.0]],
             "landmark_radius": 0.05}
    grid, (ox, oy) = rasterise_world(world, 0.1, margin=0.5)
    col = lambda x: int(math.floor((x - ox) / 0.1))  # noqa: E731
    row = lambda y: int(math.floor((y - oy) / 0.1))  # noqa: E731
    # The cell holding the wall x = 4.0 has its centre on 4.0 (no half-cell bias).
    assert ox + (col(4.0) + 0.5) * 0.1 == pytest.approx(4.0)
    assert grid[row(1.5), col(4.0)] == 100 and grid[row(1.5), col(3.85)] == 0
    assert grid[row(1.5), col(1.5)] == 100           # polygon interior is solid
    assert grid[row(2.0), col(3.0)] == 100           # the pole
    assert grid[row(0.5), col(0.5)] == 0             # inside the room: free
    assert grid[0, 0] == -1                          # outside the walls: unknown


def test_map_yaml_pgm_round_trip(tmp_path):
    sc = load_scenario(scenario_path("loop"))
    m = OccupancyMap.from_scenario(sc, 0.05)
    m2 = OccupancyMap.from_yaml(m.save_yaml(tmp_path / "loop.yaml"))
    assert m2.resolution == m.resolution and m2.origin == pytest.approx(m.origin)
    assert np.array_equal(m2.grid, m.grid)


def test_occupancy_grid_and_particle_cloud_survive_the_bag(tmp_path):
    from graphfuse.io.bag import read_bag, write_bag
    from graphfuse.io.estimate_bag import write_estimate_bag
    from graphfuse.recording import Recording

    topic = _loop()["/map"]
    write_bag(Recording({"/map": topic}), tmp_path / "map_bag")
    back = read_bag(tmp_path / "map_bag")["/map"]
    m, m2 = OccupancyMap.from_topic(topic), OccupancyMap.from_topic(back)
    assert np.array_equal(m.grid, m2.grid) and m2.origin == pytest.approx(m.origin)

    log, inputs, _ = _run("loop", None)
    out = read_bag(write_estimate_bag(log, tmp_path / "amcl_out", inputs))
    assert {"/amcl_pose", "/particle_cloud", "/tf", "/odometry/filtered"} <= set(out.topics)
    tf = out["/tf"]
    assert set(tf.frame_id) == {"map"} and set(tf["child_frame_id"]) == {"odom"}
    n_upd = int(np.sum(log.meta["series"]["updated"]))
    assert len(out["/amcl_pose"]) == n_upd
    assert out["/particle_cloud"]["n_poses"].max() == log.meta["params"]["cloud_snapshot_size"]


# ----------------------------------------------------------------------------------------------- maths
def test_motion_model_moments_match_the_alpha_formula():
    rng = np.random.default_rng(1)
    X = np.zeros((200_000, 3))
    a = (0.1, 0.05, 0.02, 0.02)          # small enough that trans < 0 (folded by the norm below) never happens
    out = pf.sample_motion_model_odometry(X, (0.0, 0.0, 0.0), (1.0, 0.0, 0.3), a, rng)
    trans = np.hypot(out[:, 0], out[:, 1])
    # d_trans = 1, d_rot1 = 0, d_rot2 = 0.3: var(trans) = alpha3 + alpha4 * 0.09, var(rot1 + rot2) =
    # 2 alpha2 + alpha1 * 0.09.
    assert trans.mean() == pytest.approx(1.0, abs=3e-3)
    assert trans.var() == pytest.approx(a[2] + a[3] * 0.09, rel=0.03)
    assert out[:, 2].mean() == pytest.approx(0.3, abs=3e-3)
    assert out[:, 2].var() == pytest.approx(2 * a[1] + a[0] * 0.09, rel=0.03)


def test_kld_bound_and_sample_count():
    # Fox 2003: k = 2 bins, eps = 0.05, z = 0.99 -> n = ceil(1/0.1 (1 - 2/9 + sqrt(2/9) 0.99)^3) = 12
    assert int(pf.kld_bound(np.array([2]), 0.05, 0.99, 1, 10**6)[0]) == math.ceil(
        10 * (1 - 2 / 9 + math.sqrt(2 / 9) * 0.99) ** 3)
    assert pf.kld_bound(np.array([1, 10**6]), 0.05, 0.99, 100, 5000).tolist() == [100, 5000]
    keys = np.zeros(3000, np.int64)            # one bin: the minimum
    assert pf.kld_sample_count(keys, 0.05, 0.99, 100, 3000) == 100
    keys = np.arange(3000, dtype=np.int64)     # every sample a new bin: never satisfied -> the maximum
    assert pf.kld_sample_count(keys, 0.05, 0.99, 100, 3000) == 3000


def test_low_variance_resampling_counts_are_floor_or_ceil():
    rng = np.random.default_rng(3)
    w = rng.random(50)
    w /= w.sum()
    idx = pf.low_variance_resample(w, 1000, rng)
    counts = np.bincount(idx, minlength=50)
    assert np.all(np.abs(counts - 1000 * w) <= 1.0 + 1e-9)


def test_likelihood_field_prefers_the_true_pose():
    sc = load_scenario(scenario_path("loop"))
    omap = OccupancyMap.from_scenario(sc)
    field = pf.likelihood_table(omap, "likelihood_field", 0.5, 0.5, 0.2, 2.0, 20.0)
    from graphfuse.sim.world import World
    w = sc["world"]
    world = World(w["walls"], w["polygons"], w["landmarks"], w["landmark_radius"])
    truth = np.array([1.0, 0.5, 0.3])
    bearings = np.linspace(-np.pi, np.pi, 60, endpoint=False)
    r = world.raycast(truth[:2], truth[2] + bearings)
    ends = pf.beam_endpoints_base(r, bearings, (0.0, 0.0, 0.0))
    X = np.array([truth, truth + [0.3, 0, 0], truth + [0, -0.3, 0], truth + [0, 0, 0.2], truth + [3.0, 1.0, 2.0]])
    ll = pf.laser_log_likelihood(field.to_grid(X), ends, field, "likelihood_field")
    assert np.argmax(ll) == 0 and np.all(ll[1:] < ll[0])


def test_particle_covariance_has_cross_terms_and_wraps_yaw():
    rng = np.random.default_rng(5)
    C = np.array([[0.04, 0.03, 0.01], [0.03, 0.09, -0.02], [0.01, -0.02, 0.02]])
    X = pf.gaussian_poses(100_000, [1.0, 2.0, np.pi - 0.05], C, rng)     # straddles +-pi
    mean, cov = pf.weighted_mean_cov(X, np.ones(len(X)))
    assert abs(pf.angle_diff(mean[2], np.pi - 0.05)) < 0.01
    assert cov == pytest.approx(C, abs=3e-3)


def test_param_errors_name_file_key_expected_found():
    with pytest.raises(GraphfuseError, match=r"f\.yaml: max_particles: expected an integer >= min_particles"):
        parse_params({"amcl": {"ros__parameters": {"min_particles": 500, "max_particles": 100}}}, "f.yaml")
    with pytest.raises(GraphfuseError, match=r"f\.yaml: alpha1: expected a finite number, found str"):
        parse_params({"alpha1": "lots"}, "f.yaml")
    with pytest.raises(GraphfuseError, match="beam model is not implemented"):
        parse_params({"laser_model_type": "beam"}, "f.yaml")


def test_no_map_is_a_clear_error():
    rec = _loop().copy()
    del rec.topics["/map"]
    inputs, _ = rec.split_truth()
    with pytest.raises(GraphfuseError, match="no map"):
        AMCL.run(inputs, AMCL.load_config(None))


# ----------------------------------------------------------------------------------------------- acceptance
def test_tracking_on_loop_ate_below_10cm_with_consistency_metrics():
    log, inputs, truth = _run("loop", None)
    m = evaluate(log, truth)
    assert m.online.ate.rmse < 0.1, m.online.ate.rmse
    # The particle covariance is evaluated like the other estimators' (x, y, yaw NEES and coverage).
    assert m.online.nees is not None and m.online.coverage is not None
    assert np.isfinite(log.states.pose_cov[:, [0, 1, 5], [0, 1, 5]]).all()
    assert np.any(np.abs(log.states.pose_cov[:, 0, 1]) > 0)         # cross terms are kept
    assert log.frame == "map"


def test_global_localization_converges_within_10s_of_driving():
    # The kidnapped scenario's room is asymmetric; the window ends at its kidnap (40 s).
    log, inputs, truth = _run("kidnapped", str(GLOBAL_CONFIG))
    assert log.meta["series"]["n_particles"][0] == 5000
    t, e_xy, e_yaw = _errors(log, inputs, truth)
    t_drive = _driving_start(inputs)
    t_loc = _localized_from(t, e_xy, e_yaw, 0.0, 40.0)
    assert t_loc is not None and t_loc - t_drive <= 10.0, (t_loc, t_drive)
    assert e_xy[0] > 1.0          # it really started lost


def test_global_localization_on_loop_finds_the_true_pose_or_its_mirror():
    # `loop`'s room and block are symmetric under a half turn about (3, 2) and two of its three poles swap
    # under it: a laser-only localizer can settle on either pose. This pins down what happens.
    log, inputs, truth = _run("loop", str(GLOBAL_CONFIG))
    t, e_xy, e_yaw = _errors(log, inputs, truth)
    tr = truth_from_recording(truth)
    st = log.states
    x = np.interp(st.t, tr.t, tr.pose[:, 0])
    y = np.interp(st.t, tr.t, tr.pose[:, 1])
    mirror = np.hypot(st.pose[:, 0] - (6.0 - x), st.pose[:, 1] - (4.0 - y))
    late = t > _driving_start(inputs) + 10.0
    assert np.all(np.minimum(e_xy[late], mirror[late]) < POS_TOL)


def test_kidnapped_recovers_within_20s():
    sc, _ = _kidnapped()
    t_k = sc["kidnap"][0]["time"]
    log, inputs, truth = _run("kidnapped", str(KIDNAP_CONFIG))
    t, e_xy, e_yaw = _errors(log, inputs, truth)
    assert _localized_from(t, e_xy, e_yaw, 0.0, t_k) is not None      # localized before the kidnap
    assert e_xy[np.searchsorted(t, t_k + 0.2)] > 1.0                 # the kidnap is seen as a 1.2 m error
    t_rec = _localized_from(t, e_xy, e_yaw, t_k, t[-1] + 1)
    assert t_rec is not None and t_rec - t_k <= 20.0, t_rec
    assert sum(log.meta["series"]["n_random"]) > 0                   # recovery came with random particles


def test_kidnap_moves_truth_and_laser_but_not_the_wheels():
    sc, rec = _kidnapped()
    plain = simulate({**{k: v for k, v in sc.items() if k != "kidnap"}})
    t_k = rec.start_ns + int(sc["kidnap"][0]["time"] * 1e9)
    assert np.array_equal(rec["/wheel/odom"]["position"], plain["/wheel/odom"]["position"])
    assert np.array_equal(rec["/imu/data"]["angular_velocity"], plain["/imu/data"]["angular_velocity"])
    gt, gp = rec["/ground_truth/odom"], plain["/ground_truth/odom"]
    after = gt.stamp >= t_k
    d = gt["position"][:, :2] - gp["position"][:, :2]
    assert np.allclose(d[~after], 0) and np.allclose(d[after], [0.8, -0.9], atol=1e-9)
    s_after = rec["/scan"].stamp >= t_k
    assert np.array_equal(rec["/scan"]["ranges"][~s_after], plain["/scan"]["ranges"][~s_after])
    assert not np.allclose(np.nan_to_num(rec["/scan"]["ranges"][s_after], posinf=0, neginf=0),
                           np.nan_to_num(plain["/scan"]["ranges"][s_after], posinf=0, neginf=0), atol=0.1)


def test_same_seed_same_result_other_seed_differs():
    rec = _loop()
    inputs, _ = rec.split_truth()
    a = _run("loop", None)[0]
    b = AMCL.run(inputs, AMCL.load_config(None))
    c = AMCL.run(inputs, AMCL.load_config(None, random_seed=1))
    assert np.array_equal(a.states.pose, b.states.pose) and np.array_equal(a.states.pose_cov, b.states.pose_cov)
    assert a.meta["particle_cloud"] == b.meta["particle_cloud"]
    assert not np.array_equal(a.states.pose, c.states.pose)


def test_amcl_never_sees_truth():
    from graphfuse import registry

    rec = _loop().copy()
    seen = {}
    real = AMCL.run

    def spy(inputs, config=None):
        seen["topics"] = set(inputs.topics)
        seen["meta"] = set(inputs.metadata)
        return real(inputs, config)

    AMCL.run = spy
    try:
        registry.get("amcl")          # the registered object is this one
        assert registry.get("amcl") is AMCL
        registry.run_estimator("amcl", rec, AMCL.load_config(None, max_particles=500))
    finally:
        AMCL.run = real
    assert not any(t.startswith("/ground_truth/") for t in seen["topics"])
    assert "scenario" not in seen["meta"]
