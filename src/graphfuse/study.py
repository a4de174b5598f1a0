"""Studies: scenarios x faults x estimators x seeds, run as pure jobs.

A study file (TOML, validated like every graphfuse config: errors name the file, the key, what was expected and
what was found):

    name = "default"                       # results go to <results>/<name>/
    description = "..."
    scenarios = ["straight_turn_straight", "loop.toml"]   # scenario files, relative to this file (.toml optional)
    seeds = []                             # empty: each scenario's own seed
    estimators = ["*"]                     # "*": every registered estimator (one that fails to import is skipped
                                           # with a note); or names
    [estimator.ekf]                        # optional base configuration of one estimator
    config = "../baselines/ekf/configs/sim_rover.yaml"   # relative to this file; absent: the estimator's default
    options = { record_gain = false }      # keyword options for load_config; "{scenario}" in a string option is
                                           # the job's scenario file (e.g. amcl's map drawn from its world)
    entry = "pkg.module:OBJECT"            # optional: an estimator object not (yet) registered as an entry point

    [evaluation]                           # optional graphfuse.metrics.EvaluationOptions
    max_gap_s = 0.5

    [[fault]]                              # one "fault" case: data faults and/or estimator config variants
    name = "imu_dropout"                   # the results folder name
    inject = ["dropout imu=12:22"]         # graphfuse.faults specs (strings or tables), applied in order
    [fault.estimator.ekf]                  # a config variant for this case (overrides the base config/options)
    options = { imu_variance_scale = 10.0 }

A case that only changes estimator configs (no `inject`) does not apply to an estimator it gives no variant for:
that cell is reported as "n/a", never silently run as a copy of the nominal case.

Jobs. Every (scenario, seed, fault, estimator) is a `Job`: a plain picklable record of its inputs. Its key is a
hash of the scenario file's content, the seed, the fault specs, the estimator (name, entry, config file content,
options), the evaluation options and the code version (a hash of the source files of graphfuse and of the
estimator's top-level package). `run_job` is pure: it reads the scenario's cached bag, checks it, injects the
faults, runs the estimator (truth split off first), evaluates, and renames the complete job folder into place
(`atomic_path`), so an interrupted job leaves nothing. A rerun skips a job whose folder holds the same key.
Jobs run on a local process pool, or with `scheduler` on a Dask distributed cluster (`Client(address)`; the
workers must see the same file system and have graphfuse installed).
"""
from __future__ import annotations

import concurrent.futures as cf
import contextlib
import dataclasses
import hashlib
import importlib
import importlib.util
import io
import json
import multiprocessing
import os
import shutil
import signal
import threading
import time
import traceback
from dataclasses import asdict, dataclass, field
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np

from graphfuse import registry
from graphfuse.atomic import atomic_path, atomic_write_text
from graphfuse.config import B, ConfigError, F, I, L, S, load_toml, validate
from graphfuse.errors import GraphfuseError
from graphfuse.estimate_log import Level
from graphfuse.io.results import (
    CheckFinding,
    CheckSummary,
    JobChecks,
    JobInfo,
    JobRecord,
)
from graphfuse.plain import to_plain

PACKAGE_DIR = Path(__file__).resolve().parent
REPO_ROOT = PACKAGE_DIR.parents[1]
DEFAULT_STUDY = "scenarios/study_default.toml"
JOB_FILES = ("metrics.json", "trajectory.tum", "log.npz", "series.npz")
NS = 1_000_000_000

STUDY_SCHEMA = {
    "name": S(help="results folder name"),
    "description": S(""),
    "scenarios": L(),
    "seeds": L([]),
    "estimators": L(["*"]),
    "workers": I(2, min=1, max=256),
}
ESTIMATOR_SCHEMA = {"config": S(""), "options": None, "entry": S("")}   # options: free table, checked below
VARIANT_SCHEMA = {"config": S(""), "options": None}
FAULT_SCHEMA = {"name": S(), "description": S(""), "inject": L([]), "estimator": None}
EVALUATION_SCHEMA = {
    "max_gap_s": F(0.5, min=1e-6), "align_se2": B(True), "rpe_delta_m": F(1.0, min=1e-6),
    "confidence": F(0.95, min=0.5, max=0.9999), "whiteness_lags": I(10, min=1, max=1000),
    "lag_max_s": F(1.0, min=1e-3, max=60.0), "recovery_quantile": F(1.0, min=0.5, max=1.0),
    "recovery_hold_s": F(1.0, min=0.0, max=600.0),
}
_SAFE_NAME = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-+."


# --------------------------------------------------------------------------------------------- study file
@dataclass
class EstimatorSpec:
    name: str
    config: str | None = None      # absolute path or None (the estimator's default)
    options: dict = field(default_factory=dict)
    entry: str = ""


@dataclass
class FaultCase:
    name: str
    description: str = ""
    inject: list = field(default_factory=list)       # canonical fault spec dicts
    variants: dict = field(default_factory=dict)     # estimator -> {"config": path|None, "options": {...}}


@dataclass
class Study:
    name: str
    path: str
    description: str
    scenarios: list[str]           # absolute paths
    seeds: list[int]
    estimators: list[str]          # as written ("*" allowed)
    estimator_specs: dict          # name -> EstimatorSpec (base configs)
    faults: list[FaultCase]
    evaluation: dict
    workers: int = 2


def _where(path: Path, key: str) -> str:
    return f"{path}: {key}"


def _table(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise ConfigError(f"{where}: expected a table, found {type(value).__name__} {value!r}")
    return value


def _options(value, where: str) -> dict:
    if value is None:
        return {}
    value = _table(value, where)
    for k, v in value.items():
        if not isinstance(v, (int, float, bool, str, list)):
            raise ConfigError(f"{where}.{k}: expected a number, boolean, string or list, found "
                              f"{type(v).__name__} {v!r}")
    return dict(value)


def _rel_path(base: Path, text: str, where: str, suffix: str = "") -> str:
    p = Path(text)
    if not p.is_absolute():
        p = base / p
    if suffix and not p.exists() and p.suffix != suffix:
        p = p.with_name(p.name + suffix)
    if not p.is_file():
        raise ConfigError(f"{where}: expected an existing file, found '{text}' ({p} does not exist)")
    return str(p.resolve())


def _check_name(name: str, where: str) -> str:
    if not name or any(c not in _SAFE_NAME for c in name) or name.startswith("."):
        raise ConfigError(f"{where}: expected a folder name of letters, digits and _-+. (not starting with '.'), "
                          f"found {name!r}")
    return name


def load_study(path: str | Path) -> Study:
    """Read and validate a study file (see the module docstring)."""
    from graphfuse.faults import parse_fault_spec

    path = Path(path).resolve()
    doc = load_toml(path)
    base = path.parent
    top = {k: v for k, v in doc.items() if k not in ("estimator", "fault", "evaluation")}
    for k in top:
        if k not in STUDY_SCHEMA:
            raise ConfigError(f"{path}: unknown key '{k}' (known keys: "
                              f"{', '.join(sorted([*STUDY_SCHEMA, 'estimator', 'fault', 'evaluation']))})")
    top = validate({"name": path.stem.removeprefix("study_"), **top}, STUDY_SCHEMA, str(path))
    _check_name(top["name"], _where(path, "name"))
    if not top["scenarios"]:
        raise ConfigError(f"{path}: scenarios: expected a non-empty list of scenario files, found []")
    scenarios = []
    for i, s in enumerate(top["scenarios"]):
        if not isinstance(s, str):
            raise ConfigError(f"{path}: scenarios[{i}]: expected a scenario file name, found {type(s).__name__} {s!r}")
        scenarios.append(_rel_path(base, s, _where(path, f"scenarios[{i}]"), ".toml"))
    seeds = []
    for i, s in enumerate(top["seeds"]):
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ConfigError(f"{path}: seeds[{i}]: expected an integer >= 0, found {type(s).__name__} {s!r}")
        seeds.append(s)
    names = []
    for i, e in enumerate(top["estimators"]):
        if not isinstance(e, str) or not e:
            raise ConfigError(f"{path}: estimators[{i}]: expected an estimator name or \"*\", found {e!r}")
        names.append(e)
    if not names:
        raise ConfigError(f"{path}: estimators: expected a non-empty list (\"*\" for every estimator), found []")

    specs = {}
    for name, value in _table(doc.get("estimator", {}), _where(path, "estimator")).items():
        where = _where(path, f"estimator.{name}")
        v = _table(value, where)
        if not set(v) <= set(ESTIMATOR_SCHEMA):
            _unknown(v, ESTIMATOR_SCHEMA, where)
        checked = validate({k: x for k, x in v.items() if k != "options"}, {"config": S(""), "entry": S("")}, where)
        specs[name] = EstimatorSpec(name, _rel_path(base, checked["config"], f"{where}.config")
                                    if checked["config"] else None,
                                    _options(v.get("options"), f"{where}.options"), checked["entry"])

    faults, seen = [], set()
    items = doc.get("fault", [{"name": "nominal"}])
    if not isinstance(items, list):
        raise ConfigError(f"{path}: fault: expected an array of tables ([[fault]]), found {type(items).__name__}")
    for i, item in enumerate(items):
        where = _where(path, f"fault[{i}]")
        item = _table(item, where)
        if not set(item) <= set(FAULT_SCHEMA):
            _unknown(item, FAULT_SCHEMA, where)
        f = validate({k: x for k, x in item.items() if k != "estimator"},
                     {k: s for k, s in FAULT_SCHEMA.items() if s is not None}, where)
        name = _check_name(f["name"], f"{where}.name")
        if name in seen:
            raise ConfigError(f"{where}.name: expected a unique case name, found a second '{name}'")
        seen.add(name)
        inject = [parse_fault_spec(s, where=f"{where}.inject[{j}]").spec() for j, s in enumerate(f["inject"])]
        variants = {}
        for est, var in _table(item.get("estimator", {}), f"{where}.estimator").items():
            w = f"{where}.estimator.{est}"
            var = _table(var, w)
            if not set(var) <= set(VARIANT_SCHEMA):
                _unknown(var, VARIANT_SCHEMA, w)
            cfg = validate({k: x for k, x in var.items() if k != "options"}, {"config": S("")}, w)["config"]
            variants[est] = {"config": _rel_path(base, cfg, f"{w}.config") if cfg else None,
                             "options": _options(var.get("options"), f"{w}.options")}
        faults.append(FaultCase(name, f["description"], inject, variants))
    evaluation = validate(doc.get("evaluation", {}), EVALUATION_SCHEMA, _where(path, "evaluation"))
    return Study(top["name"], str(path), top["description"], scenarios, seeds, names, specs, faults, evaluation,
                 top["workers"])


def _unknown(doc: dict, schema: dict, where: str):
    for k in doc:
        if k not in schema:
            raise ConfigError(f"{where}: unknown key '{k}' (known keys: {', '.join(sorted(schema))})")
    raise AssertionError("unreachable")


def find_default_study() -> Path:
    """scenarios/study_default.toml in the current folder, else in the repository graphfuse is installed from."""
    for base in (Path.cwd(), REPO_ROOT):
        p = base / DEFAULT_STUDY
        if p.is_file():
            return p
    raise GraphfuseError(f"no default study: {DEFAULT_STUDY} is neither in {Path.cwd()} nor in {REPO_ROOT}")


def named_toml(arg: str, kind: str) -> Path:
    """A scenario or study given as a file or by name: `loop` -> scenarios/loop.toml, `default` ->
    scenarios/study_default.toml, looked up in the current folder, then in the repository's."""
    p = Path(arg)
    if p.is_file():
        return p
    patterns = ("study_{}.toml", "{}.toml") if kind == "study" else ("{}.toml",)
    for base in (Path.cwd(), REPO_ROOT):
        for pattern in patterns:
            cand = base / "scenarios" / pattern.format(arg)
            if cand.is_file():
                return cand
    names = ", ".join(toml_names(kind)) or "none"
    raise GraphfuseError(f"no {kind} '{arg}': not a file, and no scenarios/{patterns[0].format(arg)} (names: {names})")


def toml_names(kind: str) -> list[str]:
    """The scenario (or study) names the repository ships, for --help and errors."""
    folder = REPO_ROOT / "scenarios"
    files = sorted(folder.glob("*.toml")) if folder.is_dir() else []
    if kind == "study":
        return [f.stem[len("study_"):] for f in files if f.stem.startswith("study_")]
    return [f.stem for f in files if not f.stem.startswith("study_")]


# --------------------------------------------------------------------------------------------- hashing
def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_sha(path: str | None) -> str:
    return _sha(Path(path).read_bytes()) if path else ""


def _tree_hash(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.suffix in (".py", ".toml", ".yaml", ".yml", ".json") and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(root)).encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


_CODE_CACHE: dict[str, str] = {}


def code_version(entry: str = "") -> str:
    """Hash of graphfuse's source files, and of the top-level package that holds the estimator `entry`."""
    tops = ["graphfuse"]
    if entry:
        tops.append(entry.split(":")[0].split(".")[0])
    parts = []
    for top in sorted(set(tops)):
        if top not in _CODE_CACHE:
            spec = importlib.util.find_spec(top)
            if spec is None:
                _CODE_CACHE[top] = "missing"
            elif spec.submodule_search_locations:
                _CODE_CACHE[top] = _tree_hash(Path(list(spec.submodule_search_locations)[0]))
            else:
                _CODE_CACHE[top] = _file_sha(spec.origin)
        parts.append(f"{top}={_CODE_CACHE[top]}")
    return _sha(";".join(parts).encode())[:16]


def _entry_of(name: str) -> str:
    """The registered entry point ("module:attr") of an estimator, "" if it is not registered."""
    for ep in entry_points(group=registry.GROUP):
        if ep.name == name:
            return ep.value
    return ""


def load_estimator(name: str, entry: str = ""):
    """An estimator object: from `entry` ("module:attr") when given, else through the registry."""
    if not entry:
        return registry.get(name)
    module, _, attr = entry.partition(":")
    obj = importlib.import_module(module)
    for part in attr.split(".") if attr else ():
        obj = getattr(obj, part)
    return obj


# --------------------------------------------------------------------------------------------- jobs
@dataclass(frozen=True)
class BagJob:
    scenario_path: str
    seed: int
    bag_path: str


@dataclass(frozen=True)
class Job:
    study: str
    scenario: str                 # scenario name (results folder)
    scenario_path: str
    seed: int
    fault: str                    # case name (results folder)
    inject: tuple                 # fault specs (dicts), applied in order
    estimator: str
    entry: str                    # "module:attr" or "" (registry)
    config_path: str | None
    options: tuple                # sorted (key, value) pairs
    evaluation: tuple             # sorted (key, value) pairs of EvaluationOptions
    out_dir: str
    bag_path: str
    key: str = ""

    @property
    def label(self) -> str:
        return f"{self.scenario}/{self.fault}/{self.estimator}" + (f" seed {self.seed}" if self.seed else "")


@dataclass
class Plan:
    study: Study
    results_dir: Path
    jobs: list[Job]
    bags: list[BagJob]
    notes: list[str]                        # estimators skipped, cases that do not apply
    not_applicable: list[tuple[str, str]]   # (fault, estimator)
    scenario_names: list[str]
    estimators: list[str]


def _scenario_name(path: str) -> str:
    text = Path(path).read_text()
    import tomllib
    try:
        name = tomllib.loads(text).get("name")
    except tomllib.TOMLDecodeError:
        name = None
    return name if isinstance(name, str) and name else Path(path).stem


def _scenario_seed(path: str) -> int:
    from graphfuse.sim import load_scenario
    return int(load_scenario(path)["seed"])


def resolve_estimators(study: Study) -> tuple[list[str], dict[str, str], list[str]]:
    """The estimators the study runs (names, their entries) and notes for the ones it skips."""
    wanted = []
    for n in study.estimators:
        if n == "*":
            wanted += [a for a in registry.available() if a not in wanted]
        elif n not in wanted:
            wanted.append(n)
    wanted += [n for n, s in study.estimator_specs.items() if s.entry and n not in wanted and "*" in study.estimators]
    names, entries, notes = [], {}, []
    for n in wanted:
        spec = study.estimator_specs.get(n)
        entry = spec.entry if spec and spec.entry else ""
        try:
            load_estimator(n, entry)
        except Exception as e:      # an estimator that cannot be imported is skipped, never fatal
            notes.append(f"estimator '{n}' skipped: it could not be loaded ({type(e).__name__}: "
                         f"{' '.join(str(e).split())})")
            continue
        names.append(n)
        entries[n] = entry or _entry_of(n)
    return names, entries, notes


def plan_study(study: Study, results_root: str | Path = "results") -> Plan:
    results_dir = Path(results_root).resolve() / study.name
    names, entries, notes = resolve_estimators(study)
    if not names:
        raise GraphfuseError(f"{study.path}: no estimator to run" + (f" ({'; '.join(notes)})" if notes else ""))
    jobs, bags, na = [], {}, []
    scen_names = []
    for sp in study.scenarios:
        sname = _scenario_name(sp)
        if sname in scen_names:
            raise ConfigError(f"{study.path}: scenarios: two scenarios are named '{sname}'")
        scen_names.append(sname)
        seeds = study.seeds or [_scenario_seed(sp)]
        for seed in seeds:
            bag_key = _sha(f"{_file_sha(sp)}|{seed}|{code_version()}".encode())[:12]
            bag = BagJob(sp, seed, str(results_dir / "bags" / f"{sname}-seed{seed}-{bag_key}.mcap"))
            bags[bag.bag_path] = bag
            for case in study.faults:
                for est in names:
                    base = study.estimator_specs.get(est) or EstimatorSpec(est)
                    variant = case.variants.get(est)
                    if not case.inject and case.variants and variant is None:
                        if (case.name, est) not in na:
                            na.append((case.name, est))
                        continue
                    config = (variant or {}).get("config") or base.config
                    options = {k: _substitute(v, sp) for k, v in
                               {**base.options, **(variant or {}).get("options", {})}.items()}
                    seed_dir = "" if not study.seeds or len(seeds) == 1 else f"seed{seed}"
                    out = results_dir / sname / case.name / est
                    out = out / seed_dir if seed_dir else out
                    job = Job(study.name, sname, sp, seed, case.name, tuple(case.inject), est, entries[est], config,
                              tuple(sorted(options.items())), tuple(sorted(study.evaluation.items())), str(out),
                              bag.bag_path)
                    jobs.append(_with_key(job))
    for f, e in na:
        notes.append(f"case '{f}' does not apply to '{e}': it changes estimator configs and has no variant for it")
    return Plan(study, results_dir, jobs, list(bags.values()), notes, na, scen_names, names)


def _substitute(value, scenario_path: str):
    """"{scenario}" in a string option is the job's scenario file (e.g. for a map drawn from its world)."""
    return value.replace("{scenario}", scenario_path) if isinstance(value, str) else value


def job_key(job: Job) -> str:
    inputs = {"scenario": _file_sha(job.scenario_path), "seed": job.seed, "inject": list(job.inject),
              "estimator": job.estimator, "entry": job.entry, "config": _file_sha(job.config_path),
              "options": [list(p) for p in job.options], "evaluation": [list(p) for p in job.evaluation],
              "code": code_version(job.entry)}
    return _sha(json.dumps(inputs, sort_keys=True, default=str).encode())[:20]


def _with_key(job: Job) -> Job:
    return dataclasses.replace(job, key=job_key(job))


def read_metrics(out_dir: str | Path) -> dict | None:
    p = Path(out_dir) / "metrics.json"
    try:
        return json.loads(p.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def is_done(job: Job) -> bool:
    m = read_metrics(job.out_dir)
    return bool(m and m.get("status") == "ok" and m.get("job", {}).get("key") == job.key)


# --------------------------------------------------------------------------------------------- execution
def make_bag(bag: BagJob) -> str:
    """Simulate a scenario and write its bag (atomically; nothing if it is already there)."""
    from graphfuse.io.bag import write_bag
    from graphfuse.sim import load_scenario, simulate

    if not Path(bag.bag_path).exists():
        write_bag(simulate(load_scenario(bag.scenario_path), seed=bag.seed), bag.bag_path)
    return bag.bag_path


def event_windows(faults: list, kidnaps: list, start_ns: int) -> list[tuple[int, int]]:
    """Windows [t0, t1] (ns) after which recovery is measured: input dropouts from the applied faults, and the
    instants of kidnaps (truth metadata, for evaluation only). Their times are seconds from the bag start."""
    out = [(start_ns + int(round(f["start"] * NS)), start_ns + int(round(f["end"] * NS)))
           for f in faults if f.get("kind") == "dropout"]
    out += [(start_ns + int(round(k["time"] * NS)),) * 2 for k in kidnaps]
    return sorted(out)


def _check_summary(report) -> CheckSummary:
    d = report.to_dict()
    return CheckSummary(d["summary"], [CheckFinding(f["level"], f["topic"], f["code"], f["message"])
                                       for f in d["findings"] if f["level"] != "ok"])


def run_job(job: Job) -> dict:
    """Run one job and rename its complete folder into place; returns a short status record."""
    from graphfuse.contracts import check_recording
    from graphfuse.estimate_log import EstimateLog
    from graphfuse.faults import apply_faults
    from graphfuse.io.bag import read_bag
    from graphfuse.io.tum import write_states_tum
    from graphfuse.metrics import EvaluationOptions, evaluate
    from graphfuse.io.rl_params import RlParams

    t_job = time.perf_counter()
    record = JobRecord(job=JobInfo(job.key, job.study, job.scenario, job.scenario_path, job.seed, job.fault,
                                   list(job.inject), job.estimator, job.entry, job.config_path, dict(job.options),
                                   code_version(job.entry)))
    log: EstimateLog | None = None
    try:
        rec = read_bag(job.bag_path)
        start_ns = rec.start_ns
        check_input = check_recording(rec)
        faulted = apply_faults(rec, list(job.inject))
        est = load_estimator(job.estimator, job.entry)
        cfg = est.load_config(job.config_path, **dict(job.options))
        rl = getattr(cfg, "params", None)
        check_faulted = check_recording(faulted, rl if isinstance(rl, RlParams) else None)
        inputs, truth = faulted.split_truth()      # truth for the evaluation only
        chatter = io.StringIO()       # an estimator's prints go to the record, not over the progress bar
        with contextlib.redirect_stdout(chatter), contextlib.redirect_stderr(chatter):
            t0 = time.perf_counter()
            log = registry.run_estimator(est, faulted, cfg)     # the one truth split: it never sees truth
            runtime = time.perf_counter() - t0
        applied = faulted.metadata.get("faults") or []
        windows = event_windows(applied, truth.metadata.get("kidnap") or [], start_ns)
        opts = EvaluationOptions(**dict(job.evaluation), dropouts=windows)
        m = evaluate(log, truth, opts, inputs)
        record = dataclasses.replace(
            record, status="ok", start_ns=int(start_ns), end_ns=int(rec.end_ns), faults_applied=applied,
            fault_windows_s=[[(a - start_ns) / NS, (b - start_ns) / NS] for a, b in windows], runtime_s=runtime,
            check=JobChecks(_check_summary(check_input), _check_summary(check_faulted)),
            diagnostics=_diagnostic_counts(log), resets=log.meta.get("resets"),
            estimator_output=chatter.getvalue()[-4000:], metrics=m)
        series = _series_arrays(m, truth, opts)
    except Exception as e:        # a failing estimator is a result to report, not a crash of the study
        record = dataclasses.replace(record, status="failed", error=f"{type(e).__name__}: {' '.join(str(e).split())}",
                                     traceback=traceback.format_exc(limit=8))
        series = None
    record.job_wall_s = time.perf_counter() - t_job
    with atomic_path(Path(job.out_dir)) as d:
        d.mkdir()
        if log is not None and series is not None:
            log.save(d / "log.npz")
            write_states_tum(d / "trajectory.tum", log.states)
            np.savez_compressed(d / "series.npz", **series)
        (d / "metrics.json").write_text(json.dumps(record.to_dict(), indent=1, sort_keys=True, allow_nan=False))
    return {"label": job.label, "status": record.status, "error": record.error}


def _diagnostic_counts(log) -> dict:
    d = log.diagnostics
    if d is None or len(d) == 0:
        return {}
    out: dict[str, int] = {}
    for lvl, src in zip(d.level.tolist(), d.source.tolist()):
        k = f"{Level(min(max(int(lvl), 0), 2)).name} {src}"
        out[k] = out.get(k, 0) + 1
    return out


def _series_arrays(m, truth, opts) -> dict:
    """What the report plots besides the log: the evaluation series and the truth at the same stamps."""
    from graphfuse.metrics import truth_from_recording

    tr = truth_from_recording(truth, opts)
    out = {"truth.t": tr.t, "truth.pose": tr.pose}
    for which in ("online", "smoothed"):
        tm = getattr(m, which)
        if tm is None or not tm.series:
            continue
        for k, v in tm.series.items():
            if isinstance(v, dict):
                for kk, vv in v.items():
                    out[f"{which}.{k}.{kk}"] = np.asarray(vv)
            else:
                out[f"{which}.{k}"] = np.asarray(v)
    for name in ("gyro_bias", "accel_bias"):
        if getattr(tr, name) is not None:
            out[f"truth.{name}.t"] = getattr(tr, name + "_t")
            out[f"truth.{name}"] = getattr(tr, name)
    return out


# --------------------------------------------------------------------------------------------- executors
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
        # key per job: a resubmitted identical job is the same task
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
    return item.key if isinstance(item, Job) else _sha(item.bag_path.encode())[:16]


# --------------------------------------------------------------------------------------------- the run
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
    needed = {j.bag_path for j in todo}
    bags = [b for b in plan.bags if b.bag_path in needed and not Path(b.bag_path).exists()]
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
        for r in executor.map_unordered(run_job, todo):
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
    keep = {Path(b.bag_path).name for b in plan.bags}
    for p in d.iterdir():
        if p.name not in keep and not p.name.startswith("."):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)


def _display_path(path: str) -> str:
    """Relative to the repository when inside it, so a committed file does not carry one machine's paths."""
    try:
        return str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def _fault_json(f: FaultCase) -> dict:
    d = asdict(f)
    for v in d["variants"].values():
        if v.get("config"):
            v["config"] = _display_path(v["config"])
    return d


def write_plan(plan: Plan) -> None:
    """results/<study>/study.json: what the study is, so `graphfuse report` and the summary need only the folder."""
    data = {"name": plan.study.name, "file": _display_path(plan.study.path), "description": plan.study.description,
            "scenarios": plan.scenario_names, "faults": [_fault_json(f) for f in plan.study.faults],
            "estimators": plan.estimators, "notes": plan.notes,
            "not_applicable": [list(p) for p in plan.not_applicable],
            "jobs": [{"scenario": j.scenario, "seed": j.seed, "fault": j.fault, "estimator": j.estimator,
                      "dir": os.path.relpath(j.out_dir, plan.results_dir), "key": j.key} for j in plan.jobs]}
    atomic_write_text(plan.results_dir / "study.json", json.dumps(to_plain(data), indent=1, sort_keys=True))
