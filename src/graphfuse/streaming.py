"""The streaming estimator interface: messages in receive-time order in, the current belief out at any time.

A closed-loop run (the rover drives on the estimator's belief) needs an estimator that can be asked "where am I
now?" between messages; an open-loop run is the same loop over a recorded bag. The contract:

- `start(static)`: what is known before the first message: the recording's /tf_static and /map topics and its
  metadata (never ground truth: `registry.run_estimator`'s truth split comes first).
- `push(name, rows)`: the next message(s) of topic `name` (`topic.select(rows)`). Within a topic receive times do
  not go backwards from push to push, and everything received up to t is pushed before `belief(t)`; a message
  received at or before a time the estimator already processed (a belief was given for it) is refused. Between
  topics the pushes may come in any order (a control step pushes each topic's messages since the last step).
  The estimator may process them at once or queue them (robot_localization processes its queue at each cycle of
  its `frequency`). Ground-truth topics (TRUTH_PREFIX) and the static topics are refused (`check_push`); no rows
  declares a topic (an empty topic is not an absent one).
- `belief(t_ns)`: the estimate at time t (not before an earlier belief's t), after processing everything it
  would have processed by then: pose (x y z roll pitch yaw) and its covariance in `frame`; None before it has one.
- `finish()`: the EstimateLog of the whole run, identical to what the batch `run()` gives for the same messages.

`push_recording` is the batch loop over this interface (every topic whole, then finish); `stream_recording`
pushes a recording step by step in receive order, asking for the belief at each step, as a closed loop does.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from graphfuse.estimate_log import EstimateLog
from graphfuse.errors import GraphfuseError
from graphfuse.recording import TRUTH_PREFIX, Recording, Topic

STATIC_TOPICS = ("/tf_static", "/map")      # known before the first message: given to start(), never pushed


@dataclass
class Belief:
    t_ns: int                  # the time the pose is for (an estimator's own time, at or before the asked time)
    frame: str                 # world frame of pose and pose_cov (odom or map)
    pose: np.ndarray           # (6,) x y z roll pitch yaw
    pose_cov: np.ndarray       # (6, 6), world frame, as EstimateLog.states.pose_cov


class StreamingEstimator(Protocol):
    def start(self, static: Recording) -> None: ...
    def push(self, name: str, rows: Topic) -> None: ...
    def belief(self, t_ns: int) -> Belief | None: ...
    def finish(self) -> EstimateLog: ...


def static_part(recording: Recording) -> Recording:
    """The topics an estimator is given before the first message (STATIC_TOPICS), with the metadata."""
    return Recording({n: t for n, t in recording.topics.items() if n in STATIC_TOPICS}, dict(recording.metadata))


def receive_order(recording: Recording) -> list[tuple[int, str, int]]:
    """(receive time, topic, row) of every streamed message, in receive order (ties: topic name, then row)."""
    out = []
    for name in sorted(recording.topics):
        if name in STATIC_TOPICS:
            continue
        t = recording.topics[name]
        out += [(int(r), name, i) for i, r in enumerate(np.asarray(t.recv, np.int64).tolist())]
    out.sort()
    return out


def check_push(estimator: str, name: str, rows: Topic, last_recv: int | None, processed_ns: int | None) -> None:
    """The push contract, one GraphfuseError naming the topic per breach: no ground truth, no static topic,
    receive times not going backwards from push to push within the topic (`last_recv`: the topic's newest
    receive time pushed before; the rows of one push are ordered by the estimator, as a batch run orders a
    whole topic) and none at or before `processed_ns` (what the estimator already processed)."""
    if name.startswith(TRUTH_PREFIX):
        raise GraphfuseError(f"{estimator}: push({name!r}): ground-truth topics ({TRUTH_PREFIX}*) are evaluation "
                             f"only; an estimator never sees them")
    if name in STATIC_TOPICS:
        raise GraphfuseError(f"{estimator}: push({name!r}): static topics are given to start(), not pushed")
    if not len(rows):
        return
    recv = np.asarray(rows.recv, np.int64)
    first = int(recv.min())
    if last_recv is not None and first < last_recv:
        raise GraphfuseError(f"{estimator}: push({name!r}): receive time goes backwards: {first} ns after "
                             f"{last_recv} ns already pushed on {name}")
    if processed_ns is not None and first <= processed_ns:
        raise GraphfuseError(f"{estimator}: push({name!r}): receive time {first} ns is at or before {processed_ns} "
                             f"ns, which the estimator already processed (push everything received up to t before "
                             f"belief(t))")


def push_recording(est: StreamingEstimator, recording: Recording) -> EstimateLog:
    """The batch run through the streaming interface: start with the static part, push every other topic whole
    (its messages in recorded order), finish. Truth must already be split off (registry.run_estimator)."""
    est.start(static_part(recording))
    for name in sorted(recording.topics):
        if name not in STATIC_TOPICS:
            est.push(name, recording.topics[name])
    return est.finish()


def stream_recording(est: StreamingEstimator, recording: Recording, step_ns: int, until_ns: int | None = None,
                     started: bool = False) -> tuple[EstimateLog, list[tuple[int, Belief | None]]]:
    """An open-loop run as a closed loop makes it: at t = start + step, start + 2 step, ... (the last step at
    the last receive time, or `until_ns`) push every message received in (t - step, t], one push per message in
    receive order (`receive_order`), then ask belief(t). Returns the log and the beliefs [(t, belief)]. Truth must
    already be split off; `started`: `est` was started already (registry.stream_estimator)."""
    if not started:
        est.start(static_part(recording))
    for name, t in recording.topics.items():        # declare every topic (an empty one is not an absent one)
        if name not in STATIC_TOPICS and len(t) == 0:
            est.push(name, t)
    order = receive_order(recording)
    beliefs = []
    if not order:
        return est.finish(), beliefs
    t0 = min([order[0][0]] + [int(t.recv.min()) for n, t in recording.topics.items() if n in STATIC_TOPICS and len(t)])
    end = order[-1][0] if until_ns is None else max(until_ns, order[-1][0])
    k, t = 0, t0
    while t < end:
        t = min(t + step_ns, end)
        while k < len(order) and order[k][0] <= t:
            r, name, i = order[k]
            est.push(name, recording.topics[name].select(np.array([i])))
            k += 1
        beliefs.append((t, est.belief(t)))
    return est.finish(), beliefs
