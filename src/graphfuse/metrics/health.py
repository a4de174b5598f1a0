"""What a guarded estimator's sensor-health monitor decided, judged against the injected fault (evaluation only).

From the log's meta["health"] (graphfuse.sensor_health.SensorHealth.summary) and the fault's start, which the
estimator never knew: the detection delay (the first quarantine or alarm at or after the fault started), the
quarantines, alarms and re-admissions, each sensor's quarantined share of the run, and on a run without a fault
the false alarms (every quarantine and alarm is one) per hour.
"""
from __future__ import annotations

from dataclasses import dataclass, field

NS = 1e9


@dataclass
class HealthResult:
    hours: float = 0.0                       # the monitor's span
    quarantines: int = 0
    alarms: int = 0
    readmissions: int = 0
    faulted: bool = False                    # the job injected a fault (else every event is a false alarm)
    detection_s: float | None = None         # first quarantine/alarm at or after the fault start, minus the start
    detection: str = ""                      # "quarantine /imu/data gravity"
    false_alarms: int | None = None          # a run without a fault: quarantines + alarms; else None
    false_alarms_per_hour: float | None = None
    quarantined_fraction: dict[str, float] = field(default_factory=dict)   # per sensor, of the monitor's span
    quarantined_fraction_max: float = 0.0
    events: list[dict] = field(default_factory=list)   # t_s from the bag start, action, sensor, test, statistic, bound
    config: dict = field(default_factory=dict)         # the monitor's windows and bounds (HealthConfig)


def health_result(meta: dict, bag_start_ns: int, fault_start_ns: int | None) -> HealthResult:
    """`fault_start_ns` None: a run without a fault."""
    t0, t1 = meta.get("t_start_ns"), meta.get("t_end_ns")
    span = (t1 - t0) / NS if t0 is not None and t1 is not None and t1 > t0 else 0.0
    ev = meta.get("events") or []
    out = HealthResult(hours=span / 3600.0, faulted=fault_start_ns is not None, config=dict(meta.get("config") or {}))
    out.quarantines = sum(e["action"] == "quarantine" for e in ev)
    out.alarms = sum(e["action"] == "alarm" for e in ev)
    out.readmissions = sum(e["action"] == "readmit" for e in ev)
    out.events = [{"t_s": (e["t_ns"] - bag_start_ns) / NS, "action": e["action"], "sensor": e["sensor"],
                   "test": e["test"], "statistic": e["statistic"], "bound": e["bound"]} for e in ev]
    if fault_start_ns is None:
        out.false_alarms = out.quarantines + out.alarms
        out.false_alarms_per_hour = out.false_alarms / out.hours if out.hours > 0 else None
    else:
        first = next((e for e in ev if e["action"] != "readmit" and e["t_ns"] >= fault_start_ns), None)
        if first is not None:
            out.detection_s = (first["t_ns"] - fault_start_ns) / NS
            out.detection = f"{first['action']} {first['sensor']} {first['test']}"
    for name, s in (meta.get("sensors") or {}).items():
        q = sum(b - a for a, b in s.get("quarantined") or []) / NS
        out.quarantined_fraction[name] = q / span if span > 0 else 0.0
    out.quarantined_fraction_max = max(out.quarantined_fraction.values(), default=0.0)
    return out
