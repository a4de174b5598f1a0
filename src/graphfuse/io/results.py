"""The typed record of one study job, as saved in its metrics.json, and typed paths into it.

`JobRecord` is what `graphfuse.study.run_job` writes; `graphfuse.summary` reads numbers out of the saved JSON by
dotted paths (`"metrics.online.ate.rmse"`). `typed_path` checks such a path against the dataclasses when the
module that declares it is imported, so renaming a metrics field fails there, loudly, instead of blanking a
summary column. Dict keys and list indices inside a path are checked against the container's declared element
type (`dict[str, NisStats]`, `list[DropoutRecovery]`); `*` stands for any key.
"""
from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from typing import Any

from graphfuse.metrics import Metrics
from graphfuse.metrics.health import HealthResult
from graphfuse.metrics.navigation import NavigationResult


@dataclass
class JobInfo:
    """What ran: the job's identity and inputs (its key changes with any of them)."""
    key: str = ""
    study: str = ""
    scenario: str = ""
    scenario_file: str = ""
    seed: int | None = None
    fault: str = ""
    inject: list[str] = field(default_factory=list)
    estimator: str = ""
    entry: str = ""
    config: str | None = None
    options: dict[str, Any] = field(default_factory=dict)
    code_version: str = ""
    reference: dict[str, Any] = field(default_factory=dict)     # a recording's reference (ReferenceSpec)
    repair: bool = False          # the bag was repaired after the injection (graphfuse.repair)


@dataclass
class CheckFinding:
    level: str = ""
    topic: str = ""
    code: str = ""
    message: str = ""


@dataclass
class CheckSummary:
    """`graphfuse check` of the job's bag: counts per level, and the findings that are not ok."""
    summary: dict[str, int] = field(default_factory=dict)
    findings: list[CheckFinding] = field(default_factory=list)


@dataclass
class JobChecks:
    input: CheckSummary = field(default_factory=CheckSummary)        # the bag as simulated or recorded
    faulted: CheckSummary = field(default_factory=CheckSummary)      # after the job's injected faults


@dataclass
class JobRecord:
    """metrics.json of one job. A failed job has status 'failed', `error` and `traceback`, and no numbers. A
    mission's truth-driven job has `navigation` and no `metrics` (no estimate to score)."""
    status: str = "ok"
    job: JobInfo = field(default_factory=JobInfo)
    start_ns: int | None = None
    end_ns: int | None = None
    faults_applied: list[dict[str, Any]] = field(default_factory=list)
    fault_windows_s: list[list[float]] = field(default_factory=list)
    runtime_s: float | None = None           # estimator wall clock: the one number that differs between runs
    check: JobChecks = field(default_factory=JobChecks)
    diagnostics: dict[str, int] = field(default_factory=dict)     # "LEVEL source" -> count
    resets: int | None = None                # failure resets of an estimator that has them (the smoother)
    time_offset_s: float | None = None       # the smoother's online IMU-odometry time offset estimate (time_offset)
    time_offset_sigma_s: float | None = None  # and its marginal sigma; None without the state
    estimator_output: str = ""
    metrics: Metrics | None = None
    error: str = ""
    traceback: str = ""
    job_wall_s: float | None = None
    # a closed-loop mission job (a study's mission scenario): what the rover truly did on the estimator's belief,
    # with the time and path ratios to the truth-driven run of the same mission and seed; None for other jobs
    navigation: NavigationResult | None = None
    # a guarded estimator's sensor-health monitor against the injected fault (graphfuse.metrics.health)
    health: HealthResult | None = None
    # a case with repair = true: the corrections graphfuse.repair made after the injection, and what it refused
    # (each {kind, topic, params, evidence} / {kind, topic, reason, evidence}); empty for other jobs
    repairs: list[dict[str, Any]] = field(default_factory=list)
    repair_refusals: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict:
        """Plain data for metrics.json: a failed job keeps its identity and error only."""
        from graphfuse.plain import to_plain
        if self.status != "ok":
            keep = ("status", "job", "error", "traceback", "job_wall_s")
        else:
            keep = tuple(f.name for f in dataclasses.fields(self) if f.name not in ("error", "traceback"))
        out = {}
        for name in keep:
            v = getattr(self, name)
            plain_record = dataclasses.is_dataclass(v) and not hasattr(v, "to_dict")
            out[name] = to_plain(dataclasses.asdict(v) if plain_record else v)
        return out


def _without_none(tp):
    """X for `X | None` (and Optional[X])."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0] if len(args) == 1 else tp
    return tp


def typed_path(root: type, dotted: str) -> tuple:
    """The parts of `dotted` (list indices as ints), each checked against the declared types from `root` on.
    Raises TypeError naming the path and the field that is not there."""
    tp, parts = root, []
    for part in dotted.split("."):
        tp = _without_none(tp)
        origin = typing.get_origin(tp)
        if dataclasses.is_dataclass(tp):
            hints = typing.get_type_hints(tp)
            if part not in hints:
                raise TypeError(f"path '{dotted}': {tp.__name__} has no field '{part}' (it has "
                                f"{', '.join(sorted(hints))})")
            parts.append(part)
            tp = hints[part]
        elif origin is dict:
            parts.append(part)
            tp = typing.get_args(tp)[1]
        elif origin is list:
            if not part.isdigit():
                raise TypeError(f"path '{dotted}': '{part}' indexes a list; give a number")
            parts.append(int(part))
            tp = typing.get_args(tp)[0]
        elif tp is Any:
            raise TypeError(f"path '{dotted}': '{part}' goes into an untyped value; declare its type")
        else:
            raise TypeError(f"path '{dotted}': '{part}' goes into a {getattr(tp, '__name__', tp)}, not a record")
    return tuple(parts)


def at(record: dict, path: tuple):
    """The value at a typed path in a saved (plain JSON) record; None where the record has no value there."""
    d = record
    for p in path:
        if d is None:
            return None
        if isinstance(d, list):
            d = d[p] if isinstance(p, int) and -len(d) <= p < len(d) else None
        else:
            d = d.get(p)
    return d
