"""Running a plan: one run of a study at a time (`study_lock`), stale temporaries removed, bags made, then every job
that is not up to date (`run_plan`)."""
from __future__ import annotations

import contextlib
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from graphfuse.errors import GraphfuseError
from graphfuse.study.executors import DaskExecutor, LocalExecutor
from graphfuse.study.job import make_bag, run_job, truth_tum_path
from graphfuse.study.plan import TRUTH, Plan, is_done


@dataclass
class RunResult:
    plan: Plan
    ran: list[dict] = field(default_factory=list)
    skipped: int = 0
    failed: list[dict] = field(default_factory=list)
    wall_s: float = 0.0


@contextlib.contextmanager
def study_lock(results_dir: Path):
    """One run of a study at a time: a second one refuses (it would delete the first one's staging folders as
    stale). The lock is the OS's (flock): a killed run releases it."""
    import fcntl
    results_dir.mkdir(parents=True, exist_ok=True)
    path = results_dir / ".lock"
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            who = f.read().strip() or "another process"
            raise GraphfuseError(f"{results_dir}: another graphfuse run of this study is running ({who}); wait for it "
                                 f"to finish or stop it") from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()}")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def remove_stale_temporaries(results_dir: Path) -> list[Path]:
    """Temporary folders an earlier, killed run left (atomic_path's '.<name>.*.tmp')."""
    found = [p for p in results_dir.rglob(".*.tmp") if p.is_dir()] if results_dir.is_dir() else []
    for p in found:
        shutil.rmtree(p, ignore_errors=True)
    return found


def run_plan(plan: Plan, workers: int | None = None, scheduler: str | None = None, force: bool = False,
             progress=None) -> RunResult:
    """Run every job of `plan` that is not up to date; returns what ran. KeyboardInterrupt stops the workers and
    propagates (finished job folders stay; no partial one is left)."""
    t0 = time.perf_counter()
    res = RunResult(plan)
    remove_stale_temporaries(plan.results_dir)
    todo = [j for j in plan.jobs if force or not is_done(j)]
    res.skipped = len(plan.jobs) - len(todo)
    needed = {j.bag_path for j in todo if j.bag_path}
    bags = [b for b in plan.bags if b.bag_path in needed
            and not (Path(b.bag_path).exists() and truth_tum_path(b.bag_path).exists())]
    _prune_bags(plan)
    if not todo:
        res.wall_s = time.perf_counter() - t0
        return res
    total = len(bags) + len(todo)
    done = 0
    executor = DaskExecutor(scheduler) if scheduler else LocalExecutor(workers or plan.study.workers)
    try:
        for _ in executor.map_unordered(make_bag, bags):
            done += 1
            if progress:
                progress(done, total)
        # the missions' truth-driven runs first: the other mission jobs take their time and path ratios from them
        first = [j for j in todo if j.mission and j.estimator == TRUTH]
        for batch in (first, [j for j in todo if j not in first]):
            for r in executor.map_unordered(run_job, batch):
                done += 1
                res.ran.append(r)
                if r["status"] != "ok":
                    res.failed.append(r)
                if progress:
                    progress(done, total)
    except BaseException:
        executor.stop()
        remove_stale_temporaries(plan.results_dir)
        raise
    executor.close()
    res.wall_s = time.perf_counter() - t0
    return res


def _prune_bags(plan: Plan) -> None:
    """Cached bags no job of this study refers to any more (an old scenario version or code version)."""
    d = plan.results_dir / "bags"
    if not d.is_dir():
        return
    keep = {Path(p).name for b in plan.bags for p in (b.bag_path, truth_tum_path(b.bag_path))}
    for p in d.iterdir():
        if p.name not in keep and not p.name.startswith("."):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
