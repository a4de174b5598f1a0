"""AMCL throughput: particle updates per second (motion + laser model + resample) at 500, 2000 and 5000
particles, and the real-time factor on `loop` (10 Hz scans, 2000 particles).

    .venv/bin/python benchmarks/bench_amcl.py

A "particle update" = one particle through one filter update (motion model, 60-beam likelihood field,
KLD resample). The real-time factor is measured twice: updating on every scan (update_min_d = update_min_a = 0,
the worst case; KLD still adapts the count), and with a fixed 2000-particle set (min_particles = max_particles
= 2000) on every scan; the target is >= 20x. Prints ratios, never fails.
"""
from __future__ import annotations

import time

import numpy as np

from baselines.amcl import AMCL
from baselines.amcl import filter as pf
from baselines.amcl.map import OccupancyMap
from baselines.amcl.params import AmclParams
from graphfuse.sim import load_scenario, simulate
from graphfuse.sim.mapping import occupancy_grid_topic

ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _best(fn, repeat=5):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def updates_per_second(sc, rec, n: int, steps: int = 20) -> float:
    omap = OccupancyMap.from_scenario(sc)
    free = omap.free_cells()
    p = AmclParams(min_particles=n, max_particles=n)
    field = pf.likelihood_table(omap, p.laser_model_type, p.z_hit, p.z_rand, p.sigma_hit,
                                p.laser_likelihood_max_dist, 20.0)
    scans = rec["/scan"]
    rng = np.random.default_rng(0)
    X0 = pf.gaussian_poses(n, [0.0, 0.0, 0.0], np.diag([0.05, 0.05, 0.01]), rng)

    def run():
        X, logw = X0.copy(), np.full(n, -np.log(n))
        for k in range(steps):
            X = pf.sample_motion_model_odometry(X, (0, 0, 0), (0.1, 0.0, 0.02), (0.05, 0.01, 0.02, 0.01), rng)
            r, b = pf.select_beams(scans["ranges"][100 + k], float(scans["angle_min"][0]),
                                   float(scans["angle_increment"][0]), p.max_beams, 0.1, 20.0)
            ll = pf.laser_log_likelihood(field.to_grid(X), pf.beam_endpoints_base(r, b, (0.2, 0.0, 0.0)), field,
                                         p.laser_model_type)
            logw, _ = pf.measurement_update(logw, ll)
            X = pf.resample(X, logw, p, 0.0, omap, free, rng).X
            logw = np.full(X.shape[0], -np.log(X.shape[0]))
    return n * steps / _best(run, 3)


def main():
    sc = load_scenario(ROOT / "scenarios" / "loop.toml")
    rec = simulate(sc)
    rec.topics["/map"] = occupancy_grid_topic(sc)
    inputs, _ = rec.split_truth()
    duration = (inputs["/scan"].stamp[-1] - inputs["/scan"].stamp[0]) / 1e9
    print("particles  updates/s   ms per filter update")
    for n in (500, 2000, 5000):
        ups = updates_per_second(sc, rec, n)
        print(f"{n:9d}  {ups:10.3g}   {1e3 * n / ups:6.2f}")
    for label, opts in (("configured (update_min_d 0.25 m, update_min_a 0.2 rad)", {}),
                        ("every scan, KLD-adaptive 500..2000", dict(update_min_d=0.0, update_min_a=0.0)),
                        ("every scan, fixed 2000 particles", dict(update_min_d=0.0, update_min_a=0.0,
                                                                min_particles=2000))):
        cfg = AMCL.load_config(None, **opts)
        wall = _best(lambda: AMCL.run(inputs, cfg), 2)
        print(f"real-time factor, {label}: {duration / wall:6.1f}x  ({wall:.2f} s for {duration:.0f} s of 10 Hz scans)")


if __name__ == "__main__":
    main()
