"""Scenario configuration at the edge: presets, files (TOML, JSON, YAML) and validation.

A scenario file holds optional `preset` (the base, default "paper"), `name` and
`description`, and any of the sections of `sim.params.SimParams` (top-level numbers such as
`dt`, `duration`, `seed`, `model_error`, and tables `gains`, `guidance`, `sensors`,
`filter`, `diver`, `current`, `initial`, `vehicle`). Every number has a unit and a range in
`sim.params`; anything else is rejected with the field, the value and the rule.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args, get_type_hints

import yaml
from pydantic import TypeAdapter, ValidationError

from sim.params import SimParams

_ADAPTER = TypeAdapter(SimParams)


class ConfigError(ValueError):
    """Invalid configuration; `problems` lists one line per bad field."""

    def __init__(self, source: str, problems: list[str]):
        self.problems = problems
        super().__init__(f"invalid scenario {source}:\n  " + "\n  ".join(problems))


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    params: SimParams


PRESETS: dict[str, tuple[str, dict[str, Any]]] = {
    "paper": (
        "Section VI of the paper: diver at [5, 5, 20] m swimming [0.1, 0.1, 0] m/s, AUV from "
        "[15, 15, 30] m, i.i.d. USBL fixes (0.4 m) every 1 s, 10 % model error, constant "
        "current unknown to the controller, r_safe 4 m.",
        {},
    ),
    "realistic_usbl": (
        "The paper scenario with the realistic USBL: range/bearing noise, blind cone, "
        "dropouts and acoustic delay.",
        {"sensors": {"usbl_model": "realistic"}},
    ),
    "wandering_diver": (
        "A diver swimming at random (bounded speed and depth) in a slowly varying current, "
        "realistic USBL and a noisy DVL: the workshop scenario.",
        {
            "duration": 600.0,
            "diver": {"motion": "wander", "speed_max": 0.3},
            "current": {"varying": True},
            "sensors": {"usbl_model": "realistic", "dvl_sigma": 0.01},
        },
    ),
    "survey_legs": (
        "A diver swimming scripted legs (out, across, back) while the AUV follows and keeps "
        "pointing at the mission site.",
        {
            "duration": 300.0,
            "diver": {
                "motion": "scripted",
                "legs": [[80, [0.2, 0.0, 0.0]], [60, [0.0, 0.2, 0.0]], [80, [-0.2, 0.0, 0.05]]],
            },
        },
    ),
    "strong_current": (
        "The paper scenario in a 0.35 m/s cross current: the observer and thrusters work hard.",
        {"current": {"v_n": [0.0, 0.35, 0.0]}},
    ),
}


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _section_fields(loc: tuple) -> list[str]:
    """The field names allowed in the section that holds loc."""
    cls: Any = SimParams
    for part in loc[:-1]:
        fields = {f.name: f for f in dataclasses.fields(cls)}
        if part not in fields or not dataclasses.is_dataclass(fields[part].default_factory):
            return []
        cls = fields[part].default_factory
    return [f.name for f in dataclasses.fields(cls)]


def field_problems(
    error: ValidationError, allowed: Callable[[tuple], Iterable[str]] | None = None
) -> list[str]:
    """One line per bad field of a pydantic error: the field's dotted path, its value and the
    rule; an unknown field lists the fields allowed beside it (`allowed(loc)`)."""
    allowed = allowed or _section_fields
    lines = []
    for e in error.errors():
        where = ".".join(str(part) for part in e["loc"]) or "(top level)"
        value = e.get("input")
        shown = repr(value) if not isinstance(value, dict) else "{...}"
        message = e["msg"]
        if e["type"] in ("unexpected_keyword_argument", "extra_forbidden"):
            message = "unknown field; allowed: " + ", ".join(allowed(e["loc"]))
        lines.append(f"{where} = {shown}: {message}")
    return lines


def validate(data: dict[str, Any], source: str = "") -> SimParams:
    """SimParams from a plain dict, or ConfigError naming every bad field."""
    try:
        return _ADAPTER.validate_python(data)
    except ValidationError as error:
        raise ConfigError(source, field_problems(error)) from None


def to_dict(params: SimParams) -> dict[str, Any]:
    return dataclasses.asdict(params)


def preset(name: str) -> Scenario:
    if name not in PRESETS:
        allowed = ", ".join(PRESETS)
        raise ConfigError(f"preset {name!r}", [f"preset = {name!r}: allowed are {allowed}"])
    description, overrides = PRESETS[name]
    return Scenario(name, description, validate(overrides, f"preset {name}"))


def read_table(path: Path) -> dict[str, Any]:
    suffix = path.suffix.lower()
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise ConfigError(
            str(path), [f"not UTF-8 text ({error.reason} at byte {error.start})"]
        ) from None
    except OSError as error:
        raise ConfigError(str(path), [f"cannot read it: {error.strerror}"]) from None
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        elif suffix in (".yaml", ".yml"):
            data = yaml.safe_load(text) or {}
        else:
            raise ConfigError(str(path), [f"file type {suffix!r}: use .toml, .json, .yaml or .yml"])
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, yaml.YAMLError) as error:
        raise ConfigError(str(path), [f"not valid {suffix[1:].upper()}: {error}"]) from None
    if not isinstance(data, dict):
        raise ConfigError(str(path), ["the top level must be a table of sections"])
    return data


def load_file(path: str | Path) -> Scenario:
    path = Path(path)
    if not path.is_file():
        presets = ", ".join(PRESETS)
        raise ConfigError(
            str(path),
            [
                f"no preset or file named {str(path)!r}: presets are {presets}; "
                "files end in .toml, .json, .yaml or .yml"
            ],
        )
    data = read_table(path)
    base_name = data.pop("preset", "paper")
    name = str(data.pop("name", path.stem))
    description = str(data.pop("description", f"from {path.name}"))
    if base_name not in PRESETS:
        allowed = ", ".join(PRESETS)
        raise ConfigError(str(path), [f"preset = {base_name!r}: allowed are {allowed}"])
    base = preset(str(base_name))
    params = validate(_merge(to_dict(base.params), data), str(path))
    return Scenario(name, description, params)


def load(name_or_path: str) -> Scenario:
    """A preset by name, or a scenario file by path."""
    return preset(name_or_path) if name_or_path in PRESETS else load_file(name_or_path)


def with_changes(params: SimParams, changes: dict[str, Any]) -> SimParams:
    """New validated params with dotted-path changes, e.g. {"gains.k_p": 0.5}.
    Raises ConfigError (and leaves `params` as it was) if any change is invalid."""
    data = to_dict(params)
    for path, value in changes.items():
        *sections, leaf = path.split(".")
        node = data
        for section in sections:
            if not isinstance(node.get(section), dict):
                raise ConfigError("change", [f"{path}: no such section {section!r}"])
            node = node[section]
        if leaf not in node:
            raise ConfigError("change", [f"{path}: no such field {leaf!r}"])
        node[leaf] = value
    return validate(data, "change")


def field_range(path: str) -> tuple[float, float]:
    """The [lo, hi] allowed for a numeric field, e.g. field_range("gains.k_p") = (0.01, 5)."""
    cls: Any = SimParams
    *sections, leaf = path.split(".")
    for section in sections:
        cls = {f.name: f for f in dataclasses.fields(cls)}[section].default_factory
    lo = hi = None
    for meta in get_args(get_type_hints(cls, include_extras=True)[leaf])[1:]:
        for constraint in getattr(meta, "metadata", ()):
            lo = getattr(constraint, "ge", lo)
            hi = getattr(constraint, "le", hi)
    if lo is None or hi is None:
        raise KeyError(f"{path} has no numeric range")
    return float(lo), float(hi)
