"""The one registry through which graphfuse finds estimators.

Estimators are declared as entry points in the group `graphfuse.estimators` (see pyproject.toml), each an
object with `name`, `load_config(path: str | None) -> config` and `run(inputs: Recording, config) -> EstimateLog`.
`run_estimator` is the only way the study runner and the CLI call one: it splits ground truth off first, so
no estimator can ever see it. `stream_estimator` is the closed-loop way in (graphfuse.streaming): the same split,
then a started streaming estimator that refuses truth topics on push.
"""
from __future__ import annotations

from importlib.metadata import entry_points
from typing import Protocol

from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import EstimateLog
from graphfuse.recording import TRUTH_TOPICS, Recording, Topic
from graphfuse.streaming import Belief, StreamingEstimator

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


class _TruthGuard:
    """A streaming estimator behind the truth split: push refuses the recording's evaluation-only topics (the
    ones `split_truth` sends to the truth side: /ground_truth/* and those named in its metadata)."""

    def __init__(self, est: StreamingEstimator, name: str, truth: set[str]):
        self._est, self.name, self._truth = est, name, truth

    def start(self, static: Recording) -> None:
        raise GraphfuseError(f"{self.name}: stream_estimator has started the estimator already")

    def push(self, name: str, rows: Topic) -> None:
        if name in self._truth:
            raise GraphfuseError(f"{self.name}: push({name!r}): {name} is evaluation-only (ground truth); an "
                                 f"estimator never sees it")
        self._est.push(name, rows)

    def belief(self, t_ns: int) -> Belief | None:
        return self._est.belief(t_ns)

    def finish(self) -> EstimateLog:
        return self._est.finish()


def stream_estimator(estimator: str | Estimator, recording: Recording, config) -> StreamingEstimator:
    """A started streaming estimator (graphfuse.streaming) for a closed-loop run: `recording` is what is known
    before the first message (its /tf_static and /map, its metadata; any other topic in it only declares a topic
    name, type and first frames for sensor discovery and is not fed). Ground truth is split off here as in
    run_estimator, and the estimator returned refuses truth topics on push. The estimator needs a `stream(static,
    config)` method."""
    inputs, truth = recording.split_truth()
    est = get(estimator) if isinstance(estimator, str) else estimator
    if not hasattr(est, "stream"):
        raise GraphfuseError(f"estimator '{est.name}' has no streaming form (stream(static, config))")
    named = set(truth.topics) | set(recording.metadata.get(TRUTH_TOPICS) or ())
    return _TruthGuard(est.stream(inputs.copy(), config), est.name, named)
