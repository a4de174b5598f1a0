"""Planning a study: the code version and job keys (hashes of every input), `Job` / `BagJob` / `Plan`,
`plan_study`, whether a job is up to date (`is_done`), and `write_plan` (results/<study>/study.json)."""
from __future__ import annotations

import dataclasses
import hashlib
import importlib
import importlib.util
import json
import os
from dataclasses import asdict, dataclass
from importlib.metadata import entry_points
from pathlib import Path

from graphfuse import registry
from graphfuse.atomic import atomic_write_text
from graphfuse.config import ConfigError
from graphfuse.errors import GraphfuseError
from graphfuse.plain import to_plain
from graphfuse.study.spec import REPO_ROOT, EstimatorSpec, FaultCase, RecordingSpec, Study

RECORDED = "recorded"           # the case folder of a recording's jobs: results/<study>/<recording>/recorded/<est>/
TRUTH_DRIVEN = "truth-driven"   # the case folder of a mission's truth-driven run: <mission>/truth-driven/truth/
TRUTH = "truth"                 # its estimator name (the controller steers on the true pose: the upper bound)


# --------------------------------------------------------------------------------------------- hashing
def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _file_sha(path: str | None) -> str:
    return _sha(Path(path).read_bytes()) if path else ""


def _bag_sha(path: str) -> str:
    """A bag's content hash: the file (ROS 1 bag, MCAP), or every file of a rosbag2 folder."""
    p = Path(path)
    h = hashlib.sha256()
    for f in sorted(p.rglob("*")) if p.is_dir() else [p]:
        if f.is_file():
            h.update(str(f.relative_to(p) if p.is_dir() else f.name).encode() + b"\0")
            with open(f, "rb") as fh:
                for chunk in iter(lambda: fh.read(1 << 20), b""):
                    h.update(chunk)
    return h.hexdigest()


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
    reference: str = ""           # a recording's reference (ReferenceSpec as sorted JSON); "" for a scenario
    recorded: bool = False        # a recorded bag (scenario/scenario_path are the recording's name and bag)
    mission: bool = False         # a closed-loop mission: drive_mission on the estimator's streaming form (no bag)
    reference_dir: str = ""       # a mission job: the folder of the truth-driven job of the same mission and seed
    reference_key: str = ""       # ... and its key
    repair: bool = False          # the case repairs the bag after injecting its faults (graphfuse.repair)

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
    recordings: list[RecordingSpec] = dataclasses.field(default_factory=list)    # the ones that run
    missions: list[str] = dataclasses.field(default_factory=list)         # the mission scenarios (closed loop)
    mission_skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)   # (estimator, why)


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
    names, entries, notes = resolve_estimators(study) if study.scenarios else ([], {}, [])
    if study.scenarios and not names:
        raise GraphfuseError(f"{study.path}: no estimator to run" + (f" ({'; '.join(notes)})" if notes else ""))
    jobs, bags, na = [], {}, []
    scen_names, missions, mission_notes, mission_skipped = [], [], [], {}
    for sp in study.scenarios:
        sname = _scenario_name(sp)
        if sname in scen_names:
            raise ConfigError(f"{study.path}: scenarios: two scenarios are named '{sname}'")
        scen_names.append(sname)
        seeds = study.seeds or [_scenario_seed(sp)]
        if _is_mission(sp):
            missions.append(sname)
            jobs += _mission_jobs(study, sp, sname, seeds, names, entries, results_dir, na, mission_notes,
                                  mission_skipped)
            continue
        for seed in seeds:
            bag_key = _sha(f"{_file_sha(sp)}|{seed}|{code_version()}".encode())[:12]
            bag = BagJob(sp, seed, str(results_dir / "bags" / f"{sname}-seed{seed}-{bag_key}.mcap"))
            bags[bag.bag_path] = bag
            for case in study.faults:
                for est in names:
                    chosen = _case_config(study, case, est, sp, na)
                    if chosen is None:
                        continue
                    config, options = chosen
                    seed_dir = "" if not study.seeds or len(seeds) == 1 else f"seed{seed}"
                    out = results_dir / sname / case.name / est
                    out = out / seed_dir if seed_dir else out
                    job = Job(study.name, sname, sp, seed, case.name, tuple(case.inject), est, entries[est], config,
                              tuple(sorted(options.items())), tuple(sorted(study.evaluation.items())), str(out),
                              bag.bag_path, repair=case.repair)
                    jobs.append(_with_key(job))
    for f, e in na:
        notes.append(f"case '{f}' does not apply to '{e}': it changes estimator configs and has no variant for it")
    for e, why in mission_skipped.items():
        notes.append(f"estimator '{e}' skipped on the missions ({', '.join(missions)}): {why}")
    notes += mission_notes
    rec_jobs, recordings = _recording_jobs(study, results_dir, scen_names, notes)
    jobs += rec_jobs
    names = names + [j.estimator for j in rec_jobs if j.estimator not in names]
    if not jobs:
        raise GraphfuseError(f"{study.path}: nothing to run" + (f" ({'; '.join(notes)})" if notes else ""))
    return Plan(study, results_dir, jobs, list(bags.values()), notes, na, scen_names, names, recordings, missions,
                list(mission_skipped.items()))


def _is_mission(path: str) -> bool:
    from graphfuse.sim import load_scenario
    from graphfuse.sim.scenario import has_mission
    return has_mission(load_scenario(path))


def not_causal(spec: dict) -> str:
    """Why a fault spec cannot be applied in closed loop ("" when it can): drive_mission refuses it."""
    from graphfuse.sim.closed_loop import CAUSAL_FAULTS, NOT_CAUSAL
    kind = spec.get("kind", "")
    if kind in NOT_CAUSAL:
        return f"{kind} is not causal ({NOT_CAUSAL[kind]})"
    if kind not in CAUSAL_FAULTS:
        return f"{kind} is not known to be causal (closed loop applies {', '.join(CAUSAL_FAULTS)})"
    return ""


def _case_config(study: Study, case, est: str, sp: str, na: list) -> tuple[str | None, dict] | None:
    """The config file and options of estimator `est` in `case` (its variant over the study's estimator spec);
    None when the case only changes configs and has no variant for it (recorded in `na`)."""
    base = study.estimator_specs.get(est) or EstimatorSpec(est)
    variant = case.variants.get(est)
    if not case.inject and case.variants and variant is None:
        if (case.name, est) not in na:
            na.append((case.name, est))
        return None
    config = (variant or {}).get("config") or base.config
    options = {k: _substitute(v, sp) for k, v in {**base.options, **(variant or {}).get("options", {})}.items()}
    return config, options


def _mission_jobs(study: Study, sp: str, sname: str, seeds: list[int], names: list[str], entries: dict,
                  results_dir: Path, na: list, notes: list[str], skipped: dict) -> list[Job]:
    """A mission scenario: per seed one truth-driven job (the upper bound; faults do not apply to it), and per
    case x estimator x seed one closed-loop job on the estimator's streaming form. An estimator without one is
    skipped (`skipped`: estimator -> why), a case with a fault that is not causal does not apply (a note)."""
    jobs = []
    multi = len(seeds) > 1
    streaming = []
    for est in names:
        spec = study.estimator_specs.get(est)
        try:
            loaded = load_estimator(est, spec.entry if spec else "")
            reason = loaded.no_stream() if hasattr(loaded, "no_stream") else ""    # an estimator may say why not
            has = hasattr(loaded, "stream") and not reason
        except Exception as e:          # resolve_estimators loaded it already; be safe
            has, why = False, f"it could not be loaded ({type(e).__name__}: {e})"
        else:
            why = f"it has no streaming form: {reason or 'not yet (stream(static, config)); it runs once it has one'}"
        if has:
            streaming.append(est)
        else:
            skipped.setdefault(est, why)
    cases = []
    for case in study.faults:
        refused = [r for r in (not_causal(f) for f in case.inject) if r]
        if case.repair:
            refused.append("repair = true needs the whole recorded bag (not causal)")
        if refused:
            notes.append(f"case '{case.name}' does not apply to the mission '{sname}': {'; '.join(refused)}")
            continue
        cases.append(case)
    evaluation = tuple(sorted(study.evaluation.items()))
    for seed in seeds:
        seed_dir = f"seed{seed}" if multi else ""
        out = results_dir / sname / TRUTH_DRIVEN / TRUTH
        truth = _with_key(Job(study.name, sname, sp, seed, TRUTH_DRIVEN, (), TRUTH, "", None, (), evaluation,
                              str(out / seed_dir if seed_dir else out), "", mission=True))
        jobs.append(truth)
        for case in cases:
            for est in streaming:
                chosen = _case_config(study, case, est, sp, na)
                if chosen is None:
                    continue
                config, options = chosen
                out = results_dir / sname / case.name / est
                jobs.append(_with_key(Job(study.name, sname, sp, seed, case.name, tuple(case.inject), est,
                                          entries[est], config, tuple(sorted(options.items())), evaluation,
                                          str(out / seed_dir if seed_dir else out), "", mission=True,
                                          reference_dir=truth.out_dir, reference_key=truth.key)))
    return jobs


def reference_json(rec: RecordingSpec) -> str:
    return json.dumps(dataclasses.asdict(rec.reference), sort_keys=True) if rec.reference else ""


def _recording_jobs(study: Study, results_dir: Path, scenario_names: list[str], notes: list[str]):
    """One job per recording x estimator; a recording whose bag is absent, and an estimator that cannot be loaded,
    are skipped with a note."""
    jobs, running = [], []
    for rec in study.recordings:
        if rec.name in scenario_names:
            raise ConfigError(f"{study.path}: recording '{rec.name}' has the name of a scenario of the study; "
                              f"expected a name of its own (it is its results folder)")
        if rec.missing:
            notes.append(f"recording '{rec.name}' skipped: {rec.missing}")
            continue
        ran = False
        for est in rec.estimators:
            spec = rec.estimator_specs.get(est) or EstimatorSpec(est)
            try:
                load_estimator(est, spec.entry)
            except Exception as e:
                notes.append(f"recording '{rec.name}': estimator '{est}' skipped: it could not be loaded "
                             f"({type(e).__name__}: {' '.join(str(e).split())})")
                continue
            job = Job(study.name, rec.name, rec.bag, 0, RECORDED, (), est, spec.entry or _entry_of(est), spec.config,
                      tuple(sorted(spec.options.items())), tuple(sorted(study.evaluation.items())),
                      str(results_dir / rec.name / RECORDED / est), rec.bag, reference=reference_json(rec),
                      recorded=True)
            jobs.append(_with_key(job))
            ran = True
        if ran:
            running.append(rec)
    return jobs, running


def _substitute(value, scenario_path: str):
    """"{scenario}" in a string option is the job's scenario file (e.g. for a map drawn from its world)."""
    return value.replace("{scenario}", scenario_path) if isinstance(value, str) else value


def job_key(job: Job) -> str:
    scenario = _bag_sha(job.scenario_path) if job.recorded else _file_sha(job.scenario_path)
    inputs = {"scenario": scenario, "seed": job.seed, "inject": list(job.inject),
              "estimator": job.estimator, "entry": job.entry, "config": _file_sha(job.config_path),
              "options": [list(p) for p in job.options], "evaluation": [list(p) for p in job.evaluation],
              "code": code_version(job.entry)}
    if job.recorded:
        ref = json.loads(job.reference) if job.reference else {}
        inputs.update(reference=ref, reference_tum=_file_sha(ref.get("tum")))
    if job.mission:
        inputs.update(closed_loop=True, reference_key=job.reference_key)
    if job.repair:
        inputs.update(repair=True)      # the corrections follow from the bag, the faults and the code (all keyed)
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


# --------------------------------------------------------------------------------------------- study.json
def _display_path(path: str) -> str:
    """Relative to the repository when inside it, so a committed file does not carry one machine's paths."""
    try:
        return str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def _fault_json(f: FaultCase) -> dict:
    d = asdict(f)
    if not d.get("repair"):
        d.pop("repair", None)           # as before repairs existed: an unrepaired case's study.json is unchanged
    for v in d["variants"].values():
        if v.get("config"):
            v["config"] = _display_path(v["config"])
    return d


def _beside_path(path: str) -> str:
    """Relative to the repository even outside it (../shared/data/...: the real data lies beside the repository)."""
    try:
        return os.path.relpath(path, REPO_ROOT)
    except ValueError:
        return str(path)


def _recording_json(rec: RecordingSpec) -> dict:
    ref = dataclasses.asdict(rec.reference) if rec.reference else None
    if ref and ref.get("tum"):
        ref["tum"] = _beside_path(ref["tum"])
    return {"name": rec.name, "bag": _beside_path(rec.bag), "description": rec.description,
            "estimators": rec.estimators, "case": RECORDED, "reference": ref}


def write_plan(plan: Plan) -> None:
    """results/<study>/study.json: what the study is, so `graphfuse report` and the summary need only the folder."""
    data = {"name": plan.study.name, "file": _display_path(plan.study.path), "description": plan.study.description,
            "scenarios": plan.scenario_names, "faults": [_fault_json(f) for f in plan.study.faults],
            "estimators": plan.estimators, "notes": plan.notes,
            "not_applicable": [list(p) for p in plan.not_applicable],
            "recordings": [_recording_json(r) for r in plan.recordings],
            "missions": plan.missions, "mission_skipped": [list(p) for p in plan.mission_skipped],
            "jobs": [{"scenario": j.scenario, "seed": j.seed, "fault": j.fault, "estimator": j.estimator,
                      "dir": os.path.relpath(j.out_dir, plan.results_dir), "key": j.key} for j in plan.jobs]}
    atomic_write_text(plan.results_dir / "study.json", json.dumps(to_plain(data), indent=1, sort_keys=True))
