"""The study report: results/<study>/report.html, static and self-contained (PNG images embedded as base64).

The page, in order: the findings (report/findings.py, from summary.json's "findings"), a table of contents, one
section per (scenario, case) with its figures (report/figures.py: trajectories as small multiples coloured by
error, error with +-3 sigma and NEES, innovations and NIS per fused sensor, the gyro-z bias per bias estimator,
AMCL's particle cloud), one section per recorded bag (report/recordings.py), one per closed-loop mission
(report/navigation.py: success rates over the seeds and the true paths of one seed), the full summary table, and the
plan's notes collapsed. Plots only what the study saved: each job's log.npz and series.npz (thinned for plots)
and metrics.json, plus summary.json.
"""
from __future__ import annotations

import html
import json
from pathlib import Path

from graphfuse.atomic import atomic_write_text
from graphfuse.findings import anchor, navigation_anchor
from graphfuse.report.findings import findings_html
from graphfuse.report.figures import (
    JobData,
    fig_bias,
    fig_errors,
    fig_innovations,
    fig_particle_cloud,
    fig_trajectory,
)
from graphfuse.report.navigation import is_mission, navigation_sections
from graphfuse.report.recordings import is_recorded, recording_sections
from graphfuse.summary import build_summary, table_rows


CSS = """body{font-family:sans-serif;margin:1.5em;max-width:1400px}table{border-collapse:collapse;font-size:12px}
td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}td:nth-child(-n+3),th{text-align:left}
th{background:#eee}img{max-width:100%;display:block;margin:0.5em 0}h3{margin-top:1.5em}.note{color:#555}
.na{color:#999}table.matrix td{text-align:center}table.matrix td:first-child{text-align:left}
td.over{color:#a00;font-weight:bold}td.cautious{color:#05a;font-weight:bold}ul.findings li{margin:0.3em 0}
.ev{font-size:11px;color:#555}details{margin:1em 0}"""


def _table_html(summary: dict) -> str:
    head, body = table_rows(summary)
    out = ["<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for cells in body:
        out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    return "\n".join(out) + "</table>"


def _contents_html(tasks: list, recordings: list[str], missions: list[str] = ()) -> str:
    """Links to every case section, one line per scenario, to each recording's section and to the full table."""
    by_scen: dict[str, list] = {}
    for _, scen, fault, seed, *_ in tasks:
        by_scen.setdefault(scen, []).append((fault, seed))
    lines = []
    for scen, cases in by_scen.items():
        multi = len({seed for _, seed in cases}) > 1
        links = ", ".join(f"<a href='#{html.escape(anchor(scen, f))}'>{html.escape(f)}"
                          f"{f' (seed {seed})' if multi else ''}</a>" for f, seed in cases)
        lines.append(f"<li>{html.escape(scen)}: {links}</li>")
    if recordings:
        lines.append("<li>recordings: " + ", ".join(f"<a href='#recording-{html.escape(n)}'>{html.escape(n)}</a>"
                                                     for n in recordings) + "</li>")
    if missions:
        lines.append("<li>closed-loop missions: " + ", ".join(
            f"<a href='#{html.escape(navigation_anchor(n))}'>{html.escape(n)}</a>" for n in missions) + "</li>")
    return ("<h2 id='contents'>Cases</h2><ul class='contents'>" + "".join(lines)
            + "<li><a href='#all-numbers'>all numbers (the full table)</a></li></ul>")


def _img(b64: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


def _section(results_dir: str, scen: str, fault: str, seed, rows: list[dict], case: dict, na: list, multi: bool) -> str:
    """The HTML of one (scenario, fault[, seed]) section with its figures (pure: runs in a worker process)."""
    results_dir = Path(results_dir)
    jobs = []
    for r in rows:
        folder = results_dir / r["dir"]
        if (folder / "metrics.json").is_file():
            j = JobData(folder, r)
            if j.ok:
                jobs.append(j)
    title = f"{scen} / {fault}" + (f" / seed {seed}" if multi else "")
    parts = [f"<h2 id='{html.escape(anchor(scen, fault))}'>{html.escape(title)}</h2>"]
    inject = "; ".join(" ".join(f"{k}={v}" for k, v in f.items()) for f in case.get("inject", []))
    parts.append(f"<p>{html.escape(case.get('description', ''))}"
                 + (f" <code>{html.escape(inject)}</code>" if inject else "") + "</p>")
    if jobs and jobs[0].windows:
        parts.append("<p class='note'>dropout windows / kidnaps (s from bag start): " + ", ".join(
            f"{a:.1f}–{b:.1f}" if b > a else f"{a:.1f}" for a, b in jobs[0].windows) + "</p>")
    for r in rows:
        if r.get("status") != "ok":
            parts.append(f"<p class='na'>{html.escape(r['estimator'])}: {html.escape(str(r.get('status')))} "
                         f"{html.escape(r.get('error', ''))}</p>")
    for f, e in na:
        if f == fault:
            parts.append(f"<p class='na'>{html.escape(e)}: n/a (this case has no config variant for it)</p>")
    if not jobs:
        return "\n".join(parts)
    figures = (("Trajectories against truth, coloured by position error", fig_trajectory, "trajectories"),
               ("Error against time with ±3σ, and NEES", fig_errors, "errors"),
               ("Innovations and NIS per sensor", fig_innovations, "innovations"),
               ("Gyro-z bias against truth", fig_bias, "gyro bias"),
               ("Particle cloud", fig_particle_cloud, "particle cloud"))
    for heading, draw, alt in figures:
        b64 = draw(jobs)
        if b64:
            parts.append(f"<h3>{html.escape(heading)}</h3>" + _img(b64, f"{title} {alt}"))
    return "\n".join(parts)


def _section_star(args) -> tuple[int, str]:
    i, task = args
    return i, _section(*task)


def build_report(results_dir: str | Path, progress=None, workers: int = 1) -> str:
    """The report page; `workers` > 1 draws the sections in that many processes."""
    results_dir = Path(results_dir)
    summary = build_summary(results_dir)
    st = json.loads((results_dir / "study.json").read_text())
    desc = {f["name"]: f for f in st["faults"]}
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>graphfuse study {html.escape(summary['study'])}"
             f"</title><style>{CSS}</style></head><body>",
             f"<h1>graphfuse study <code>{html.escape(summary['study'])}</code></h1>",
             f"<p>{html.escape(summary.get('description', ''))}</p>"]
    if summary.get("findings"):
        parts.append(findings_html(summary["findings"], summary["faults"]))
    groups: dict[tuple, list[dict]] = {}
    for r in (r for r in summary["rows"] if not is_recorded(summary, r) and not is_mission(summary, r)):
        # recordings and missions: their own sections
        groups.setdefault((r["scenario"], r["fault"], r.get("seed")), []).append(r)
    tasks = [(str(results_dir), scen, fault, seed, rows, desc.get(fault, {}), summary.get("not_applicable", []),
              len({r.get("seed") for r in summary["rows"] if r["scenario"] == scen}) > 1)
             for (scen, fault, seed), rows in groups.items()]
    sections = []
    if workers > 1 and len(tasks) > 1:
        from graphfuse.study import LocalExecutor      # the study's workers: quiet on Ctrl-C, stopped on a signal
        executor = LocalExecutor(workers)
        done: dict[int, str] = {}
        try:
            for i, sec in executor.map_unordered(_section_star, list(enumerate(tasks))):
                done[i] = sec
                if progress:
                    progress(len(done), len(tasks))
        except BaseException:
            executor.stop()
            raise
        executor.close()
        sections = [done[i] for i in range(len(tasks))]
    else:
        for i, t in enumerate(tasks):
            sections.append(_section(*t))
            if progress:
                progress(i + 1, len(tasks))
    parts.append(_contents_html(tasks, [r["name"] for r in summary.get("recordings") or []],
                                summary.get("missions") or []))
    parts += sections
    parts += recording_sections(results_dir, summary)
    parts += navigation_sections(results_dir, summary)
    parts += ["<h2 id='all-numbers'>All numbers</h2>", "<p class='note'>Online estimates. NEES on (x, y, yaw), "
              "honest ≈ 3; bands are per-sample two-sided 95 % chi-square bands. Grey spans on time plots: dropout "
              "windows; grey lines: kidnaps.</p>", _table_html(summary)]
    notes = summary.get("notes") or []
    if notes:
        parts.append(f"<details><summary>{len(notes)} notes on the plan</summary><ul>"
                     + "".join(f"<li class='note'>{html.escape(n)}</li>" for n in notes) + "</ul></details>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(results_dir: str | Path, output: str | Path | None = None, progress=None, workers: int = 1) -> Path:
    results_dir = Path(results_dir)
    out = Path(output) if output else results_dir / "report.html"
    atomic_write_text(out, build_report(results_dir, progress, workers))
    return out
