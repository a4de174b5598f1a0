"""The findings as HTML, the report's first section (summary.md's Markdown is graphfuse.findings): the statements
with links to their cases, then per scenario the estimator x case matrix coloured by ATE ratio and marked by consistency."""
from __future__ import annotations

import html

from graphfuse.findings import LEGEND, NOMINAL, by_kind, cell_text

# ATE ratio to the estimator's nominal -> cell colour (no harm, some, a lot, broken)
RATIO_COLOURS = ((1.2, "#dff0d8"), (2.0, "#fcf3cf"), (5.0, "#fad7a0"), (float("inf"), "#f5b7b1"))
VERDICT_CLASS = {"overconfident": "over", "too cautious": "cautious"}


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
    return "\n".join(parts)
