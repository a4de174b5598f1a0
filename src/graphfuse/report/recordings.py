"""The report's section of a recorded bag (a study's [[recording]] entry), one per recording, after the simulated
sections: each estimator's end point against the reference's target (table and plot with the tolerance circle),
the deviation from a reference trajectory when there is one, NIS per sensor, innovations over time per sensor,
and the checker's findings on the recording. Everything comes from the saved job folders and summary.json; the
figures are base64 PNGs drawn here."""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from graphfuse.report.figures import COLORS, _figure, _one_collection, _png, _thin
from graphfuse.report.layout import Panels

NS = 1_000_000_000


def recorded_rows(summary: dict) -> dict[str, list[dict]]:
    """The summary rows of each recording, by recording name (the recording's case folder is its `case`)."""
    out: dict[str, list[dict]] = {}
    for rec in summary.get("recordings") or []:
        out[rec["name"]] = [r for r in summary["rows"] if r["scenario"] == rec["name"] and r["fault"] == rec["case"]]
    return out


def is_recorded(summary: dict, row: dict) -> bool:
    return any(row in rows for rows in recorded_rows(summary).values())


class _Job:
    def __init__(self, folder: Path, row: dict):
        self.row, self.folder = row, folder
        self.metrics = json.loads((folder / "metrics.json").read_text())
        self.start_ns = int(self.metrics.get("start_ns") or 0)
        self._log = None

    @property
    def ok(self) -> bool:
        return self.metrics.get("status") == "ok" and (self.folder / "log.npz").is_file()

    @property
    def log(self):
        if self._log is None:
            from graphfuse.estimate_log import EstimateLog
            self._log = EstimateLog.load(self.folder / "log.npz")
        return self._log

    def reference_pose(self) -> np.ndarray:
        p = self.folder / "series.npz"
        if not p.is_file():
            return np.zeros((0, 6))
        with np.load(p, allow_pickle=False) as z:
            return z["truth.pose"] if "truth.pose" in z.files else np.zeros((0, 6))

    def end_point(self, which: str) -> dict | None:
        return ((self.metrics.get("metrics") or {}).get(which) or {}).get("end_point")


def _img(b64: str, alt: str) -> str:
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{b64}">'


def _num(v, fmt: str = "{:.4f}") -> str:
    return "–" if v is None else fmt.format(v)


def _table(head: list[str], body: list[list[str]], cls: str) -> str:
    out = [f"<table class='{cls}'><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for cells in body:
        out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    return "\n".join(out) + "</table>"


@_one_collection
def fig_recorded_trajectories(jobs: list[_Job], target: list[float] | None, tolerance: float | None,
                              reference_label: str) -> str:
    """x-y trajectories (online solid, smoothed dashed), the reference trajectory, and the target with its
    tolerance circle; the right panel zooms on the target."""
    n = 2 if target is not None else 1
    fig = _figure(6.2 * n, 5.0)
    panels = Panels(fig, 1, n)
    ref = next((j.reference_pose() for j in jobs if len(j.reference_pose())), np.zeros((0, 6)))
    for a in range(n):
        ax = panels.add(0, a)
        if len(ref):
            k = _thin(len(ref))
            ax.plot(ref[k, 0], ref[k, 1], "k-", lw=2.2, alpha=0.4, label=reference_label)
        for i, j in enumerate(jobs):
            col = COLORS[i % len(COLORS)]
            p = j.log.states.pose
            k = _thin(len(p))
            ax.plot(p[k, 0], p[k, 1], "-", color=col, lw=1.2, label=j.row["estimator"])
            ax.plot(p[-1, 0], p[-1, 1], "o", color=col, ms=5)
            sm = j.log.smoothed
            if sm is not None and len(sm):
                k = _thin(len(sm))
                ax.plot(sm.pose[k, 0], sm.pose[k, 1], "--", color=col, lw=1.0, label=f"{j.row['estimator']} (smoothed)")
                ax.plot(sm.pose[-1, 0], sm.pose[-1, 1], "s", color=col, ms=5, mfc="none")
        if target is not None:
            th = np.linspace(0, 2 * np.pi, 200)
            ax.plot(target[0], target[1], "kx", ms=9, mew=2, label="target")
            ax.plot(target[0] + tolerance * np.cos(th), target[1] + tolerance * np.sin(th), "k:", lw=1.2,
                    label=f"tolerance {tolerance:g} m")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
        if a == 1:
            r = 2.5 * tolerance
            ax.set_xlim(target[0] - r, target[0] + r)
            ax.set_ylim(target[1] - r, target[1] + r)
            ax.set_aspect("equal")
            ax.set_title("end points at the target (o online, □ smoothed)")
        else:
            ax.set_aspect("equal", adjustable="datalim")
            ax.set_title("trajectories (x-y)")
            ax.legend(fontsize=7)
    panels.arrange(inner_x=True)
    return _png(fig)


@_one_collection
def fig_recorded_innovations(jobs: list[_Job]) -> str | None:
    """Per sensor (rows) and estimator (columns): each innovation component normalised by its sqrt(S) against
    time, with the +-2 band (an honest filter keeps about 95 % inside)."""
    sensors = sorted({s for j in jobs if j.log.innovations is not None for s in j.log.innovations.sensor.tolist()})
    if not sensors:
        return None
    fig = _figure(6.0 * len(jobs), 2.4 * len(sensors) + 0.6)
    panels = Panels(fig, len(sensors), len(jobs))
    first = None
    for c, j in enumerate(jobs):
        inn = j.log.innovations
        for r, sensor in enumerate(sensors):
            ax = panels.add(r, c, sharex=first)
            first = first or ax
            ax.set_title(f"{j.row['estimator']}: {sensor} innovation / √S", fontsize=9)
            ax.grid(alpha=0.3)
            ax.axhline(2, color="0.4", lw=0.8, ls="--")
            ax.axhline(-2, color="0.4", lw=0.8, ls="--")
            if inn is None or not np.any(inn.sensor == sensor):
                ax.text(0.5, 0.5, "no innovations from this sensor", ha="center", va="center",
                        transform=ax.transAxes, color="0.4")
                continue
            sub = inn.for_sensor(sensor)
            order = np.argsort(sub.t, kind="stable")
            variables = sub.variables[order]
            seen: list[str] = []           # one colour per variable name, whichever rows carry it
            for group in dict.fromkeys(variables.tolist()):
                rows = order[variables == group]
                t = (sub.t[rows] - j.start_ns) / NS
                for q, name in enumerate(str(group).split(",")[: sub.y.shape[1]]):
                    y, s = sub.y[rows, q], sub.S[rows, q, q]
                    if not name or not np.any(np.abs(y[np.isfinite(y)]) > 1e-12):
                        continue            # rows forced to zero (e.g. two_d_mode): nothing to see
                    with np.errstate(invalid="ignore", divide="ignore"):
                        z = np.where(s > 0, y / np.sqrt(np.abs(s)), np.nan)
                    if name not in seen:
                        seen.append(name)
                    k = _thin(len(t))
                    ax.plot(t[k], z[k], ".", ms=1.5, color=COLORS[seen.index(name) % len(COLORS)],
                            label=name if name not in ax.get_legend_handles_labels()[1] else None)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7, loc="upper left", markerscale=4)
            if r == len(sensors) - 1:
                ax.set_xlabel("t (s)")
    panels.arrange()                # one time axis: its tick labels under the bottom row
    return _png(fig)


def recording_section(results_dir: str | Path, rec: dict, rows: list[dict]) -> str:
    """The HTML of one recording's section."""
    results_dir = Path(results_dir)
    name = rec["name"]
    ref = rec.get("reference") or {}
    parts = [f"<h2 id='recording-{html.escape(name)}'>Recording {html.escape(name)}</h2>",
             f"<p>{html.escape(rec.get('description', ''))} <code>{html.escape(rec.get('bag', ''))}</code></p>"]
    if ref.get("what"):
        parts.append(f"<p class='note'>reference: {html.escape(ref['what'])}</p>")
    jobs = []
    for r in rows:
        folder = results_dir / r["dir"]
        job = _Job(folder, r) if (folder / "metrics.json").is_file() else None
        if job is not None and job.ok and r.get("status") == "ok":
            jobs.append(job)
        else:
            parts.append(f"<p class='na'>{html.escape(r['estimator'])}: {html.escape(str(r.get('status')))} "
                         f"{html.escape(r.get('error', ''))}</p>")
    if not jobs:
        return "\n".join(parts)
    target, tol = ref.get("target"), ref.get("tolerance_m")
    if target is not None:
        body = []
        for j in jobs:
            for which, label in (("online", j.row["estimator"]), ("smoothed", f"{j.row['estimator']} (smoothed)")):
                ep = j.end_point(which)
                if not ep:
                    continue
                # the errors and the verdict come from summary.json's row (the same numbers as summary.md)
                err = j.row.get("end_error_m") if which == "online" else j.row.get("end_error_smoothed_m")
                exy = j.row.get("end_error_xy_m") if which == "online" else ep.get("error_xy_m")
                within = j.row.get("end_within") if which == "online" else ep.get("within")
                x, y, z = (ep.get("position") or [None] * 3)[:3]
                body.append([label, _num(x, "{:.3f}"), _num(y, "{:.3f}"), _num(z, "{:.3f}"), _num(err),
                             _num(exy), _num(tol), "yes" if within else "no"])
        parts.append("<h3>End point against the target</h3><p class='note'>target (x, y"
                     + (", z" if len(target) > 2 else "") + ") = (" + ", ".join(f"{v:g}" for v in target)
                     + f") m{' in ' + html.escape(ref['frame']) if ref.get('frame') else ''}, tolerance {tol:g} m"
                     " (error: 3D distance of the last position; within: error ≤ tolerance)</p>")
        parts.append(_table(["estimator", "end x m", "end y m", "end z m", "error m", "error x-y m", "tolerance m",
                             "within"], body, "end-points"))
    ref_label = "reference trajectory" if (ref.get("tum") or ref.get("truth_topic")) else ""
    if ref_label:
        body = [[j.row["estimator"], _num(j.row.get("ate_m")), _num(j.row.get("ate_se2_m")),
                 _num(j.row.get("ate_smoothed_m")), _num(j.row.get("rpe_trans_m"))] for j in jobs]
        src = ref.get("tum") or ref.get("truth_topic")
        parts.append(f"<h3>Deviation from the reference trajectory</h3><p class='note'>against "
                     f"<code>{html.escape(str(src))}</code>, interpolated at its stamps</p>")
        parts.append(_table(["estimator", "ATE m", "ATE SE(2) m", "ATE smoothed m", "RPE m"], body, "deviation"))
    parts.append("<h3>Trajectories</h3>" + _img(fig_recorded_trajectories(jobs, target, tol, ref_label or "reference"),
                                                 f"{name} trajectories and end points"))
    body = []
    for j in jobs:
        for sensor, s in sorted((j.row.get("nis") or {}).items()):
            body.append([j.row["estimator"], sensor, str(s.get("n")), _num(s.get("mean"), "{:.2f}"),
                         _num(None if s.get("in_band") is None else 100 * s["in_band"], "{:.0f}%"),
                         _num(None if s.get("accepted") is None else 100 * s["accepted"], "{:.0f}%")])
    if body:
        parts.append("<h3>NIS per sensor</h3><p class='note'>mean NIS (≈ the measurement's dimension when S is "
                     "honest) and the share inside the per-sample two-sided 95 % chi-square band</p>")
        parts.append(_table(["estimator", "sensor", "n", "mean NIS", "in band", "accepted"], body, "nis"))
    inn = fig_recorded_innovations(jobs)
    if inn:
        parts.append("<h3>Innovations per sensor</h3>" + _img(inn, f"{name} innovations"))
    findings: dict[tuple, list[str]] = {}
    for j in jobs:
        for f in ((j.metrics.get("check") or {}).get("faulted") or {}).get("findings") or []:
            findings.setdefault((f["level"], f["topic"], f["code"], f["message"]), []).append(j.row["estimator"])
    parts.append("<h3>Checker findings on the recording</h3>")
    if findings:
        parts.append(_table(["level", "topic", "code", "message", "with the config of"],
                            [[*k, ", ".join(v)] for k, v in findings.items()], "findings"))
    else:
        parts.append("<p>no warnings or errors</p>")
    return "\n".join(parts)


def recording_sections(results_dir: str | Path, summary: dict) -> list[str]:
    rows = recorded_rows(summary)
    return [recording_section(results_dir, rec, rows[rec["name"]]) for rec in summary.get("recordings") or []]
