"""EKF benchmark on long_run: filter cycles per second, real-time factor, and the same predict/update sequence
through our Ekf versus filterpy's ExtendedKalmanFilter. Prints numbers and ratios (not part of the tests).

    .venv/bin/python benchmarks/bench_ekf.py [scenario.toml] [--repeat N] [--profile]

Every timing is the best of N runs (default 5), and each is interleaved with its reference (the full run with
the fast update against the same run with the textbook update; ours against filterpy's on the same sequence),
so that a busy machine slows both alike; wall-clock and process CPU time are both shown (on a shared machine
the CPU time is the steadier of the two). BLAS is held to one thread (unless the environment says otherwise):
these are 15x15 matrices, and idle BLAS threads spinning would only add to the CPU time of both.

--profile adds what does not depend on the machine's load: function calls per cycle (cProfile's count, numpy's
methods included) and the functions that take the time. --numba measures the compiled-kernel option
(benchmarks/ekf_numba_option.py; numba is not a dependency, see there) on the same sequence and on the full run,
with what it costs a process to start (import, compile or cache load).
"""
import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import cProfile  # noqa: E402
import pstats  # noqa: E402
import time  # noqa: E402
from pathlib import Path

import numpy as np  # noqa: E402

from baselines.ekf import EKF  # noqa: E402
from baselines.ekf.filter import Ekf  # noqa: E402
from graphfuse.sim import load_scenario, simulate  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def best_of(fn, repeat):
    """(best wall seconds, best CPU seconds) of `repeat` calls."""
    wall = cpu = np.inf
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        wall, cpu = min(wall, time.perf_counter() - w), min(cpu, time.process_time() - c)
    return wall, cpu


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "long_run.toml"))
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--profile", action="store_true", help="calls per cycle and the top functions (cProfile)")
    ap.add_argument("--numba", action="store_true", help="also measure the compiled-kernel option (needs numba)")
    args = ap.parse_args()
    rec = simulate(load_scenario(args.scenario), seed=0)
    inputs, _ = rec.split_truth()
    duration = (inputs.end_ns - inputs.start_ns) * 1e-9
    cfg = EKF.load_config(None)

    # Record the exact predict/update sequence of one run.
    ops = []
    orig_p, orig_u = Ekf.predict, Ekf.update

    def rp(self, dt):
        ops.append(("p", dt))
        return orig_p(self, dt)

    def ru(self, z, H, R, angle_rows=None, threshold=np.inf, model=None):
        ops.append(("u", z.copy(), H, R.copy(), model))
        return orig_u(self, z, H, R, angle_rows, threshold, model)

    Ekf.predict, Ekf.update = rp, ru
    try:
        log = EKF.run(inputs, cfg)
    finally:
        Ekf.predict, Ekf.update = orig_p, orig_u
    cycles = int(round(duration * cfg.params.frequency))
    print(f"scenario {Path(args.scenario).name}: {duration:.1f} s of data, {cycles} cycles, "
          f"{len(log.innovations)} updates; best of {args.repeat}")
    def textbook(self, z, H, R, angle_rows=None, threshold=np.inf, model=None):
        return self.update_textbook(z, H, R, angle_rows, threshold)

    def run_textbook(c):
        Ekf.update = textbook
        try:
            return EKF.run(inputs, c)
        finally:
            Ekf.update = orig_u

    for label, c in (("full run (prepare + loop + log)", cfg),
                     ("full run without storing gains", EKF.load_config(None, record_gain=False))):
        t_fast = t_text = np.array([np.inf, np.inf])
        for _ in range(args.repeat):      # interleaved with the reference: the same run, textbook update
            t_fast = np.minimum(t_fast, best_of(lambda: EKF.run(inputs, c), 1))
            t_text = np.minimum(t_text, best_of(lambda: run_textbook(c), 1))
        (wall, cpu), (_, cpu_ref) = t_fast, t_text
        print(f"{label}: wall {wall:.3f} s -> {cycles / wall:.0f} cycles/s, {duration / wall:.0f}x real time; "
              f"CPU {cpu:.3f} s -> {cycles / cpu:.0f} cycles/s, {duration / cpu:.0f}x (target >= 300x); "
              f"reference (textbook update) CPU {cpu_ref:.3f} s, {duration / cpu_ref:.0f}x: ratio {cpu_ref / cpu:.2f}x")
    a, b = EKF.run(inputs, cfg).states, run_textbook(cfg).states
    print(f"fast vs textbook full run: max |d pose| {np.abs(a.pose - b.pose).max():.2e}, max |d pose_cov| "
          f"{np.abs(a.pose_cov - b.pose_cov).max():.2e}, max |d twist| {np.abs(a.twist - b.twist).max():.2e}")
    if args.profile:
        prof = cProfile.Profile()
        prof.enable()
        EKF.run(inputs, cfg)
        prof.disable()
        st = pstats.Stats(prof)
        print(f"profile of one full run: {st.total_calls} function calls, {st.total_calls / cycles:.1f} per cycle; "
              f"top 12 by own time (cProfile's overhead inflates the times; the counts are exact):")
        rows = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:12]
        for (file, line, fn), (_, ncalls, tottime, cumtime, _) in rows:
            where = f"{Path(file).name}:{line}({fn})" if line else fn
            print(f"  {ncalls:8d} calls {ncalls / cycles:6.2f}/cycle  own {tottime:6.3f} s  cum {cumtime:6.3f} s  {where}")

    p = cfg.params
    n_p = sum(1 for o in ops if o[0] == "p")

    def run_ours():
        ours = Ekf(p.process_noise_covariance, p.initial_estimate_covariance, p.initial_state)
        for o in ops:
            if o[0] == "p":
                ours.predict(o[1])
            else:
                ours.update(o[1], o[2], o[3], model=o[4])
        return ours

    try:
        from filterpy.kalman import ExtendedKalmanFilter
    except ImportError:
        print("filterpy not installed: skipping the comparison")
        return

    def run_ref():
        ref = ExtendedKalmanFilter(dim_x=15, dim_z=1)
        ref.x, ref.P = p.initial_state.copy(), p.initial_estimate_covariance.copy()
        helper = Ekf(p.process_noise_covariance, p.initial_estimate_covariance, p.initial_state)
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
        return ref

    t_ours = t_ref = np.array([np.inf, np.inf])
    for _ in range(args.repeat):          # interleaved: a load spike hits both
        t_ours = np.minimum(t_ours, best_of(run_ours, 1))
        t_ref = np.minimum(t_ref, best_of(run_ref, 1))
    dx = np.abs(run_ours().x - run_ref().x).max()
    print(f"same {n_p} predicts + {len(ops) - n_p} updates: ours {t_ours[0]:.3f} s, filterpy {t_ref[0]:.3f} s "
          f"(wall), ratio {t_ref[0] / t_ours[0]:.2f}x; CPU ours {t_ours[1]:.3f} s, filterpy {t_ref[1]:.3f} s, "
          f"ratio {t_ref[1] / t_ours[1]:.2f}x (target >= 2x); final |dx| = {dx:.2e}")
    if args.numba:
        numba_option(args, inputs, cfg, duration, run_ours, run_ref)


def numba_option(args, inputs, cfg, duration, run_ours, run_ref):
    """The compiled-kernel option on the same sequence (against ours and filterpy) and on the full run."""
    c = time.process_time()
    try:
        import numba  # noqa: F401
    except ImportError:
        print("--numba: numba is not installed (pip install --target DIR numba llvmlite; PYTHONPATH=DIR)")
        return
    t_import = time.process_time() - c
    import ekf_numba_option as opt
    with opt.patched():
        c = time.process_time()
        run_ours()                     # the first call compiles the kernels, or loads them from numba's cache
        t_first = time.process_time() - c
    t_k = t_o = t_f = np.array([np.inf, np.inf])
    for _ in range(args.repeat):
        with opt.patched():
            t_k = np.minimum(t_k, best_of(run_ours, 1))
        t_o = np.minimum(t_o, best_of(run_ours, 1))
        t_f = np.minimum(t_f, best_of(run_ref, 1))
    with opt.patched():
        k = run_ours()
    o = run_ours()
    print(f"numba option: import {t_import:.2f} s CPU, first call (compile or cache load) {t_first:.2f} s CPU; same "
          f"sequence CPU kernel {t_k[1]:.3f} s, ours {t_o[1]:.3f} s, filterpy {t_f[1]:.3f} s: kernel vs ours "
          f"{t_o[1] / t_k[1]:.2f}x, vs filterpy {t_f[1] / t_k[1]:.2f}x; |dx| {np.abs(k.x - o.x).max():.2e}, "
          f"|dP| {np.abs(k.P - o.P).max():.2e}")
    t_k = t_o = np.array([np.inf, np.inf])
    for _ in range(args.repeat):
        with opt.patched():
            t_k = np.minimum(t_k, best_of(lambda: EKF.run(inputs, cfg), 1))
        t_o = np.minimum(t_o, best_of(lambda: EKF.run(inputs, cfg), 1))
    print(f"numba option, full run: CPU {t_k[1]:.3f} s, {duration / t_k[1]:.0f}x real time (numpy {t_o[1]:.3f} s, "
          f"{duration / t_o[1]:.0f}x: ratio {t_o[1] / t_k[1]:.2f}x); with a process's import + first call: "
          f"{duration / (t_k[1] + t_import + t_first):.0f}x")


if __name__ == "__main__":
    main()
