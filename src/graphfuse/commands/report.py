"""graphfuse report STUDY: results/<study>/report.html from a study's saved results (self-contained HTML)."""
from __future__ import annotations

import sys
from pathlib import Path

from graphfuse.errors import GraphfuseError


def add_parser(sub) -> None:
    p = sub.add_parser("report", help="write results/<study>/report.html from a study's saved results")
    p.add_argument("study", help="study name, study file, or results folder (results/<study>)")
    p.add_argument("--results", default="results", help="results root (default: results)")
    p.add_argument("-o", "--output", default=None, help="output file (default: results/<study>/report.html)")
    p.set_defaults(func=run)


def results_folder(arg: str, results_root: str) -> Path:
    p = Path(arg)
    if p.is_dir() and (p / "study.json").is_file():
        return p
    if p.suffix == ".toml" and p.is_file():
        from graphfuse.study import load_study
        return Path(results_root) / load_study(p).name
    cand = Path(results_root) / arg
    if (cand / "study.json").is_file():
        return cand
    raise GraphfuseError(f"no results for study '{arg}': {cand}/study.json is missing (run `graphfuse run {arg}` first)")


def run(args) -> int:
    from graphfuse import report, summary

    folder = results_folder(args.study, args.results)
    if not (folder / "summary.json").is_file():
        summary.write_summary(folder)
    out = report.write_report(folder, args.output)
    print(f"wrote {out}", file=sys.stderr)
    return 0
