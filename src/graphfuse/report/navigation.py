"""The report's section of a closed-loop mission (a study's [mission] scenario), one per mission, after the case
sections: the success rates over the seeds per estimator x case with the other navigation numbers (from summary.json's
findings, so the same numbers as the findings' matrix), and a figure per mission for one seed: per case, the TRUE
path of every estimator's run (where the rover really went on that estimator's belief), the truth-driven run's
path, the goals with their tolerance circles, where each estimator believed it had arrived (the true position at
that moment) and collisions, over the world's walls and obstacles. Everything comes from the saved job folders
(series.npz: the true path; metrics.json: the navigation record) and summary.json."""
from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from graphfuse.findings import NOMINAL, TRUTH_CASE, TRUTH_ESTIMATOR, navigation_anchor
from graphfuse.report.figures import COLORS, _figure, _one_collection, _png, _thin
from graphfuse.report.layout import Panels

NS = 1_000_000_000


def is_mission(summary: dict, row: dict) -> bool:
    return row["scenario"] in (summary.get("missions") or [])


class _Run:
    """One saved mission job: its navigation record and true path."""

    def __init__(self, folder: Path, row: dict):
        self.row, self.folder = row, folder
        self.metrics = json.loads((folder / "metrics.json").read_text())
        self.nav = self.metrics.get("navigation") or {}
        self.path = np.zeros((0, 6))
        self.t = np.zeros(0, np.int64)
        p = folder / "series.npz"
        if p.is_file():
            with np.load(p, allow_pickle=False) as z:
                if "truth.pose" in z.files:
                    self.path, self.t = np.asarray(z["truth.pose"], float), np.asarray(z["truth.t"], np.int64)

    @property
    def ok(self) -> bool:
        return self.metrics.get("status") == "ok" and bool(self.nav) and len(self.path) > 0

    def position_at(self, t_s: float) -> tuple[float, float]:
        """The true x, y at t_s seconds since the start of the run (from the thinned path)."""
        t = (self.t - int(self.metrics.get("start_ns") or 0)) / NS
        return float(np.interp(t_s, t, self.path[:, 0])), float(np.interp(t_s, t, self.path[:, 1]))


def _world(scenario_file: str) -> dict | None:
    from graphfuse.sim import load_scenario
    try:
        return load_scenario(scenario_file)["world"]
    except Exception:           # the figure is drawn without the world when the scenario file is not here
        return None


def _view(runs: list[_Run], goals: np.ndarray, margin: float = 1.2):
    """Limits around the goals and the truth-driven path, widened for runs that went elsewhere, by at most 3 m."""
    core = [goals] + [r.path[:, :2] for r in runs if r.row["estimator"] == TRUTH_ESTIMATOR]
    lo, hi = np.min(np.vstack(core), axis=0) - margin, np.max(np.vstack(core), axis=0) + margin
    allp = np.vstack([r.path[:, :2] for r in runs])
    return np.maximum(np.minimum(lo, allp.min(axis=0) - 0.3), lo - 3.0), \
        np.minimum(np.maximum(hi, allp.max(axis=0) + 0.3), hi + 3.0)


@_one_collection
def fig_mission(runs: list[_Run], truth: _Run | None, cases: list[str], estimators: list[str], world: dict | None,
                seed) -> str | None:
    """One panel per case: the true paths on each estimator's belief, the truth-driven path, goals and tolerance."""
    if not runs:
        return None
    ref = truth or runs[0]
    goals = np.array([g["goal"] for g in ref.nav["goals"]], float)
    tol = float(ref.nav["tolerance_m"])
    lo, hi = _view(runs + ([truth] if truth else []), goals)
    wide = (hi[0] - lo[0]) / max(hi[1] - lo[1], 1e-6) > 3.0
    ncols = 1 if wide else min(3, len(cases))
    nrows = -(-len(cases) // ncols)
    w = 12.0 / ncols
    h = w * (hi[1] - lo[1]) / (hi[0] - lo[0]) + 0.5
    fig = _figure(12.0, h * nrows + 0.6)
    panels = Panels(fig, nrows, ncols)
    th = np.linspace(0, 2 * np.pi, 100)
    colour = {e: COLORS[i % len(COLORS)] for i, e in enumerate(estimators)}
    for k, case in enumerate(cases):
        ax = panels.add(k // ncols, k % ncols)
        if world:
            for x0, y0, x1, y1 in world.get("walls", []):
                ax.plot([x0, x1], [y0, y1], "-", color="0.3", lw=2.0)
            for poly in world.get("polygons", []):
                ax.fill(*np.array(poly, float).T, color="0.75", ec="0.3")
            for px, py in world.get("landmarks", []):
                ax.plot(px, py, "o", color="0.3", ms=3)
        if truth is not None:
            k_ = _thin(len(truth.path))
            ax.plot(truth.path[k_, 0], truth.path[k_, 1], "--", color="k", lw=2.2, alpha=0.45,
                    label="truth-driven")
        for i, (gx, gy) in enumerate(goals):
            ax.plot(gx + tol * np.cos(th), gy + tol * np.sin(th), ":", color="k", lw=1.0)
            ax.plot(gx, gy, "*", color="k", ms=8)
            ax.annotate(str(i + 1), (gx, gy), xytext=(4, 4), textcoords="offset points", fontsize=8)
        for r in (r for r in runs if r.row["fault"] == case):
            e = r.row["estimator"]
            col = colour.get(e, "tab:gray")
            k_ = _thin(len(r.path))
            n = r.nav
            ax.plot(r.path[k_, 0], r.path[k_, 1], "-", color=col, lw=1.3,
                    label=f"{e} {n['goals_reached']}/{n['goals_total']}")
            for g in n["goals"]:
                if g.get("reached_by_belief") and g.get("t_s") is not None:
                    x, y = r.position_at(g["t_s"])
                    ax.plot(x, y, "o" if g.get("truly_reached") else "X", color=col, ms=5 if g.get(
                        "truly_reached") else 7, mec="k", mew=0.5)
            if n.get("collision") and n.get("collision_position"):
                cx, cy = n["collision_position"][:2]
                ax.plot(cx, cy, "x", color="red", ms=10, mew=2.5)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"{case} (seed {seed})")
        ax.grid(alpha=0.25)
        ax.legend(fontsize=6.5, loc="best", framealpha=0.7)
    panels.arrange(inner_x=True)
    return _png(fig)


def _table(head: list[str], body: list[list[str]]) -> str:
    out = ["<table class='navigation'><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>"]
    for cells in body:
        out.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    return "\n".join(out) + "</table>"


def _n(v, fmt: str) -> str:
    return "–" if v is None else fmt.format(v)


def _success(c: dict) -> str:
    return "–" if c["success_rate"] is None else f"{100 * c['success_rate']:.0f} % ({c['goals_reached']}/{c['goals_total']})"


def navigation_sections(results_dir: str | Path, summary: dict) -> list[str]:
    results_dir = Path(results_dir)
    navigation = (summary.get("findings") or {}).get("navigation") or {}
    out = []
    for mission in summary.get("missions") or []:
        nav = navigation.get(mission) or {"cells": {}, "truth": None, "skipped": {}}
        rows = [r for r in summary["rows"] if r["scenario"] == mission]
        parts = [f"<h2 id='{html.escape(navigation_anchor(mission))}'>{html.escape(mission)}: closed-loop "
                 f"navigation</h2>",
                 "<p>Each run drives the mission by pure pursuit on the estimator's belief; a goal counts as truly "
                 "reached when the rover is within the tolerance of it at the moment the estimator believed it had "
                 "arrived. Success rate = goals truly reached / goals, over the seeds; ratios to the truth-driven run "
                 "(the same mission and seed steered on the true pose) over the runs where both completed.</p>"]
        head = ["estimator", "case", "success (reached/goals)", "runs believed wrongly", "collisions",
                "completed runs", "final goal error m (mean)", "time ×", "path ×", "ATE m (mean)", "NEES (mean)"]
        body = []
        for e, m in nav["cells"].items():
            for f in summary["faults"]:
                c = m.get(f)
                if c is None:
                    continue
                body.append([e, f, _success(c),
                             f"{c['believed_wrongly_runs']}/{c['runs']}", str(c["collisions"]),
                             f"{c['completed']}/{c['runs']}", _n(c["final_goal_error_m"], "{:.3f}"),
                             _n(c["time_ratio"], "{:.2f}"), _n(c["path_ratio"], "{:.2f}"), _n(c["ate_m"], "{:.3f}"),
                             _n(c["nees_mean"], "{:.2f}")])
        t = nav["truth"]
        if t:
            body.append([TRUTH_ESTIMATOR, TRUTH_CASE, _success(t), f"{t['believed_wrongly_runs']}/{t['runs']}",
                         str(t["collisions"]), f"{t['completed']}/{t['runs']}", _n(t["final_goal_error_m"], "{:.3f}"),
                         "1.00", "1.00", "–", "–"])
        parts.append(_table(head, body))
        for e, why in nav["skipped"].items():
            parts.append(f"<p class='na'>{html.escape(e)}: not run on this mission: {html.escape(why)}</p>")
        for r in rows:
            if r.get("status") != "ok":
                parts.append(f"<p class='na'>{html.escape(r['fault'])} / {html.escape(r['estimator'])} seed "
                             f"{r.get('seed')}: {html.escape(str(r.get('status')))} {html.escape(r.get('error', ''))}"
                             f"</p>")
        seeds = sorted({r.get("seed") for r in rows if r.get("status") == "ok"}, key=lambda s: (s is None, s))
        if seeds:
            seed = seeds[0]
            runs = [_Run(results_dir / r["dir"], r) for r in rows
                    if r.get("seed") == seed and r.get("status") == "ok" and (results_dir / r["dir"]).is_dir()]
            runs = [r for r in runs if r.ok]
            truth = next((r for r in runs if r.row["estimator"] == TRUTH_ESTIMATOR), None)
            driven = [r for r in runs if r is not truth]
            cases = [f for f in summary["faults"] if any(r.row["fault"] == f for r in driven)] or [NOMINAL]
            estimators = [e for e in summary["estimators"] if any(r.row["estimator"] == e for r in driven)]
            scen_file = (truth or (driven[0] if driven else None))
            world = _world(scen_file.metrics["job"]["scenario_file"]) if scen_file else None
            b64 = fig_mission(driven, truth, cases, estimators, world, seed)
            if b64:
                parts.append("<h3>True paths on each estimator's belief, one seed</h3><p class='note'>Solid: where "
                             "the rover truly went steered by that estimator (legend: goals truly reached / goals); "
                             "dashed black: the truth-driven run; stars with dotted circles: the goals and their "
                             "tolerance; o / X: the true position when the estimator believed it had arrived, within "
                             "the tolerance / not; red x: a collision.</p>"
                             f'<img alt="{html.escape(mission)} navigation paths" src="data:image/png;base64,{b64}">')
        out.append("\n".join(parts))
    return out
