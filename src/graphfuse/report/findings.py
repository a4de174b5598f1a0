"""The findings as HTML, the report's first section (summary.md's Markdown is graphfuse.findings): the statements
with links to their cases, then per scenario the estimator x case matrix coloured by ATE ratio and marked by consistency."""
from __future__ import annotations

import html

from graphfuse.findings import LEGEND, NAV_LEGEND, NOMINAL, by_kind, cell_text, nav_cell_text, navigation_anchor

# ATE ratio to the estimator's nominal -> cell colour (no harm, some, a lot, broken)
RATIO_COLOURS = ((1.2, "#dff0d8"), (2.0, "#fcf3cf"), (5.0, "#fad7a0"), (float("inf"), "#f5b7b1"))
VERDICT_CLASS = {"overconfident": "over", "too cautious": "cautious"}
# success rate of a mission (goals truly reached / goals) -> cell colour
SUCCESS_COLOURS = ((0.95, "#dff0d8"), (0.75, "#fcf3cf"), (0.5, "#fad7a0"), (-1.0, "#f5b7b1"))


def _colour(ratio) -> str:
    return "" if ratio is None else next(c for limit, c in RATIO_COLOURS if ratio <= limit)


def _ev_links(st: dict) -> str:
    seen, links = set(), []
    for ev in st.get("evidence", []):
        if ev["anchor"] in seen:
            continue
        seen.add(ev["anchor"])
        links.append(f"<a href='#{html.escape(ev['anchor'])}'>{html.escape(ev['scenario'])} / "
                     f"{html.escape(ev['fault'])}</a>")
    return (" <span class='ev'>(" + ", ".join(links) + ")</span>") if links else ""


def findings_html(findings: dict, faults: list[str]) -> str:
    parts = ["<h2 id='findings'>Findings</h2>"]
    for heading, sts in by_kind(findings["statements"]):
        parts.append(f"<h4>{html.escape(heading)}</h4><ul class='findings'>")
        for st in sts:
            parts.append(f"<li class='{html.escape(st['kind'])}'>{html.escape(st['text'])}{_ev_links(st)}</li>")
        parts.append("</ul>")
    for scen, m in ((s, m) for s, m in findings["matrices"].items() if m):
        cases = [f for f in faults if any(f in cells for cells in m.values())]
        parts.append(f"<h3>{html.escape(scen)}: estimator × case</h3><table class='matrix'><tr><th>estimator</th>"
                     + "".join(f"<th><a href='#{html.escape(scen)}-{html.escape(f)}'>{html.escape(f)}</a></th>"
                               for f in cases) + "</tr>")
        for est, cells in m.items():
            row = [f"<td>{html.escape(est)}</td>"]
            for f in cases:
                c = cells.get(f)
                if c is None:
                    row.append("<td class='na'>n/a</td>")
                    continue
                cls = VERDICT_CLASS.get(c["verdict"], "")
                colour = "" if f == NOMINAL else _colour(c["ratio"])
                style = f" style='background:{colour}'" if colour else ""
                row.append(f"<td{style} class='{cls}' data-ate='{c['ate_m']}' data-ratio='{c['ratio']}'"
                           f" data-case='{html.escape(f)}' data-estimator='{html.escape(est)}'>"
                           f"{html.escape(cell_text(f, c))}</td>")
            parts.append("<tr>" + "".join(row) + "</tr>")
        parts.append("</table>")
    if any(findings["matrices"].values()):
        parts.append(f"<p class='note'>{html.escape(LEGEND)}</p>")
    parts += navigation_html(findings.get("navigation") or {}, faults)
    return "\n".join(parts)


def navigation_html(navigation: dict, faults: list[str]) -> list[str]:
    """Per mission the estimator x case matrix of success rates over the seeds, coloured, and the truth-driven run."""
    parts = []
    for scen, nav in navigation.items():
        cases = [f for f in faults if any(f in m for m in nav["cells"].values())]
        parts.append(f"<h3><a href='#{html.escape(navigation_anchor(scen))}'>{html.escape(scen)}</a>: success rate, "
                     f"estimator × case</h3><table class='matrix navigation'><tr><th>estimator</th>"
                     + "".join(f"<th>{html.escape(f)}</th>" for f in cases) + "</tr>")
        for est, m in nav["cells"].items():
            row = [f"<td>{html.escape(est)}</td>"]
            for f in cases:
                c = m.get(f)
                if c is None:
                    row.append("<td class='na'>n/a</td>")
                    continue
                rate = c["success_rate"]
                colour = "" if rate is None else next(col for limit, col in SUCCESS_COLOURS if rate >= limit)
                style = f" style='background:{colour}'" if colour else ""
                row.append(f"<td{style} data-success='{rate}' data-reached='{c['goals_reached']}' "
                           f"data-total='{c['goals_total']}' data-wrong='{c['believed_wrongly_runs']}' "
                           f"data-case='{html.escape(f)}' data-estimator='{html.escape(est)}' "
                           f"data-mission='{html.escape(scen)}'>{html.escape(nav_cell_text(c))}</td>")
            parts.append("<tr>" + "".join(row) + "</tr>")
        for est, why in nav["skipped"].items():
            parts.append(f"<tr><td>{html.escape(est)}</td>" + "".join(
                f"<td class='na' title='{html.escape(why)}'>skipped</td>" for _ in cases) + "</tr>")
        parts.append("</table>")
        if nav["truth"]:
            parts.append(f"<p class='note'>truth-driven (the upper bound): {html.escape(nav_cell_text(nav['truth']))}"
                         "</p>")
    if navigation:
        parts.append(f"<p class='note'>{html.escape(NAV_LEGEND)}</p>")
    return parts
