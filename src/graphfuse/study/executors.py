"""Executors: a local process pool (spawned workers, quiet on Ctrl-C, stopped by SIGTERM, killed with their
parent) or a Dask distributed cluster. Both map a picklable function over items, yielding results unordered."""
from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import signal
import threading

from graphfuse.errors import GraphfuseError
from graphfuse.study.plan import Job, _sha


def _worker_init() -> None:
    # Ctrl-C reaches the whole process group: only the parent handles it, and it stops the workers with
    # SIGTERM, which unwinds the running job (atomic_path removes its temporary folder).
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def _term(signum, frame):
        # SystemExit unwinds the running job, but the pool's worker loop catches it and waits for the next job,
        # which never comes when the parent was killed: a backstop ends the process once the job has unwound.
        threading.Timer(10.0, os._exit, args=(143,)).start()
        raise SystemExit(143)
    signal.signal(signal.SIGTERM, _term)
    _die_with_parent()


def _die_with_parent() -> None:
    """A worker whose parent is killed outright (kill -9 gives it no chance to stop them) gets SIGTERM from the
    kernel (Linux prctl PR_SET_PDEATHSIG), so no orphan goes on writing into the results folder."""
    import ctypes
    parent = os.getppid()
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)              # PR_SET_PDEATHSIG = 1
    if os.getppid() != parent:                               # the parent died before prctl took effect
        raise SystemExit(143)


class LocalExecutor:
    def __init__(self, workers: int):
        self.pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                           initializer=_worker_init)

    def map_unordered(self, fn, items):
        futures = [self.pool.submit(fn, it) for it in items]
        for f in cf.as_completed(futures):
            yield f.result()

    def stop(self) -> None:
        procs = list((getattr(self.pool, "_processes", None) or {}).values())   # the workers this pool started
        self.pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            with contextlib.suppress(ProcessLookupError, OSError, ValueError):
                os.kill(p.pid, signal.SIGTERM)
        for p in procs:
            with contextlib.suppress(Exception):
                p.join(timeout=60)

    def close(self) -> None:
        self.pool.shutdown(wait=True)


class DaskExecutor:
    def __init__(self, address: str):
        try:
            from distributed import Client
        except ImportError as e:
            raise GraphfuseError(f"--scheduler needs dask.distributed (pip install 'dask[distributed]'): {e}") from None
        try:
            self.client = Client(address, timeout="20s")
        except Exception as e:
            raise GraphfuseError(f"cannot connect to the Dask scheduler at {address}: {e}") from None
        self.futures = []

    def map_unordered(self, fn, items):
        from distributed import as_completed
        items = list(items)
        if not items:
            return
        # key per job: a resubmitted identical job is the same task; two jobs with the same inputs but their own
        # folders (two cases that inject the same faults) are two tasks. The scheduler starts equal-priority tasks in
        # submission order: the plan's, a bag's jobs together, as on the local pool.
        self.futures = self.client.map(fn, items, key=[f"graphfuse-{fn.__name__}-{_item_key(i)}" for i in items])
        for f in as_completed(self.futures):
            yield f.result()

    def stop(self) -> None:
        with contextlib.suppress(Exception):
            self.client.cancel(self.futures)
        self.close()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.close()


def _item_key(item) -> str:
    if isinstance(item, Job):
        return item.key + "-" + _sha(item.out_dir.encode())[:8]
    return _sha(item.bag_path.encode())[:16]
