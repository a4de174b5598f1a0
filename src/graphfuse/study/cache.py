"""What a worker process keeps between jobs, so a study does no repeated work: each bag it reads (once, not once
per job), the contract checks of that bag (the input check once, the faulted check once per distinct faults and
robot_localization parameters), and the numeric-library threads (one, see `single_threaded_blas`).

The plan lists the jobs of one bag consecutively (scenario -> seed -> case -> estimator), so a worker runs the jobs
of one bag in a row: a cache of BAG_CACHE_SIZE bags is enough. A cached bag is keyed by its path and its files'
size, mtime and inode (a bag is written to a temporary folder and renamed into place, so a rewritten bag never
matches an old entry). Every job gets its own deep copy of the Recording: a job cannot change what the next one
reads. The caches are per process (a Dask worker's threads share them under a lock)."""
from __future__ import annotations

import contextlib
import ctypes
import os
import pickle
import threading
from collections import OrderedDict
from pathlib import Path

BAG_CACHE_SIZE = 2
# The environment variables that fix the thread count of numeric libraries loaded after this (and of any process
# this one starts); the already-loaded OpenBLAS copies (numpy's, scipy's) are set through their own API.
THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

_lock = threading.RLock()
_bags: OrderedDict[tuple, "CachedBag"] = OrderedDict()
_blas_done = False
stats = {"reads": 0, "hits": 0, "checks": 0, "check_hits": 0}     # this process's counts (tests read them)


class CachedBag:
    """One bag as read, and the check reports computed on it (keyed by what they depend on besides the bag)."""

    def __init__(self, recording):
        self.recording = recording
        self.checks: dict = {}

    def copy(self):
        """A Recording of the job's own: a deep copy of every array and of the metadata."""
        return self.recording.copy()

    def check(self, key: tuple, recording, rl_params=None):
        """check_recording(recording, rl_params), computed once per key. `key` must name everything `recording`
        depends on besides this bag (the faults injected), and rl_params is part of the key (pickled)."""
        from graphfuse.contracts import check_recording
        k = key + (pickle.dumps(rl_params, protocol=4),)
        with _lock:
            hit = self.checks.get(k)
            if hit is not None:
                stats["check_hits"] += 1
                return hit
        report = check_recording(recording, rl_params)
        with _lock:
            stats["checks"] += 1
            return self.checks.setdefault(k, report)


def bag_identity(path: str | Path) -> tuple:
    """The bag's path and, per file (a rosbag2 folder has several), its name, size, mtime and inode."""
    p = Path(path).resolve()
    files = sorted(f for f in p.rglob("*") if f.is_file()) if p.is_dir() else [p]
    out = [str(p)]
    for f in files:
        s = f.stat()
        out.append((str(f.relative_to(p)) if p.is_dir() else f.name, s.st_size, s.st_mtime_ns, s.st_ino))
    return tuple(out)


def cached_bag(path: str | Path) -> CachedBag:
    """The bag at `path`, read once per worker process (read_bag's errors propagate and nothing is cached)."""
    from graphfuse.io.bag import read_bag
    key = bag_identity(path)
    with _lock:
        hit = _bags.get(key)
        if hit is not None:
            _bags.move_to_end(key)
            stats["hits"] += 1
            return hit
        entry = CachedBag(read_bag(path))        # under the lock: a second thread wanting it waits, never rereads
        stats["reads"] += 1
        _bags[key] = entry
        while len(_bags) > BAG_CACHE_SIZE:
            _bags.popitem(last=False)
        return entry


def clear() -> None:
    with _lock:
        _bags.clear()
        for k in stats:
            stats[k] = 0


def single_threaded_blas() -> None:
    """One thread for OpenBLAS (numpy's and scipy's copies) in this process, and for numeric libraries loaded later.

    A study runs one job per core already; each job's BLAS calls are small (a dot product over a few thousand
    samples, 6x6 solves), where OpenBLAS's own threads only contend with the other workers for the same cores (the
    turn-lag correlation of one job: 2 s with them, 0.03 s without, on this 2-core machine). One thread also makes a
    job's numbers independent of the machine's core count and of how it runs (a Dask nanny starts its workers with
    OPENBLAS_NUM_THREADS=1 too). Idempotent; cheap after the first call."""
    global _blas_done
    if _blas_done:
        return
    with _lock:
        if _blas_done:
            return
        for v in THREAD_VARIABLES:
            os.environ[v] = "1"
        import numpy  # noqa: F401  (loads numpy's OpenBLAS)
        with contextlib.suppress(ImportError):
            import scipy.linalg  # noqa: F401  (loads scipy's)
        for lib in _loaded_openblas():
            with contextlib.suppress(OSError):
                handle = ctypes.CDLL(lib)
                for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                             "openblas_set_num_threads64_", "openblas_set_num_threads"):
                    fn = getattr(handle, name, None)
                    if fn is not None:
                        fn.argtypes = [ctypes.c_int]
                        fn.restype = None
                        fn(1)
                        break
        _blas_done = True


def _loaded_openblas() -> list[str]:
    """Paths of the OpenBLAS libraries mapped into this process (Linux: /proc/self/maps; elsewhere none)."""
    try:
        lines = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return []
    paths = {line.split(None, 5)[-1] for line in lines if "openblas" in line.lower() and ".so" in line}
    return sorted(p for p in paths if p.startswith("/"))
