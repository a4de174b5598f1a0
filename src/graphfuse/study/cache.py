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


@contextlib.contextmanager
def single_threaded_blas():
    """One thread for OpenBLAS (numpy's and scipy's copies) while a job runs, and for numeric libraries loaded then.

    A study runs one job per core already; each job's BLAS calls are small (a dot product over a few thousand
    samples, 6x6 solves), where OpenBLAS's own threads only contend with the other workers for the same cores (the
    turn-lag correlation of one job: 2 s with them, 0.03 s without, on this 2-core machine). One thread also makes a
    job's numbers independent of the machine's core count and of how it runs (a Dask nanny starts its workers with
    OPENBLAS_NUM_THREADS=1): a long dot product split over threads sums in another order. Nested and concurrent
    uses (a Dask worker's threads) share one setting; the last one out restores what the process had, so a caller
    running jobs in its own process (a test, an in-process cluster) keeps its own BLAS threads outside them."""
    global _blas_users, _blas_saved
    with _lock:
        if _blas_users == 0:
            _blas_saved = ({v: os.environ.get(v) for v in THREAD_VARIABLES}, _set_blas_threads(1))
            for v in THREAD_VARIABLES:
                os.environ[v] = "1"
        _blas_users += 1
    try:
        yield
    finally:
        with _lock:
            _blas_users -= 1
            if _blas_users == 0 and _blas_saved is not None:
                env, threads = _blas_saved
                for v, old in env.items():
                    if old is None:
                        os.environ.pop(v, None)
                    else:
                        os.environ[v] = old
                for fn_set, n in threads:
                    fn_set(n)
                _blas_saved = None


_blas_users = 0
_blas_saved = None


def blas_threads() -> list[int]:
    """The thread count of every OpenBLAS loaded in this process."""
    return [get() for get, _ in _blas_functions()]


def _set_blas_threads(n: int) -> list:
    """Set every loaded OpenBLAS to `n` threads; returns (setter, previous count) pairs."""
    _ensure_loaded()
    out = []
    for get, set_ in _blas_functions():
        out.append((set_, get()))
        set_(n)
    return out


def _ensure_loaded() -> None:
    import numpy  # noqa: F401  (loads numpy's OpenBLAS)
    with contextlib.suppress(ImportError):
        import scipy.linalg  # noqa: F401  (loads scipy's)


_FUNCTIONS: dict[str, tuple] = {}


def _blas_functions() -> list[tuple]:
    """(get_num_threads, set_num_threads) of every OpenBLAS mapped into this process."""
    out = []
    for lib in _loaded_openblas():
        if lib not in _FUNCTIONS:
            pair = None
            with contextlib.suppress(OSError):
                h = ctypes.CDLL(lib)
                for suffix in ("64_", ""):
                    for prefix in ("scipy_openblas", "openblas"):
                        get = getattr(h, f"{prefix}_get_num_threads{suffix}", None)
                        set_ = getattr(h, f"{prefix}_set_num_threads{suffix}", None)
                        if get is not None and set_ is not None and pair is None:
                            get.restype, get.argtypes = ctypes.c_int, []
                            set_.restype, set_.argtypes = None, [ctypes.c_int]
                            pair = (get, set_)
            _FUNCTIONS[lib] = pair
        if _FUNCTIONS[lib] is not None:
            out.append(_FUNCTIONS[lib])
    return out


def _loaded_openblas() -> list[str]:
    """Paths of the OpenBLAS libraries mapped into this process (Linux: /proc/self/maps; elsewhere none)."""
    try:
        lines = Path("/proc/self/maps").read_text().splitlines()
    except OSError:
        return []
    paths = {line.split(None, 5)[-1] for line in lines if "openblas" in line.lower() and ".so" in line}
    return sorted(p for p in paths if p.startswith("/"))
