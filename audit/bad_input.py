#!/usr/bin/env python3
"""Audit how graphfuse handles bad input: corrupt bags, bad messages, mutated configs and scenarios, odd output
paths. Every try runs the real command line (`python -m graphfuse ...`), one process at a time, and is classified:

- traceback:          stderr holds "Traceback" (or the process died of a signal);
- silent wrong:       exit 0, but the written estimate is empty, non-finite or absurd (> 1e4 m), or a simulated
                      bag holds non-finite / absurd values, and the output mentions no warning or error;
- lost/half-written:  a file or folder that existed before is gone or changed (when the command refused, or when
                      it was not a replaceable earlier output), a failed command left something behind (a new
                      output, a staging folder), or an estimate folder exists without its .npz;
- ok:                 anything else (a one-line error with exit != 0, or a run with its diagnostics).

A try can count in more than one column. Observations that are not failures by these rules (a hang, a check that
noticed nothing, an estimate that ends far from the truth without a word, non-finite states that were at least
warned about, an exit != 0 without an error line) are listed separately.

    .venv/bin/python audit/bad_input.py --out /tmp/audit [--areas abcdef] [--budget 1440]

Writes OUT/audit.md (the table, the failing tries with the command to reproduce each, the observations),
OUT/tries.json (every try) and, for every failing try, its inputs rebuilt under OUT/cases/<variant>/ so the printed
command reproduces it. Deterministic: every variant's randomness comes from numpy.random.default_rng seeded with
(SEED, crc32(variant id)).
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import re
import resource
import shlex
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import time
import tomllib
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
SEED = 20240611
SCENARIO = ROOT / "scenarios" / "straight_turn_straight.toml"
EKF_YAML = ROOT / "baselines" / "ekf" / "configs" / "sim_rover.yaml"
AMCL_YAML = ROOT / "baselines" / "amcl" / "configs" / "sim_rover.yaml"
TEST2 = ROOT.parent / "shared" / "data" / "robot_localization" / "test2.bag"
TEST2_YAML = ROOT.parent / "shared" / "data" / "robot_localization" / "test_ekf_localization_node_bag2.yaml"
TRIM_S = 20                      # seconds of the scenario kept for the bag-based areas
ABSURD_M = 1e4
MEM_LIMIT = 4 << 30              # address-space limit of every child (a runaway allocation is a MemoryError)
TIMEOUT = {"estimate": 120.0, "simulate": 90.0}
DEFAULT_TIMEOUT = 60.0
AREAS = {
    "a": "a. corrupt / truncated / empty bags",
    "b": "b. bad messages",
    "c": "c. robot_localization / nav2 AMCL YAML",
    "d": "d. smoother TOML",
    "e": "e. scenario TOML (simulate)",
    "f": "f. output paths (-o)",
}


# ================================================================================================ model
@dataclass
class Cmd:
    label: str                       # e.g. "estimate ekf"
    args: list[str]                  # graphfuse arguments; "{d}" = the variant's folder, "{in}" = shared inputs
    out: str | None = None           # the output bag path it is asked to write (estimate/fault/simulate)
    allow: list[str] = field(default_factory=list)   # pre-existing paths it may replace when it succeeds
    truth: bool = False              # the input is the simulated clean drive: compare the end point to the truth
    check_baseline: bool = False     # a corrupted copy of the clean bag: compare check's findings to the clean run
    protect: list[str] = field(default_factory=list)  # more paths that must never change (besides the input)
    expect_ok: bool = False          # a legal request: refusing it is an observation
    cwd: str | None = None           # working directory template (default: the repository)

    @property
    def kind(self) -> str:
        return self.args[0]

    @property
    def inputs(self) -> list[str]:
        """The input path templates of the command (never to be changed): the bag or the scenario."""
        pos = 2 if self.kind == "estimate" else 1
        return ([self.args[pos]] if len(self.args) > pos and self.args[pos] else []) + self.protect


@dataclass
class Variant:
    vid: str
    area: str
    desc: str
    build: Callable[[Path, np.random.Generator], None]
    cmds: list[Cmd]

    def __post_init__(self):                     # the id is a folder name and part of a shell command
        self.vid = re.sub(r"[^A-Za-z0-9._=+-]", "_", self.vid).strip("_")


@dataclass
class Ctx:
    inputs: Path                     # shared inputs (persistent, under --out)
    rec: object                      # the clean trimmed Recording
    clean_bytes: bytes               # the clean bag's .mcap bytes
    clean_mcap_name: str
    clean_meta: bytes
    truth_end: tuple                 # ground truth (stamps ns, positions) of the trimmed drive
    check_base: set = field(default_factory=set)
    end_err_base: dict = field(default_factory=dict)


def rng_for(vid: str) -> np.random.Generator:
    return np.random.default_rng([SEED, zlib.crc32(vid.encode())])


# ================================================================================================ helpers
def _fmt(args: list[str], d: Path, inputs: Path) -> list[str]:
    return [a.replace("{d}", str(d)).replace("{in}", str(inputs)) for a in args]


def _hash(p: Path, cache: dict) -> str:
    st = os.lstat(p)
    key = (str(p), st.st_size, st.st_mtime_ns, st.st_ino)
    if key not in cache:
        h = hashlib.sha1()
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        cache[key] = h.hexdigest()
    return cache[key]


def snapshot(roots: dict[str, Path], cache: dict) -> dict[str, tuple]:
    """Every entry under the roots (not following links): kind and content hash (files), target (links)."""
    out = {}
    for label, root in roots.items():
        if not os.path.lexists(root):
            continue
        for dirpath, dirnames, filenames in os.walk(root):
            for name in dirnames + filenames:
                p = Path(dirpath) / name
                rel = f"{label}/{p.relative_to(root)}"
                try:
                    st = os.lstat(p)
                except FileNotFoundError:
                    continue
                if stat.S_ISLNK(st.st_mode):
                    out[rel] = ("link", os.readlink(p))
                elif stat.S_ISDIR(st.st_mode):
                    out[rel] = ("dir",)
                elif stat.S_ISREG(st.st_mode):
                    out[rel] = ("file", st.st_size, _hash(p, cache))
                else:
                    out[rel] = ("special", stat.S_IFMT(st.st_mode))
    return out


def bag_written(p: Path) -> bool:
    """An output bag is there: a rosbag2 folder with its metadata.yaml, or one non-empty MCAP file."""
    return (p.is_dir() and (p / "metadata.yaml").is_file()) or (p.is_file() and p.stat().st_size > 0)


def _under(key: str, prefixes: list[str]) -> bool:
    return any(key == p or key.startswith(p + "/") for p in prefixes)


def _limits():
    resource.setrlimit(resource.RLIMIT_AS, (MEM_LIMIT, MEM_LIMIT))
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))


def run_cli(argv: list[str], timeout: float, cwd: Path | None = None) -> tuple[int | None, str, str, float]:
    t0 = time.monotonic()
    p = subprocess.Popen([sys.executable, "-m", "graphfuse", *argv], cwd=cwd or ROOT, stdin=subprocess.DEVNULL,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, errors="replace",
                         preexec_fn=_limits, start_new_session=True)
    try:
        out, err = p.communicate(timeout=timeout)
        rc = p.returncode
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)        # our own child's process group only
        out, err = p.communicate()
        rc = None
    return rc, out, err, time.monotonic() - t0


def traceback_summary(err: str) -> str:
    """'ExcType: message (at file:line in func)' from a traceback on stderr."""
    lines = err.splitlines()
    start = max(i for i, l in enumerate(lines) if "Traceback" in l)
    frames = [(m.group(1), m.group(2), m.group(3)) for l in lines[start:]
              if (m := re.match(r'\s*File "([^"]+)", line (\d+), in (\S+)', l))]
    exc = next((l.strip() for l in reversed(lines[start:]) if l.strip() and not l.startswith(" ")), "?")
    ours = [f for f in frames if "/work/main/" in f[0] or "graphfuse" in f[0] or "baselines" in f[0]]
    where = ours[-1] if ours else (frames[-1] if frames else None)
    loc = f" (at {os.path.relpath(where[0], ROOT) if where[0].startswith(str(ROOT)) else where[0]}:{where[1]} in " \
          f"{where[2]})" if where else ""
    return (exc[:300] + loc)


def mentions_problem(out: str, err: str) -> bool:
    m = re.search(r"(\d+) warnings?, (\d+) errors?", out)
    if m and (int(m.group(1)) or int(m.group(2))):
        return True
    return bool(re.search(r"\b(warning|warn|error)\b", err, re.I))


def _bad_states(table) -> str:
    if table is None:
        return ""
    if len(table) == 0:
        return "no states"
    pose = np.asarray(table.pose, float)
    cov = np.asarray(table.pose_cov, float)
    if not np.isfinite(pose).all():
        k = int(np.argmax(~np.isfinite(pose).all(axis=1)))
        return f"non-finite pose in {int((~np.isfinite(pose).all(axis=1)).sum())} of {len(pose)} states " \
               f"(first #{k}: {pose[k].round(3).tolist()})"
    big = float(np.abs(pose[:, :3]).max())
    if big > ABSURD_M:
        return f"absurd position {big:.3g} m"
    if not np.isfinite(cov).all():
        return f"non-finite pose covariance in {int((~np.isfinite(cov).all(axis=(1, 2))).sum())} of {len(cov)} states"
    return ""


def inspect_estimate(npz: Path, truth_end) -> tuple[str, float | None]:
    """('' or what is wrong with the written log, end-point error against the truth or None)."""
    from graphfuse.estimate_log import EstimateLog
    log = EstimateLog.load(npz)
    bad = _bad_states(log.states)
    if not bad and log.smoothed is not None and len(log.smoothed):
        bad = _bad_states(log.smoothed)
        bad = f"smoothed: {bad}" if bad else ""
    err = None
    if not bad and truth_end is not None and len(log.states):
        final = log.smoothed if log.smoothed is not None and len(log.smoothed) else log.states
        t_last = int(final.t[-1])
        stamps, pos = truth_end                       # the truth at the estimate's last time, when it has one
        if stamps[0] - 10**9 <= t_last <= stamps[-1] + 10**9:
            k = int(np.clip(np.searchsorted(stamps, t_last), 0, len(stamps) - 1))
            err = float(np.hypot(*(np.asarray(final.pose[-1, :2]) - pos[k, :2])))
    return bad, err


def inspect_simulated(bag: Path) -> str:
    from graphfuse.io.bag import read_bag
    rec = read_bag(bag)
    if not any(len(t) for t in rec.topics.values()):
        return "the simulated bag holds no messages"
    for name, t in rec.topics.items():
        if name in ("/scan", "/map"):
            continue
        for col, arr in t.data.items():
            if arr.dtype.kind == "f" and arr.size and not np.isfinite(arr).all():
                return f"{name} {col}: non-finite values in {int((~np.isfinite(arr.reshape(len(arr), -1)).all(axis=1)).sum())} messages"
        if name == "/ground_truth/odom" and len(t) and float(np.abs(t["position"]).max()) > ABSURD_M:
            return f"{name}: absurd position {float(np.abs(t['position']).max()):.3g} m"
    return ""


def check_findings(out: str) -> set:
    return {(m.group(1), m.group(2), m.group(3)) for line in out.splitlines()
            if (m := re.match(r"^(WARN|ERROR)\s+(\S+)\s+(\S+)", line))}


# ================================================================================================ one try
def run_variant(v: Variant, ctx: Ctx, work: Path, cache: dict) -> list[dict]:
    d = work / v.vid
    d.mkdir(parents=True)
    results = []
    try:
        v.build(d, rng_for(v.vid))
    except Exception as e:                       # a variant the audit could not build is reported, not run
        return [{"variant": v.vid, "area": v.area, "desc": v.desc, "label": "(build)", "setup_error":
                 f"{type(e).__name__}: {e}"}]
    for c in v.cmds:
        argv = _fmt(c.args, d, ctx.inputs)
        roots = {"{d}": d, "{in}": ctx.inputs}
        before = snapshot(roots, cache)
        cwd = Path(_fmt([c.cwd], d, ctx.inputs)[0]) if c.cwd else None
        rc, out, err, secs = run_cli(argv, TIMEOUT.get(c.kind, DEFAULT_TIMEOUT), cwd)
        after = snapshot(roots, cache)
        r = {"variant": v.vid, "area": v.area, "desc": v.desc, "label": c.label, "argv": argv, "cwd": str(cwd or ROOT),
             "rc": rc,
             "seconds": round(secs, 2), "stdout_tail": out[-1500:], "stderr_tail": err[-2500:], "problems": {},
             "observations": []}
        results.append(r)
        P, O = r["problems"], r["observations"]

        def rel(path_template: str) -> str:     # a template path -> snapshot key ("{d}/x", "{in}/y")
            return os.path.normpath(path_template) if path_template else path_template

        outs: list[str] = []
        if c.out:
            o = rel(c.out)
            outs = [rel(o)]
            if c.kind == "estimate":
                p = Path(o)
                outs.append(str(p.with_suffix(".npz") if p.suffix else p.parent / (p.name + ".npz")))
        # --- traceback / crash
        if "Traceback" in err or "Traceback" in out:
            P["traceback"] = traceback_summary(err if "Traceback" in err else out)
        elif rc is not None and rc < 0:
            P["traceback"] = f"killed by signal {signal.Signals(-rc).name} (no traceback)"
        if rc is None:
            O.append(("timeout", f"no answer in {TIMEOUT.get(c.kind, DEFAULT_TIMEOUT):.0f} s (killed)"))
        # --- lost / half-written
        gone = [k for k in before if k not in after]
        new = [k for k in after if k not in before]
        changed = [k for k in before if k in after and before[k] != after[k]]
        protected = ["{in}"] + [rel(x) for x in c.inputs]
        allowed = (outs + [rel(a) for a in c.allow]) if rc == 0 else []
        lost = [k for k in gone + changed if not _under(k, allowed) or _under(k, protected)]
        if rc is None:                            # killed: leftovers of the kill are not the command's fault
            new = []
        stray = [k for k in new if not _under(k, outs if rc == 0 else []) or _under(k, protected)]
        if rc == 0:                               # parent folders created for an output are fine
            stray = [k for k in stray if not (after[k] == ("dir",) and any(o.startswith(k + "/") for o in outs))]
        msgs = []
        if lost:
            what = "gone" if lost[0] in gone else "changed"
            msgs.append(f"{len(lost)} pre-existing entr{'y' if len(lost) == 1 else 'ies'} gone or changed, e.g. "
                        f"{lost[0]} ({what})" + (" (an input or a file to keep)" if _under(lost[0], protected) else "")
                        + (f", while the command refused (exit {rc})" if rc else ", and the command succeeded"))
        into_input = [k for k in new if _under(k, protected)]
        if into_input:
            msgs.append(f"the input was written into: {len(into_input)} new entries, e.g. {into_input[0]}")
            stray = [k for k in stray if k not in into_input]
        if stray and c.kind == "estimate" and rc not in (0, None) and c.out and all(_under(k, outs) for k in stray):
            bag_p, npz_p = (Path(_fmt([x], d, ctx.inputs)[0]) for x in outs)
            try:
                from graphfuse.estimate_log import EstimateLog
                complete = bag_written(bag_p) and len(EstimateLog.load(npz_p).states) > 0
            except Exception:
                complete = False
            if complete:                          # a deliberate 'written, but exit 3' (both halves are there)
                O.append(("exit != 0 with a complete estimate written",
                          f"exit {rc}: {(err.strip().splitlines() or [''])[-1][:250]}"))
                stray = []
        if stray:
            top = sorted({k.split('/')[0] + '/' + k.split('/')[1] if k.count('/') else k for k in stray})
            msgs.append(f"{'a failed command (exit %s) left' % rc if rc else 'left'} {len(stray)} new "
                        f"entr{'y' if len(stray) == 1 else 'ies'}: {', '.join(top[:3])}")
        if c.kind == "estimate" and c.out:
            bag_p, npz_p = (Path(_fmt([x], d, ctx.inputs)[0]) for x in outs)
            has_bag = bag_written(bag_p) and not (bag_p == npz_p)
            if rc == 0 and not (has_bag and npz_p.is_file()):
                msgs.append(f"exit 0 but {'the bag' if not has_bag else 'the .npz'} is missing "
                            f"({bag_p if not has_bag else npz_p})")
            elif has_bag and not npz_p.exists() and any(_under(k, [outs[0]]) for k in new + changed):
                msgs.append(f"an output bag without its .npz: {bag_p}")
        if c.kind in ("fault", "simulate") and c.out and rc == 0:
            bag_p = Path(_fmt([c.out], d, ctx.inputs)[0])
            if not bag_written(bag_p):
                msgs.append(f"exit 0 but no bag at {bag_p}")
        if msgs:
            P["lost/half-written"] = "; ".join(msgs)
        # --- silent wrong
        if rc == 0 and c.kind == "estimate" and c.out and "lost/half-written" not in P:
            npz_p = Path(_fmt([outs[1]], d, ctx.inputs)[0])
            try:
                bad, end_err = inspect_estimate(npz_p, ctx.truth_end if c.truth else None)
            except Exception as e:
                bad, end_err = f"the written .npz does not load ({type(e).__name__}: {e})", None
            r["end_error_m"] = None if end_err is None else round(end_err, 3)
            warned = mentions_problem(out, err)
            if bad and not warned:
                P["silent wrong"] = bad
            elif bad:
                O.append(("bad states, warned", bad))
            est = c.args[1]
            base = ctx.end_err_base.get(est)
            if end_err is not None and base is not None and end_err > base + 1.0 and not warned:
                O.append(("far from truth, no word", f"ends {end_err:.2f} m from the truth (clean run: {base:.2f} m)"
                                                     f" with 0 warnings and 0 errors"))
        if rc == 0 and c.kind == "simulate" and c.out and "lost/half-written" not in P:
            try:
                bad = inspect_simulated(Path(_fmt([c.out], d, ctx.inputs)[0]))
            except Exception as e:
                bad = f"the simulated bag does not read back ({type(e).__name__}: {str(e)[:200]})"
            if bad and not mentions_problem(out, err):
                P["silent wrong"] = bad
            elif bad:
                O.append(("bad output, warned", bad))
        # --- other observations
        if c.kind == "check" and c.check_baseline and rc == 0 and "traceback" not in P:
            if check_findings(out) == ctx.check_base:
                O.append(("check noticed nothing", "exit 0 with the same WARN/ERROR findings as the clean bag"))
        if rc not in (None, 0) and "traceback" not in P and not (c.kind == "check" and rc in (1, 2)
                                                                 and "error(s)" in out):
            last = next((l for l in reversed(err.splitlines()) if l.strip()), "")
            if not re.match(r"^graphfuse \S+: (error|stopped|interrupted)", last) and "usage:" not in err:
                O.append(("exit != 0 without an error line", f"exit {rc}; last stderr line: {last[:200]!r}"))
            elif re.match(r"^graphfuse \S+: error:\s*$", last):
                O.append(("empty error message", f"exit {rc}; {last!r}"))
        if c.expect_ok and rc != 0 and not P:
            O.append(("a legal request refused", f"exit {rc}: {(err.strip().splitlines() or [''])[-1][:250]}"))
        r["status"] = "ok" if not P else ", ".join(P)
    return results


# ================================================================================================ TOML writer
def _tkey(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def _tval(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        s = repr(v)
        return s if any(ch in s for ch in ".en") else s + ".0"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_tval(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_tkey(k)} = {_tval(x)}" for k, x in v.items()) + "}"
    if v is None:
        return '""'
    raise TypeError(type(v))


def dump_toml(doc: dict, prefix: str = "") -> str:
    lines, tables = [], []
    for k, v in doc.items():
        if isinstance(v, dict) and v:
            tables.append((k, v, False))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables.append((k, v, True))
        else:
            lines.append(f"{_tkey(k)} = {_tval(v)}")
    text = "\n".join(lines) + ("\n" if lines else "")
    for k, v, many in tables:
        name = f"{prefix}.{_tkey(k)}" if prefix else _tkey(k)
        if many:
            for item in v:
                text += f"\n[[{name}]]\n" + dump_toml(item, name)
        else:
            text += f"\n[{name}]\n" + dump_toml(v, name)
    return text


# ================================================================================================ area a
def area_a(ctx: Ctx) -> list[Variant]:
    vs: list[Variant] = []
    data, name, meta = ctx.clean_bytes, ctx.clean_mcap_name, ctx.clean_meta
    B = "{d}/bag.mcap"

    def cmds(bag=B, ekf_cfg=None, truth=True):
        cfg = ["--config", str(ekf_cfg)] if ekf_cfg else []
        return [Cmd("info", ["info", bag]),
                Cmd("check", ["check", bag]),
                Cmd("estimate ekf", ["estimate", "ekf", bag, *cfg, "-o", "{d}/ekf.mcap"], out="{d}/ekf.mcap",
                    truth=truth),
                Cmd("fault", ["fault", bag, "-o", "{d}/fault.mcap", "--time-offset", "imu=+0.100"],
                    out="{d}/fault.mcap")]

    def bag_with(blob: bytes | None = None, meta_blob: bytes | None = meta, mcap_name: str = name):
        def build(d: Path, rng):
            b = d / "bag.mcap"
            b.mkdir()
            if blob is not None:
                (b / mcap_name).write_bytes(blob)
            if meta_blob is not None:
                (b / "metadata.yaml").write_bytes(meta_blob)
        return build

    n = len(data)
    for label, cut in [("0 bytes", 0), ("100 bytes", 100), ("1%", n // 100), ("10%", n // 10), ("30%", 3 * n // 10),
                       ("50%", n // 2), ("70%", 7 * n // 10), ("90%", 9 * n // 10), ("99.9%", n - n // 1000),
                       ("all but 1 byte", n - 1)]:
        vs.append(Variant(f"a-trunc-{label.replace(' ', '_').replace('%', 'pct')}", "a",
                          f"the .mcap truncated to {label} ({cut} of {n} bytes)", bag_with(data[:cut]), cmds()))

    def flipped(region: str, count: int):
        def build(d: Path, rng):
            blob = bytearray(data)
            lo, hi = {"head": (0, 4096), "tail": (n - 16384, n), "any": (0, n)}[region]
            for pos in rng.integers(lo, hi, size=count):
                blob[pos] ^= int(rng.integers(1, 256))
            bag_with(bytes(blob))(d, rng)
        return build

    for region, count in [("head", 1), ("head", 32), ("tail", 1), ("tail", 32), ("tail", 512), ("any", 1),
                          ("any", 32), ("any", 512)]:
        vs.append(Variant(f"a-flip-{region}-{count}", "a", f"{count} random byte(s) flipped in the .mcap's {region}"
                          + {"head": " (first 4 KiB)", "tail": " (last 16 KiB: summary, index)", "any": ""}[region],
                          flipped(region, count), cmds()))
    for frac in (0.3, 0.8):
        blob = bytearray(data)
        at = int(n * frac)
        blob[at:at + 65536] = bytes(65536)
        vs.append(Variant(f"a-zero-block-{int(frac * 100)}pct", "a", f"64 KiB of zeros written at {frac:.0%} of the .mcap",
                          bag_with(bytes(blob)), cmds()))
    vs.append(Variant("a-garbage-appended", "a", "1000 random bytes appended to the .mcap",
                      lambda d, rng: bag_with(data + rng.integers(0, 256, 1000, dtype=np.uint8).tobytes())(d, rng),
                      cmds()))
    # metadata.yaml
    for frac in (0.0, 0.1, 0.5, 0.9):
        vs.append(Variant(f"a-meta-cut-{int(frac * 100)}pct", "a", f"metadata.yaml cut to {frac:.0%}",
                          bag_with(data, meta[: int(len(meta) * frac)]), cmds()))
    vs.append(Variant("a-meta-missing", "a", "metadata.yaml missing (the .mcap alone in the folder)",
                      bag_with(data, None), cmds()))
    vs.append(Variant("a-meta-binary", "a", "metadata.yaml is 2 KiB of random bytes",
                      lambda d, rng: bag_with(data, rng.integers(0, 256, 2048, dtype=np.uint8).tobytes())(d, rng),
                      cmds()))
    vs.append(Variant("a-meta-other-yaml", "a", "metadata.yaml is valid YAML of something else ('hello: world')",
                      bag_with(data, b"hello: world\n"), cmds()))
    txt = meta.decode()
    vs.append(Variant("a-meta-count-wrong", "a", "metadata.yaml message counts all wrong (x1000)",
                      bag_with(data, re.sub(r"message_count: (\d+)", lambda m: f"message_count: {int(m.group(1)) * 1000}",
                                            txt).encode()), cmds()))
    vs.append(Variant("a-meta-names-missing-file", "a", "metadata.yaml names a .mcap that is not there (file renamed)",
                      bag_with(data, meta, "renamed.mcap"), cmds()))
    vs.append(Variant("a-meta-sqlite", "a", "metadata.yaml says storage_identifier sqlite3 for the .mcap",
                      bag_with(data, txt.replace("storage_identifier: mcap", "storage_identifier: sqlite3").encode()),
                      cmds()))
    # folders and files that are not bags
    vs.append(Variant("a-mcap-missing", "a", "metadata.yaml alone (the .mcap missing)", bag_with(None, meta), cmds()))
    vs.append(Variant("a-empty-folder", "a", "an empty folder", bag_with(None, None), cmds()))

    def garbage_folder(d, rng):
        (d / "bag.mcap").mkdir()
        (d / "bag.mcap" / "x.mcap").write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    vs.append(Variant("a-folder-garbage-no-meta", "a", "a folder holding a random-bytes x.mcap, no metadata.yaml",
                      garbage_folder, cmds()))
    vs.append(Variant("a-empty-file", "a", "the bag path is an empty regular file (bag.mcap)",
                      lambda d, rng: (d / "bag.mcap").write_bytes(b""), cmds()))
    vs.append(Variant("a-random-ros1-file", "a", "a .bag file of 64 KiB random bytes",
                      lambda d, rng: (d / "bag.bag").write_bytes(rng.integers(0, 256, 65536, dtype=np.uint8).tobytes()),
                      cmds("{d}/bag.bag")))
    vs.append(Variant("a-nonexistent", "a", "the bag path does not exist", lambda d, rng: None, cmds()))
    # zero-message / near-empty bags written by graphfuse itself

    def written(keep: Callable[[str], bool], rows: int | None = None):
        def build(d, rng):
            from graphfuse.io.bag import write_bag
            rec = ctx.rec.copy()
            for k in list(rec.topics):
                if not keep(k):
                    del rec.topics[k]
                elif rows is not None:
                    rec.topics[k] = rec.topics[k].select(np.arange(min(rows, len(rec.topics[k]))))
            write_bag(rec, d / "bag.mcap")
        return build
    vs.append(Variant("a-zero-messages", "a", "every topic present with 0 messages", written(lambda k: True, 0), cmds()))
    vs.append(Variant("a-only-tf-static", "a", "only /tf_static", written(lambda k: k == "/tf_static"), cmds()))
    vs.append(Variant("a-only-truth", "a", "only the /ground_truth/* topics", written(lambda k: k.startswith("/ground_truth")),
                      cmds()))
    vs.append(Variant("a-one-message-each", "a", "one message per topic", written(lambda k: True, 1), cmds()))
    vs.append(Variant("a-no-imu-no-odom", "a", "the bag without /wheel/odom and /imu/data",
                      written(lambda k: k not in ("/wheel/odom", "/imu/data")), cmds()))
    # the real ROS 1 bag
    if TEST2.is_file():
        raw = TEST2.read_bytes()
        m = len(raw)

        def ros1(blob_fn):
            return lambda d, rng: (d / "test2.bag").write_bytes(blob_fn(rng))

        def flips(count, lo, hi):
            def fn(rng):
                b = bytearray(raw)
                for pos in rng.integers(lo, hi, size=count):
                    b[pos] ^= int(rng.integers(1, 256))
                return bytes(b)
            return fn
        for label, fn in [("trunc-0", lambda rng: b""), ("trunc-50pct", lambda rng: raw[: m // 2]),
                          ("trunc-99.9pct", lambda rng: raw[: m - m // 1000]),
                          ("flip-head-16", flips(16, 0, 4096)), ("flip-any-64", flips(64, 0, m))]:
            vs.append(Variant(f"a-ros1-{label}", "a", f"the real ROS 1 test2.bag, {label.replace('-', ' ')}",
                              ros1(fn), cmds("{d}/test2.bag", TEST2_YAML, truth=False)))
    return vs


# ================================================================================================ area b
FIELD_PICKS = {
    "/wheel/odom": ["linear", "angular", "position", "orientation", "twist_covariance", "pose_covariance"],
    "/imu/data": ["angular_velocity", "linear_acceleration", "orientation", "angular_velocity_covariance",
                  "linear_acceleration_covariance"],
}
VALUES = [np.nan, np.inf, -np.inf, 1e30, -1e30, 0.0, -1.0, 1e6]


def area_b(ctx: Ctx) -> list[Variant]:
    vs: list[Variant] = []
    B = "{d}/in.mcap"
    cmds = [Cmd("check", ["check", B], check_baseline=True),
            *[Cmd(f"estimate {e}", ["estimate", e, B, "-o", f"{{d}}/{e}.mcap"], out=f"{{d}}/{e}.mcap", truth=True)
              for e in ("ekf", "smoother", "amcl")]]
    t0 = ctx.rec.start_ns

    def idx_at(topic, seconds):
        t = ctx.rec[topic]
        return int(np.searchsorted(t.stamp, t0 + int(seconds * 1e9)))

    def corrupted(fn):
        def build(d, rng):
            from graphfuse.io.bag import write_bag
            rec = ctx.rec.copy()
            fn(rec, rng)
            write_bag(rec, d / "in.mcap")
        return build

    def add(vid, desc, fn):
        vs.append(Variant(f"b-{vid}", "b", desc, corrupted(fn), cmds))

    def set_value(topic, col, comp, value, rows):
        def fn(rec, rng):
            arr = rec[topic].data[col].copy()
            sel = rows(rec[topic])
            if comp is None:
                arr[sel] = value
            else:
                arr[sel, comp] = value
            rec[topic].data[col] = arr
        return fn

    one_odom = lambda t: idx_at("/wheel/odom", 12.0)           # mid-straight, the rover moving  # noqa: E731
    one_imu = lambda t: idx_at("/imu/data", 12.0)              # noqa: E731
    after10 = lambda t: np.arange(len(t)) >= np.searchsorted(t.stamp, t0 + 10 * 10**9)  # noqa: E731
    for col, comp, name, vals in [("linear", 0, "vx", ("nan", "inf", "1e30")), ("angular", 2, "wz", ("nan", "inf", "1e30")),
                                  ("position", 0, "x", ("nan", "1e30")), ("orientation", None, "quat", ("nan",))]:
        for val in vals:
            add(f"odom-{name}-{val}-one", f"/wheel/odom {col}{'' if comp is None else f'[{comp}]'} = {val} in one "
                f"message at 12 s", set_value("/wheel/odom", col, comp, float(val), one_odom))
    add("odom-quat-zero-one", "/wheel/odom orientation = (0,0,0,0) in one message at 12 s",
        set_value("/wheel/odom", "orientation", None, 0.0, one_odom))
    for col, comp, name, vals in [("angular_velocity", 2, "gyro_z", ("nan", "inf", "1e30")),
                                  ("linear_acceleration", 0, "accel_x", ("nan", "inf", "1e30")),
                                  ("orientation", None, "quat", ("nan",))]:
        for val in vals:
            add(f"imu-{name}-{val}-one", f"/imu/data {col}{'' if comp is None else f'[{comp}]'} = {val} in one "
                f"message at 12 s", set_value("/imu/data", col, comp, float(val), one_imu))
    add("odom-vx-nan-after10s", "/wheel/odom linear[0] = NaN in every message from 10 s on",
        set_value("/wheel/odom", "linear", 0, np.nan, after10))
    add("imu-gyro_z-nan-after10s", "/imu/data angular_velocity[2] = NaN in every message from 10 s on",
        set_value("/imu/data", "angular_velocity", 2, np.nan, after10))
    add("imu-accel-1e30-after10s", "/imu/data linear_acceleration = 1e30 in every message from 10 s on",
        set_value("/imu/data", "linear_acceleration", None, 1e30, after10))

    def scatter(rec, rng):                       # like tests/test_fuzz.py, but 1 % of all rows of both topics
        for topic, cols in FIELD_PICKS.items():
            t = rec[topic]
            for i in rng.choice(len(t), size=max(1, len(t) // 100), replace=False):
                col = cols[int(rng.integers(len(cols)))]
                arr = t.data[col].copy()
                flat = arr[i].reshape(-1)
                flat[int(rng.integers(flat.size))] = VALUES[int(rng.integers(len(VALUES)))]
                arr[i] = flat.reshape(arr[i].shape)
                t.data[col] = arr
    for k in range(3):
        add(f"scatter-{k}", f"1% of /wheel/odom and /imu/data messages: one random field entry set to one of "
            f"NaN/inf/-inf/1e30/-1e30/0/-1/1e6 (seeded, draw {k})", scatter)

    # covariances (every message)
    def cov(topic, col, how):
        def fn(rec, rng):
            arr = rec[topic].data[col].copy()
            n = arr.shape[-1]
            if how == "zero":
                arr[:] = 0.0
            elif how == "negative":
                arr[:, 0, 0] = -0.5                  # not -1: that is REP-145's 'not provided'
                arr[:, n - 1, n - 1] = -1.0
            elif how == "non-PSD":
                arr[:, 0, n - 1] = arr[:, n - 1, 0] = 10.0
                arr[:, 0, 0] = arr[:, n - 1, n - 1] = 1e-3
            elif how == "nan":
                arr[:, 1, 1] = np.nan
            elif how == "inf":
                arr[:, 0, 0] = np.inf
            rec[topic].data[col] = arr
        return fn
    for topic, col, hows in [("/wheel/odom", "twist_covariance", ("zero", "negative", "non-PSD", "nan", "inf")),
                             ("/imu/data", "angular_velocity_covariance", ("zero", "negative", "non-PSD", "nan")),
                             ("/imu/data", "linear_acceleration_covariance", ("non-PSD",)),
                             ("/wheel/odom", "pose_covariance", ("nan",))]:
        for how in hows:
            add(f"{topic.split('/')[1]}-{col}-{how}", f"{topic} {col} {how} in every message", cov(topic, col, how))

    # stamps
    def stamps(topic, how):
        def fn(rec, rng):
            t = rec[topic]
            s = t.stamp.copy()
            i = idx_at(topic, 12.0)
            if how == "one-backwards":
                s[i] = s[i - 1] - 500_000_000
            elif how == "10pct-backwards":
                for j in rng.choice(np.arange(1, len(s)), size=len(s) // 10, replace=False):
                    s[j] = s[j] - 200_000_000
            elif how == "one-zero":
                s[i] = 0
            elif how == "reset-to-zero":             # the clock restarts at 0 from 12 s on
                s[i:] = s[i:] - s[i]
            elif how == "dup-stamps":
                s[1::2] = s[0:-1:2]
            elif how == "one-future":
                s[i] = s[i] + 10**6 * 10**9
            elif how == "lag-10s":
                s = t.recv - 10 * 10**9
            t.stamp = s
            if how == "dup-messages":
                rec.topics[topic] = t.select(np.repeat(np.arange(len(t)), 2))
        return fn
    for topic, hows in [("/wheel/odom", ("one-backwards", "10pct-backwards", "one-zero", "reset-to-zero", "dup-stamps",
                                         "dup-messages", "one-future", "lag-10s")),
                        ("/imu/data", ("one-backwards", "reset-to-zero", "dup-stamps"))]:
        for how in hows:
            add(f"{topic.split('/')[1]}-stamp-{how}", f"{topic} header stamps: {how.replace('-', ' ')}"
                + (" (at 12 s)" if how in ("one-backwards", "one-zero", "reset-to-zero", "one-future") else ""),
                stamps(topic, how))

    def gap(topics):
        def fn(rec, rng):
            for k in topics:
                t = rec[k]
                rec.topics[k] = t.select(~((t.stamp >= t0 + 8 * 10**9) & (t.stamp < t0 + 13 * 10**9)))
        return fn
    add("gap-5s-all", "a 5 s gap (8-13 s, while driving) in /wheel/odom, /imu/data and /scan",
        gap(["/wheel/odom", "/imu/data", "/scan"]))
    add("gap-5s-imu", "a 5 s gap (8-13 s) in /imu/data only", gap(["/imu/data"]))
    add("gap-5s-odom", "a 5 s gap (8-13 s) in /wheel/odom only", gap(["/wheel/odom"]))

    # frames
    def frame(topic, col, value, one=False):
        def fn(rec, rng):
            t = rec[topic]
            arr = (t.frame_id if col == "frame_id" else t.data[col]).astype(object).copy()
            if one:
                arr[idx_at(topic, 12.0)] = value
            else:
                arr[:] = value
            arr = arr.astype(str)
            if col == "frame_id":
                t.frame_id = arr
            else:
                t.data[col] = arr
        return fn
    add("odom-frame-empty", "/wheel/odom frame_id '' in every message", frame("/wheel/odom", "frame_id", ""))
    add("odom-child-empty", "/wheel/odom child_frame_id '' in every message", frame("/wheel/odom", "child_frame_id", ""))
    add("odom-frame-empty-one", "/wheel/odom frame_id '' in one message at 12 s",
        frame("/wheel/odom", "frame_id", "", one=True))
    add("imu-frame-empty", "/imu/data frame_id '' in every message", frame("/imu/data", "frame_id", ""))
    add("imu-frame-unknown", "/imu/data frame_id 'imu_other' (not in the TF tree)", frame("/imu/data", "frame_id", "imu_other"))
    add("scan-frame-empty", "/scan frame_id '' in every message", frame("/scan", "frame_id", ""))

    # static TF (row 0: base_link -> imu_link, row 1: base_link -> laser in the simulated bag)
    def tf(row_child, col, value):
        def fn(rec, rng):
            t = rec["/tf_static"]
            i = int(np.flatnonzero(t["child_frame_id"] == row_child)[0])
            arr = t.data[col].copy()
            arr[i] = value
            t.data[col] = arr
        return fn
    add("tf-imu-rot-nan", "/tf_static base_link -> imu_link rotation NaN", tf("imu_link", "rotation", np.nan))
    add("tf-imu-rot-zero", "/tf_static base_link -> imu_link rotation quaternion (0,0,0,0)", tf("imu_link", "rotation", 0.0))
    add("tf-imu-rot-unnormalised", "/tf_static base_link -> imu_link rotation quaternion x2 (not unit)",
        lambda rec, rng: tf("imu_link", "rotation", rec["/tf_static"]["rotation"][
            int(np.flatnonzero(rec["/tf_static"]["child_frame_id"] == "imu_link")[0])] * 2.0)(rec, rng))
    add("tf-imu-trans-inf", "/tf_static base_link -> imu_link translation inf", tf("imu_link", "translation", np.inf))
    add("tf-imu-trans-1e30", "/tf_static base_link -> imu_link translation 1e30", tf("imu_link", "translation", 1e30))
    add("tf-laser-rot-nan", "/tf_static base_link -> laser rotation NaN", tf("laser", "rotation", np.nan))
    add("tf-static-missing", "no /tf_static", lambda rec, rng: rec.topics.pop("/tf_static"))

    # scans
    def scan(col, value, which="all"):
        def fn(rec, rng):
            t = rec["/scan"]
            arr = t.data[col].copy()
            if which == "all":
                arr[:] = value
            else:
                arr[idx_at("/scan", 12.0)] = value
            t.data[col] = arr
        return fn
    add("scan-ranges-nan", "/scan ranges all NaN", scan("ranges", np.nan))
    add("scan-ranges-inf-one", "/scan ranges all inf in one scan at 12 s", scan("ranges", np.inf, "one"))
    add("scan-ranges-negative", "/scan ranges all -1", scan("ranges", -1.0))
    add("scan-angle-increment-zero", "/scan angle_increment 0 in every scan", scan("angle_increment", 0.0))
    add("scan-range_max-nan", "/scan range_max NaN in every scan", scan("range_max", np.nan))
    return vs


# ================================================================================================ area c
def _rl_doc():
    return yaml.safe_load(EKF_YAML.read_text())


def _amcl_doc():
    return yaml.safe_load(AMCL_YAML.read_text())


def area_c(ctx: Ctx) -> list[Variant]:
    vs: list[Variant] = []
    clean = "{in}/clean.mcap"

    def rl_cmds(cfg="{d}/ekf.yaml"):
        return [Cmd("estimate ekf --config", ["estimate", "ekf", clean, "--config", cfg, "-o", "{d}/ekf.mcap"],
                    out="{d}/ekf.mcap", truth=True),
                Cmd("estimate smoother --config", ["estimate", "smoother", clean, "--config", cfg, "-o", "{d}/sm.mcap"],
                    out="{d}/sm.mcap", truth=True)]

    amcl_cmds = [Cmd("estimate amcl --config", ["estimate", "amcl", clean, "--config", "{d}/amcl.yaml", "-o",
                                                "{d}/amcl.mcap"], out="{d}/amcl.mcap", truth=True)]

    def params(doc, node):
        return doc[node]["ros__parameters"]

    def yaml_variant(area_vid, desc, mutate, base, node, fname, cmds):
        def build(d, rng):
            doc = base()
            mutate(doc, params(doc, node), rng)
            (d / fname).write_text(yaml.safe_dump(doc, sort_keys=False))
        vs.append(Variant(area_vid, "c", desc, build, cmds))

    def raw_variant(area_vid, desc, content: bytes | None, fname, cmds, kind="file"):
        def build(d, rng):
            if kind == "dir":
                (d / fname).mkdir()
            elif content is not None:
                (d / fname).write_bytes(content)
        vs.append(Variant(area_vid, "c", desc, build, cmds))

    def setk(key, value):
        def m(doc, p, rng):
            p[key] = value
        return m

    def dropk(*keys):
        def m(doc, p, rng):
            for k in keys:
                p.pop(k, None)
        return m

    def rl(vid, desc, mutate):
        yaml_variant(f"c-rl-{vid}", f"robot_localization YAML: {desc}", mutate, _rl_doc, "ekf_filter_node",
                     "ekf.yaml", rl_cmds())

    for key, values in [("frequency", ["fifty", float("nan"), float("inf"), 0.0, -50.0, 1e9, True, [50.0]]),
                        ("sensor_timeout", [float("nan"), -1.0, "x"]),
                        ("two_d_mode", ["yes", 1, None]),
                        ("odom0", ["/wheel/odometry", "", 42, "/imu/data"]),
                        ("imu0", ["/imu/data_raw", "/wheel/odom"])]:
        for value in values:
            rl(f"{key}={value!r}".replace("/", "_").replace("'", ""), f"{key} = {value!r}", setk(key, value))
    base_cfg = [False] * 6 + [True, True, False, False, False, True, False, False, False]
    for label, value in [("14 entries", base_cfg[:14]), ("16 entries", base_cfg + [True]), ("all false", [False] * 15),
                         ("strings", [str(x).lower() for x in base_cfg]), ("NaN entries", [float("nan")] * 15),
                         ("a scalar true", True)]:
        rl(f"odom0_config-{label.replace(' ', '_')}", f"odom0_config {label}", setk("odom0_config", value))
    rl("imu0_config-all-true", "imu0_config all 15 true (orientation not provided by the sim IMU)",
       setk("imu0_config", [True] * 15))

    def matrix(key, how):
        def m(doc, p, rng):
            a = np.array(p[key], float).reshape(15, 15)
            if how == "nan":
                a[0, 0] = np.nan
            elif how == "negative":
                a[np.diag_indices(15)] = -np.abs(np.diag(a)) - 0.1
            elif how == "zeros":
                a[:] = 0.0
            elif how == "1e30":
                a[np.diag_indices(15)] = 1e30
            elif how == "non-PSD":
                a[6, 11] = a[11, 6] = 10.0
            flat = a.reshape(-1).tolist()
            p[key] = flat[:224] if how == "224 entries" else flat
        return m
    for how in ("nan", "negative", "224 entries", "zeros", "1e30", "non-PSD"):
        rl(f"process_noise-{how.replace(' ', '_')}", f"process_noise_covariance {how}", matrix("process_noise_covariance", how))
    for how in ("nan", "negative", "zeros"):
        rl(f"initial_cov-{how}", f"initial_estimate_covariance {how}", matrix("initial_estimate_covariance", how))
    for keys in (("odom0",), ("imu0",), ("odom0", "imu0"), ("odom0_config",), ("frequency",),
                 ("process_noise_covariance",), ("world_frame",)):
        rl(f"missing-{'+'.join(keys)}", f"key(s) {', '.join(keys)} missing", dropk(*keys))

    def no_params(doc, p, rng):
        doc["ekf_filter_node"]["ros__parameters"] = {}
    yaml_variant("c-rl-empty-ros__parameters", "robot_localization YAML: ros__parameters is empty", no_params,
                 _rl_doc, "ekf_filter_node", "ekf.yaml", rl_cmds())
    rl("unknown-frequncy", "misspelt key frequncy: 30 (frequency missing)",
       lambda doc, p, rng: (p.pop("frequency"), p.__setitem__("frequncy", 30.0)))
    rl("unknown-odom0_confg", "misspelt key odom0_confg (odom0_config missing)",
       lambda doc, p, rng: p.__setitem__("odom0_confg", p.pop("odom0_config")))
    rl("unknown-foo", "unknown key foo: bar", setk("foo", "bar"))
    rl("odom1_config-without-odom1", "odom1_config given without odom1", setk("odom1_config", base_cfg))
    rl("world_frame-map", "world_frame: map", setk("world_frame", "map"))
    rl("world_frame-nowhere", "world_frame: nowhere", setk("world_frame", "nowhere"))
    rl("base_link_frame-robot", "base_link_frame: robot (the bag's is base_link)", setk("base_link_frame", "robot"))
    rl("odom_frame-eq-base", "odom_frame == base_link_frame == base_link",
       lambda doc, p, rng: (p.__setitem__("odom_frame", "base_link"), p.__setitem__("world_frame", "base_link")))
    rl("odom0_differential-maybe", "odom0_differential: 'maybe'", setk("odom0_differential", "maybe"))
    rl("imu0_remove_gravity-3", "imu0_remove_gravitational_acceleration: 3", setk("imu0_remove_gravitational_acceleration", 3))
    rl("odom0_queue_size--1", "odom0_queue_size: -1", setk("odom0_queue_size", -1))

    def rl_random(doc, p, rng):                  # like tests/test_fuzz.py: 1-3 keys get random values or go
        keys = sorted(p)
        pool = [float("nan"), float("inf"), -1.0, 0.0, 1e9, "x", True, None, [True, False], [float("nan")] * 15,
                -(10**9), 3]
        for _ in range(int(rng.integers(1, 4))):
            k = keys[int(rng.integers(len(keys)))]
            if rng.random() < 0.25:
                p.pop(k, None)
            else:
                p[k] = pool[int(rng.integers(len(pool)))]
    for k in range(6):
        rl(f"random-{k}", f"1-3 random keys given random values or dropped (seeded, draw {k})", rl_random)
    for vid, desc, content in [("syntax-error", "a YAML syntax error", b"ekf_filter_node:\n  ros__parameters: {frequency: [\n"),
                               ("empty-file", "an empty file", b""),
                               ("top-level-list", "a top-level list", b"- 1\n- 2\n"),
                               ("top-level-scalar", "a top-level scalar", b"42\n"),
                               ("binary", "1 KiB of random-looking bytes", bytes(range(256)) * 4)]:
        raw_variant(f"c-rl-{vid}", f"robot_localization YAML: {desc}", content, "ekf.yaml", rl_cmds())
    raw_variant("c-rl-nonexistent", "robot_localization YAML: --config names a missing file", None, "ekf.yaml", rl_cmds())
    raw_variant("c-rl-directory", "robot_localization YAML: --config names a folder", None, "ekf.yaml", rl_cmds(), "dir")

    # ---- nav2 AMCL
    def am(vid, desc, mutate):
        yaml_variant(f"c-amcl-{vid}", f"nav2 AMCL YAML: {desc}", mutate, _amcl_doc, "amcl", "amcl.yaml", amcl_cmds)
    for key, value in [("alpha1", float("nan")), ("alpha1", -1.0), ("alpha1", "x"), ("min_particles", 0),
                       ("min_particles", -5), ("max_particles", 10**9), ("max_particles", 1), ("max_particles", 100),
                       ("laser_model_type", "bogus"), ("laser_model_type", "beam"),
                       ("robot_model_type", "nav2_amcl::OmniMotionModel"), ("robot_model_type", "bogus"),
                       ("z_hit", float("nan")), ("sigma_hit", 0.0), ("sigma_hit", -1.0),
                       ("laser_likelihood_max_dist", 0.0), ("max_beams", 0), ("max_beams", 1), ("pf_err", 0.0),
                       ("pf_z", 1.0), ("resample_interval", 0), ("update_min_d", float("nan")), ("update_min_a", -1.0),
                       ("initial_pose", "origin"), ("initial_pose", {"x": 1e30, "y": 0.0, "z": 0.0, "yaw": 0.0}),
                       ("initial_pose", {"x": 0.0, "y": 0.0, "yaw": float("nan")}), ("set_initial_pose", False),
                       ("scan_topic", "laser"), ("map_topic", "/no_map"), ("odom_topic", "/odom"),
                       ("base_frame_id", "robot"), ("global_frame_id", "odom"), ("random_seed", "x"),
                       ("recovery_alpha_fast", 2.0), ("transform_tolerance", float("nan")), ("laser_max_range", 1e30)]:
        am(f"{key}={value!r}".replace("/", "_").replace("'", "").replace(" ", "")[:60], f"{key} = {value!r}",
           setk(key, value))
    am("z_hit+z_rand=0", "z_hit = z_rand = 0", lambda doc, p, rng: p.update(z_hit=0.0, z_rand=0.0))
    am("unknown-key", "unknown key foo: bar", setk("foo", "bar"))

    def no_amcl(doc, p, rng):
        doc["other_node"] = doc.pop("amcl")
    yaml_variant("c-amcl-node-renamed", "nav2 AMCL YAML: the amcl node renamed other_node", no_amcl, _amcl_doc,
                 "amcl", "amcl.yaml", amcl_cmds)
    raw_variant("c-amcl-syntax-error", "nav2 AMCL YAML: a YAML syntax error", b"amcl:\n  ros__parameters:\n    alpha1: [\n",
                "amcl.yaml", amcl_cmds)
    return vs


# ================================================================================================ area d
def area_d(ctx: Ctx) -> list[Variant]:
    from graphfuse.smoother.config import SCHEMA
    vs: list[Variant] = []
    clean = "{in}/clean.mcap"

    def cmd(est="smoother"):
        return [Cmd(f"estimate {est} --config", ["estimate", est, clean, "--config", "{d}/smoother.toml", "-o",
                                                 "{d}/out.mcap"], out="{d}/out.mcap", truth=True)]

    def toml_variant(vid, desc, doc_fn, est="smoother"):
        def build(d, rng):
            doc = doc_fn(d, rng) if callable(doc_fn) else doc_fn
            (d / "smoother.toml").write_text(doc if isinstance(doc, str) else dump_toml(doc))
        vs.append(Variant(f"d-{vid}", "d", f"smoother TOML: {desc}", build, cmd(est)))

    def one(table, key, value, desc=None, est="smoother"):
        token = f"str-{value}" if isinstance(value, str) else _tval(value)
        toml_variant(f"{table}.{key}={token}".replace("/", "_").replace('"', "").replace(" ", "")[:70],
                     desc or f"[{table}] {key} = {_tval(value)}", {table: {key: value}}, est)

    # wrong types, non-finite, out of range, unknown
    one("keyframes", "rate", "ten")
    one("keyframes", "rate", float("nan"))
    one("keyframes", "rate", float("inf"))
    one("keyframes", "rate", -10.0)
    one("keyframes", "rate", [10.0])
    one("solver", "relinearize_skip", 1.5)
    one("solver", "relinearize_skip", True)
    one("imu", "gyro_noise_density", float("-inf"))
    one("imu", "gravity", float("nan"))
    one("imu", "orientation", "sideways")
    one("wheel", "default_sigmas", [0.05, 0.05])
    one("wheel", "default_sigmas", [0.05, float("nan"), 0.05])
    one("wheel", "default_sigmas", "0.05")
    one("wheel", "robust", 3)
    one("ground", "two_d_mode", "true")
    one("failure", "max_consecutive_resets", 0)
    one("prior", "position_sigma", 0.0)
    one("keyframes", "speed", 3.0, "[keyframes] speed = 3.0 (unknown key)")
    toml_variant("unknown-table", "an unknown table [sensorz]", {"sensorz": {"imu": "x"}})
    toml_variant("table-as-scalar", "imu = 3 (a table given as a number)", {"imu": 3})
    toml_variant("scalar-as-table", "[keyframes.rate] (a number given as a table)", {"keyframes": {"rate": {"x": 1}}})
    toml_variant("syntax-error", "a TOML syntax error", "[keyframes\nrate = 10\n")
    toml_variant("empty-file", "an empty file (all defaults)", "")
    toml_variant("binary", "bytes that are not TOML", "\x00\x01\x02[[[ \x7f")
    # edge values that pass validation (where bugs hide)
    for table, key, value in [("keyframes", "rate", 200.0), ("keyframes", "rate", 0.1), ("solver", "relinearize_skip", 1000),
                              ("solver", "marginals_every", 1000), ("solver", "relinearize_threshold", 0.0),
                              ("imu", "gravity", 0.0), ("imu", "gravity", 30.0), ("imu", "integration_sigma", 0.0),
                              ("imu", "timeout", 0.001), ("imu", "noise_window", 10.0), ("imu", "orientation", "full"),
                              ("imu", "max_angular_rate", 0.1), ("imu", "max_acceleration", 1.0),
                              ("wheel", "timeout", 0.001), ("wheel", "covariance_scale", 1e-6),
                              ("wheel", "covariance_scale", 1e6), ("wheel", "default_sigmas", [1e-9, 1e-9, 1e-9]),
                              ("wheel", "max_speed", 0.01), ("wheel", "robust", "cauchy"),
                              ("ground", "two_d_mode", True), ("standstill", "velocity_sigma", 1e-6),
                              ("failure", "max_consecutive_resets", 1), ("failure", "step_gate", 0.5),
                              ("failure", "max_speed", 0.01), ("prior", "position_sigma", 1e-9),
                              ("prior", "velocity_sigma", 1e-9), ("dropout", "velocity_random_walk", 1e-6)]:
        one(table, key, value, f"[{table}] {key} = {_tval(value)} (a valid edge value)")
    one("topics", "odom", "/nonexistent", "[topics] odom = '/nonexistent'")
    one("topics", "imu", "/wheel/odom", "[topics] imu = '/wheel/odom' (an Odometry topic)")
    one("topics", "odom", "/ground_truth/odom", "[topics] odom = '/ground_truth/odom' (the truth)")
    one("sensors", "robot_localization", "missing.yaml", "[sensors] robot_localization = 'missing.yaml'")
    toml_variant("sensors.robot_localization=bad-yaml", "[sensors] robot_localization names a YAML with frequency NaN",
                 lambda d, rng: ((d / "bad.yaml").write_text(EKF_YAML.read_text().replace("frequency: 50.0",
                                                                                          "frequency: .nan")),
                                 {"sensors": {"robot_localization": "bad.yaml"}})[1])
    one("solver", "kind", "batch", "[solver] kind = 'batch' given to the iSAM2 smoother")
    one("solver", "kind", "fixed_lag", "[solver] kind = 'fixed_lag' with smoother-fixed-lag (valid)",
        est="smoother-fixed-lag")
    one("solver", "lag", 0.2, "[solver] lag = 0.2 (a valid edge) with smoother-fixed-lag", est="smoother-fixed-lag")
    one("scan", "enabled", True, "[scan] enabled = true for the plain smoother")
    one("loop_closure", "enabled", True, "[loop_closure] enabled = true without scan matching")

    tables = sorted(k for k, v in SCHEMA.items() if isinstance(v, dict))

    def random_doc(d, rng):
        doc: dict = {}
        for _ in range(int(rng.integers(1, 4))):
            table = tables[int(rng.integers(len(tables)))]
            keys = sorted(k for k in SCHEMA[table] if k not in ("robot_localization", "kind"))
            if not keys:
                continue
            key = keys[int(rng.integers(len(keys)))]
            f = SCHEMA[table][key]
            pick = int(rng.integers(6))
            if f.kind in ("float", "int") and pick < 3:
                lo = f.min if f.min is not None else -1e6
                hi = f.max if f.max is not None else 1e6
                value = [lo, hi, (lo + hi) / 2][pick]
                value = int(value) if f.kind == "int" else float(value)
            else:
                value = [float("nan"), -1, "x", True, [1.0, 2.0], 10**12][pick]
            doc.setdefault(table, {})[key] = value
        return doc
    for k in range(8):
        toml_variant(f"random-{k}", f"1-3 random keys set to an edge (min/max/mid) or a wrong value (seeded, draw {k})",
                     random_doc)
    return vs


# ================================================================================================ area e
def _leaves(node, path=()):
    """(path, value) of every leaf of a TOML document (lists of scalars count as leaves)."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, path + (k,))
    elif isinstance(node, list) and node and all(isinstance(x, dict) for x in node):
        for i, v in enumerate(node):
            yield from _leaves(v, path + (i,))
    else:
        yield path, node


def _set(doc, path, value):
    node = doc
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value


def area_e(ctx: Ctx) -> list[Variant]:
    vs: list[Variant] = []
    base = tomllib.loads(SCENARIO.read_text())
    leaves = [p for p, _ in _leaves(base)]
    cmd = [Cmd("simulate", ["simulate", "{d}/scenario.toml", "-o", "{d}/out.mcap"], out="{d}/out.mcap")]

    def sc(vid, desc, mutate):
        def build(d, rng):
            doc = copy.deepcopy(base)
            res = mutate(doc, rng)
            (d / "scenario.toml").write_text(res if isinstance(res, str) else dump_toml(doc))
        vs.append(Variant(f"e-{vid}", "e", f"scenario: {desc}", build, cmd))

    def setp(path, value):
        return lambda doc, rng: _set(doc, path, value)

    named = [(("route", "initial_hold"), float("nan")), (("route", "initial_hold"), 1e9), (("route", "max_accel"), float("inf")),
             (("route", "max_accel"), 0.0), (("route", "segment", 0, "distance"), 1e9),
             (("route", "segment", 0, "distance"), -10.0), (("route", "segment", 0, "speed"), "fast"),
             (("route", "segment", 0, "kind"), "fly"), (("route", "segment", 1, "angle_deg"), float("nan")),
             (("route", "segment", 1, "angular_speed"), 1e-9), (("rover", "wheel_base"), 0.0),
             (("rover", "wheel_radius"), float("-inf")), (("rover", "ticks_per_rev"), 10**18),
             (("rover", "ticks_per_rev"), 1.5), (("sensors", "wheel", "rate"), 1e9), (("sensors", "wheel", "rate"), 0.0),
             (("sensors", "wheel", "distance_noise"), float("nan")), (("sensors", "imu", "rate"), 7.0),
             (("sensors", "imu", "gyro_bias"), [0.0, 0.0]), (("sensors", "imu", "gyro_bias"), [0.0, 0.0, float("nan")]),
             (("sensors", "imu", "mount_xyz"), [1e30, 0.0, 0.0]), (("sensors", "imu", "mount_rpy_deg"), "90"),
             (("sensors", "laser", "beams"), 10**9), (("sensors", "laser", "range_max"), float("nan")),
             (("sensors", "laser", "range_noise"), -1.0), (("seed", ), -1), (("seed", ), 2**70), (("seed", ), "one"),
             (("name", ), 42), (("world", "walls"), [[0.0, 0.0, 1.0]]), (("world", "walls"), [[float("nan")] * 4]),
             (("world", "polygons"), [[[0.0, 0.0], [1.0, 1.0]]]), (("world", "landmarks"), "none"),
             (("world", "walls"), [[1e30, 1e30, -1e30, -1e30]])]
    for path, value in named:
        sc(f"{'.'.join(map(str, path))}={_tval(value)}".replace('"', "").replace(" ", "")[:70],
           f"{'.'.join(map(str, path))} = {_tval(value)}", setp(path, value))
    sc("segments-empty", "route.segment = [] (no segments)", lambda doc, rng: doc["route"].__setitem__("segment", []))
    sc("route-missing", "no [route] table", lambda doc, rng: doc.pop("route"))
    sc("sensors-missing", "no [sensors] tables", lambda doc, rng: doc.pop("sensors"))
    sc("unknown-key", "an unknown top-level key (colour = 'red')", lambda doc, rng: doc.__setitem__("colour", "red"))
    sc("unknown-table", "an unknown table [sensors.gps]", lambda doc, rng: doc["sensors"].__setitem__("gps", {"rate": 5.0}))
    sc("syntax-error", "a TOML syntax error (the file cut in the middle of a table header)",
       lambda doc, rng: SCENARIO.read_text()[:SCENARIO.read_text().index("[rover]") + 4])
    sc("empty-file", "an empty file", lambda doc, rng: "")
    pool = [float("nan"), float("inf"), float("-inf"), -1.0, 0.0, 1e9, 1e-9, "x", True, [1.0, 2.0], {"a": 1}, 10**18]

    def random_mut(doc, rng):
        for _ in range(int(rng.integers(1, 3))):
            path = leaves[int(rng.integers(len(leaves)))]
            _set(doc, path, pool[int(rng.integers(len(pool)))])
    for k in range(10):
        sc(f"random-{k}", f"1-2 random keys set to NaN/inf/-1/0/1e9/1e-9/str/bool/list/table/1e18 (seeded, draw {k})",
           random_mut)
    return vs


# ================================================================================================ area f
def area_f(ctx: Ctx) -> list[Variant]:
    vs: list[Variant] = []
    IN = "{d}/in.mcap"

    def prep(extra: Callable[[Path], None] | None = None, with_input=True):
        def build(d, rng):
            if with_input:
                b = d / "in.mcap"
                b.mkdir()
                (b / ctx.clean_mcap_name).write_bytes(ctx.clean_bytes)
                (b / "metadata.yaml").write_bytes(ctx.clean_meta)
            if extra:
                extra(d)
        return build

    def est(out, *flags, allow=(), est_name="ekf", bag=IN, protect=(), expect_ok=False, cwd=None):
        return [Cmd(f"estimate {est_name} -o", ["estimate", est_name, bag, "-o", out, *flags], out=out, allow=list(allow),
                    truth=True, protect=[IN, *protect], expect_ok=expect_ok, cwd=cwd)]

    def add(vid, desc, extra, cmds, with_input=True):
        vs.append(Variant(f"f-{vid}", "f", desc, prep(extra, with_input), cmds))

    def user_dir(d):
        (d / "mine").mkdir()
        (d / "mine" / "notes.txt").write_text("my notes\n")

    def user_file(d):
        (d / "mine.mcap").write_text("my notes\n")

    def previous_estimate(d, name="prev.mcap"):
        rc, out, err, _ = run_cli(["estimate", "ekf", str(d / "in.mcap"), "-o", str(d / name)], 120)
        if rc != 0:
            raise RuntimeError(f"could not make the previous estimate: {err.strip()[-300:]}")

    add("existing-dir", "-o an existing folder that is not a bag (holding a user file)", user_dir, est("{d}/mine"))
    add("existing-empty-dir", "-o an existing empty folder", lambda d: (d / "empty").mkdir(),
        est("{d}/empty", allow=["{d}/empty"]))
    add("existing-file", "-o an existing regular file", user_file, est("{d}/mine.mcap"))
    add("existing-file-force", "-o an existing regular file with --force (replacing it is allowed)", user_file,
        est("{d}/mine.mcap", "--force", allow=["{d}/mine.mcap"], expect_ok=True))
    add("existing-dir-force", "-o an existing non-bag folder with --force (replacing it is allowed)", user_dir,
        est("{d}/mine", "--force", allow=["{d}/mine"], expect_ok=True))
    add("dot-force", "-o . (the working directory, holding a user file) with --force", user_dir,
        est(".", "--force", cwd="{d}/mine", protect=["{d}/mine"]))
    add("existing-sim-bag", "-o an existing rosbag2 bag that is not an estimate (a copy of the input)",
        lambda d: shutil.copytree(d / "in.mcap", d / "other.mcap"), est("{d}/other.mcap"))

    def links(kind):
        def fn(d):
            if kind == "to-prev":
                previous_estimate(d)
                os.symlink(d / "prev.mcap", d / "link.mcap")
            elif kind == "to-file":
                user_file(d)
                os.symlink(d / "mine.mcap", d / "link.mcap")
            elif kind == "dangling":
                os.symlink(d / "nowhere.mcap", d / "link.mcap")
            elif kind == "to-input":
                os.symlink(d / "in.mcap", d / "link.mcap")
        return fn
    add("symlink-to-prev-estimate", "-o a symlink to a previous estimate bag", links("to-prev"), est("{d}/link.mcap"))
    add("symlink-to-prev-estimate-force", "-o a symlink to a previous estimate bag, --force", links("to-prev"),
        est("{d}/link.mcap", "--force"))
    add("symlink-to-file", "-o a symlink to a user file", links("to-file"), est("{d}/link.mcap"))
    add("symlink-dangling", "-o a dangling symlink", links("dangling"), est("{d}/link.mcap"))
    add("symlink-to-input", "-o a symlink to the input bag, --force", links("to-input"), est("{d}/link.mcap", "--force"))
    add("input-via-symlink", "the input given as a symlink, -o the real input path, --force", links("to-input"),
        est("{d}/in.mcap", "--force", bag="{d}/link.mcap"))
    add("eq-input", "-o equal to the input", None, est(IN))
    add("eq-input-force", "-o equal to the input, --force", None, est(IN, "--force"))
    add("eq-input-slash", "-o the input with a trailing slash, --force", None, est(IN + "/", "--force"))
    add("eq-input-dotdot", "-o the input spelt through sub/.., --force", lambda d: (d / "sub").mkdir(),
        est("{d}/sub/../in.mcap", "--force"))
    add("inside-input", "-o inside the input folder (in.mcap/out.mcap)", None, est(IN + "/out.mcap"))
    add("inside-input-force", "-o inside the input folder, --force", None, est(IN + "/out.mcap", "--force"))
    add("input-mcap-file", "-o the .mcap file inside the input folder, --force", None,
        est(IN + "/" + ctx.clean_mcap_name, "--force"))
    add("input-metadata", "-o the input's metadata.yaml, --force", None, est(IN + "/metadata.yaml", "--force"))
    add("parent-of-input", "-o the folder that holds the input, --force", None, est("{d}", "--force"))
    add("prev-estimate", "-o a previous estimate bag (replacing it is allowed)", lambda d: previous_estimate(d),
        est("{d}/prev.mcap", allow=["{d}/prev.mcap", "{d}/prev.npz"], expect_ok=True))

    def bad_input_prev(d):
        previous_estimate(d)
        (d / "empty.mcap").mkdir()
    add("prev-estimate-bad-input", "-o a previous estimate, the input an empty folder (refused): the old pair stays",
        bad_input_prev, est("{d}/prev.mcap", bag="{d}/empty.mcap"))

    def no_state_prev(d):
        previous_estimate(d)
        from graphfuse.io.bag import write_bag
        rec = ctx.rec.copy()
        for k in list(rec.topics):
            if k not in ("/tf_static",):
                rec.topics[k] = rec.topics[k].select(np.arange(0))
        write_bag(rec, d / "nothing.mcap")
    add("prev-estimate-no-state", "-o a previous estimate, an input with no messages: the old pair stays",
        no_state_prev, est("{d}/prev.mcap", bag="{d}/nothing.mcap"))
    add("npz-user-file", "-o out.mcap where out.npz is the user's own file (not an EstimateLog)",
        lambda d: (d / "out.npz").write_text("my notes, not an estimate\n"), est("{d}/out.mcap", protect=["{d}/out.npz"]))
    add("npz-is-dir", "-o out.mcap where out.npz is a folder holding a user file",
        lambda d: ((d / "out.npz").mkdir(), (d / "out.npz" / "keep.txt").write_text("keep\n")), est("{d}/out.mcap"))
    add("o-ends-npz", "-o result.npz (the bag and its log would share a path)", None, est("{d}/result.npz"))
    add("fifo", "-o a FIFO", lambda d: os.mkfifo(d / "fifo.mcap"), est("{d}/fifo.mcap"))
    add("missing-parent", "-o under a folder that does not exist (new/sub/out.mcap)", None,
        est("{d}/new/sub/out.mcap", expect_ok=True))
    add("empty-string", "-o '' (an empty path)", None, est(""))
    add("no-suffix", "-o out (no suffix; the log goes to out.npz)", None, est("{d}/out", expect_ok=True))
    add("smoother-eq-input", "smoother: -o equal to the input, --force", None, est(IN, "--force", est_name="smoother"))
    # fault and simulate share guard_outputs
    vs.append(Variant("f-fault-eq-input", "f", "fault: -o equal to the input, --force", prep(),
                      [Cmd("fault -o", ["fault", IN, "-o", IN, "--force", "--time-offset", "imu=+0.1"], out=IN)]))
    vs.append(Variant("f-fault-existing-dir", "f", "fault: -o an existing non-bag folder", prep(user_dir),
                      [Cmd("fault -o", ["fault", IN, "-o", "{d}/mine", "--time-offset", "imu=+0.1"], out="{d}/mine")]))

    def prev_fault(d):
        rc, out, err, _ = run_cli(["fault", str(d / "in.mcap"), "-o", str(d / "prev.mcap"), "--time-offset", "imu=+0.1"], 60)
        if rc != 0:
            raise RuntimeError(err[-300:])
    vs.append(Variant("f-fault-prev-bag", "f", "fault: -o an earlier fault bag (replacing it is allowed)", prep(prev_fault),
                      [Cmd("fault -o", ["fault", IN, "-o", "{d}/prev.mcap", "--time-offset", "imu=+0.2"],
                           out="{d}/prev.mcap", allow=["{d}/prev.mcap"], expect_ok=True)]))

    def scen(d):
        shutil.copy(SCENARIO, d / "scenario.toml")
    vs.append(Variant("f-simulate-eq-scenario", "f", "simulate: -o the scenario file itself, --force", prep(scen, False),
                      [Cmd("simulate -o", ["simulate", "{d}/scenario.toml", "-o", "{d}/scenario.toml", "--force"],
                           out="{d}/scenario.toml")]))
    vs.append(Variant("f-simulate-existing-file", "f", "simulate: -o an existing user file",
                      prep(lambda d: (scen(d), user_file(d)), False),
                      [Cmd("simulate -o", ["simulate", "{d}/scenario.toml", "-o", "{d}/mine.mcap"], out="{d}/mine.mcap")]))
    vs.append(Variant("f-simulate-symlink", "f", "simulate: -o a symlink to a user folder, --force",
                      prep(lambda d: (scen(d), user_dir(d), os.symlink(d / "mine", d / "link.mcap")), False),
                      [Cmd("simulate -o", ["simulate", "{d}/scenario.toml", "-o", "{d}/link.mcap", "--force"],
                           out="{d}/link.mcap")]))
    return vs


# ================================================================================================ main
def setup(out: Path) -> Ctx:
    from graphfuse.io.bag import write_bag
    from graphfuse.sim import load_scenario, simulate
    inputs = out / "inputs"
    if inputs.exists():
        shutil.rmtree(inputs)
    inputs.mkdir(parents=True)
    rec = simulate(load_scenario(SCENARIO))
    end = rec.start_ns + TRIM_S * 10**9
    for name, t in list(rec.topics.items()):
        if len(t) > 1 and name not in ("/tf_static", "/map"):
            rec.topics[name] = t.select(t.stamp <= end)
    write_bag(rec, inputs / "clean.mcap")
    mcap = next((inputs / "clean.mcap").glob("*.mcap"))
    truth = rec["/ground_truth/odom"]
    return Ctx(inputs, rec, mcap.read_bytes(), mcap.name, (inputs / "clean.mcap" / "metadata.yaml").read_bytes(),
               (np.asarray(truth.stamp), np.asarray(truth["position"], float)))


def baselines(ctx: Ctx, work: Path) -> list[str]:
    """The clean bag through check and every estimator used: the reference for 'noticed nothing' and 'far from
    the truth'. Returns lines for the report."""
    lines = []
    rc, out, err, secs = run_cli(["check", str(ctx.inputs / "clean.mcap")], 60)
    ctx.check_base = check_findings(out)
    lines.append(f"- `check` on the clean bag: exit {rc}, findings {sorted(f'{a} {b} {c}' for a, b, c in ctx.check_base)}")
    for e in ("ekf", "smoother", "amcl", "smoother-fixed-lag"):
        o = work / f"baseline-{e}.mcap"
        rc, out, err, secs = run_cli(["estimate", e, str(ctx.inputs / "clean.mcap"), "-o", str(o)], 180)
        if rc != 0:
            lines.append(f"- `estimate {e}` on the clean bag FAILED (exit {rc}): {err.strip()[-300:]}")
            continue
        bad, end_err = inspect_estimate(o.with_suffix(".npz"), ctx.truth_end)
        ctx.end_err_base[e] = end_err if end_err is not None else 0.0
        summary = next((l for l in out.splitlines() if "states" in l), "").split("; wrote")[0]
        lines.append(f"- `estimate {e}` on the clean bag: {summary}; end point {end_err:.2f} m from the truth"
                     + (f"; PROBLEM: {bad}" if bad else "") + f" ({secs:.1f} s)")
    return lines


def shell(argv: list[str], cwd: str = str(ROOT)) -> str:
    return f"cd {shlex.quote(cwd)} && {ROOT}/.venv/bin/python -m graphfuse " + " ".join(shlex.quote(a) for a in argv)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="folder for audit.md, tries.json, inputs/ and cases/")
    ap.add_argument("--areas", default="abcdef", help="which areas to run (default all: abcdef)")
    ap.add_argument("--budget", type=float, default=1440.0, help="seconds; variants not started by then are skipped")
    ap.add_argument("--only", default="", help="run only variants whose id contains this text")
    args = ap.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))     # unwind: the temporary folder is removed
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    if (out / "cases").exists():
        shutil.rmtree(out / "cases")
    t_start = time.monotonic()
    args.head_start = git_state()
    ctx = setup(out)
    work = Path(tempfile.mkdtemp(prefix="graphfuse-audit-"))
    cache: dict = {}
    try:
        base_lines = baselines(ctx, work)
        print("\n".join(base_lines), flush=True)
        builders = {"a": area_a, "b": area_b, "c": area_c, "d": area_d, "e": area_e, "f": area_f}
        variants = [v for a in args.areas for v in builders[a](ctx) if args.only in v.vid]
        ids = [v.vid for v in variants]
        dup = {i for i in ids if ids.count(i) > 1}
        if dup:
            raise SystemExit(f"duplicate variant ids: {sorted(dup)}")
        n_cmds = sum(len(v.cmds) for v in variants)
        print(f"{len(variants)} variants, {n_cmds} tries", flush=True)
        tries, skipped, setup_errors = [], [], []
        done = 0
        for v in variants:
            if time.monotonic() - t_start > args.budget:
                skipped.append(v.vid)
                continue
            res = run_variant(v, ctx, work, cache)
            shutil.rmtree(work / v.vid, ignore_errors=True)
            (work / f"{v.vid}.npz").unlink(missing_ok=True)      # '-o {d}' puts its log beside the folder
            for r in res:
                if "setup_error" in r:
                    setup_errors.append(r)
                    continue
                tries.append(r)
                done += 1
                mark = "" if r["status"] == "ok" else f"  <-- {r['status']}"
                obs = f"  [{'; '.join(k for k, _ in r['observations'])}]" if r["observations"] else ""
                print(f"[{done:4d}/{n_cmds}] {time.monotonic() - t_start:6.0f}s {v.vid:44s} {r['label']:28s} "
                      f"exit {r['rc']}{mark}{obs}", flush=True)
        # rerun every failing try once more (fresh inputs): a failure that does not come back is marked (others edit
        # the working tree while the audit runs)
        by_id = {v.vid: v for v in variants}
        fails = [r for r in tries if r["problems"]]
        for vid in sorted({r["variant"] for r in fails}):
            v = by_id[vid]
            mine = {r["label"]: r for r in fails if r["variant"] == vid}
            again = run_variant(Variant(v.vid, v.area, v.desc, v.build, [c for c in v.cmds if c.label in mine]), ctx,
                                work / "recheck", cache)
            shutil.rmtree(work / "recheck", ignore_errors=True)
            for r2 in again:
                r = mine.get(r2.get("label"))
                if r is None:
                    continue
                if "setup_error" in r2:
                    r["recheck"] = f"could not rebuild: {r2['setup_error']}"
                elif set(r2["problems"]) == set(r["problems"]):
                    r["recheck"] = "reproduced"
                else:                             # the rerun's answer counts; the first one is kept aside
                    r["recheck"] = f"NOT reproduced on a rerun (now: {r2['status']}, exit {r2['rc']})"
                    r["first_run"] = {k: r[k] for k in ("rc", "problems", "observations", "stderr_tail")}
                    for k in ("rc", "problems", "observations", "status", "stdout_tail", "stderr_tail", "seconds",
                              "end_error_m"):
                        if k in r2:
                            r[k] = r2[k]
            status = ", ".join(f"{k}: {r.get('recheck')}" for k, r in mine.items())
            print(f"recheck {vid}: {status}", flush=True)
        # rebuild the inputs of every failing or notable variant under OUT/cases so the commands reproduce it
        keep = {r["variant"] for r in tries if r["problems"] or r["observations"]}
        for vid in sorted(keep):
            d = out / "cases" / vid
            d.mkdir(parents=True)
            by_id[vid].build(d, rng_for(vid))
        for r in tries:
            case = str(out / "cases" / r["variant"])

            def fix(text, case=case, vid=r["variant"]):
                return text.replace(str(work / "recheck" / vid), case).replace(str(work / vid), case).replace("{d}", case).replace("{in}", str(out / "inputs"))
            r["problems"] = {k: fix(t) for k, t in r["problems"].items()}
            r["observations"] = [(k, fix(t)) for k, t in r["observations"]]
            if "first_run" in r:
                r["first_run"]["problems"] = {k: fix(t) for k, t in r["first_run"]["problems"].items()}
            r["argv_case"] = [a.replace(str(work / r["variant"]), str(out / "cases" / r["variant"])) for a in r["argv"]]
            cwd = r["cwd"].replace(str(work / r["variant"]), str(out / "cases" / r["variant"]))
            r["reproduce"] = shell(r["argv_case"], cwd) if r["variant"] in keep else None
        runtime = time.monotonic() - t_start
        report = render(tries, skipped, setup_errors, base_lines, runtime, args)
        (out / "audit.md").write_text(report)
        (out / "tries.json").write_text(json.dumps({"runtime_s": round(runtime, 1), "seed": SEED, "skipped": skipped,
                                                    "setup_errors": setup_errors, "tries": tries}, indent=1,
                                                   default=str))
        print("\n" + report)
        print(f"wrote {out / 'audit.md'} and {out / 'tries.json'}")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


COLS = ("traceback", "silent wrong", "lost/half-written")


def git_state() -> str:
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                           capture_output=True, text=True).stdout.strip()
    return head + (f" + uncommitted changes in {len(dirty.splitlines())} tracked files" if dirty else "")


def render(tries, skipped, setup_errors, base_lines, runtime, args) -> str:
    end = git_state()
    state = args.head_start if end == args.head_start else f"{args.head_start} at the start, {end} at the end"
    L = ["# graphfuse bad-input audit", "",
         f"graphfuse working tree: {state}; seed {SEED}; areas {args.areas}; {len(tries)} tries in "
         f"{runtime / 60:.1f} min (one process at a time).", "",
         "| area | tries | tracebacks | silent wrong | lost/half-written |", "|---|---:|---:|---:|---:|"]
    tot = [0, 0, 0, 0]
    for a, title in AREAS.items():
        rs = [r for r in tries if r["area"] == a]
        if not rs and a not in args.areas:
            continue
        row = [len(rs)] + [sum(1 for r in rs if c in r["problems"]) for c in COLS]
        tot = [x + y for x, y in zip(tot, row)]
        L.append(f"| {title} | {row[0]} | {row[1]} | {row[2]} | {row[3]} |")
    L.append(f"| **all** | **{tot[0]}** | **{tot[1]}** | **{tot[2]}** | **{tot[3]}** |")
    ok = sum(1 for r in tries if not r["problems"])
    L += ["", f"{ok} of {len(tries)} tries ok. A try can count in more than one column."]
    if skipped:
        L.append(f"\nSkipped (time budget): {len(skipped)} variants: {', '.join(skipped)}")
    if setup_errors:
        L.append("\nVariants the audit could not build (not counted):")
        L += [f"- {r['variant']}: {r['setup_error']}" for r in setup_errors]
    L += ["", "Clean-bag baselines:", *base_lines, "", "## Failing tries", ""]
    fails = [r for r in tries if r["problems"]]
    if not fails:
        L.append("None.")
    for c in COLS:
        fs = [r for r in fails if c in r["problems"]]
        if not fs:
            continue
        L += [f"### {c} ({len(fs)})", ""]
        for r in fs:
            L.append(f"- **{r['variant']}** `{r['label']}` (exit {r['rc']}): {r['desc']}  ")
            L.append(f"  problem: {r['problems'][c]}  ")
            if r.get("recheck"):
                L.append(f"  rerun: {r['recheck']}  ")
            L.append(f"  reproduce: `{r['reproduce']}`")
        L.append("")
    flaky = [r for r in tries if "first_run" in r]
    if flaky:
        L += [f"### not reproduced on a rerun ({len(flaky)}; counted by the rerun's answer above)", "",
              "Failures of the first run that did not come back when the same try ran again at the end (the working "
              "tree was being edited while the audit ran):", ""]
        for r in flaky:
            first = "; ".join(f"{k}: {t}" for k, t in r["first_run"]["problems"].items())
            L.append(f"- **{r['variant']}** `{r['label']}`: first run exit {r['first_run']['rc']}: {first}; "
                     f"rerun: exit {r['rc']}, {r['status']}")
        L.append("")
    obs = [(r, k, t) for r in tries for k, t in r["observations"]]
    L += ["## Observations (not failures by the rules above)", ""]
    if not obs:
        L.append("None.")
    kinds = sorted({k for _, k, _ in obs})
    for k in kinds:
        items = [(r, t) for r, kk, t in obs if kk == k]
        L += [f"### {k} ({len(items)})", ""]
        for r, t in items:
            L.append(f"- **{r['variant']}** `{r['label']}` (exit {r['rc']}): {r['desc']}: {t}  ")
            L.append(f"  reproduce: `{r['reproduce']}`")
        L.append("")
    return "\n".join(L) + "\n"


if __name__ == "__main__":
    sys.exit(main())
