"""The study summary: one row per (scenario, fault, estimator[, seed]) from the saved job folders.

Reads results/<study>/study.json and each job's metrics.json; writes results/<study>/summary.json (every row with
its numbers in SI units: m, rad, s) and summary.md (the same table, headings in degrees where a reader thinks in
degrees). No maths here beyond picking and combining numbers graphfuse.metrics computed.

Columns (online estimate):
- ate_m: RMSE of the position error; ate_se2_m: after SE(2) alignment; ate_smoothed_m: the smoother's final estimate
- heading_final_rad, heading_final_sigma_rad: yaw error and its sigma at the last truth stamp
- nees_mean, nees_in_band: mean (x, y, yaw) NEES (3 dof; 3 when honest) and share of samples inside the per-sample
  95 % chi-square band
- nis_in_band: share of innovations inside their per-sample band, over all sensors (per sensor in `nis`);
  nis_mean_per_dof_max: the largest mean NIS / dof of any sensor (honest ~1)
- coverage_2sigma: share of samples inside the 2-sigma (x, y, yaw) ellipsoid (0.954 when honest)
- lag_s: turn lag of the estimated yaw rate behind the true one
- step_rms_m, step_rms_yaw_rad: smoothness, the RMS change of the position / yaw error from one online state to
  the next (jitter and correction jumps; drift hardly counts); per state, so compare one estimator across cases
- innovation_rho1: largest |lag-1 autocorrelation| of any normalised innovation component (white: ~0);
  innovation_rho1_yaw: per sensor, the lag-1 autocorrelation of its yaw / yaw-rate innovation (a time offset
  between the IMU and the wheels shows up here)
- recovery_s: time after the end of a dropout until position error, heading error and NEES are all back in their
  pre-dropout band (recovery_{position,heading,nees}_s each; None: never within the data; without an absolute
  sensor the position error of dead-reckoning fusion cannot come back, so "never" there is the honest answer);
  sigma_yaw_t0_rad / sigma_yaw_t1_rad: yaw sigma at the dropout's start and end
- gyro_bias_error_z, gyro_bias_sigma_z: final gyro-z bias error and its sigma (estimators with a bias state)
- resets: the smoother's failure resets (a failure test tripped and it restarted from the last good keyframe);
  None for estimators without failure detection
- time_offset_s, time_offset_sigma_s: the smoother's online IMU-to-odometry time offset estimate and its marginal
  sigma (time_offset.enabled; > 0: IMU stamps late); only rows of estimators with the state have them
- runtime_s: estimator run time (wall clock; the only column that differs between identical runs)
- end_error_m, end_error_xy_m, end_tolerance_m, end_within, end_error_smoothed_m: a recording's end-point target
  (a peer's pass criterion): distance of the last online (and smoothed) position from it, 3D and in the plane,
  the tolerance, and whether the online end is within it
- goals_reached, goals_believed, goals_total, success_rate, final_goal_error_m, collision, nav_completed, nav_time_s,
  nav_path_m, nav_time_ratio, nav_path_ratio: a closed-loop mission (graphfuse.metrics.navigation): goals truly
  reached (within the tolerance when the estimator believed it had arrived), believed reached, in all; their share;
  the true distance from the last goal at the end; whether the run ended in a collision; whether every goal was
  believed reached; the driving time and true path length, and their ratios to the truth-driven run of the same
  mission and seed (None when either did not complete). The truth-driven run is the row with estimator "truth"
  and case "truth-driven" (ratios 1). Only a mission's rows have these keys (the other rows stay as they were)
- guard_detection_s, guard_detection, guard_quarantines, guard_alarms, guard_readmissions, guard_false_alarms,
  guard_hours, guard_quarantined_max: a guarded estimator's sensor-health monitor (graphfuse.metrics.health): the
  delay from the fault's start (the bag start for a whole-bag fault, a dropout's window start) to its first
  quarantine or alarm, and which; the counts; on a job without a fault, its quarantines and alarms (each a false
  alarm) and the monitored hours; the largest share of the run any sensor spent in quarantine. Only rows of
  estimators with the monitor have these keys
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from graphfuse.atomic import atomic_write_text
from graphfuse.errors import GraphfuseError
from graphfuse.findings import build_findings, findings_markdown
from graphfuse.io.results import JobRecord, at, typed_path

NONDETERMINISTIC = ("runtime_s",)

# Summary columns that are one number of the job record, by typed path (checked against JobRecord on import).
NUMBER_COLUMNS = {
    "ate_m": "metrics.online.ate.rmse",
    "ate_se2_m": "metrics.online.ate_se2.rmse",
    "ate_smoothed_m": "metrics.smoothed.ate.rmse",
    "rpe_trans_m": "metrics.online.rpe.trans_rmse",
    "heading_final_rad": "metrics.online.heading.final",
    "heading_final_sigma_rad": "metrics.online.heading.final_sigma",
    "heading_rmse_rad": "metrics.online.heading.rmse",
    "step_rms_m": "metrics.online.smoothness.step_rms_m",
    "step_rms_yaw_rad": "metrics.online.smoothness.step_rms_yaw_rad",
    "nees_mean": "metrics.online.nees.mean",
    "nees_in_band": "metrics.online.nees.fraction_in_band",
    "coverage_2sigma": "metrics.online.coverage.mahalanobis.2",
    "lag_s": "metrics.online.turn_lag.lag_s",
    "runtime_s": "runtime_s",
    "recovery_s": "metrics.online.dropouts.0.recovery_s",
    "recovered": "metrics.online.dropouts.0.recovered",
    "recovery_position_s": "metrics.online.dropouts.0.position.recovery_s",
    "recovery_heading_s": "metrics.online.dropouts.0.heading.recovery_s",
    "recovery_nees_s": "metrics.online.dropouts.0.nees.recovery_s",
    "sigma_yaw_t0_rad": "metrics.online.dropouts.0.sigma_yaw_at_t0",
    "sigma_yaw_t1_rad": "metrics.online.dropouts.0.sigma_yaw_at_t1",
    "gyro_bias_error_z": "metrics.online.gyro_bias.final_error.2",
    "gyro_bias_sigma_z": "metrics.online.gyro_bias.final_sigma.2",
    "transform_age_mean_s": "metrics.transform_age.mean",
    "resets": "resets",
    "time_offset_s": "time_offset_s",
    "time_offset_sigma_s": "time_offset_sigma_s",
    "check_warn": "check.faulted.summary.warn",
    "check_error": "check.faulted.summary.error",
    "end_error_m": "metrics.online.end_point.error_m",
    "end_error_xy_m": "metrics.online.end_point.error_xy_m",
    "end_tolerance_m": "metrics.online.end_point.tolerance_m",
    "end_within": "metrics.online.end_point.within",
    "end_error_smoothed_m": "metrics.smoothed.end_point.error_m",
    # closed-loop missions (a study's [mission] scenarios; graphfuse.metrics.navigation)
    "goals_reached": "navigation.goals_reached",
    "goals_believed": "navigation.goals_believed",
    "goals_total": "navigation.goals_total",
    "success_rate": "navigation.success_rate",
    "final_goal_error_m": "navigation.final_goal_error_m",
    "collision": "navigation.collision",
    # a guarded estimator's sensor-health monitor (graphfuse.metrics.health); only rows that have one
    "guard_detection_s": "health.detection_s",
    "guard_detection": "health.detection",
    "guard_quarantines": "health.quarantines",
    "guard_alarms": "health.alarms",
    "guard_readmissions": "health.readmissions",
    "guard_false_alarms": "health.false_alarms",
    "guard_hours": "health.hours",
    "guard_quarantined_max": "health.quarantined_fraction_max",
    "guard_config": "health.config",
    "nav_completed": "navigation.completed",
    "nav_time_s": "navigation.time_s",
    "nav_path_m": "navigation.path_length_m",
    "nav_time_ratio": "navigation.time_ratio",
    "nav_path_ratio": "navigation.path_ratio",
}
# The per-sensor columns read these (a '*' is any sensor / variable / dimension).
SOURCE_PATHS = {
    "nis": "metrics.nis",
    "nis_n": "metrics.nis.*.n",
    "nis_mean": "metrics.nis.*.mean",
    "nis_in_band": "metrics.nis.*.fraction_in_band",
    "nis_accepted": "metrics.nis.*.accepted_fraction",
    "nis_by_dim": "metrics.nis.*.by_dim",
    "nis_mean_per_dof": "metrics.nis.*.by_dim.*.mean_per_dof",
    "innovations": "metrics.innovations",
    "innovation_rho": "metrics.innovations.*.*.autocorrelation.0",
    "findings": "check.faulted.findings",
    "finding_code": "check.faulted.findings.0.code",
    "scenario": "job.scenario", "fault": "job.fault", "estimator": "job.estimator", "seed": "job.seed",
    "key": "job.key", "status": "status", "error": "error",
    "repairs": "repairs", "repair_refusals": "repair_refusals",
}


def declared_paths() -> tuple[dict[str, tuple], dict[str, tuple]]:
    """Every path the summary reads, checked against the typed job record (TypeError naming a missing field)."""
    return ({k: typed_path(JobRecord, v) for k, v in NUMBER_COLUMNS.items()},
            {k: typed_path(JobRecord, v) for k, v in SOURCE_PATHS.items()})


_NUMBER, _SOURCE = declared_paths()        # a renamed metrics field fails here, on import


def _name(key: str):
    """The last field name of a source path: what to read inside one sensor's (or variable's) record."""
    return _SOURCE[key][-1]


def row_from_metrics(rec: dict) -> dict:
    """The summary row of one job's metrics.json record (a saved JobRecord)."""
    row = {k: at(rec, _SOURCE[k]) for k in ("scenario", "fault", "estimator", "seed", "status")}
    if row["status"] != "ok":
        row["error"] = at(rec, _SOURCE["error"]) or ""
        return row
    # a closed-loop mission's columns only in a mission's rows, a health monitor's only in a guarded estimator's
    has = {root: rec.get(root) is not None for root in ("navigation", "health", "time_offset_s", "time_offset_sigma_s")}
    row.update({k: at(rec, path) for k, path in _NUMBER.items() if has.get(path[0], True)})
    nis, n_tot, n_in = {}, 0, 0.0
    for sensor, s in sorted((at(rec, _SOURCE["nis"]) or {}).items()):
        n, in_band = s.get(_name("nis_n")), s.get(_name("nis_in_band"))
        nis[sensor] = {"n": n, "mean": s.get(_name("nis_mean")), "in_band": in_band,
                       "accepted": s.get(_name("nis_accepted"))}
        if n and in_band is not None:
            n_tot += n
            n_in += n * in_band
    row["nis_in_band"] = n_in / n_tot if n_tot else None
    per_dof = [c.get(_name("nis_mean_per_dof")) for s in (at(rec, _SOURCE["nis"]) or {}).values()
               for c in (s.get(_name("nis_by_dim")) or {}).values() if c.get(_name("nis_mean_per_dof")) is not None]
    row["nis_mean_per_dof_max"] = max(per_dof, default=None)
    row["nis"] = nis
    rho = {}
    rho_field, rho_lag = _SOURCE["innovation_rho"][-2:]
    for sensor, comps in sorted((at(rec, _SOURCE["innovations"]) or {}).items()):
        for var, st in sorted(comps.items()):
            r1 = at(st, (rho_field, rho_lag))
            if r1 is not None:
                rho[f"{sensor}:{var}"] = r1
    row["innovation_rho1"] = max((abs(v) for v in rho.values()), default=None)
    row["innovation_rho1_by_component"] = rho
    yaw: dict[str, float] = {}      # per sensor, the yaw / yaw-rate component with the largest |rho1|
    for comp, v in rho.items():
        sensor, _, var = comp.rpartition(":")
        if var in ("yaw", "vyaw") and (sensor not in yaw or abs(v) > abs(yaw[sensor])):
            yaw[sensor] = v
    row["innovation_rho1_yaw"] = yaw
    row["check_codes"] = sorted({f[_name("finding_code")] for f in at(rec, _SOURCE["findings"]) or []})
    fixed, refused = at(rec, _SOURCE["repairs"]), at(rec, _SOURCE["repair_refusals"])
    if fixed or refused:        # a repair = true case only: every other row keeps its columns
        row["repairs"] = [repair_label(c) for c in fixed or []]
        row["repair_refused"] = [f"{r.get('kind')} {r.get('topic')}: {r.get('reason')}" for r in refused or []]
    return row


def repair_label(c: dict) -> str:
    """One correction in a few words, e.g. "time-offset /imu/data -96.6 ms", "imu-sign /imu/data z"."""
    p = c.get("params") or {}
    what = (f"{p['offset'] * 1e3:+.1f} ms" if "offset" in p else p.get("axis") or
            (f"{p['removed']} removed" if "removed" in p else ""))
    return " ".join(str(x) for x in (c.get("kind"), c.get("topic"), what) if x)


def load_study_json(results_dir: Path) -> dict:
    p = Path(results_dir) / "study.json"
    if not p.is_file():
        raise GraphfuseError(f"{results_dir}: not a study results folder (no study.json; run `graphfuse run` first)")
    return json.loads(p.read_text())


def build_summary(results_dir: str | Path) -> dict:
    """Rows in the study's order (scenario, fault, estimator); missing job folders are rows with status 'missing'."""
    results_dir = Path(results_dir)
    st = load_study_json(results_dir)
    rows = []
    for j in st["jobs"]:
        p = results_dir / j["dir"] / "metrics.json"
        if p.is_file():
            rec = json.loads(p.read_text())
            row = row_from_metrics(rec)
            if at(rec, _SOURCE["key"]) != j["key"]:
                row["stale"] = True       # from an older version of the inputs or code
        else:
            row = {k: j[k] for k in ("scenario", "fault", "estimator", "seed")} | {"status": "missing"}
        row["dir"] = j["dir"]
        rows.append(row)
    out = {"study": st["name"], "description": st.get("description", ""), "scenarios": st["scenarios"],
           "faults": [f["name"] for f in st["faults"]], "estimators": st["estimators"], "notes": st["notes"],
           "not_applicable": st.get("not_applicable", []), "rows": rows, "recordings": st.get("recordings", []),
           # each case's injected IMU time offset, s (what an online offset estimate is judged against)
           "injected_time_offsets": {f["name"]: sum(i["offset"] for i in f.get("inject") or []
                                                    if i.get("kind") == "time-offset" and "imu" in i.get("topic", ""))
                                     for f in st["faults"]}}
    if st.get("missions"):
        out.update(missions=st["missions"], mission_skipped=st.get("mission_skipped", []))
    out["findings"] = build_findings(out)
    return out


# --------------------------------------------------------------------------------------------- markdown
def _f(v, fmt="{:.3f}", scale=1.0):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return fmt.format(v * scale)


def _short(topic: str) -> str:
    """/wheel/odom -> wheel, /imu/data -> imu: enough to tell a study's sensors apart in a table cell."""
    return next((p for p in topic.split("/") if p), topic)


def _pct(v):
    return _f(v, "{:.0f}%", 100.0)


MD_COLUMNS = [
    ("ATE m", lambda r: _f(r.get("ate_m"))),
    ("ATE smoothed m", lambda r: _f(r.get("ate_smoothed_m"))),
    ("final heading err deg (±1σ)", lambda r: "–" if r.get("heading_final_rad") is None else
     f"{math.degrees(r['heading_final_rad']):+.2f} (±{_f(r.get('heading_final_sigma_rad'), '{:.2f}', 180 / math.pi)})"),
    ("mean NEES (3)", lambda r: _f(r.get("nees_mean"), "{:.2f}")),
    ("NEES in band", lambda r: _pct(r.get("nees_in_band"))),
    ("NIS in band", lambda r: _pct(r.get("nis_in_band"))),
    ("2σ coverage", lambda r: _pct(r.get("coverage_2sigma"))),
    ("lag ms", lambda r: _f(r.get("lag_s"), "{:.0f}", 1000.0)),
    ("step RMS mm / mdeg", lambda r: "–" if r.get("step_rms_m") is None else
     f"{1000 * r['step_rms_m']:.2f} / {1000 * math.degrees(r['step_rms_yaw_rad']):.1f}"),
    ("yaw innovation ρ1 per sensor", lambda r: ", ".join(
        f"{_short(k)} {v:+.2f}" for k, v in sorted((r.get("innovation_rho1_yaw") or {}).items())) or "–"),
    ("NIS mean/dof (worst sensor)", lambda r: _f(r.get("nis_mean_per_dof_max"), "{:.2f}")),
    ("recovery s: NEES / heading / position", lambda r: "–" if r.get("sigma_yaw_t0_rad") is None else
     " / ".join("never" if r.get(f"recovery_{p}_s") is None else _f(r.get(f"recovery_{p}_s"), "{:.1f}")
                for p in ("nees", "heading", "position"))),
    ("σyaw dropout start→end deg", lambda r: "–" if r.get("sigma_yaw_t0_rad") is None else
     f"{math.degrees(r['sigma_yaw_t0_rad']):.2f}→{math.degrees(r['sigma_yaw_t1_rad']):.2f}"),
    ("gyro-z bias err mrad/s (±1σ)", lambda r: "–" if r.get("gyro_bias_error_z") is None else
     f"{1000 * r['gyro_bias_error_z']:+.2f} (±{_f(r.get('gyro_bias_sigma_z'), '{:.2f}', 1000.0)})"),
    ("resets", lambda r: "–" if r.get("resets") is None else str(r["resets"])),
    ("health: detected after s · quarantines / alarms · most quarantined", lambda r: "–"
     if r.get("guard_quarantines") is None else
     f"{'–' if r.get('guard_detection_s') is None else _f(r['guard_detection_s'], '{:.2f}')} · "
     f"{r['guard_quarantines']} / {r['guard_alarms']} · {_pct(r.get('guard_quarantined_max'))}"),
    ("runtime s", lambda r: _f(r.get("runtime_s"), "{:.2f}")),
    ("end error m (tolerance)", lambda r: "–" if r.get("end_error_m") is None else
     f"{r['end_error_m']:.4f} ({_f(r.get('end_tolerance_m'), '{:.4f}')}, {'within' if r.get('end_within') else 'beyond'})"),
    ("goals reached / believed / total", lambda r: "–" if r.get("goals_total") is None else
     f"{r['goals_reached']} / {r['goals_believed']} / {r['goals_total']}" + (" collision" if r.get("collision") else "")),
    ("final goal error m", lambda r: _f(r.get("final_goal_error_m"))),
    ("time / path vs truth-driven", lambda r: "–" if r.get("nav_time_ratio") is None else
     f"×{r['nav_time_ratio']:.2f} / ×{r['nav_path_ratio']:.2f}"),
]


def table_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """Header and cells of the summary table (shared by summary.md and the report)."""
    head = ["scenario", "fault", "estimator"] + [c for c, _ in MD_COLUMNS]
    multi_seed = any(len({r.get("seed") for r in summary["rows"] if r["scenario"] == s}) > 1
                     for s in {r["scenario"] for r in summary["rows"]})
    if multi_seed:
        head.insert(3, "seed")
    body = []
    for r in summary["rows"]:
        cells = [r["scenario"], r["fault"], r["estimator"]] + ([str(r.get("seed"))] if multi_seed else [])
        if r.get("status") != "ok":
            cells += [f"{r.get('status')}: {r.get('error', '')}"[:120]] + [""] * (len(MD_COLUMNS) - 1)
        else:
            cells += [fn(r) for _, fn in MD_COLUMNS]
        if r.get("stale"):
            cells[2] += " (stale)"
        body.append(cells)
    return head, body


def to_markdown(summary: dict) -> str:
    """Findings first (graphfuse.findings), then every row, then the notes."""
    head, body = table_rows(summary)
    lines = [f"# Study `{summary['study']}`", ""]
    if summary.get("description"):
        lines += [summary["description"], ""]
    if summary.get("findings"):
        lines += findings_markdown(summary["findings"], summary["faults"])
    lines += ["## All numbers", "", "Online estimates against ground truth (a recorded bag: against its reference). "
              "NEES on (x, y, yaw), 3 dof: honest ≈ 3; bands are the per-sample two-sided 95 % chi-square bands "
              "(honest ≈ 95 % in band). Columns are explained in `graphfuse.summary`; every number is in "
              "summary.json.", ""]
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "|".join("---" for _ in head) + "|")
    for cells in body:
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    notes = list(summary.get("notes") or [])
    if notes:
        lines += ["", "Notes:", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def write_summary(results_dir: str | Path) -> dict:
    results_dir = Path(results_dir)
    s = build_summary(results_dir)
    atomic_write_text(results_dir / "summary.json", json.dumps(s, indent=1, sort_keys=True, allow_nan=False) + "\n")
    atomic_write_text(results_dir / "summary.md", to_markdown(s))
    return s


def comparable(row: dict) -> dict:
    """A row without its wall-clock columns: what two runs of the same job must agree on."""
    return {k: v for k, v in row.items() if k not in NONDETERMINISTIC}
