"""Ground truth is evaluation-only: an estimator run through the registry cannot see it."""
from __future__ import annotations

from graphfuse import registry
from graphfuse.estimate_log import DiagnosticRecorder, EstimateLog, InnovationRecorder, StateRecorder


class Spy:
    name = "spy"
    seen = None

    def load_config(self, path, **options):
        return {}

    def run(self, inputs, config):
        Spy.seen = inputs
        return EstimateLog("spy", "odom", "base_link", StateRecorder().build(), InnovationRecorder().build(),
                           DiagnosticRecorder().build())


def test_estimators_never_see_truth(monkeypatch, simulated):
    rec = simulated("straight_turn_straight")
    rec.metadata["faults"] = [{"kind": "dropout", "topic": "/imu/data", "start": 10.0, "end": 20.0}]
    assert any(n.startswith("/ground_truth/") for n in rec.topics)
    assert rec.metadata["scenario"]["sensors"]["imu"]["gyro_bias"] == [0.0, 0.0, 0.01]
    monkeypatch.setattr(registry, "get", lambda name: Spy())
    registry.run_estimator("spy", rec, {})
    seen = Spy.seen
    assert seen is not None
    assert not any(n.startswith("/ground_truth/") for n in seen.topics)
    assert {"/wheel/odom", "/imu/data", "/scan", "/tf_static"} <= set(seen.topics)
    # The scenario text carries the true biases: it is truth too.
    assert "scenario" not in seen.metadata and "seed" not in seen.metadata and "faults" not in seen.metadata
    assert "0.01" not in repr(seen.metadata)
    # The caller's recording is untouched.
    assert "/ground_truth/odom" in rec.topics


def test_the_study_runs_estimators_through_the_one_truth_split(monkeypatch, tmp_path):
    """The path that produces the committed results (study.run_job) goes through registry.run_estimator too:
    the estimator gets the inputs without truth, and the job's metrics are still computed against truth."""
    import json
    from pathlib import Path

    from graphfuse import study
    tiny = Path(__file__).resolve().parent / "data" / "study_tiny.toml"
    plan = study.plan_study(study.load_study(tiny), tmp_path)
    study.make_bag(plan.bags[0])
    calls = []
    real = registry.run_estimator

    def spying(est, recording, config):
        calls.append(est)
        return real(Spy(), recording, config)
    monkeypatch.setattr(registry, "run_estimator", spying)
    job = plan.jobs[0]
    study.run_job(job)
    assert len(calls) == 1
    seen = Spy.seen
    assert not any(n.startswith("/ground_truth/") for n in seen.topics) and "scenario" not in seen.metadata
    rec = json.loads((Path(job.out_dir) / "metrics.json").read_text())
    assert rec["status"] == "ok" and rec["metrics"]["online"]["association"]["n_truth"] > 0
