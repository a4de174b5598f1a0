"""One closed-loop job of a study's mission scenario (a scenario with [mission]): `drive_mission` steered on the
estimator's streaming form (`registry.stream_estimator`: truth split off, the same config as an open-loop job of
the same case) with the case's faults applied causally, or on the truth (the truth-driven job, estimator "truth":
the upper bound, faults do not apply to it). No bag is cached: the mission is simulated as it is driven.

The job folder: metrics.json (a JobRecord whose `navigation` is the NavigationResult with the time and path ratios
to the truth-driven run of the same mission and seed, and whose `metrics` score the estimate against the run's
truth with graphfuse.metrics.evaluate, as for an open-loop job), trajectory.tum (the full-rate estimate; for the
truth-driven job the true path), and for the report the thinned log.npz and series.npz (the true trajectory
is series.npz's truth.pose). The closed-loop bag itself is not kept (about 1 MB a run); `drive_mission` gives it
again, byte for byte, from the same scenario, seed, faults and estimator.

The runner runs the truth-driven jobs first; a mission job reads its reference from the truth-driven job's folder
(same key), and drives the truth-driven run itself when that folder is not there (on a cluster that ran them out
of order): the same run, so the same ratios.
"""
from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np

from graphfuse.atomic import atomic_path
from graphfuse.io.results import JobChecks, JobInfo, JobRecord
from graphfuse.study.plan import TRUTH, Job, code_version, load_estimator


class TimedStream:
    """A registered estimator's streaming form for drive_mission that keeps the finished EstimateLog and the time
    spent inside the estimator (start, push, belief, finish)."""

    def __init__(self, estimator, config):
        self.estimator, self.config, self.name = estimator, config, estimator.name
        self.seconds, self.log, self._stream = 0.0, None, None

    def _timed(self, fn, *args):
        t0 = time.perf_counter()
        try:
            return fn(*args)
        finally:
            self.seconds += time.perf_counter() - t0

    def start(self, static) -> None:
        from graphfuse import registry
        self._stream = self._timed(registry.stream_estimator, self.estimator, static, self.config)

    def push(self, name, rows) -> None:
        self._timed(self._stream.push, name, rows)

    def belief(self, t_ns):
        return self._timed(self._stream.belief, t_ns)

    def finish(self):
        self.log = self._timed(self._stream.finish)
        return self.log


def _truth_series(truth_rec, opts) -> dict:
    from graphfuse.metrics import truth_from_recording
    tr = truth_from_recording(truth_rec, opts)
    return {"truth.t": tr.t, "truth.pose": tr.pose}


def reference_navigation(job: Job, sc: dict):
    """The truth-driven run's NavigationResult for `job`: from its job folder, or driven again."""
    from graphfuse.metrics.navigation import NavigationResult
    from graphfuse.sim.closed_loop import drive_mission
    p = Path(job.reference_dir) / "metrics.json"
    with contextlib.suppress(FileNotFoundError, json.JSONDecodeError, TypeError):
        d = json.loads(p.read_text())
        if d.get("status") == "ok" and d.get("job", {}).get("key") == job.reference_key and d.get("navigation"):
            return NavigationResult.from_dict(d["navigation"])
    return drive_mission(sc, seed=job.seed, estimator_name=TRUTH)[1]


def run_mission_job(job: Job) -> dict:
    from graphfuse.contracts import check_recording
    from graphfuse.metrics import EvaluationOptions, evaluate
    from graphfuse.sim import load_scenario
    from graphfuse.sim.closed_loop import drive_mission
    from graphfuse.study.job import (_check_summary, _diagnostic_counts, _series_arrays, _thinned_series,
                                     event_windows, failed, finish_job, PLOT_ROWS)

    t_job = time.perf_counter()
    record = JobRecord(job=JobInfo(job.key, job.study, job.scenario, job.scenario_path, job.seed, job.fault,
                                   list(job.inject), job.estimator, job.entry, job.config_path, dict(job.options),
                                   code_version(job.entry)))
    log, series = None, None
    try:
        sc = load_scenario(job.scenario_path)
        if job.estimator == TRUTH:
            t0 = time.perf_counter()
            rec, nav = drive_mission(sc, seed=job.seed, estimator_name=TRUTH)
            runtime = time.perf_counter() - t0
            _, truth = rec.split_truth()
            record = dataclasses.replace(record, status="ok", start_ns=int(rec.start_ns), end_ns=int(rec.end_ns),
                                         runtime_s=runtime, navigation=nav.with_reference(nav))
            series = _thinned_series(_truth_series(truth, EvaluationOptions(**dict(job.evaluation))), PLOT_ROWS)
            return _finish_truth(job, record, truth, series, t_job)
        est = load_estimator(job.estimator, job.entry)
        cfg = est.load_config(job.config_path, **dict(job.options))
        stream = TimedStream(est, cfg)
        chatter = io.StringIO()       # an estimator's prints go to the record, not over the progress bar
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            rec, nav = drive_mission(sc, seed=job.seed, estimator_stream_factory=lambda: stream,
                                     faults=list(job.inject), estimator_name=job.estimator)
        log = stream.log
        nav = nav.with_reference(reference_navigation(job, sc))
        inputs, truth = rec.split_truth()          # truth (and the belief, the estimator's outputs): evaluation only
        applied = rec.metadata.get("faults") or []
        windows = event_windows(applied, [], rec.start_ns)
        opts = EvaluationOptions(**dict(job.evaluation), dropouts=windows)
        m = evaluate(log, truth, opts, inputs)
        checked = _check_summary(check_recording(inputs))
        record = dataclasses.replace(
            record, status="ok", start_ns=int(rec.start_ns), end_ns=int(rec.end_ns), faults_applied=applied,
            fault_windows_s=[[(a - rec.start_ns) / 1e9, (b - rec.start_ns) / 1e9] for a, b in windows],
            runtime_s=stream.seconds, check=JobChecks(checked, checked), diagnostics=_diagnostic_counts(log),
            resets=log.meta.get("resets"),
            time_offset_s=(log.meta.get("time_offset") or {}).get("final_s"),
            time_offset_sigma_s=(log.meta.get("time_offset") or {}).get("sigma_s"),
            estimator_output=chatter.getvalue()[-4000:], metrics=m, navigation=nav)
        series = _series_arrays(m, truth, opts)
    except Exception as e:        # a failing job is a result to report, not a crash of the study
        record, series, log = failed(record, e), None, None
    return finish_job(job, record, log, series, t_job)


def _finish_truth(job: Job, record: JobRecord, truth, series: dict, t_job: float) -> dict:
    """The truth-driven job's folder: metrics.json, the true path as trajectory.tum, series.npz (thinned)."""
    from graphfuse.io.tum import write_odometry_tum
    from graphfuse.study.job import TUM_DECIMALS
    record.job_wall_s = time.perf_counter() - t_job
    with atomic_path(Path(job.out_dir)) as d:
        d.mkdir()
        write_odometry_tum(d / "trajectory.tum", truth["/ground_truth/odom"], TUM_DECIMALS)
        np.savez_compressed(d / "series.npz", **series)
        (d / "metrics.json").write_text(json.dumps(record.to_dict(), indent=1, sort_keys=True, allow_nan=False))
    return {"label": job.label, "status": record.status, "error": record.error}
