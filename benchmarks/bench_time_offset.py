"""Online IMU-wheel time offset (smoother time_offset.enabled) over seeds: offset error and ATE ratio to nominal.

    python benchmarks/bench_time_offset.py [--seeds 10] [--scenarios straight_turn_straight loop]
        [--estimator smoother] [--offset 0.1] [--faulted-only] [--noise-free] [--set KEY=VALUE ...]

Per scenario and seed: the nominal bag without the state (reference ATE), the nominal bag with it (estimate and
sigma, ATE), the faulted bag (--time-offset imu=+offset) without and with it. Prints one row per run and the
per-scenario mean / max |offset error| and ATE ratios. `--faulted-only` skips the nominal bag with the state (the
costly run on loop; its estimate and ratio then read nan). `--noise-free` simulates without wheel or IMU noise
(the encoder ticks remain) and tells the estimator the scenario's noise densities, so what td reads is the model's
own bias (e.g. `--noise-free --seeds 1 --set imu.integration=forward`). `--set` passes estimator options (values
as JSON, else strings). Not part of the test run.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from graphfuse import registry
from graphfuse.faults import apply_faults
from graphfuse.metrics import evaluate_states, truth_from_recording
from graphfuse.sim import load_scenario, simulate

ROOT = Path(__file__).resolve().parents[1]


def run(name, rec, **options):
    est = registry.get(name)
    t = time.perf_counter()
    log = registry.run_estimator(name, rec, est.load_config(None, **options))
    return log, time.perf_counter() - t


def ate(log, truth):
    return float(evaluate_states(log.states, truth).ate.rmse)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--scenarios", nargs="+", default=["straight_turn_straight", "loop"])
    ap.add_argument("--estimator", default="smoother")
    ap.add_argument("--offset", type=float, default=0.1)
    ap.add_argument("--faulted-only", action="store_true", help="no run of the nominal bag with the state")
    ap.add_argument("--noise-free", action="store_true", help="no wheel or IMU noise in the simulated bags")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="an estimator option")
    a = ap.parse_args(argv)
    options = {}
    for kv in a.set:
        key, _, value = kv.partition("=")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    for scen in a.scenarios:
        path = ROOT / "scenarios" / f"{scen}.toml"
        sc = load_scenario(path)
        opts = dict(options)
        # The messages then claim no noise: tell the estimator the scenario's densities, and floor the wheel twist
        # sigmas (only the encoder ticks are left in them) so the wheels are not taken as exact.
        if a.noise_free:
            imu = sc["sensors"]["imu"]
            opts = {"imu.gyro_noise_density": imu["gyro_noise_density"],
                    "imu.accel_noise_density": imu["accel_noise_density"],
                    "wheel.min_twist_sigmas": [0.005, 0.005, 0.01], **options}
            sc = load_scenario(path, {"sensors": {"wheel": {"distance_noise": 0.0},
                                                  "imu": {"gyro_noise_density": 0.0, "accel_noise_density": 0.0}}})
        on = {"time_offset.enabled": True, **opts}
        errs, r_fault, r_nom, r_plain, z_nom, cost = [], [], [], [], [], []
        for seed in range(a.first_seed, a.first_seed + a.seeds):
            rec = simulate(sc, seed=seed)
            truth = truth_from_recording(rec)
            bad = apply_faults(rec.copy(), [f"time-offset imu={a.offset:+.3f}"])
            nom, t_nom = run(a.estimator, rec, **opts)
            nom_on, t_on = (None, float("nan")) if a.faulted_only else run(a.estimator, rec, **on)
            bad_off, _ = run(a.estimator, bad, **opts)
            bad_on, t_bad = run(a.estimator, bad, **on)
            a0, a2, a3 = ate(nom, truth), ate(bad_off, truth), ate(bad_on, truth)
            a1 = ate(nom_on, truth) if nom_on is not None else float("nan")
            tb = bad_on.meta["time_offset"]
            tn = nom_on.meta["time_offset"] if nom_on is not None else {"final_s": float("nan"), "sigma_s": 1.0}
            err = tb["final_s"] - a.offset
            errs.append(abs(err))
            r_fault.append(a3 / a0)
            r_plain.append(a2 / a0)
            r_nom.append(a1 / a0)
            z_nom.append(tn["final_s"] / tn["sigma_s"])
            n = len(nom.states)
            cost.append(((t_on - t_nom) / n * 1e3, (t_bad - t_nom) / n * 1e3))
            print(f"{scen} seed {seed}: nominal td {tn['final_s'] * 1e3:+.2f} +- {tn['sigma_s'] * 1e3:.2f} ms "
                  f"(z {z_nom[-1]:+.2f}); faulted td {tb['final_s'] * 1e3:+.2f} +- {tb['sigma_s'] * 1e3:.2f} ms "
                  f"(err {err * 1e3:+.2f}); ATE m: nominal {a0:.4f} nominal+td {a1:.4f} fault {a2:.4f} "
                  f"fault+td {a3:.4f} (ratio {a3 / a0:.3f}); +ms/kf {cost[-1][0]:.2f}/{cost[-1][1]:.2f}",
                  flush=True)
        e = np.array(errs) * 1e3
        print(f"== {scen} ({a.estimator}, {a.seeds} seeds): |td err| mean {e.mean():.2f} max {e.max():.2f} ms; "
              f"ATE ratio fault+td/nominal mean {np.mean(r_fault):.3f} max {np.max(r_fault):.3f}; "
              f"fault without td/nominal mean {np.mean(r_plain):.3f}; nominal+td/nominal mean {np.mean(r_nom):.3f} "
              f"max {np.max(r_nom):.3f}; nominal |z| max {np.max(np.abs(z_nom)):.2f}; extra ms per keyframe "
              f"{np.mean([c[0] for c in cost]):.2f} (nominal) {np.mean([c[1] for c in cost]):.2f} (faulted)",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
