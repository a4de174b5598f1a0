"""The study file: its dataclasses, `load_study` (validation with errors naming file, key, expected and found),
and how a scenario or study is found by name (`named_toml`, `toml_names`, `find_default_study`)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from graphfuse.config import B, ConfigError, F, I, L, S, V, load_toml, validate
from graphfuse.errors import GraphfuseError

PACKAGE_DIR = Path(__file__).resolve().parents[1]     # src/graphfuse (this file is src/graphfuse/study/spec.py)
REPO_ROOT = PACKAGE_DIR.parents[1]
DEFAULT_STUDY = "scenarios/study_default.toml"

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
FAULT_SCHEMA = {"name": S(), "description": S(""), "inject": L([]), "repair": B(False), "estimator": None}
EVALUATION_SCHEMA = {
    "max_gap_s": F(0.5, min=1e-6), "align_se2": B(True), "rpe_delta_m": F(1.0, min=1e-6),
    "confidence": F(0.95, min=0.5, max=0.9999), "whiteness_lags": I(10, min=1, max=1000),
    "lag_max_s": F(1.0, min=1e-3, max=60.0), "recovery_quantile": F(1.0, min=0.5, max=1.0),
    "recovery_hold_s": F(1.0, min=0.0, max=600.0),
}
RECORDING_SCHEMA = {"name": S(), "bag": S(), "description": S(""), "estimators": L(), "estimator": None,
                    "reference": None}
REFERENCE_SCHEMA = {"truth_topic": S(""), "tum": S(""), "target": V(None, None), "tolerance": F(None, min=0.0),
                    "frame": S(""), "what": S("")}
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
    repair: bool = False     # after the injection, `graphfuse.repair.repair_recording` corrects what it can


@dataclass
class ReferenceSpec:
    """What a recording is judged against: a trajectory (a topic of the bag, split off before the estimator runs
    like /ground_truth/*, or a TUM file) and/or an end-point target with its tolerance (a peer's regression
    criterion: the last position within `tolerance_m` of `target`)."""
    truth_topic: str = ""
    tum: str | None = None              # absolute path
    target: list[float] | None = None   # [x, y] or [x, y, z] in `frame`
    tolerance_m: float | None = None
    frame: str = ""
    what: str = ""                      # what the reference is (a peer's output, a motion-capture system, ...)


@dataclass
class RecordingSpec:
    """A recorded bag in a study: run with each of `estimators` (their configs in `estimator_specs`)."""
    name: str
    bag: str                            # absolute path; may not exist (then `missing` says so)
    description: str
    estimators: list[str]
    estimator_specs: dict               # name -> EstimatorSpec
    reference: ReferenceSpec | None = None
    missing: str = ""                   # why it cannot run (its bag is absent); "" when it can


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
    recordings: list[RecordingSpec] = field(default_factory=list)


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
    """Read and validate a study file (see the `graphfuse.study` docstring)."""
    from graphfuse.faults import parse_fault_spec

    path = Path(path).resolve()
    doc = load_toml(path)
    base = path.parent
    top = {k: v for k, v in doc.items() if k not in ("estimator", "fault", "evaluation", "recording")}
    for k in top:
        if k not in STUDY_SCHEMA:
            raise ConfigError(f"{path}: unknown key '{k}' (known keys: "
                              f"{', '.join(sorted([*STUDY_SCHEMA, 'estimator', 'fault', 'evaluation', 'recording']))})")
    top = validate({"name": path.stem.removeprefix("study_"), "scenarios": [], **top}, STUDY_SCHEMA, str(path))
    _check_name(top["name"], _where(path, "name"))
    recordings = _recordings(doc.get("recording", []), path)
    if not top["scenarios"] and not recordings:
        raise ConfigError(f"{path}: scenarios: expected a non-empty list of scenario files (or [[recording]] "
                          f"entries), found []")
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
        faults.append(FaultCase(name, f["description"], inject, variants, bool(f["repair"])))
    evaluation = validate(doc.get("evaluation", {}), EVALUATION_SCHEMA, _where(path, "evaluation"))
    return Study(top["name"], str(path), top["description"], scenarios, seeds, names, specs, faults, evaluation,
                 top["workers"], recordings)


def _recordings(items, path: Path) -> list[RecordingSpec]:
    """The [[recording]] entries. A recording whose bag is absent is kept with `missing` set (the plan skips it
    with a note), and its other files are not required then (they usually live beside the bag)."""
    if not isinstance(items, list):
        raise ConfigError(f"{path}: recording: expected an array of tables ([[recording]]), found "
                          f"{type(items).__name__}")
    base, out, seen = path.parent, [], set()
    for i, item in enumerate(items):
        where = _where(path, f"recording[{i}]")
        item = _table(item, where)
        if not set(item) <= set(RECORDING_SCHEMA):
            _unknown(item, RECORDING_SCHEMA, where)
        r = validate({k: x for k, x in item.items() if k not in ("estimator", "reference")},
                     {k: s for k, s in RECORDING_SCHEMA.items() if s is not None}, where)
        name = _check_name(r["name"], f"{where}.name")
        if name in seen:
            raise ConfigError(f"{where}.name: expected a unique recording name, found a second '{name}'")
        seen.add(name)
        bag = Path(r["bag"]) if Path(r["bag"]).is_absolute() else base / r["bag"]
        missing = "" if bag.exists() else f"its bag {r['bag']} ({bag.resolve()}) does not exist"
        files = (lambda text, w: str((base / text).resolve())) if missing else \
            (lambda text, w: _rel_path(base, text, w))
        names = []
        for j, e in enumerate(r["estimators"]):
            if not isinstance(e, str) or not e or e == "*":
                raise ConfigError(f"{where}.estimators[{j}]: expected an estimator name, found {e!r}")
            names.append(e)
        if not names:
            raise ConfigError(f"{where}.estimators: expected a non-empty list of estimator names, found []")
        specs = {}
        for est, value in _table(item.get("estimator", {}), f"{where}.estimator").items():
            w = f"{where}.estimator.{est}"
            v = _table(value, w)
            if not set(v) <= set(ESTIMATOR_SCHEMA):
                _unknown(v, ESTIMATOR_SCHEMA, w)
            if est not in names:
                raise ConfigError(f"{w}: expected one of the recording's estimators ({', '.join(names)}), "
                                  f"found '{est}'")
            checked = validate({k: x for k, x in v.items() if k != "options"}, {"config": S(""), "entry": S("")}, w)
            specs[est] = EstimatorSpec(est, files(checked["config"], f"{w}.config") if checked["config"] else None,
                                       _options(v.get("options"), f"{w}.options"), checked["entry"])
        reference = None
        if "reference" in item:
            reference = _reference(_table(item["reference"], f"{where}.reference"), f"{where}.reference", files)
        out.append(RecordingSpec(name, str(bag.resolve()), r["description"], names, specs, reference, missing))
    return out


def _reference(doc: dict, where: str, files) -> ReferenceSpec:
    ref = validate(doc, REFERENCE_SCHEMA, where)
    if ref["truth_topic"] and ref["tum"]:
        raise ConfigError(f"{where}: expected one reference trajectory (truth_topic or tum), found both")
    if (ref["target"] is None) != (ref["tolerance"] is None):
        raise ConfigError(f"{where}: expected target and tolerance together, found only "
                          f"{'target' if ref['tolerance'] is None else 'tolerance'}")
    if ref["target"] is not None and len(ref["target"]) not in (2, 3):
        raise ConfigError(f"{where}.target: expected [x, y] or [x, y, z], found {len(ref['target'])} numbers")
    if not (ref["truth_topic"] or ref["tum"] or ref["target"] is not None):
        raise ConfigError(f"{where}: expected truth_topic, tum or target + tolerance, found none of them")
    if ref["truth_topic"] and not ref["truth_topic"].startswith("/"):
        raise ConfigError(f"{where}.truth_topic: expected a topic name starting with '/', found "
                          f"'{ref['truth_topic']}'")
    return ReferenceSpec(ref["truth_topic"], files(ref["tum"], f"{where}.tum") if ref["tum"] else None,
                         ref["target"], ref["tolerance"], ref["frame"], ref["what"])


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
