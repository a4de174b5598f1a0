"""Outputs are written to a temporary path beside the target and renamed into place: an interrupted run
leaves the previous result intact and never a half-written file."""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())        # mkstemp's 0600 is not what a results file should be
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode())


@contextlib.contextmanager
def atomic_path(target: Path):
    """Yield a not-yet-existing path with the same name as `target` inside a temporary folder beside it;
    on success the result (file or directory) replaces `target`, on failure it is removed."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmpdir = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    try:
        staged = tmpdir / target.name
        yield staged
        if staged.is_dir():
            os.chmod(staged, 0o777 & ~_umask())
        if not staged.exists():
            raise FileNotFoundError(f"nothing was written to {staged}")
        if target.is_dir() and not target.is_symlink():
            old = tmpdir / (target.name + ".old")
            os.replace(target, old)
            os.replace(staged, target)
        else:
            os.replace(staged, target)
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)


@contextlib.contextmanager
def atomic_set(*targets: Path):
    """Stage several outputs (files or folders) that belong together, e.g. an estimate bag and its log; on
    success all are renamed into place with SIGINT/SIGTERM/SIGHUP held back, so an interrupt leaves either the
    old set or the new one, never a new bag beside an old log."""
    import signal
    targets = [Path(t) for t in targets]
    with contextlib.ExitStack() as stack:
        tmpdirs = []
        for t in targets:
            t.parent.mkdir(parents=True, exist_ok=True)
            d = Path(tempfile.mkdtemp(prefix=f".{t.name}.", suffix=".tmp", dir=t.parent))
            stack.callback(shutil.rmtree, d, ignore_errors=True)
            tmpdirs.append(d)
        staged = [d / t.name for d, t in zip(tmpdirs, targets)]
        yield staged
        for s in staged:
            if not s.exists():
                raise FileNotFoundError(f"nothing was written to {s}")
        held = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
        old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
        try:
            for s, t, d in zip(staged, targets, tmpdirs):
                if s.is_dir():
                    os.chmod(s, 0o777 & ~_umask())
                if t.is_dir() and not t.is_symlink():
                    os.replace(t, d / (t.name + ".old"))
                os.replace(s, t)
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def is_rosbag2(path: Path) -> bool:
    """A rosbag2 folder (what graphfuse writes for a bag)."""
    return path.is_dir() and (path / "metadata.yaml").is_file()


def _is_estimate_log(path: Path) -> bool:
    """An .npz an earlier graphfuse estimate wrote (an EstimateLog holds a 'header' entry), not a user's file."""
    if not (path.is_file() and path.suffix == ".npz"):
        return False
    import zipfile
    try:
        with zipfile.ZipFile(path) as z:
            return {"header.npy", "states.t.npy"} <= set(z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def guard_outputs(targets, inputs=(), force: bool = False, previous=is_rosbag2) -> None:
    """Outputs never destroy: no target is an input (or inside or around one), none is a symlink, a FIFO or a
    device, and an existing target is replaced only when `previous(target)` says it is an earlier output of the
    same kind, or with `force`. Raises GraphfuseError naming the path."""
    from graphfuse.errors import GraphfuseError
    srcs = [Path(i).resolve() for i in inputs]
    for target in map(Path, targets):
        if target.is_symlink():
            raise GraphfuseError(f"{target}: is a symbolic link; graphfuse does not write through links")
        if target.exists() and not (target.is_dir() or target.is_file()):
            raise GraphfuseError(f"{target}: is not a regular file or folder (a FIFO or device?); not written")
        r = target.resolve()
        for src in srcs:
            if r == src or src in r.parents or r in src.parents:
                raise GraphfuseError(f"{target}: is an input ({src}) or contains it: choose another output")
        if target.exists() and not force and not previous(target) and not _is_estimate_log(target):
            raise GraphfuseError(f"{target}: exists and is not an earlier output of this command; not replaced (use "
                                 f"--force to replace it)")
