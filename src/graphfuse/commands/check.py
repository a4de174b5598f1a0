"""graphfuse check BAG [--config ekf.yaml] [--json] [--strict]: the input-contract report, before fusing.

`graphfuse check --list` prints the rules instead: each with its codes, what it measures and its thresholds.
Exit status: 0 clean, 1 warnings (only with --strict), 2 errors (or a bag that cannot be read).
"""
from __future__ import annotations

import json
import textwrap

from graphfuse.atomic import atomic_write_text
from graphfuse.contracts import LIMITS, RULES, CheckLimits, CheckReport, Rule, check_recording
from graphfuse.contracts.checker import with_overrides
from graphfuse.errors import GraphfuseError
from graphfuse.io.bag import read_bag
from graphfuse.limits import PHYSICAL

_MARK = {"error": "ERROR", "warn": "WARN", "ok": "ok"}


def add_parser(sub) -> None:
    p = sub.add_parser("check", help="check a bag's input contracts (stamps, frames, covariances, TF, config)",
                       description=__doc__.splitlines()[0])
    p.add_argument("bag", nargs="?", help="bag to check (ROS 1 .bag or rosbag2 folder)")
    p.add_argument("--list", action="store_true",
                   help="list every rule, in order, with its codes and thresholds, and exit (no bag needed)")
    p.add_argument("--config", help="robot_localization parameter YAML: also check the sensor configs")
    p.add_argument("--json", action="store_true", help="print the report as JSON instead of tables")
    p.add_argument("--strict", action="store_true", help="exit 1 when there are warnings")
    p.add_argument("--timeout", type=float, metavar="S", help="report gaps between messages longer than S "
                   f"seconds (default {LIMITS.gap_timeout_s:g}: CheckLimits.gap_timeout_s)")
    p.add_argument("--max-speed", type=float, metavar="M/S", help="plausible wheel speed limit "
                   f"(default {LIMITS.max_wheel_speed:g}: CheckLimits.max_wheel_speed)")
    p.add_argument("--quiet", action="store_true", help="tables: only warnings and errors")
    p.add_argument("-o", "--output", metavar="REPORT.json", help="also write the JSON report to this file")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.list:
        print(format_rules(RULES, with_overrides(LIMITS, timeout_s=args.timeout, max_wheel_speed=args.max_speed)))
        return 0
    if args.bag is None:
        raise GraphfuseError("no bag to check: graphfuse check BAG, or graphfuse check --list for the rules")
    rl = None
    if args.config:
        from graphfuse.io.rl_params import load_rl_params
        rl = load_rl_params(args.config)
    rec = read_bag(args.bag)
    report = check_recording(rec, rl_params=rl, timeout_s=args.timeout, max_wheel_speed=args.max_speed)
    report.source = str(args.bag)
    doc = report.to_dict()
    if args.output:
        atomic_write_text(args.output, json.dumps(doc, indent=2) + "\n")
    if args.json:
        print(json.dumps(doc, indent=2))
    else:
        print(format_report(report, quiet=args.quiet))
    return report.exit_code(strict=args.strict)


def _num(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def format_report(report: CheckReport, quiet: bool = False, width: int = 110) -> str:
    """The report as two plain-text tables: topics, then findings (errors first)."""
    lines = [f"graphfuse check: {report.source}", ""]
    head = ("topic", "type", "count", "rate Hz", "jitter ms", "lag ms", "frame")
    rows = []
    for name, s in report.topics.items():
        if s.get("truth"):
            rows.append((name, s["type"].split("/")[-1], str(s["count"]), "", "", "", "(truth: evaluation only)"))
            continue
        frame = ",".join(s.get("frame_id") or [])
        if s.get("child_frame_id"):
            frame += " -> " + ",".join(s["child_frame_id"])
        rows.append((name, s["type"].split("/")[-1], str(s["count"]), _num(s.get("rate_hz"), ".1f"),
                     _num(s.get("jitter_ms"), ".2f"), _num(s.get("lag_ms_median"), ".1f"), frame))
    lines += _table(head, rows)
    lines.append("")
    shown = [f for f in report.findings if not (quiet and f.level == "ok")]
    w_topic = max((len(f.topic or "(bag)") for f in shown), default=5)
    w_code = max((len(f.code) for f in shown), default=4)
    indent = 5 + 2 + w_topic + 2 + w_code + 2
    for f in shown:
        wrapped = textwrap.wrap(f.message, max(40, width - indent)) or [""]
        lines.append(f"{_MARK[f.level]:<5}  {f.topic or '(bag)':<{w_topic}}  {f.code:<{w_code}}  {wrapped[0]}")
        lines += [" " * indent + w for w in wrapped[1:]]
    n_err, n_warn = len(report.errors), len(report.warnings)
    lines += ["", f"{n_err} error(s), {n_warn} warning(s), {len(report.findings) - n_err - n_warn} ok"]
    return "\n".join(lines)


def format_rules(rules: tuple[Rule, ...], limits: CheckLimits) -> str:
    """Every rule in the order it runs: name, scope, what it measures, its codes and its thresholds (value and
    unit from `limits`); then every threshold with the reason for its value."""
    described = {name: (value, unit, why) for name, value, unit, why in limits.described()}
    lines = [f"graphfuse check: {len(rules)} rules, in the order they run", ""]
    for i, r in enumerate(rules, 1):
        scope = ["per topic" + (f" ({', '.join(t.split('/')[-1] for t in r.types)})" if r.types else "")
                 if r.per_topic else "whole bag"]
        if r.needs_config:
            scope.append("with --config")
        lines.append(f"{i:2d}. {r.name}  [{', '.join(scope)}]")
        lines += [f"      {w}" for w in textwrap.wrap(r.measures, 100)]
        lines += textwrap.wrap(f"codes: {', '.join(r.codes)}", 106, initial_indent=" " * 6,
                               subsequent_indent=" " * 13)
        for name in r.limits:
            value, unit, _ = described[name]
            lines.append(f"      limit: {name} = {value:g} {unit}")
        for name, unit in r.physical:
            lines.append(f"      limit: PHYSICAL.{name} = {getattr(PHYSICAL, name):g} {unit} (graphfuse.limits, "
                         f"shared with the estimators)")
    lines += ["", "Thresholds (graphfuse.contracts.limits.CheckLimits):"]
    for name, (value, unit, why) in described.items():
        lines.append(f"  {name} = {value:g} {unit}")
        lines += [f"      {w}" for w in textwrap.wrap(why, 100)]
    return "\n".join(lines)


def _table(head, rows) -> list[str]:
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    fmt = "  ".join(f"{{:<{w}}}" if i in (0, 1, 6) else f"{{:>{w}}}" for i, w in enumerate(widths))
    out = [fmt.format(*head), "  ".join("-" * w for w in widths)]
    out += [fmt.format(*r) for r in rows]
    return out

