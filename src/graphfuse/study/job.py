"""One job, pure: `run_job` reads the scenario's cached bag (`make_bag`), checks it, injects the faults, runs the
estimator through `registry.run_estimator` (truth split off first), evaluates, and renames the complete job
folder into place."""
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
from graphfuse.study.plan import BagJob, Job, code_version, load_estimator

JOB_FILES = ("metrics.json", "trajectory.tum", "log.npz", "series.npz")
NS = 1_000_000_000


def make_bag(bag: BagJob) -> str:
    """Simulate a scenario and write its bag (atomically; nothing if it is already there)."""
    from graphfuse.io.bag import write_bag
    from graphfuse.sim import load_scenario, simulate

    if not Path(bag.bag_path).exists():
        write_bag(simulate(load_scenario(bag.scenario_path), seed=bag.seed), bag.bag_path)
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
    """Run one job and rename its complete folder into place; returns a short status record."""
    from graphfuse.contracts import check_recording
    from graphfuse.estimate_log import EstimateLog
    from graphfuse.faults import apply_faults
    from graphfuse.io.bag import read_bag
    from graphfuse.io.tum import write_states_tum
    from graphfuse.metrics import EvaluationOptions, evaluate
    from graphfuse.io.rl_params import RlParams

    if job.recorded:
        from graphfuse.study.recorded import run_recorded_job
        return run_recorded_job(job)
    t_job = time.perf_counter()
    record = JobRecord(job=JobInfo(job.key, job.study, job.scenario, job.scenario_path, job.seed, job.fault,
                                   list(job.inject), job.estimator, job.entry, job.config_path, dict(job.options),
                                   code_version(job.entry)))
    log: EstimateLog | None = None
    try:
        rec = read_bag(job.bag_path)
        start_ns = rec.start_ns
        check_input = check_recording(rec)
        faulted = apply_faults(rec, list(job.inject))
        est = load_estimator(job.estimator, job.entry)
        cfg = est.load_config(job.config_path, **dict(job.options))
        rl = getattr(cfg, "params", None)
        check_faulted = check_recording(faulted, rl if isinstance(rl, RlParams) else None)
        inputs, truth = faulted.split_truth()      # truth for the evaluation only
        chatter = io.StringIO()       # an estimator's prints go to the record, not over the progress bar
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            t0 = time.perf_counter()
            log = registry.run_estimator(est, faulted, cfg)     # the one truth split: it never sees truth
            runtime = time.perf_counter() - t0
        applied = faulted.metadata.get("faults") or []
        windows = event_windows(applied, truth.metadata.get("kidnap") or [], start_ns)
        opts = EvaluationOptions(**dict(job.evaluation), dropouts=windows)
        m = evaluate(log, truth, opts, inputs)
        record = dataclasses.replace(
            record, status="ok", start_ns=int(start_ns), end_ns=int(rec.end_ns), faults_applied=applied,
            fault_windows_s=[[(a - start_ns) / NS, (b - start_ns) / NS] for a, b in windows], runtime_s=runtime,
            check=JobChecks(_check_summary(check_input), _check_summary(check_faulted)),
            diagnostics=_diagnostic_counts(log), resets=log.meta.get("resets"),
            estimator_output=chatter.getvalue()[-4000:], metrics=m)
        series = _series_arrays(m, truth, opts)
    except Exception as e:        # a failing estimator is a result to report, not a crash of the study
        record = dataclasses.replace(record, status="failed", error=f"{type(e).__name__}: {' '.join(str(e).split())}",
                                     traceback=traceback.format_exc(limit=8))
        series = None
    record.job_wall_s = time.perf_counter() - t_job
    with atomic_path(Path(job.out_dir)) as d:
        d.mkdir()
        if log is not None and series is not None:
            log.save(d / "log.npz")
            write_states_tum(d / "trajectory.tum", log.states)
            np.savez_compressed(d / "series.npz", **series)
        (d / "metrics.json").write_text(json.dumps(record.to_dict(), indent=1, sort_keys=True, allow_nan=False))
    return {"label": job.label, "status": record.status, "error": record.error}


def _diagnostic_counts(log) -> dict:
    d = log.diagnostics
    if d is None or len(d) == 0:
        return {}
    out: dict[str, int] = {}
    for lvl, src in zip(d.level.tolist(), d.source.tolist()):
        k = f"{Level(min(max(int(lvl), 0), 2)).name} {src}"
        out[k] = out.get(k, 0) + 1
    return out


def _series_arrays(m, truth, opts) -> dict:
    """What the report plots besides the log: the evaluation series and the truth at the same stamps."""
    from graphfuse.metrics import truth_from_recording

    tr = truth_from_recording(truth, opts)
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
