"""The study's answers, computed from the summary rows: what each estimator got right, where its uncertainty was
dishonest, which faults broke it and whether its innovations showed it.

Pure: `build_findings(summary)` takes the summary (graphfuse.summary.build_summary) and returns plain data, kept
in summary.json under "findings" and rendered first in summary.md and the report. Every number in a finding is
a summary column of a named row, or a ratio of two; each statement names its rows (scenario, case, estimator) so
a reader can follow it to the evidence.

Verdicts (thresholds in THRESHOLDS):
- ATE ratio: a case's ATE over the same estimator's nominal ATE on the same scenario. A fault *hurt* an estimator
  when the ratio is at least `hurt_ratio` and the ATE grew by at least `hurt_min_m` (a 2x of 1 cm is no harm).
- Consistency: the mean (x, y, yaw) NEES against the per-sample two-sided 95 % chi-square(3) band [0.22, 9.35]:
  above it "overconfident" (the covariance claims more than the error allows), below it "too cautious" (the
  covariance is far wider than the error), inside it "consistent" (honest = 3).
- Exposed: a fault's innovations showed it when the worst sensor's mean NIS per dof is at least `nis_ratio` times
  nominal's and above `nis_per_dof_min`, or the share of innovations in their band fell by `nis_band_drop`.
  A fault that hurt an estimator whose NIS did not show it is the dangerous kind: smooth, confident and wrong.
- Bias recovered: the final gyro-z bias error within `bias_sigmas` of its own sigma.
"""
from __future__ import annotations

import math

from graphfuse.metrics import chi2_band

NOMINAL = "nominal"
THRESHOLDS = {"hurt_ratio": 1.5, "hurt_min_m": 0.02, "nis_ratio": 2.0, "nis_per_dof_min": 2.0, "nis_band_drop": 0.10,
              "bias_sigmas": 2.0, "heading_drift_deg": 5.0, "confidence": 0.95}
SMOOTHNESS_CASE = "imu_r_x10"        # the R-scaling comparison: a weaker IMU, judged against nominal
DROPOUT_CASE = "imu_dropout_10s"


def _num(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) else None


def consistency_verdict(nees_mean) -> str | None:
    """'overconfident' / 'too cautious' / 'consistent' from the mean (x, y, yaw) NEES; None without one."""
    v = _num(nees_mean)
    if v is None:
        return None
    lo, hi = chi2_band(3, 1, THRESHOLDS["confidence"])
    return "overconfident" if v > hi else "too cautious" if v < lo else "consistent"


def exposed(row: dict, nominal: dict) -> bool | None:
    """Did the case's innovations show the fault (see the module docstring)? None without innovations."""
    t = THRESHOLDS
    nis, nis0 = _num(row.get("nis_mean_per_dof_max")), _num(nominal.get("nis_mean_per_dof_max"))
    band, band0 = _num(row.get("nis_in_band")), _num(nominal.get("nis_in_band"))
    if nis is None and band is None:
        return None
    by_nis = nis is not None and nis0 is not None and nis > t["nis_per_dof_min"] and nis >= t["nis_ratio"] * nis0
    by_band = band is not None and band0 is not None and band0 - band >= t["nis_band_drop"]
    return bool(by_nis or by_band)


def anchor(scenario: str, fault: str) -> str:
    """The report's id of a case section (page.py uses the same)."""
    return f"{scenario}-{fault}"


def _cell(row: dict, nominal: dict | None) -> dict:
    ate, ate0 = _num(row.get("ate_m")), _num((nominal or {}).get("ate_m"))
    ratio = ate / ate0 if ate is not None and ate0 else None
    cell = {"ate_m": ate, "ratio": ratio, "nees_mean": _num(row.get("nees_mean")),
            "verdict": consistency_verdict(row.get("nees_mean")), "nis_in_band": _num(row.get("nis_in_band")),
            "nis_mean_per_dof_max": _num(row.get("nis_mean_per_dof_max"))}
    if nominal is not None and row.get("fault") != NOMINAL:
        cell["hurt"] = bool(ratio is not None and ratio >= THRESHOLDS["hurt_ratio"]
                            and ate - ate0 >= THRESHOLDS["hurt_min_m"])
        cell["exposed"] = exposed(row, nominal)
        # duplicated evidence rarely moves the ATE; it shows as a covariance that claims too much
        cell["made_overconfident"] = (cell["verdict"] == "overconfident"
                                      and consistency_verdict(nominal.get("nees_mean")) != "overconfident")
    return cell


def _ev(scenario: str, fault: str, estimator: str) -> dict:
    return {"scenario": scenario, "fault": fault, "estimator": estimator, "anchor": anchor(scenario, fault)}


def build_findings(summary: dict) -> dict:
    missions = set(summary.get("missions") or [])
    all_ok = [r for r in summary["rows"] if r.get("status") == "ok"]
    ok = [r for r in all_ok if r["scenario"] not in missions]      # the open-loop answers; missions: navigation
    first_seed = {}                   # a study over several seeds: the findings read each scenario's first seed
    for r in ok:
        first_seed[r["scenario"]] = min(first_seed.get(r["scenario"], r.get("seed") or 0), r.get("seed") or 0)
    by = {(r["scenario"], r["fault"], r["estimator"]): r for r in ok
          if (r.get("seed") or 0) == first_seed[r["scenario"]]}
    scenarios = [s for s in summary["scenarios"] if any(k[0] == s for k in by)]
    faults, estimators = summary["faults"], summary["estimators"]
    matrices = {}
    for s in scenarios:
        m = {}
        for e in estimators:
            nominal = by.get((s, NOMINAL, e))
            cells = {f: _cell(by[(s, f, e)], nominal) for f in faults if (s, f, e) in by}
            if cells:
                m[e] = cells
        matrices[s] = m
    statements = (_fault_statements(matrices, faults) + _consistency_statements(matrices)
                  + _bias_statements(by, scenarios, estimators) + _heading_statements(by, scenarios, estimators)
                  + _dropout_statements(by, scenarios, estimators) + _smoothness_statements(by, scenarios, estimators)
                  + _recording_statements(summary, ok))
    from graphfuse.findings_faults import fault_aware_statements     # it reads this module's helpers
    statements += fault_aware_statements(ok, scenarios, faults, estimators, summary.get("injected_time_offsets"))
    out = {"thresholds": dict(THRESHOLDS), "nees_band": list(chi2_band(3, 1, THRESHOLDS["confidence"])),
           "matrices": matrices, "statements": statements}
    if missions:
        out["navigation"] = navigation_matrices(summary)
        statements += _navigation_statements(out["navigation"], faults)
    return out


# --------------------------------------------------------------------------------------------- navigation
TRUTH_CASE, TRUTH_ESTIMATOR = "truth-driven", "truth"       # graphfuse.study.TRUTH_DRIVEN, TRUTH


def _mean(values) -> float | None:
    v = [x for x in (_num(x) for x in values) if x is not None]
    return sum(v) / len(v) if v else None


def navigation_cell(rows: list[dict], failed: int = 0) -> dict:
    """One (mission, case, estimator) over its seeds: goals truly reached / goals (the success rate), the runs
    that believed a goal reached where it was not, collisions, and means of the other navigation and error
    columns (the ratios over the runs that have them: both runs completed)."""
    reached = sum(int(r.get("goals_reached") or 0) for r in rows)
    total = sum(int(r.get("goals_total") or 0) for r in rows)
    wrong = sum(1 for r in rows if (r.get("goals_believed") or 0) > (r.get("goals_reached") or 0))
    return {"runs": len(rows), "failed": failed, "seeds": sorted(r.get("seed") for r in rows),
            "goals_reached": reached, "goals_total": total, "success_rate": reached / total if total else None,
            "goals_believed": sum(int(r.get("goals_believed") or 0) for r in rows),
            "believed_wrongly_runs": wrong, "believed_wrongly_share": wrong / len(rows) if rows else None,
            "collisions": sum(1 for r in rows if r.get("collision")),
            "completed": sum(1 for r in rows if r.get("nav_completed")),
            "final_goal_error_m": _mean(r.get("final_goal_error_m") for r in rows),
            "time_ratio": _mean(r.get("nav_time_ratio") for r in rows),
            "path_ratio": _mean(r.get("nav_path_ratio") for r in rows),
            "ate_m": _mean(r.get("ate_m") for r in rows), "nees_mean": _mean(r.get("nees_mean") for r in rows)}


def navigation_matrices(summary: dict) -> dict:
    """Per mission: estimator x case cells over the seeds (navigation_cell), the truth-driven run's cell, and the
    estimators the plan skipped on the missions (no streaming form) with why."""
    out = {}
    skipped = {e: why for e, why in summary.get("mission_skipped") or []}
    for s in summary.get("missions") or []:
        rows = [r for r in summary["rows"] if r["scenario"] == s]
        cells: dict[str, dict] = {}
        for e in summary["estimators"]:
            for f in summary["faults"]:
                mine = [r for r in rows if r["estimator"] == e and r["fault"] == f]
                ok = [r for r in mine if r.get("status") == "ok"]
                if mine:
                    cells.setdefault(e, {})[f] = navigation_cell(ok, len(mine) - len(ok))
        truth = [r for r in rows if r["fault"] == TRUTH_CASE and r["estimator"] == TRUTH_ESTIMATOR]
        t_ok = [r for r in truth if r.get("status") == "ok"]
        out[s] = {"cells": cells, "truth": navigation_cell(t_ok, len(truth) - len(t_ok)) if truth else None,
                  "skipped": {e: why for e, why in skipped.items() if e not in cells}}
    return out


def _pct_text(v) -> str:
    return "–" if v is None else f"{100 * v:.0f} %"


def _navigation_statements(navigation: dict, faults: list) -> list[dict]:
    out = []
    for s, nav in navigation.items():
        cells, truth = nav["cells"], nav["truth"]
        if not cells and not truth:
            continue
        seeds = max([c["runs"] for m in cells.values() for c in m.values()] + [truth["runs"] if truth else 0])
        parts = [f"{s} over {seeds} seeds, goals truly reached / goals"]
        if truth:
            parts.append(f"the truth-driven run {_pct_text(truth['success_rate'])}")
        nominal = [(e, m[NOMINAL]) for e, m in cells.items() if NOMINAL in m]
        if nominal:
            parts.append("nominal: " + ", ".join(f"{e} {_pct_text(c['success_rate'])}" for e, c in nominal))
        worst = []
        for e, m in cells.items():
            fs = [(f, c) for f, c in m.items() if f != NOMINAL and c["success_rate"] is not None]
            if fs:
                f, c = min(fs, key=lambda fc: fc[1]["success_rate"])
                worst.append(f"{e} {_pct_text(c['success_rate'])} ({f})")
        if worst:
            parts.append("lowest under a fault: " + ", ".join(worst))
        text = "; ".join(parts)
        wrong = [(e, f, c) for e, m in cells.items() for f, c in m.items() if c["believed_wrongly_runs"]]
        runs = sum(c["runs"] for m in cells.values() for c in m.values())
        if runs:
            text += (f"; {sum(c['believed_wrongly_runs'] for _, _, c in wrong)} of {runs} runs believed a goal "
                     f"reached where it was not")
            by_est: dict[str, int] = {}
            for e, _, c in wrong:
                by_est[e] = by_est.get(e, 0) + c["believed_wrongly_runs"]
            if by_est:
                text += " (" + ", ".join(f"{e} {n}" for e, n in by_est.items()) + ")"
        collisions = sum(c["collisions"] for m in cells.values() for c in m.values())
        if collisions:
            text += f"; {collisions} collisions"
        if nav["skipped"]:
            text += "; not run (no streaming form): " + ", ".join(nav["skipped"])
        out.append({"kind": "navigation", "scenario": s, "text": text,
                    "numbers": {e: {f: c["success_rate"] for f, c in m.items()} for e, m in cells.items()}
                    | ({TRUTH_ESTIMATOR: {TRUTH_CASE: truth["success_rate"]}} if truth else {}),
                    "evidence": [{"scenario": s, "fault": "navigation", "estimator": "", "anchor":
                                  navigation_anchor(s)}]})
    return out


def navigation_anchor(mission: str) -> str:
    return f"navigation-{mission}"


def _grouped(items: list, value=None) -> str:
    """(scenario, estimator, cell) items as 'est on s1, s2; est2 on s1' (with `value(cell)` after each scenario)."""
    by: dict[str, list[str]] = {}
    for s, e, c in items:
        by.setdefault(e, []).append(s + (f" {value(c)}" if value else ""))
    return "; ".join(f"{e} on {', '.join(v)}" for e, v in by.items())


def _fault_statements(matrices: dict, faults: list) -> list[dict]:
    out = []
    for f in faults:
        if f == NOMINAL:
            continue
        hurt, silent, shown, untold, absorbed, overconfident = [], [], [], [], [], []
        for s, m in matrices.items():
            for e, cells in m.items():
                c = cells.get(f)
                if c is None or "hurt" not in c:
                    continue
                if c["hurt"]:
                    hurt.append((s, e, c))
                    {True: shown, False: silent, None: untold}[c["exposed"]].append((s, e, c))
                else:
                    absorbed.append((s, e, c))
                if c.get("made_overconfident"):
                    overconfident.append((s, e, c))
        if not hurt and not absorbed:
            continue
        n = len(hurt) + len(absorbed)
        text = f"{f}: hurt {len(hurt)} of {n} estimator runs (ATE at least x{THRESHOLDS['hurt_ratio']:g} nominal)"
        if hurt:
            worst = max(hurt, key=lambda h: h[2]["ratio"])
            text += f", worst {worst[1]} on {worst[0]} (x{worst[2]['ratio']:.1f}, {worst[2]['ate_m']:.2f} m)"
            text += f"; innovations showed it in {len(shown)}, stayed silent in {len(silent)}"
            if silent:
                text += f" ({_grouped(silent)}: smooth and wrong)"
            if untold:
                text += f", {len(untold)} without innovations to tell ({_grouped(untold)})"
        if absorbed:
            text += f"; absorbed by {len(absorbed)}"
        if overconfident:
            text += (f"; made {len(overconfident)} overconfident that were not on nominal data (mean NEES: "
                     + _grouped(overconfident, lambda c: f"{c['nees_mean']:.3g}") + ")")
        out.append({"kind": "fault", "fault": f, "text": text,
                    "numbers": {"hurt": len(hurt), "exposed": len(shown), "silent": len(silent),
                                "without_innovations": len(untold), "absorbed": len(absorbed),
                                "made_overconfident": len(overconfident)},
                    "evidence": [_ev(s, f, e) for s, e, _ in hurt + absorbed]})
    return out


def _consistency_statements(matrices: dict) -> list[dict]:
    out = []
    per_est: dict[str, list] = {}
    for s, m in matrices.items():
        for e, cells in m.items():
            c = cells.get(NOMINAL)
            if c and c["verdict"]:
                per_est.setdefault(e, []).append((s, c))
    for e, items in per_est.items():
        verdicts = {c["verdict"] for _, c in items}
        detail = ", ".join(f"{s} {c['nees_mean']:.2g}" for s, c in items)
        if verdicts == {"consistent"}:
            text = f"{e} is consistent on nominal data (mean NEES {detail}; honest 3)"
        else:
            bad = [(s, c) for s, c in items if c["verdict"] != "consistent"]
            lo, hi = chi2_band(3, 1, THRESHOLDS["confidence"])
            text = (f"{e} is " + " / ".join(sorted({c['verdict'] for _, c in bad})) + " on nominal data in "
                    f"{len(bad)} of {len(items)} scenarios (mean NEES {detail}; 95 % band {lo:.2f}-{hi:.2f})")
        out.append({"kind": "consistency", "estimator": e, "text": text,
                    "numbers": {s: c["nees_mean"] for s, c in items},
                    "verdicts": {s: c["verdict"] for s, c in items},
                    "evidence": [_ev(s, NOMINAL, e) for s, _ in items]})
    return out


def _bias_statements(by: dict, scenarios: list, estimators: list) -> list[dict]:
    out = []
    for e in estimators:
        items = []
        for s in scenarios:
            r = by.get((s, NOMINAL, e))
            err, sig = _num((r or {}).get("gyro_bias_error_z")), _num((r or {}).get("gyro_bias_sigma_z"))
            if err is not None and sig:
                items.append((s, err, sig))
        if not items:
            continue
        within = [i for i in items if abs(i[1]) <= THRESHOLDS["bias_sigmas"] * i[2]]
        detail = ", ".join(f"{s} {1000 * err:+.2f} mrad/s = {abs(err) / sig:.1f} sigma" for s, err, sig in items)
        out.append({"kind": "bias", "estimator": e,
                    "text": f"{e} recovers the gyro-z bias within {THRESHOLDS['bias_sigmas']:g} sigma in "
                            f"{len(within)} of {len(items)} scenarios (final error {detail})",
                    "numbers": {s: {"error": err, "sigma": sig, "sigmas": abs(err) / sig} for s, err, sig in items},
                    "evidence": [_ev(s, NOMINAL, e) for s, _, _ in items]})
    return out


def _heading_statements(by: dict, scenarios: list, estimators: list) -> list[dict]:
    out = []
    for e in estimators:
        items = [(s, _num(by[(s, NOMINAL, e)].get("heading_final_rad")), _num(by[(s, NOMINAL, e)].get(
            "heading_final_sigma_rad"))) for s in scenarios if (s, NOMINAL, e) in by]
        drift = [(s, h, sg) for s, h, sg in items if h is not None and abs(math.degrees(h)) >= THRESHOLDS[
            "heading_drift_deg"]]
        if drift:
            detail = ", ".join(f"{s} {math.degrees(h):+.1f} deg" + (f" (claims ±{math.degrees(sg):.1f})" if sg else "")
                               for s, h, sg in drift)
            out.append({"kind": "heading", "estimator": e,
                        "text": f"{e} drifts in heading on nominal data: final error {detail}",
                        "numbers": {s: h for s, h, _ in drift}, "evidence": [_ev(s, NOMINAL, e) for s, _, _ in drift]})
    return out


def _dropout_statements(by: dict, scenarios: list, estimators: list) -> list[dict]:
    out = []
    for s in scenarios:
        items = []
        for e in estimators:
            r = by.get((s, DROPOUT_CASE, e))
            if r is None or r.get("sigma_yaw_t0_rad") is None:
                continue
            items.append((e, _num(r.get("recovery_nees_s")), _num(r.get("recovery_heading_s")),
                          _num(r.get("recovery_position_s"))))
        if not items:
            continue
        fmt = lambda v: "never" if v is None else f"{v:.1f} s"       # noqa: E731
        detail = "; ".join(f"{e} {fmt(n)} / {fmt(h)} / {fmt(p)}" for e, n, h, p in items)
        out.append({"kind": "dropout", "scenario": s,
                    "text": f"{s}, {DROPOUT_CASE}: recovery after the dropout (NEES / heading / position): {detail}",
                    "numbers": {e: {"nees": n, "heading": h, "position": p} for e, n, h, p in items},
                    "evidence": [_ev(s, DROPOUT_CASE, e) for e, *_ in items]})
    return out


def _smoothness_statements(by: dict, scenarios: list, estimators: list) -> list[dict]:
    out = []
    for s in scenarios:
        items = []
        for e in estimators:
            r, r0 = by.get((s, SMOOTHNESS_CASE, e)), by.get((s, NOMINAL, e))
            if r is None or r0 is None:
                continue
            step, step0 = _num(r.get("step_rms_m")), _num(r0.get("step_rms_m"))
            yaw, yaw0 = _num(r.get("step_rms_yaw_rad")), _num(r0.get("step_rms_yaw_rad"))
            ate, ate0 = _num(r.get("ate_m")), _num(r0.get("ate_m"))
            if None in (step, step0, yaw, yaw0, ate, ate0) or not (step0 and yaw0 and ate0):
                continue
            items.append((e, step / step0, yaw / yaw0, ate / ate0, _num(r.get("nis_mean_per_dof_max"))))
        if not items:
            continue
        detail = "; ".join(f"{e} x{p:.2f} / x{y:.2f} (ATE x{a:.2f})" for e, p, y, a, _ in items)
        out.append({"kind": "smoothness", "scenario": s,
                    "text": f"{s}, {SMOOTHNESS_CASE} against nominal: step-to-step error change of position / yaw "
                            f"{detail} (below 1: smoother)",
                    "numbers": {e: {"step_ratio": p, "yaw_step_ratio": y, "ate_ratio": a} for e, p, y, a, _ in items},
                    "evidence": [_ev(s, SMOOTHNESS_CASE, e) for e, *_ in items]})
    return out


def _recording_statements(summary: dict, ok: list[dict]) -> list[dict]:
    """A recorded bag (no ground truth): each estimator's end point against the reference target."""
    out = []
    for rec in summary.get("recordings") or []:
        for r in (r for r in ok if r["scenario"] == rec["name"] and r["fault"] == rec.get("case")):
            err, tol = _num(r.get("end_error_m")), _num(r.get("end_tolerance_m"))
            if err is None or tol is None:
                continue
            band = _num(r.get("nis_in_band"))
            text = (f"{r['estimator']} on the recording {rec['name']} ends {err:.4f} m from the reference target, "
                    f"{'within' if err <= tol else 'outside'} its tolerance of {tol:g} m"
                    + (f"; {100 * band:.0f} % of its innovations in their band" if band is not None else ""))
            out.append({"kind": "recording", "estimator": r["estimator"], "recording": rec["name"], "text": text,
                        "numbers": {"end_error_m": err, "tolerance_m": tol, "within": err <= tol},
                        "evidence": [{"scenario": rec["name"], "fault": rec.get("case"), "estimator": r["estimator"],
                                      "anchor": f"recording-{rec['name']}"}]})
    return out


# --------------------------------------------------------------------------------------------- text
KIND_HEADINGS = {"fault": "Which faults hurt which estimator, and did its innovations show it",
                 "consistency": "Was the uncertainty honest (nominal data)",
                 "bias": "Gyro-bias recovery (nominal data)", "heading": "Heading drift (nominal data)",
                 "dropout": "Recovery after the IMU dropout", "smoothness": "Smoothness: a 10x weaker IMU (R x10)",
                 "guard": "Guarded estimators: the sensor-health monitor over every seed",
                 "repair": "Repaired bags (graphfuse repair) against nominal, over every seed",
                 "time_offset": "Online IMU-to-odometry time offset against the injected one, over every seed",
                 "recording": "Recorded bags against their reference",
                 "navigation": "Closed-loop missions: goals truly reached when the estimator believed it had arrived"}


def by_kind(statements: list[dict]) -> list[tuple[str, list[dict]]]:
    """The statements under their headings, in KIND_HEADINGS order."""
    return [(KIND_HEADINGS[k], [s for s in statements if s["kind"] == k]) for k in KIND_HEADINGS
            if any(s["kind"] == k for s in statements)]


VERDICT_MARK = {"consistent": "✓", "overconfident": "▲ over", "too cautious": "▽ cautious", None: ""}
LEGEND = ("cells: ATE on nominal, else ATE ratio to the same estimator's nominal (colour: ≤1.2 green, ≤2 yellow, "
          "≤5 orange, beyond red); ✓ mean NEES inside the 95 % χ²(3) band, ▲ over = overconfident (above it), "
          "▽ cautious = too cautious (below it); NIS! = the fault hurt and the innovations showed it, "
          "silent! = it hurt and they did not, no NIS = it hurt and the estimator logs no innovations")


def cell_text(fault: str, c: dict) -> str:
    """One matrix cell as text (the same in HTML and Markdown)."""
    if c["ate_m"] is None:
        return "–"
    head = f"{c['ate_m']:.3f} m" if fault == NOMINAL or c["ratio"] is None else f"×{c['ratio']:.2f}"
    tail = [VERDICT_MARK[c["verdict"]]] if c["verdict"] else []
    if c.get("hurt"):
        tail.append({True: "NIS!", False: "silent!", None: "no NIS"}[c.get("exposed")])
    return " ".join([head] + [t for t in tail if t])


NAV_LEGEND = ("cells: goals truly reached / goals over the seeds (the success rate; colour: ≥95 % green, ≥75 % "
              "yellow, ≥50 % orange, below red); ✗ k = k runs believed a goal reached where it was not; "
              "⊗ k = k runs ended in a collision; the truth-driven run (steered on the true pose) is the upper bound")


def nav_cell_text(c: dict) -> str:
    """One navigation matrix cell as text (the same in HTML and Markdown)."""
    if c["success_rate"] is None:
        return "failed" if c.get("failed") else "–"
    tail = [f"✗ {c['believed_wrongly_runs']}"] if c["believed_wrongly_runs"] else []
    tail += [f"⊗ {c['collisions']}"] if c["collisions"] else []
    tail += [f"{c['failed']} failed"] if c.get("failed") else []
    return " ".join([f"{100 * c['success_rate']:.0f} % ({c['goals_reached']}/{c['goals_total']})"] + tail)


def navigation_markdown(navigation: dict, faults: list[str]) -> list[str]:
    lines = []
    for s, nav in navigation.items():
        cases = [f for f in faults if any(f in m for m in nav["cells"].values())]
        lines += [f"### {s}: success rate, estimator × case", "", "| estimator | " + " | ".join(cases) + " |",
                  "|" + "|".join("---" for _ in range(len(cases) + 1)) + "|"]
        for e, m in nav["cells"].items():
            lines.append(f"| {e} | " + " | ".join(nav_cell_text(m[f]) if f in m else "n/a" for f in cases) + " |")
        for e in nav["skipped"]:
            lines.append(f"| {e} | " + " | ".join("skipped" for _ in cases) + " |")
        if nav["truth"]:
            lines += ["", f"truth-driven: {nav_cell_text(nav['truth'])}"]
        lines.append("")
    return lines + ([NAV_LEGEND, ""] if navigation else [])


def findings_markdown(findings: dict, faults: list[str]) -> list[str]:
    lines = ["## Findings", ""]
    for heading, sts in by_kind(findings["statements"]):
        lines += [f"**{heading}**", ""] + [f"- {st['text']}" for st in sts] + [""]
    for scen, m in ((s, m) for s, m in findings["matrices"].items() if m):
        cases = [f for f in faults if any(f in cells for cells in m.values())]
        lines += [f"### {scen}: estimator × case", "", "| estimator | " + " | ".join(cases) + " |",
                  "|" + "|".join("---" for _ in range(len(cases) + 1)) + "|"]
        for est, cells in m.items():
            lines.append(f"| {est} | " + " | ".join(cell_text(f, cells[f]) if f in cells else "n/a"
                                                    for f in cases) + " |")
        lines.append("")
    lines += [LEGEND, ""] if any(findings["matrices"].values()) else []
    return lines + navigation_markdown(findings.get("navigation") or {}, faults)
