"""Configuration files with validation: every error names the file, the key, what was expected and what was found.
TOML for graphfuse's own files; `load_yaml` for the ROS parameter files (robot_localization, nav2, map_server).

A schema is a dict of key -> Field (or a nested dict for a table, or [dict] for an array of tables).
`validate(doc, schema, where)` returns a plain dict with defaults filled in.
"""
from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from graphfuse.errors import GraphfuseError


class ConfigError(GraphfuseError):
    pass


_MISSING = object()


@dataclass(frozen=True)
class Field:
    kind: str                    # "float", "int", "bool", "str", "vec" (list of floats), "list" (any list)
    default: Any = _MISSING      # _MISSING: required
    min: float | None = None
    max: float | None = None
    length: int | None = None    # for "vec"
    choices: tuple | None = None
    help: str = ""
    finite: bool = True          # numbers must be finite (TOML accepts nan and inf; no bound check catches NaN)


def F(default=_MISSING, **kw) -> Field:
    return Field("float", default, **kw)


def I(default=_MISSING, **kw) -> Field:  # noqa: E743 - schema shorthand
    return Field("int", default, **kw)


def B(default=_MISSING, **kw) -> Field:
    return Field("bool", default, **kw)


def S(default=_MISSING, **kw) -> Field:
    return Field("str", default, **kw)


def V(length=None, default=_MISSING, **kw) -> Field:
    return Field("vec", default, length=length, **kw)


def L(default=_MISSING, **kw) -> Field:
    return Field("list", default, **kw)


def _describe(value) -> str:
    text = repr(value)
    return f"{type(value).__name__} {text if len(text) < 60 else text[:57] + '...'}"


def _check(value, f: Field, where: str):
    def bad(expected):
        raise ConfigError(f"{where}: expected {expected}, found {_describe(value)}")

    if f.kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            bad("a number")
        value = float(value)
    elif f.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            bad("an integer")
    elif f.kind == "bool":
        if not isinstance(value, bool):
            bad("true or false")
    elif f.kind == "str":
        if not isinstance(value, str):
            bad("a string")
        if f.choices and value not in f.choices:
            bad("one of " + ", ".join(repr(c) for c in f.choices))
    elif f.kind == "vec":
        if not isinstance(value, list) or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value):
            bad(f"a list of {f.length or ''} numbers".replace("  ", " "))
        if f.length is not None and len(value) != f.length:
            bad(f"a list of {f.length} numbers")
        value = [float(v) for v in value]
    elif f.kind == "list":
        if not isinstance(value, list):
            bad("a list")
    if f.kind == "float" and f.finite and not math.isfinite(value):
        bad("a finite number")
    if f.kind == "vec" and f.finite and not all(math.isfinite(v) for v in value):
        bad("finite numbers")
    if f.kind in ("float", "int"):
        if f.min is not None and value < f.min:
            bad(f"a value >= {f.min}")
        if f.max is not None and value > f.max:
            bad(f"a value <= {f.max}")
    if f.kind == "vec" and value:
        if f.min is not None and min(value) < f.min:
            bad(f"values >= {f.min}")
        if f.max is not None and max(value) > f.max:
            bad(f"values <= {f.max}")
    return value


def validate(doc: dict, schema: dict, where: str) -> dict:
    """Validate `doc` against `schema`; `where` is "file" or "file: table" used in messages."""
    if not isinstance(doc, dict):
        raise ConfigError(f"{where}: expected a table, found {_describe(doc)}")
    out = {}
    for key in doc:
        if key not in schema:
            known = ", ".join(sorted(schema)) or "none"
            raise ConfigError(f"{where}: unknown key '{key}' (known keys: {known})")
    for key, spec in schema.items():
        path = f"{where}{'.' if ':' in where else ': '}{key}"
        if isinstance(spec, dict):
            out[key] = validate(doc.get(key, {}), spec, path)
        elif isinstance(spec, list):      # array of tables
            items = doc.get(key, [])
            if not isinstance(items, list):
                raise ConfigError(f"{path}: expected an array of tables ([[{key}]]), found {_describe(items)}")
            out[key] = [validate(item, spec[0], f"{path}[{i}]") for i, item in enumerate(items)]
        else:
            if key in doc:
                out[key] = _check(doc[key], spec, path)
            elif spec.default is _MISSING:
                raise ConfigError(f"{path}: required key is missing")
            else:
                out[key] = spec.default
    return out


def load_toml(path: str | Path) -> dict:
    p = Path(path)
    if not p.exists():
        raise ConfigError(f"{p}: no such file")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML: {e}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a text file") from None


def load_yaml(path: str | Path, what: str = "file") -> object:
    """A YAML document (ROS parameter or map file); a missing, binary or malformed file is one clear error."""
    from ruamel.yaml import YAML
    from ruamel.yaml.error import YAMLError

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such {what}")
    try:
        text = p.read_text()
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a text file") from None
    doc = _parsed_yaml.get(text)
    if doc is None:
        try:
            doc = YAML(typ="safe").load(text)
        except YAMLError as e:
            raise ConfigError(f"{p}: not valid YAML: {' '.join(str(e).split())}") from None
        if len(_parsed_yaml) >= 64:
            _parsed_yaml.clear()
        _parsed_yaml[text] = doc
    return copy.deepcopy(doc)


# Parsed YAML by its text: ruamel's pure-Python loader takes ~40 ms for a robot_localization file, and a study's
# worker reads the same few files for every job. Each caller gets its own deep copy.
_parsed_yaml: dict[str, object] = {}
