"""Recording: a bag as columnar numpy arrays, one table per topic.

Every topic has `stamp` (header stamp, int64 ns), `recv` (bag receive time, int64 ns) and `frame_id` (N,)
and a dict `data` of columns whose first axis is the message index. Columns per message type:

- nav_msgs/msg/Odometry: child_frame_id (N,) str, position (N,3), orientation (N,4) [x y z w],
  pose_covariance (N,6,6), linear (N,3), angular (N,3), twist_covariance (N,6,6) (twist in child frame)
- sensor_msgs/msg/Imu: orientation (N,4), orientation_covariance (N,3,3), angular_velocity (N,3),
  angular_velocity_covariance (N,3,3), linear_acceleration (N,3), linear_acceleration_covariance (N,3,3)
- sensor_msgs/msg/LaserScan: angle_min, angle_max, angle_increment, time_increment, scan_time, range_min,
  range_max (N,); ranges, intensities (N,B) float32 (NaN-padded if beam counts differ); n_ranges,
  n_intensities (N,) int
- tf2_msgs/msg/TFMessage: one row per transform (not per message): msg_index (N,), child_frame_id (N,),
  translation (N,3), rotation (N,4); stamp/frame_id are the transform's header (frame_id = parent)
- geometry_msgs/msg/PoseWithCovarianceStamped: position, orientation, pose_covariance
- geometry_msgs/msg/TwistWithCovarianceStamped: linear, angular, twist_covariance
- geometry_msgs/msg/Vector3Stamped: vector (N,3)
- diagnostic_msgs/msg/DiagnosticArray: one row per status: msg_index, level (int), name, message (str)

REP-145: a covariance whose [0,0] element is -1 means "not provided"; arrays are kept as found.
"""
from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from graphfuse.errors import GraphfuseError
from graphfuse.limits import PHYSICAL, beyond
from graphfuse.transforms import TfTree, make_transform, quat_to_matrix

TRUTH_PREFIX = "/ground_truth/"
# Metadata keys an estimator may see; everything else (the scenario text with its true biases, the faults
# that were injected, the seed) is truth: a real robot's estimator is not told either.
INPUT_METADATA_KEYS = ("scenario_name", "source")
TRUTH_TOPICS = "truth_topics"      # metadata key: further topic names that are evaluation-only


@dataclass
class Topic:
    name: str
    msgtype: str
    stamp: np.ndarray
    recv: np.ndarray
    frame_id: np.ndarray
    data: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.stamp.shape[0])

    def __getitem__(self, key: str) -> np.ndarray:
        return self.data[key]

    def select(self, mask_or_index) -> "Topic":
        """A new Topic with the rows picked by a boolean mask or an index array (TF rows keep msg_index)."""
        idx = np.asarray(mask_or_index)
        return Topic(self.name, self.msgtype, self.stamp[idx], self.recv[idx], self.frame_id[idx],
                     {k: v[idx] for k, v in self.data.items()})

    @staticmethod
    def concat(parts: list["Topic"]) -> "Topic":
        """One topic from consecutive row slices of it, in order (a streaming estimator's chunks, a closed-loop
        run's intervals); empty slices add nothing, and a single slice is returned as it is."""
        keep = [p for p in parts if len(p)] or list(parts[:1])
        if len(keep) == 1:
            return keep[0]
        first = keep[0]
        return Topic(first.name, first.msgtype, np.concatenate([p.stamp for p in keep]),
                     np.concatenate([p.recv for p in keep]), np.concatenate([p.frame_id for p in keep]),
                     {k: np.concatenate([p.data[k] for p in keep]) for k in first.data})

    def copy(self) -> "Topic":
        return Topic(self.name, self.msgtype, self.stamp.copy(), self.recv.copy(), self.frame_id.copy(),
                     {k: v.copy() for k, v in self.data.items()})

    @property
    def t(self) -> np.ndarray:
        """Header stamps as float seconds (for maths only)."""
        return self.stamp.astype(np.float64) * 1e-9


@dataclass
class Recording:
    topics: dict[str, Topic] = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    # What the reader could not use: one line per topic/type, e.g. "/foo (pkg/msg/Bar): 12 messages, unsupported type"
    unused: list[str] = field(default_factory=list)

    def __contains__(self, name: str) -> bool:
        return name in self.topics

    def __getitem__(self, name: str) -> Topic:
        return self.topics[name]

    def copy(self) -> "Recording":
        return Recording({k: v.copy() for k, v in self.topics.items()}, copy.deepcopy(self.metadata),
                         list(self.unused))

    def of_type(self, msgtype: str) -> list[Topic]:
        return [t for t in self.topics.values() if t.msgtype == msgtype]

    @property
    def start_ns(self) -> int:
        starts = [int(t.recv.min()) for t in self.topics.values() if len(t)]
        return min(starts) if starts else 0

    @property
    def end_ns(self) -> int:
        ends = [int(t.recv.max()) for t in self.topics.values() if len(t)]
        return max(ends) if ends else 0

    def static_tf(self, skip_broken: bool = False) -> TfTree:
        """The static TF tree from /tf_static (newest transform per parent/child pair). A broken transform (see
        static_transform_problem) is an error naming it, or is left out with skip_broken (the checker reports it)."""
        tree = TfTree()
        topic = self.topics.get("/tf_static")
        if topic is None:
            return tree
        for i in np.argsort(topic.stamp, kind="stable"):
            problem = static_transform_problem(topic, int(i))
            if problem:
                if skip_broken:
                    continue
                raise GraphfuseError(problem + ": a sensor cannot be placed on the robot with it")
            T = make_transform(topic["translation"][i], quat_to_matrix(topic["rotation"][i]))
            tree.add(str(topic.frame_id[i]), str(topic["child_frame_id"][i]), T)
        return tree

    def split_truth(self) -> tuple["Recording", "Recording"]:
        """(inputs, truth): ground-truth topics (under /ground_truth/, and those named in metadata[TRUTH_TOPICS],
        e.g. a recorded bag's motion-capture topic a study uses as its reference) and truth-bearing metadata go to
        `truth` only."""
        named = set(self.metadata.get(TRUTH_TOPICS) or ())

        def is_truth(name: str) -> bool:
            return name.startswith(TRUTH_PREFIX) or name in named

        inputs = Recording({k: v for k, v in self.topics.items() if not is_truth(k)},
                           {k: copy.deepcopy(v) for k, v in self.metadata.items() if k in INPUT_METADATA_KEYS},
                           list(self.unused))
        truth = Recording({k: v for k, v in self.topics.items() if is_truth(k)},
                          copy.deepcopy(self.metadata), [])
        return inputs, truth

    def mark_truth(self, *names: str) -> None:
        """Make topics of this recording evaluation-only: split_truth (and so registry.run_estimator) sends them
        to the truth side, as it does /ground_truth/*."""
        self.metadata[TRUTH_TOPICS] = sorted(set(self.metadata.get(TRUTH_TOPICS) or ()) | set(names))


def static_transform_problem(topic: Topic, i: int) -> str:
    """Why /tf_static message i is unusable ('' when it is fine): a non-finite or absurd translation, or a
    rotation quaternion that is non-finite or zero (nothing to normalise)."""
    tr, q = np.asarray(topic["translation"][i], float), np.asarray(topic["rotation"][i], float)
    what = f"{topic.name} message {i} ({topic.frame_id[i]} -> {topic['child_frame_id'][i]})"
    if not np.isfinite(tr).all():
        return f"{what}: translation not finite {tr.tolist()}"
    if np.linalg.norm(tr) > PHYSICAL.max_position:
        return f"{what}: translation {beyond('', PHYSICAL.max_position, 'm').strip()}"
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-6:
        return f"{what}: rotation quaternion {q.tolist()} is not a rotation"
    return ""


CLOCK_JUMP_S = 10.0     # s: no driver's latency or clock offset varies this much from message to message


def clock_jumps(topic: Topic) -> np.ndarray:
    """Per message: a header stamp more than CLOCK_JUMP_S from the topic's median stamp-to-receive lag. One stamp
    from a jumped clock would otherwise stretch a filter's or smoother's time line to it."""
    lag = (topic.stamp - topic.recv).astype(np.float64) * 1e-9
    return np.abs(lag - np.median(lag)) > CLOCK_JUMP_S if lag.size else np.zeros(0, bool)
