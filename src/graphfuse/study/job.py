"""One job, pure: `run_job` reads the scenario's cached bag (`make_bag`), checks it, injects the faults, runs the
estimator through `registry.run_estimator` (truth split off first), evaluates, and renames the complete job
folder into place. A worker reads each bag once and checks it once per distinct faults and parameters
(`study.cache`); every job still gets its own copy of the Recording, so the order of jobs changes no result."""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import time
import traceback
from pathlib import Path

import numpy as np

from graphfuse import registry
from graphfuse.atomic import atomic_path
from graphfuse.estimate_log import Level
from graphfuse.io.results import (
    CheckFinding,
    CheckSummary,
    JobChecks,
    JobInfo,
    JobRecord,
)
from graphfuse.study.cache import cached_bag, single_threaded_blas
from graphfuse.study.plan import BagJob, Job, code_version, load_estimator

JOB_FILES = ("metrics.json", "trajectory.tum", "log.npz", "series.npz")   # + trajectory_smoothed.tum (smoothers)
NS = 1_000_000_000
# What a study keeps of a job, beside metrics.json (every number, from the full-rate estimate): the full-rate
# trajectories as TUM (evo's input), and for the report's plots a log and series thinned to PLOT_ROWS rows
# (a panel is a few hundred pixels wide) in float32.
PLOT_ROWS = 600
TUM_DECIMALS = (6, 9)         # 1 um, quaternion 1e-9: far below any estimator's error, a third of repr's size


def truth_tum_path(bag_path: str | Path) -> Path:
    """The ground truth of a study's cached bag as TUM, beside it: the reference for `evo_ape` on a job's TUM."""
    return Path(str(bag_path) + ".truth.tum")


def make_bag(bag: BagJob) -> str:
    """Simulate a scenario and write its bag (zstd chunks) and its truth TUM (atomically; nothing if there)."""
    from graphfuse.io.bag import write_bag
    from graphfuse.io.tum import write_odometry_tum
    from graphfuse.sim import load_scenario, simulate

    truth = truth_tum_path(bag.bag_path)
    if not Path(bag.bag_path).exists() or not truth.exists():
        with single_threaded_blas():
            rec = simulate(load_scenario(bag.scenario_path), seed=bag.seed)
        write_odometry_tum(truth, rec["/ground_truth/odom"], TUM_DECIMALS)
        write_bag(rec, bag.bag_path, compress=True)
    return bag.bag_path


def event_windows(faults: list, kidnaps: list, start_ns: int) -> list[tuple[int, int]]:
    """Windows [t0, t1] (ns) after which recovery is measured: input dropouts from the applied faults, and the
    instants of kidnaps (truth metadata, for evaluation only). Their times are seconds from the bag start."""
    out = [(start_ns + int(round(f["start"] * NS)), start_ns + int(round(f["end"] * NS)))
           for f in faults if f.get("kind") == "dropout"]
    out += [(start_ns + int(round(k["time"] * NS)),) * 2 for k in kidnaps]
    return sorted(out)


def _check_summary(report) -> CheckSummary:
    d = report.to_dict()
    return CheckSummary(d["summary"], [CheckFinding(f["level"], f["topic"], f["code"], f["message"])
                                       for f in d["findings"] if f["level"] != "ok"])


def run_job(job: Job) -> dict:
    """Run one job and rename its complete folder into place; returns a short status record. BLAS runs with one
    thread meanwhile (`single_threaded_blas`): the numbers do not depend on the core count or the executor."""
    with single_threaded_blas():
        return _run_job(job)


def _run_job(job: Job) -> dict:
    from graphfuse.estimate_log import EstimateLog
    from graphfuse.faults import apply_faults
    from graphfuse.metrics import EvaluationOptions, evaluate, truth_from_recording
    from graphfuse.io.rl_params import RlParams

    if job.recorded:
        from graphfuse.study.recorded import run_recorded_job
        return run_recorded_job(job)
    if job.mission:
        from graphfuse.study.navigation import run_mission_job
        return run_mission_job(job)
    t_job = time.perf_counter()
    record = JobRecord(job=JobInfo(job.key, job.study, job.scenario, job.scenario_path, job.seed, job.fault,
                                   list(job.inject), job.estimator, job.entry, job.config_path, dict(job.options),
                                   code_version(job.entry), repair=job.repair))
    log: EstimateLog | None = None
    try:
        bag = cached_bag(job.bag_path)          # read once per worker; this job's own copy
        rec = bag.copy()
        start_ns = rec.start_ns
        check_input = bag.check(_faults_key(()), rec)
        faulted = apply_faults(rec, list(job.inject))
        est = load_estimator(job.estimator, job.entry)
        cfg = est.load_config(job.config_path, **dict(job.options))
        rl = getattr(cfg, "params", None)
        rl = rl if isinstance(rl, RlParams) else None
        check_faulted = bag.check(_faults_key(job.inject), faulted, rl)     # = check_input when nothing changed
        repairs, refusals = [], []
        if job.repair:
            from graphfuse.repair import repair_recording
            fixed = repair_recording(faulted, check_faulted, rl_params=rl)
            faulted = fixed.recording      # what the estimator sees; check.faulted keeps the faults' signature
            repairs = [c.to_dict() | {"message": c.message} for c in fixed.corrections]
            refusals = [r.to_dict() for r in fixed.refusals]
        inputs, truth = faulted.split_truth()      # truth for the evaluation only
        chatter = io.StringIO()       # an estimator's prints go to the record, not over the progress bar
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            t0 = time.perf_counter()
            log = registry.run_estimator(est, faulted, cfg)     # the one truth split: it never sees truth
            runtime = time.perf_counter() - t0
        applied = faulted.metadata.get("faults") or []
        windows = event_windows(applied, truth.metadata.get("kidnap") or [], start_ns)
        opts = EvaluationOptions(**dict(job.evaluation), dropouts=windows)
        tr = truth_from_recording(truth, opts)       # once: the evaluation and the plotted series share it
        m = evaluate(log, tr, opts, inputs)
        health = None
        if log.meta.get("health"):
            from graphfuse.metrics.health import health_result
            # a whole-bag fault starts with the bag; a dropout at its window
            health = health_result(log.meta["health"], start_ns, (windows[0][0] if windows else start_ns)
                                   if applied else None)
        record = dataclasses.replace(
            record, status="ok", start_ns=int(start_ns), end_ns=int(rec.end_ns), faults_applied=applied, health=health,
            fault_windows_s=[[(a - start_ns) / NS, (b - start_ns) / NS] for a, b in windows], runtime_s=runtime,
            check=JobChecks(_check_summary(check_input), _check_summary(check_faulted)),
            diagnostics=_diagnostic_counts(log), resets=log.meta.get("resets"),
            time_offset_s=(log.meta.get("time_offset") or {}).get("final_s"),
            time_offset_sigma_s=(log.meta.get("time_offset") or {}).get("sigma_s"),
            estimator_output=chatter.getvalue()[-4000:], metrics=m, repairs=repairs, repair_refusals=refusals)
        series = _series_arrays(m, tr)
    except Exception as e:        # a failing estimator is a result to report, not a crash of the study
        record, series = failed(record, e), None
    return finish_job(job, record, log, series, t_job)


def _faults_key(inject) -> tuple:
    """What a check of the bag depends on besides the bag and the parameters: the faults injected, in order."""
    return ("faults", json.dumps(list(inject), sort_keys=True, default=str))


def failed(record: JobRecord, e: Exception) -> JobRecord:
    """The record of a job whose estimator or evaluation raised: the error in one line, and its traceback."""
    return dataclasses.replace(record, status="failed", error=f"{type(e).__name__}: {' '.join(str(e).split())}",
                               traceback=traceback.format_exc(limit=8))


def finish_job(job: Job, record: JobRecord, log, series: dict | None, t_job: float) -> dict:
    """Write the job folder and return the short status record the runner collects."""
    record.job_wall_s = time.perf_counter() - t_job
    write_job_folder(Path(job.out_dir), record, log, series)
    return {"label": job.label, "status": record.status, "error": record.error}


def write_job_folder(out_dir: Path, record: JobRecord, log, series: dict | None) -> None:
    """The job folder, renamed into place complete: metrics.json, and with a result the full-rate trajectory TUM
    files and the thinned plotting log and series (see PLOT_ROWS)."""
    from graphfuse.io.tum import write_states_tum

    with atomic_path(out_dir) as d:
        d.mkdir()
        if log is not None and series is not None:
            write_states_tum(d / "trajectory.tum", log.states, TUM_DECIMALS)
            if log.smoothed is not None and len(log.smoothed):
                write_states_tum(d / "trajectory_smoothed.tum", log.smoothed, TUM_DECIMALS)
            log.thinned(PLOT_ROWS, PLOT_ROWS).save(d / "log.npz", single=True)
            np.savez_compressed(d / "series.npz", **_thinned_series(series, PLOT_ROWS))
        (d / "metrics.json").write_text(json.dumps(record.to_dict(), indent=1, sort_keys=True, allow_nan=False))


def _diagnostic_counts(log) -> dict:
    d = log.diagnostics
    if d is None or len(d) == 0:
        return {}
    out: dict[str, int] = {}
    for lvl, src in zip(d.level.tolist(), d.source.tolist()):
        k = f"{Level(min(max(int(lvl), 0), 2)).name} {src}"
        out[k] = out.get(k, 0) + 1
    return out


def _thinned_series(series: dict, rows: int) -> dict:
    """Each series at most `rows` rows, picked evenly in index (arrays of one length share the picks), float32."""
    out = {}
    for k, v in series.items():
        if v.ndim and len(v) > rows:
            v = v[np.unique(np.linspace(0, len(v) - 1, rows).round().astype(np.int64))]
        out[k] = v.astype(np.float32) if v.dtype == np.float64 else v
    return out


def _series_arrays(m, truth, opts=None) -> dict:
    """What the report plots besides the log: the evaluation series and the truth at the same stamps (`truth`: the
    metrics Truth the evaluation used, or the truth Recording and the evaluation options)."""
    from graphfuse.metrics import truth_from_recording
    from graphfuse.metrics.truth import Truth

    tr = truth if isinstance(truth, Truth) else truth_from_recording(truth, opts)
    out = {"truth.t": tr.t, "truth.pose": tr.pose}
    for which in ("online", "smoothed"):
        tm = getattr(m, which)
        if tm is None or not tm.series:
            continue
        for k, v in tm.series.items():
            if isinstance(v, dict):
                for kk, vv in v.items():
                    out[f"{which}.{k}.{kk}"] = np.asarray(vv)
            else:
                out[f"{which}.{k}"] = np.asarray(v)
    for name in ("gyro_bias", "accel_bias"):
        if getattr(tr, name) is not None:
            out[f"truth.{name}.t"] = getattr(tr, name + "_t")
            out[f"truth.{name}"] = getattr(tr, name)
    return out
