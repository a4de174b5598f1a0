"""One job on a recorded bag (a study's [[recording]] entry): read the bag, mark a truth-topic reference as
evaluation-only, check the estimator's inputs, run the estimator through `registry.run_estimator` (truth split
off first), evaluate against the reference (a trajectory and/or an end-point target; NIS and innovations need
none), and rename the complete job folder into place, like `run_job` does for a simulated one."""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import time

import numpy as np

from graphfuse import registry
from graphfuse.io.results import JobChecks, JobInfo, JobRecord
from graphfuse.study.plan import Job, code_version, load_estimator


def run_recorded_job(job: Job) -> dict:
    from graphfuse.contracts import check_recording
    from graphfuse.estimate_log import EstimateLog
    from graphfuse.io.bag import read_bag
    from graphfuse.io.reference import truth_from_tum, truth_from_topic
    from graphfuse.io.rl_params import RlParams
    from graphfuse.metrics import EndTarget, EvaluationOptions, evaluate
    from graphfuse.study.job import _check_summary, _diagnostic_counts, failed, finish_job

    t_job = time.perf_counter()
    ref = json.loads(job.reference) if job.reference else {}
    record = JobRecord(job=JobInfo(job.key, job.study, job.scenario, job.scenario_path, job.seed, job.fault, [],
                                   job.estimator, job.entry, job.config_path, dict(job.options),
                                   code_version(job.entry), reference=ref))
    log: EstimateLog | None = None
    try:
        rec = read_bag(job.bag_path)
        opts = EvaluationOptions(**dict(job.evaluation))
        truth = None
        if ref.get("truth_topic"):
            truth = truth_from_topic(rec, ref["truth_topic"], job.bag_path)
            if ref.get("frame"):
                truth.frame = ref["frame"]
            rec.mark_truth(ref["truth_topic"])            # evaluation-only, like /ground_truth/*
        elif ref.get("tum"):
            truth = truth_from_tum(ref["tum"], ref.get("frame") or "")
        target = EndTarget(tuple(ref["target"]), float(ref["tolerance_m"]), ref.get("frame") or "",
                           ref.get("what") or "") if ref.get("target") else None
        est = load_estimator(job.estimator, job.entry)
        cfg = est.load_config(job.config_path, **dict(job.options))
        rl = getattr(cfg, "params", None)
        inputs, _ = rec.split_truth()
        checked = _check_summary(check_recording(inputs, rl if isinstance(rl, RlParams) else None))
        chatter = io.StringIO()
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            t0 = time.perf_counter()
            log = registry.run_estimator(est, rec, cfg)     # the one truth split: it never sees the reference
            runtime = time.perf_counter() - t0
        m = evaluate(log, truth, opts, inputs, target)
        record = dataclasses.replace(
            record, status="ok", start_ns=int(rec.start_ns), end_ns=int(rec.end_ns), runtime_s=runtime,
            check=JobChecks(checked, checked), diagnostics=_diagnostic_counts(log), resets=log.meta.get("resets"),
            time_offset_s=(log.meta.get("time_offset") or {}).get("final_s"),
            time_offset_sigma_s=(log.meta.get("time_offset") or {}).get("sigma_s"),
            estimator_output=chatter.getvalue()[-4000:], metrics=m)
        series = _series(m, truth)
    except Exception as e:        # a failing job is a result to report, not a crash of the study
        record, series = failed(record, e), None
    return finish_job(job, record, log, series, t_job)


def _series(m, truth) -> dict:
    """The evaluation's time series and the reference at its own stamps (empty arrays without a reference)."""
    out = {"truth.t": np.zeros(0, np.int64) if truth is None else truth.t,
           "truth.pose": np.zeros((0, 6)) if truth is None else truth.pose}
    for which in ("online", "smoothed"):
        tm = getattr(m, which)
        for k, v in (tm.series if tm is not None else {}).items():
            if isinstance(v, dict):
                for kk, vv in v.items():
                    out[f"{which}.{k}.{kk}"] = np.asarray(vv)
            else:
                out[f"{which}.{k}"] = np.asarray(v)
    return out
