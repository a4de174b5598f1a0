"""The streaming estimator interface: messages in receive-time order in, the current belief out at any time.

A closed-loop run (the rover drives on the estimator's belief) needs an estimator that can be asked "where am I
now?" between messages; an open-loop run is the same loop over a recorded bag. The contract:

- `start(static)`: what is known before the first message: the recording's /tf_static and /map topics and its
  metadata (never ground truth: `registry.run_estimator`'s truth split comes first).
- `push(name, rows)`: the next message(s) of topic `name` (`topic.select(rows)`, receive times not before any earlier
  push). The estimator may process them at once or queue them (robot_localization processes its queue at each
  cycle of its `frequency`).
- `belief(t_ns)`: the estimate at time t (>= every receive time pushed so far), after processing everything it
  would have processed by then: pose (x y z roll pitch yaw) and its covariance in `frame`; None before it has one.
- `finish()`: the EstimateLog of the whole run, identical to what the batch `run()` gives for the same messages.

`stream_recording` is the batch loop over this interface; an open-loop run through it gives the batch result.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from graphfuse.estimate_log import EstimateLog
from graphfuse.recording import Recording, Topic

STATIC_TOPICS = ("/tf_static", "/map")      # known before the first message: given to start(), never pushed


@dataclass
class Belief:
    t_ns: int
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
