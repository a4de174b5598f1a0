"""graphfuse run [STUDY]: run a study (simulate -> check -> faults -> estimate -> evaluate), then write its summary
and report. With no STUDY, the default study (scenarios/study_default.toml)."""
from __future__ import annotations

import sys
from pathlib import Path

from graphfuse.errors import GraphfuseError
from graphfuse.progress import Progress


def add_parser(sub) -> None:
    from graphfuse.study import toml_names
    p = sub.add_parser("run", help="run a study: scenarios x faults x estimators, then its summary and report")
    p.add_argument("study", nargs="?", default=None,
                   help="study file or name (" + ", ".join(toml_names("study")) + "); default: the default study")
    p.add_argument("--results", default="results", help="results root (default: results); output in RESULTS/<study>/")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: the study's, 2)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the jobs on a Dask distributed scheduler, e.g. tcp://host:8786 (shared file system)")
    p.add_argument("--force", action="store_true", help="rerun every job, even the up-to-date ones")
    p.add_argument("--no-report", action="store_true", help="write the summary but not report.html")
    p.set_defaults(func=run)


def resolve_study(arg: str | None) -> Path:
    from graphfuse.study import find_default_study, named_toml
    return find_default_study() if arg is None else named_toml(arg, "study")


def run(args) -> int:
    from graphfuse import study

    if args.workers is not None and args.workers < 1:
        raise GraphfuseError(f"--workers: expected an integer >= 1, found {args.workers}")
    st = study.load_study(resolve_study(args.study))
    plan = study.plan_study(st, args.results)
    with study.study_lock(plan.results_dir):
        return _run_locked(args, st, plan)


def _run_locked(args, st, plan) -> int:
    from graphfuse import report, study, summary

    for note in plan.notes:
        print(f"note: {note}", file=sys.stderr)
    study.write_plan(plan)
    where = f"on {args.scheduler}" if args.scheduler else f"on {args.workers or st.workers} local workers"
    bar = Progress(f"study {st.name}: {len(plan.jobs)} jobs {where}", max(len(plan.jobs), 1))
    res = study.run_plan(plan, workers=args.workers, scheduler=args.scheduler, force=args.force, progress=bar)
    bar.close(f"({len(res.ran)} ran, {res.skipped} up to date, {len(res.failed)} failed)")
    for f in res.failed:
        print(f"failed: {f['label']}: {f['error']}", file=sys.stderr)
    summary.write_summary(plan.results_dir)
    print(f"wrote {plan.results_dir / 'summary.md'} and summary.json", file=sys.stderr)
    if not args.no_report:
        rbar = Progress(f"report {st.name}", 1)
        out = report.write_report(plan.results_dir, progress=rbar, workers=args.workers or st.workers)
        rbar.close()
        print(f"wrote {out} ({_mb(out.stat().st_size)})", file=sys.stderr)
    print(f"{plan.results_dir}: {_sizes(plan.results_dir)}", file=sys.stderr)
    return 1 if res.failed else 0


def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def _sizes(folder: Path) -> str:
    """What the study folder holds on disk: in all, the cached bags, the job folders, the report."""
    files = [f for f in folder.rglob("*") if f.is_file()]
    total = sum(f.stat().st_size for f in files)
    bags = sum(f.stat().st_size for f in files if f.relative_to(folder).parts[0] == "bags")
    report = sum(f.stat().st_size for f in files if f.name == "report.html" and f.parent == folder)
    return (f"{_mb(total)} in all: bags {_mb(bags)}, jobs {_mb(total - bags - report)}, report {_mb(report)}")
