"""The one registry through which graphfuse finds estimators.

Estimators are declared as entry points in the group `graphfuse.estimators` (see pyproject.toml), each an
object with `name`, `load_config(path: str | None) -> config` and `run(inputs: Recording, config) -> EstimateLog`.
`run_estimator` is the only way the study runner and the CLI call one: it splits ground truth off first, so
no estimator can ever see it.
"""
from __future__ import annotations

from importlib.metadata import entry_points
from typing import Protocol

from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import EstimateLog
from graphfuse.recording import Recording

GROUP = "graphfuse.estimators"


class Estimator(Protocol):
    name: str

    def load_config(self, path: str | None, **options): ...

    def run(self, inputs: Recording, config) -> EstimateLog: ...


def available() -> list[str]:
    return sorted(ep.name for ep in entry_points(group=GROUP))


def get(name: str) -> Estimator:
    eps = {ep.name: ep for ep in entry_points(group=GROUP)}
    if name not in eps:
        raise GraphfuseError(f"unknown estimator '{name}'; available: {', '.join(sorted(eps)) or 'none'}")
    return eps[name].load()


def run_estimator(estimator: str | Estimator, recording: Recording, config) -> EstimateLog:
    """Run an estimator (by name, or the object a study entry loaded) on the inputs of `recording`: ground truth
    is split off here, and the estimator gets its own copy, so the caller's recording stays as recorded."""
    inputs, _truth = recording.split_truth()
    est = get(estimator) if isinstance(estimator, str) else estimator
    return est.run(inputs.copy(), config)
