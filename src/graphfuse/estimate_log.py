"""EstimateLog: what an estimator believed, in one columnar shape for every estimator.

States (`StateTable`):
- t (N,) int64 ns; pose (N,6) = x y z roll pitch yaw in the estimator's world frame (`EstimateLog.frame`);
- pose_cov (N,6,6) over (x y z roll pitch yaw) in the WORLD frame: position errors along the world axes,
  angle errors as small world-frame Euler-angle errors (robot_localization's convention). Smoothers convert
  their body-frame marginals into this frame before logging;
- twist (N,6) = vx vy vz wx wy wz in base_link, twist_cov (N,6,6) (NaN when not estimated);
- bias (N,6) = accelerometer xyz, gyro xyz in the IMU frame; bias_cov (N,6,6) (NaN when there is no bias state).

Innovations (one row per fused or rejected measurement; for a smoother, each new factor at insertion):
t, sensor (topic), variables (comma-separated names), y (M,K) innovation padded with NaN, S (M,K,K), dim (M,),
nis (M,) = y' S^-1 y, accepted (M,) bool.

Diagnostics: t, level (0 OK, 1 WARN, 2 ERROR, as diagnostic_msgs), source, message.
"""
from __future__ import annotations

import io
import json
import os
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path

import numpy as np

from graphfuse.atomic import atomic_write_bytes

class Level(IntEnum):
    """How bad a diagnostic is: ROS diagnostic_msgs' OK / WARN / ERROR (0 / 1 / 2). Estimators and the checker
    use these; `word` is the checker's spelling ("ok", "warn", "error")."""
    OK = 0
    WARN = 1
    ERROR = 2

    @property
    def word(self) -> str:
        return self.name.lower()


OK, WARN, ERROR = Level.OK, Level.WARN, Level.ERROR


@dataclass
class StateTable:
    t: np.ndarray
    pose: np.ndarray
    pose_cov: np.ndarray
    twist: np.ndarray
    twist_cov: np.ndarray
    bias: np.ndarray
    bias_cov: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @classmethod
    def empty(cls) -> "StateTable":
        return cls(np.zeros(0, np.int64), np.zeros((0, 6)), np.zeros((0, 6, 6)), np.zeros((0, 6)),
                   np.zeros((0, 6, 6)), np.zeros((0, 6)), np.zeros((0, 6, 6)))


class StateRecorder:
    """Appends states one at a time; build() returns the columnar table."""

    def __init__(self):
        self.rows: list[tuple] = []

    def add(self, t_ns: int, pose, pose_cov, twist=None, twist_cov=None, bias=None, bias_cov=None) -> None:
        nan6, nan66 = np.full(6, np.nan), np.full((6, 6), np.nan)
        self.rows.append((int(t_ns), np.asarray(pose, float), np.asarray(pose_cov, float),
                          nan6 if twist is None else np.asarray(twist, float),
                          nan66 if twist_cov is None else np.asarray(twist_cov, float),
                          nan6 if bias is None else np.asarray(bias, float),
                          nan66 if bias_cov is None else np.asarray(bias_cov, float)))

    def build(self) -> StateTable:
        if not self.rows:
            return StateTable.empty()
        cols = list(zip(*self.rows))
        return StateTable(np.array(cols[0], np.int64), *(np.stack(c) for c in cols[1:]))


@dataclass
class InnovationTable:
    t: np.ndarray
    sensor: np.ndarray
    variables: np.ndarray
    y: np.ndarray
    S: np.ndarray
    dim: np.ndarray
    nis: np.ndarray
    accepted: np.ndarray
    K: np.ndarray | None = None     # optional Kalman gains (M, n_state, K), NaN-padded; filters only

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def for_sensor(self, sensor: str) -> "InnovationTable":
        m = self.sensor == sensor
        return InnovationTable(*(None if getattr(self, f) is None else getattr(self, f)[m]
                                 for f in self.__dataclass_fields__))


class InnovationRecorder:
    def __init__(self):
        self.rows: list[tuple] = []

    def add(self, t_ns: int, sensor: str, variables, y, S, accepted: bool) -> float:
        """Record y and S; returns NIS = y' S^-1 y."""
        y = np.atleast_1d(np.asarray(y, float))
        S = np.atleast_2d(np.asarray(S, float))
        nis = float(y @ np.linalg.solve(S, y)) if y.size else 0.0
        self.rows.append((int(t_ns), sensor, ",".join(variables), y, S, nis, bool(accepted)))
        return nis

    def build(self) -> InnovationTable:
        k = max((r[3].size for r in self.rows), default=1)
        m = len(self.rows)
        y = np.full((m, k), np.nan)
        S = np.full((m, k, k), np.nan)
        dim = np.zeros(m, np.int64)
        for i, r in enumerate(self.rows):
            n = r[3].size
            y[i, :n], S[i, :n, :n], dim[i] = r[3], r[4], n
        return InnovationTable(np.array([r[0] for r in self.rows], np.int64),
                               np.array([r[1] for r in self.rows], dtype=str),
                               np.array([r[2] for r in self.rows], dtype=str), y, S, dim,
                               np.array([r[5] for r in self.rows], float),
                               np.array([r[6] for r in self.rows], bool))


@dataclass
class DiagnosticTable:
    t: np.ndarray
    level: np.ndarray
    source: np.ndarray
    message: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def grouped(self, min_level: int = WARN, first: int = 3) -> list[tuple[Level, str, int, list[str]]]:
        """What happened, by kind: (level, source, count, the first `first` distinct messages) per level and
        source at or above `min_level`, errors first, then in the order they first happened."""
        groups: dict[tuple[int, str], list] = {}
        for i in np.argsort(self.t, kind="stable"):
            lvl = int(self.level[i])
            if lvl < min_level:
                continue
            g = groups.setdefault((lvl, str(self.source[i])), [0, []])
            g[0] += 1
            msg = str(self.message[i])
            if len(g[1]) < first and msg not in g[1]:
                g[1].append(msg)
        order = sorted(groups, key=lambda k: -k[0])          # stable: first-happened order within a level
        return [(Level(k[0]), k[1], groups[k][0], groups[k][1]) for k in order]


class DiagnosticRecorder:
    """The one diagnostic sink: rows (t, level, source, message). In a log t is the header stamp in ns; a smoother
    step records its keyframe time in s, which the estimator stamps when it takes the step's rows."""

    def __init__(self):
        self.rows: list[tuple] = []

    def add(self, t, level: int, source: str, message: str) -> None:
        self.rows.append((t, Level(level), source, message))

    def __iter__(self):
        return iter(self.rows)

    def __len__(self) -> int:
        return len(self.rows)

    def build(self) -> DiagnosticTable:
        return DiagnosticTable(np.array([int(r[0]) for r in self.rows], np.int64),
                               np.array([r[1] for r in self.rows], np.int64),
                               np.array([r[2] for r in self.rows], dtype=str),
                               np.array([r[3] for r in self.rows], dtype=str))


@dataclass
class EstimateLog:
    estimator: str
    frame: str                      # world frame of pose and pose_cov (odom or map)
    base_frame: str                 # body frame of the twist (base_link)
    states: StateTable              # online (causal) estimate
    innovations: InnovationTable
    diagnostics: DiagnosticTable
    smoothed: StateTable | None = None   # final smoothed estimate, smoothers only
    meta: dict = field(default_factory=dict)

    def thinned(self, max_states: int, max_innovations: int) -> "EstimateLog":
        """The same log with at most `max_states` states (online and smoothed) and, per sensor, `max_innovations`
        innovation rows picked evenly in index (first and last kept) plus up to as many rejected ones, without the
        Kalman gains: what a plot needs, at a fraction of the size. meta["thinned"] records what was kept of what."""
        def pick(n: int, m: int) -> np.ndarray:
            return np.arange(n) if n <= m else np.unique(np.linspace(0, n - 1, m).round().astype(np.int64))

        def states(st: StateTable | None) -> StateTable | None:
            if st is None:
                return None
            k = pick(len(st), max_states)
            return StateTable(*(getattr(st, f)[k] for f in st.__dataclass_fields__))

        inn = self.innovations
        rows = []
        for sensor in np.unique(inn.sensor):
            mine = np.flatnonzero(inn.sensor == sensor)
            rejected = mine[~inn.accepted[mine]]     # the rows a reader looks for: every rejection, up to the cap
            rows += [mine[pick(len(mine), max_innovations)], rejected[pick(len(rejected), max_innovations)]]
        rows = np.unique(np.concatenate(rows)) if rows else np.zeros(0, np.int64)
        kept = InnovationTable(*(getattr(inn, f)[rows] for f in inn.__dataclass_fields__ if f != "K"))
        thin = {"states": [len(self.states), int(len(pick(len(self.states), max_states)))],
                "innovations": [len(inn), int(len(rows))]}
        return EstimateLog(self.estimator, self.frame, self.base_frame, states(self.states), kept, self.diagnostics,
                           states(self.smoothed), {**self.meta, "thinned": thin})

    # ---- persistence: one .npz, written to a temporary file and renamed into place ----
    def save(self, path: str | os.PathLike, single: bool = False) -> None:
        """`single` stores the float columns as float32 (7 significant digits: 1e-5 m at 100 m), for logs kept
        for plotting; stamps stay int64 ns."""
        arrays: dict[str, np.ndarray] = {}
        for prefix, table in (("states", self.states), ("smoothed", self.smoothed),
                              ("innovations", self.innovations), ("diagnostics", self.diagnostics)):
            if table is None:
                continue
            for name in table.__dataclass_fields__:
                a = getattr(table, name)
                if a is not None:     # optional columns (InnovationTable.K) may be absent
                    arrays[f"{prefix}.{name}"] = a.astype(np.float32) if single and a.dtype == np.float64 else a
        # meta["timing"] (wall-clock figures) is not part of the estimate: the same input saves the same bytes
        header = {"estimator": self.estimator, "frame": self.frame, "base_frame": self.base_frame,
                  "meta": {k: v for k, v in self.meta.items() if k != "timing"}}
        arrays["header"] = np.array(json.dumps(header, sort_keys=True))
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "EstimateLog":
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z["header"]))

            def table(prefix, kind):
                if f"{prefix}.t" not in z:
                    return None
                return kind(**{n: z[f"{prefix}.{n}"] for n in kind.__dataclass_fields__ if f"{prefix}.{n}" in z})

            return cls(header["estimator"], header["frame"], header["base_frame"], table("states", StateTable),
                       table("innovations", InnovationTable), table("diagnostics", DiagnosticTable),
                       table("smoothed", StateTable), header["meta"])
