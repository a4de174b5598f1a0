"""Fault-aware findings over every seed: the guarded estimators against the plain ones, repaired bags against
nominal. Pure, from the summary rows (graphfuse.findings calls `fault_aware_statements`).

- **Guarded** (an estimator `X-guarded` beside `X`): per scenario, on nominal runs the false alarms (every
  quarantine or alarm is one) over all seeds and monitored hours; per fault, in how many seeds the monitor
  reacted, the detection delay after the fault's start (mean, worst) and what reacted first, and the mean ATE of
  X-guarded against X and against X's nominal.
- **Repaired** (a case whose rows carry `repairs`, i.e. `repair = true`): per estimator, whether the repaired
  runs' ATE and mean NEES fall within the spread of that estimator's nominal runs over the seeds ([min, max]),
  and the worst per-seed ATE ratio repaired / nominal.
"""
from __future__ import annotations

from collections import Counter, defaultdict

from graphfuse.findings import NOMINAL, _ev as ev, _mean as mean, _num as num

GUARDED_SUFFIX = "-guarded"


def _by_case(ok: list[dict]) -> dict:
    out = defaultdict(list)
    for r in ok:
        out[(r["scenario"], r["fault"], r["estimator"])].append(r)
    return out


def _ate_text(v) -> str:
    return "–" if v is None else f"{v:.3f} m"


def guard_statements(ok: list[dict], scenarios: list, faults: list, estimators: list) -> list[dict]:
    rows = _by_case(ok)
    out = []
    pairs = [(g, g[: -len(GUARDED_SUFFIX)]) for g in estimators if g.endswith(GUARDED_SUFFIX)]
    for s in scenarios:
        for g, base in pairs:
            nominal = rows.get((s, NOMINAL, g)) or []
            if nominal:
                n_alarm = sum(num(r.get("guard_false_alarms")) or 0 for r in nominal)
                hours = sum(num(r.get("guard_hours")) or 0 for r in nominal)
                cfg = nominal[0].get("guard_config") or {}
                bound = (f"; windowed NIS over {cfg['window_s']:g} s against chi-square(1 - {cfg['alpha']:g}), "
                         f"gravity cos < {cfg['gravity_min_cos']:g}, yaw-rate sign correlation < "
                         f"{cfg['sign_correlation']:g}, stale after {cfg['stale_s']:g} s") if cfg else ""
                out.append({"kind": "guard", "scenario": s, "estimator": g,
                            "text": f"{g} on {s}, nominal: {n_alarm:g} false alarms in {len(nominal)} runs "
                                    f"({hours * 60:.1f} min monitored){bound}",
                            "numbers": {"false_alarms": n_alarm, "runs": len(nominal), "hours": hours},
                            "evidence": [ev(s, NOMINAL, g)]})
            base_nominal = mean(r.get("ate_m") for r in rows.get((s, NOMINAL, base)) or [])
            for f in faults:
                if f == NOMINAL:
                    continue
                gr = rows.get((s, f, g)) or []
                if not gr or any(r.get("repairs") is not None for r in gr):
                    continue
                delays = [num(r.get("guard_detection_s")) for r in gr]
                seen = [d for d in delays if d is not None]
                first = Counter(r.get("guard_detection") for r in gr if r.get("guard_detection")).most_common(1)
                ate_g = mean(r.get("ate_m") for r in gr)
                ate_b = mean(r.get("ate_m") for r in rows.get((s, f, base)) or [])
                text = f"{g} on {s}, {f}: the monitor reacted in {len(seen)} of {len(gr)} runs"
                if seen:
                    text += (f", {mean(seen):.2f} s after the fault started (worst {max(seen):.2f} s), first "
                             f"'{first[0][0]}'" if first else "")
                q = mean(r.get("guard_quarantined_max") for r in gr)
                if q is not None:
                    text += f"; quarantined {100 * q:.0f} % of the run"
                text += f"; mean ATE {_ate_text(ate_g)}" + (f" against {base}'s {_ate_text(ate_b)}" if ate_b is not None
                                                             else "")
                ratio = ate_g / base_nominal if ate_g is not None and base_nominal else None
                if ratio is not None:
                    text += f" (x{ratio:.2f} of {base}'s nominal {base_nominal:.3f} m)"
                out.append({"kind": "guard", "scenario": s, "fault": f, "estimator": g, "text": text,
                            "numbers": {"detected": len(seen), "runs": len(gr),
                                        "detection_mean_s": mean(seen), "detection_max_s": max(seen, default=None),
                                        "ate_guarded_m": ate_g, "ate_plain_m": ate_b,
                                        "ratio_to_nominal": ratio, "quarantined_mean": q},
                            "evidence": [ev(s, f, g), ev(s, f, base)]})
    return out


def repair_statements(ok: list[dict], scenarios: list, faults: list, estimators: list) -> list[dict]:
    rows = _by_case(ok)
    out = []
    for s in scenarios:
        for f in faults:
            inside, outside = [], []
            for e in estimators:
                rr = rows.get((s, f, e)) or []
                nominal = {r.get("seed"): r for r in rows.get((s, NOMINAL, e)) or []}
                if not rr or not nominal or not all(r.get("repairs") is not None for r in rr):
                    continue
                verdict = {}
                for col in ("ate_m", "nees_mean"):
                    spread = [num(r.get(col)) for r in nominal.values()]
                    spread = [v for v in spread if v is not None]
                    m = mean(r.get(col) for r in rr)
                    verdict[col] = (m, min(spread, default=None), max(spread, default=None))
                ratios = [num(r.get("ate_m")) / num(nominal[r.get("seed")].get("ate_m")) for r in rr
                          if r.get("seed") in nominal and num(r.get("ate_m")) is not None
                          and num(nominal[r.get("seed")].get("ate_m"))]
                within = all(v[0] is not None and v[1] is not None and v[1] <= v[0] <= v[2] for v in verdict.values())
                item = (e, verdict, max(ratios, default=None), sum(len(r.get("repairs") or []) for r in rr), len(rr))
                (inside if within else outside).append(item)
            if not inside and not outside:
                continue

            def one(item):
                e, v, worst, _, _ = item
                a, n = v["ate_m"], v["nees_mean"]
                fmt = lambda x, p: "–" if x is None else f"{x:.{p}f}"      # noqa: E731
                return (f"{e} ATE {fmt(a[0], 3)} m in [{fmt(a[1], 3)}, {fmt(a[2], 3)}], NEES {fmt(n[0], 2)} in "
                        f"[{fmt(n[1], 2)}, {fmt(n[2], 2)}]" + (f", worst seed x{worst:.2f}" if worst else ""))
            n_corr = sum(i[3] for i in inside + outside)
            n_runs = sum(i[4] for i in inside + outside)
            text = (f"{s}, {f} ({n_corr} corrections in {n_runs} runs): {len(inside)} of {len(inside) + len(outside)} "
                    f"estimators within their nominal spread over the seeds (mean of the repaired runs in [min, max] "
                    f"of the nominal ones)")
            if outside:
                text += "; outside: " + "; ".join(one(i) for i in outside)
            text += "; within: " + "; ".join(one(i) for i in inside) if inside else ""
            out.append({"kind": "repair", "scenario": s, "fault": f, "text": text,
                        "numbers": {i[0]: {"within": i in inside, "ate": i[1]["ate_m"], "nees": i[1]["nees_mean"],
                                           "worst_seed_ratio": i[2]} for i in inside + outside},
                        "evidence": [ev(s, f, i[0]) for i in inside + outside]})
    return out


def time_offset_statements(ok: list[dict], scenarios: list, faults: list, estimators: list,
                           injected: dict) -> list[dict]:
    """Per scenario, case and estimator with an online time-offset estimate: its estimates over the seeds
    against the injected offset (0 on a case without one), and the ATE against the same estimator's nominal."""
    rows = _by_case(ok)
    out = []
    for s in scenarios:
        for e in estimators:
            nominal = mean(r.get("ate_m") for r in rows.get((s, NOMINAL, e)) or [])
            for f in faults:
                rr = [r for r in rows.get((s, f, e)) or [] if num(r.get("time_offset_s")) is not None]
                if not rr:
                    continue
                truth = float(injected.get(f) or 0.0)
                err = [num(r["time_offset_s"]) - truth for r in rr]
                sig = [num(r.get("time_offset_sigma_s")) for r in rr]
                sig = [v for v in sig if v is not None]
                by_seed = {r.get("seed"): num(r.get("ate_m")) for r in rows.get((s, NOMINAL, e)) or []}
                paired = [num(r.get("ate_m")) / by_seed[r.get("seed")] for r in rr if by_seed.get(r.get("seed"))
                          and num(r.get("ate_m")) is not None]
                ratio = [num(r.get("ate_m")) / nominal for r in rr if nominal and num(r.get("ate_m")) is not None]
                text = (f"{e} on {s}, {f}: time offset {1e3 * mean(r['time_offset_s'] for r in rr):+.1f} ms mean over "
                        f"{len(rr)} runs against {1e3 * truth:+.0f} ms injected: error mean {1e3 * mean(err):+.1f} ms, "
                        f"largest {1e3 * max(err, key=abs):+.1f} ms, {sum(abs(v) <= 0.005 for v in err)} of {len(err)} within "
                        f"5 ms"
                        + (f" (sigma {1e3 * mean(sig):.1f} ms)" if sig else "")
                        + (f"; mean ATE x{mean(ratio):.2f} of its nominal mean" if ratio and f != NOMINAL else "")
                        + (f", per seed x{min(paired):.2f} to x{max(paired):.2f} of the same seed's nominal"
                           if paired and f != NOMINAL else ""))
                out.append({"kind": "time_offset", "scenario": s, "fault": f, "estimator": e, "text": text,
                            "numbers": {"injected_s": truth, "error_mean_s": mean(err),
                                        "error_max_abs_s": max(abs(v) for v in err), "sigma_mean_s": mean(sig),
                                        "ate_ratio_mean": mean(ratio), "ate_ratio_paired_max": max(paired, default=None),
                                        "within_5ms": sum(abs(v) <= 0.005 for v in err)},
                            "evidence": [ev(s, f, e)]})
    return out


def fault_aware_statements(ok: list[dict], scenarios: list, faults: list, estimators: list,
                           injected: dict | None = None) -> list[dict]:
    return (guard_statements(ok, scenarios, faults, estimators) + repair_statements(ok, scenarios, faults, estimators)
            + time_offset_statements(ok, scenarios, faults, estimators, injected or {}))
