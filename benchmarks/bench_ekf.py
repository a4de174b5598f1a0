"""EKF benchmark on long_run: filter cycles per second, real-time factor, and the same predict/update sequence
through our Ekf versus filterpy's ExtendedKalmanFilter. Prints numbers and ratios (not part of the tests).

    .venv/bin/python benchmarks/bench_ekf.py [scenario.toml]
"""
import sys
import time
from pathlib import Path

import numpy as np

from baselines.ekf import EKF
from baselines.ekf.filter import Ekf
from graphfuse.sim import load_scenario, simulate

ROOT = Path(__file__).resolve().parents[1]


def main():
    scenario = sys.argv[1] if len(sys.argv) > 1 else ROOT / "scenarios" / "long_run.toml"
    rec = simulate(load_scenario(scenario), seed=0)
    inputs, _ = rec.split_truth()
    duration = (inputs.end_ns - inputs.start_ns) * 1e-9
    cfg = EKF.load_config(None)

    # Record the exact predict/update sequence of one run.
    ops = []
    orig_p, orig_u = Ekf.predict, Ekf.update

    def rp(self, dt):
        ops.append(("p", dt))
        return orig_p(self, dt)

    def ru(self, z, H, R, angle_rows=None, threshold=np.inf):
        ops.append(("u", z.copy(), H, R.copy()))
        return orig_u(self, z, H, R, angle_rows, threshold)

    Ekf.predict, Ekf.update = rp, ru
    try:
        log = EKF.run(inputs, cfg)
    finally:
        Ekf.predict, Ekf.update = orig_p, orig_u
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        log = EKF.run(inputs, cfg)
        best = min(best, time.perf_counter() - t)
    cycles = int(round(duration * cfg.params.frequency))
    print(f"scenario {Path(scenario).name}: {duration:.1f} s of data, {cycles} cycles, {len(log.innovations)} updates")
    print(f"full run (prepare + loop + log): {best:.3f} s  -> {cycles / best:.0f} cycles/s, "
          f"{duration / best:.0f}x real time (target >= 300x)")
    for record_gain in (False,):
        c2 = EKF.load_config(None, record_gain=record_gain)
        t = time.perf_counter()
        EKF.run(inputs, c2)
        d = time.perf_counter() - t
        print(f"full run without storing gains: {d:.3f} s -> {duration / d:.0f}x real time")

    p = cfg.params
    n_p = sum(1 for o in ops if o[0] == "p")
    ours = Ekf(p.process_noise_covariance, p.initial_estimate_covariance, p.initial_state)
    t = time.perf_counter()
    for o in ops:
        if o[0] == "p":
            ours.predict(o[1])
        else:
            ours.update(o[1], o[2], o[3])
    t_ours = time.perf_counter() - t

    try:
        from filterpy.kalman import ExtendedKalmanFilter
    except ImportError:
        print("filterpy not installed: skipping the comparison")
        return
    ref = ExtendedKalmanFilter(dim_x=15, dim_z=1)
    ref.x, ref.P = p.initial_state.copy(), p.initial_estimate_covariance.copy()
    helper = Ekf(p.process_noise_covariance, p.initial_estimate_covariance, p.initial_state)
    t = time.perf_counter()
    for o in ops:
        if o[0] == "p":
            # filterpy needs F and f(x) from the user: the same motion model, called the same way.
            xf, F = helper.transfer(o[1], ref.x)
            ref.F, ref.Q = F, p.process_noise_covariance * o[1]
            ref.predict_x = lambda u=0, xf=xf: setattr(ref, "x", xf)
            ref.predict()
        else:
            H = o[2]
            ref.update(o[1], HJacobian=lambda x, H=H: H, Hx=lambda x, H=H: H @ x, R=o[3])
    t_ref = time.perf_counter() - t
    print(f"same {n_p} predicts + {len(ops) - n_p} updates: ours {t_ours:.3f} s, filterpy {t_ref:.3f} s, "
          f"ratio {t_ref / t_ours:.2f}x (target >= 2x); final |dx| = {np.abs(ours.x - ref.x).max():.2e}")


if __name__ == "__main__":
    main()
