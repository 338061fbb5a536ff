"""Scenario configuration at the edge: presets, files (TOML, JSON, YAML) and validation.

A scenario file holds optional `preset` (the base, default "paper"), `name` and
`description`, and any of the sections of `sim.params.SimParams` (top-level numbers such as
`dt`, `duration`, `seed`, `model_error`, and tables `gains`, `guidance`, `sensors`,
`filter`, `diver`, `current`, `initial`, `vehicle`). Every number has a unit and a range in
`sim.params`; anything else is rejected with the field, the value and the rule.

Every file, however hostile (a table where a name belongs, nesting thousands of levels deep,
an integer of 5,000 digits, YAML aliases, megabytes of text), gives a `ConfigError`, never
another exception. `scenario_toml` writes params back as a scenario file that loads into
the identical params; a results file (`metrics.json`) holds its scenario in a `scenario`
table, which `load_file` reads.
"""

from __future__ import annotations

import dataclasses
import json
import reprlib
import tomllib
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

import yaml
from pydantic import TypeAdapter, ValidationError

from sim.log import MAX_LOG_ROWS, log_bytes, log_rows
from sim.params import SimParams

_ADAPTER = TypeAdapter(SimParams)
FORMATS = ("toml", "json", "yaml", "yml")  # file suffixes, without the dot
MAX_FILE_BYTES = 1_000_000  # a scenario is a few kB; this bounds what a file or upload costs
MAX_DEPTH = 8  # tables and arrays: diver.legs[i][1][j] is 5 deep, 6 in a results file
MAX_PROBLEMS = 20  # lines of a ConfigError shown; the rest are counted


class ConfigError(ValueError):
    """Invalid configuration; `problems` lists one line per bad field."""

    def __init__(self, source: str, problems: list[str]):
        self.problems = problems
        shown = problems[:MAX_PROBLEMS]
        if len(problems) > MAX_PROBLEMS:
            shown.append(f"... and {len(problems) - MAX_PROBLEMS} more")
        where = f"invalid scenario {source}" if source else "invalid scenario"
        super().__init__(f"{where}:\n  " + "\n  ".join(shown))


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
            "filter": {"predict_per_fix": True},  # sigma_q = 0.1 over T_s = dt lags its turns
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
            "filter": {"predict_per_fix": True},  # sigma_q = 0.1 over T_s = dt lags its turns
        },
    ),
    "lbl": (
        "The paper scenario located by long baseline: the diver's unit ranges four seabed "
        "transponders (a 70 m square at 40 m depth) every 1 s, reads its depth gauge and "
        "relays its multilateration fix to the AUV by acoustic modem.",
        {"sensors": {"localisation": "lbl"}},
    ),
    "range_only": (
        "The diver located by range alone: the AUV's modem ranges the diver's every 1 s "
        "(the reply carries its depth) while the AUV orbits it at 0.1 rad/s facing it, "
        "starting 6 m from it, so that the range directions keep turning (Fig. 3).",
        {
            "sensors": {"localisation": "range_only", "range_only": {"period_s": 1.0}},
            "guidance": {"path_anchor": "orbit", "orbit_rate": 0.1, "heading_mode": "face_diver"},
            "filter": {"p0_vel": 0.04},
            "initial": {"eta0": [5.0, 11.0, 20.0, 0.0, 0.0, -1.5707963267948966]},
        },
    ),
    "visual": (
        "The diver located by the AUV's camera (80 x 64 deg, 8 m visibility, detections at "
        "5 Hz with p = 0.8): bearing and a coarse range; the AUV starts 6 m from the diver "
        "with it in view, and faces it.",
        {
            "sensors": {"localisation": "visual"},
            "guidance": {"heading_mode": "face_diver"},
            "initial": {"eta0": [5.0, 11.0, 20.0, 0.0, 0.0, -1.5707963267948966]},
        },
    ),
    "strong_current": (
        "The paper scenario in a 0.35 m/s cross current: the observer and thrusters work hard.",
        {"current": {"v_n": [0.0, 0.35, 0.0]}},
    ),
    "console": (
        "The paper scenario with the diver filter's R matched to the USBL model, so that the "
        "noise slider re-tunes it (the console's default: the paper's fixed R = 0.1 m² loses "
        "the diver beyond about 1 m of noise).",
        {"filter": {"match_sensor": True}},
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
    lines: dict[str, str] = {}  # by field, so a short vector gives one line
    for e in _short_vectors_merged(error.errors()):
        where = ".".join(str(part) for part in e["loc"]) or "(top level)"
        message = e["msg"]
        if e["type"] in ("unexpected_keyword_argument", "extra_forbidden"):
            message = "unknown field; allowed: " + ", ".join(allowed(e["loc"]))
        elif e["type"] == "tuple_type":
            message = "must be a list (an array)"
        lines.setdefault(where, f"{where} = {shown_value(e.get('input'))}: {message}")
    return list(lines.values())


def _short_vectors_merged(errors: list[dict]) -> list[dict]:
    """pydantic reports a short vector as one missing item per absent index (and a long
    one as too long): one "needs N components, got M" error per vector instead."""
    needed: dict[tuple, int] = {}
    for e in errors:
        if e["type"] == "missing" and e["loc"] and isinstance(e["loc"][-1], int):
            needed[e["loc"][:-1]] = max(needed.get(e["loc"][:-1], 0), e["loc"][-1] + 1)
        elif e["type"] == "too_long" and "max_length" in e.get("ctx", {}):
            needed[e["loc"]] = e["ctx"]["max_length"]
    out = []
    for e in errors:
        loc = e["loc"][:-1] if e["type"] == "missing" and e["loc"][:-1] in needed else e["loc"]
        if loc in needed:
            got = len(e["input"]) if isinstance(e["input"], list | tuple) else "?"
            e = {**e, "loc": loc, "msg": f"needs {needed[loc]} components, got {got}"}
        out.append(e)
    return out


_SHORT = reprlib.Repr()
_SHORT.maxlevel, _SHORT.maxstring, _SHORT.maxother = 3, 60, 60
_SHORT.maxlist = _SHORT.maxtuple = 8  # a 6-vector and then some, in full


def shown_value(value: Any) -> str:
    """A bounded, one-line repr of a bad value (a 1 MB string or a 5,000-digit integer
    shows as a short excerpt)."""
    if isinstance(value, dict):
        return "{...}"
    if isinstance(value, int) and value.bit_length() > 64:
        return f"<an integer of {value.bit_length()} bits>"
    try:
        return _SHORT.repr(value)
    except (ValueError, RecursionError):
        return f"<a {type(value).__name__}>"


def validate(data: dict[str, Any], source: str = "") -> SimParams:
    """SimParams from a plain dict, or ConfigError naming every bad field."""
    try:
        params = _ADAPTER.validate_python(data)
    except ValidationError as error:
        raise ConfigError(source, field_problems(error)) from None
    _check_log_size(params, source)
    return params


def _check_log_size(params: SimParams, source: str) -> None:
    """A run's log is preallocated: refuse one larger than `MAX_LOG_ROWS`."""
    rows = log_rows(params)
    if rows > MAX_LOG_ROWS:
        need = -(-round(params.duration / params.dt) // (MAX_LOG_ROWS - 1))
        raise ConfigError(
            source,
            [
                f"duration / dt / log_every = {params.duration:g} / {params.dt:g} / "
                f"{params.log_every} gives a log of {rows:,} rows "
                f"({log_bytes(rows) / 2**30:.1f} GiB); the limit is {MAX_LOG_ROWS:,} rows "
                f"({log_bytes(MAX_LOG_ROWS) / 2**20:.0f} MiB): set log_every to at least "
                f"{need}, or shorten the duration, or lengthen dt"
            ],
        )


def to_dict(params: SimParams) -> dict[str, Any]:
    return dataclasses.asdict(params)


def scenario_table(params: SimParams, name: str = "", description: str = "") -> dict[str, Any]:
    """`params` as a scenario file's table (JSON-ready): `name` and `description` if given,
    then every field, so the file means the same whatever the presets' defaults become.
    `scenario_of` (and so `validate`) reads it back as the identical params."""
    head = {"name": name} if name else {}
    head |= {"description": description} if description else {}
    return head | to_dict(params)


def scenario_toml(params: SimParams, name: str = "", description: str = "") -> str:
    """`params` as a scenario TOML file that `auv-sim validate` and `auv-sim run --scenario`
    accept, and that loads (`load_file`, or `load_text(text, "toml")`) into params equal to
    `params` field by field, every float bit for bit. Each number has its unit beside it."""
    table = scenario_table(params, name, description)
    lines = ["# An auv-sim scenario: auv-sim run --scenario THIS_FILE"]
    lines += _toml_lines(table, SimParams)
    return "\n".join(lines) + "\n"


def _toml_lines(table: dict[str, Any], cls: Any, prefix: str = "") -> list[str]:
    """Scalars first, then each section as a [table] (a nested one as [outer.inner])."""
    docs = _field_docs(cls)
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict)}
    lines = [_with_doc(f"{k} = {toml_value(v)}", docs.get(k)) for k, v in scalars.items()]
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for section, inner in table.items():
        if isinstance(inner, dict):
            path = prefix + section
            lines += ["", f"[{path}]"]
            lines += _toml_lines(inner, fields[section].default_factory, path + ".")
    return lines


def _with_doc(line: str, doc: str | None) -> str:
    return f"{line}  # {doc}" if doc else line


def _field_docs(cls: Any) -> dict[str, str]:
    """The description (unit and meaning) of each field of a params dataclass that is a
    number or a tuple of numbers of one kind."""
    docs = {}
    for name, hint in get_type_hints(cls, include_extras=True).items():
        elements = set(get_args(hint)) if get_origin(hint) is tuple else set()
        number = elements.pop() if len(elements) == 1 else hint
        for meta in get_args(number)[1:]:
            if getattr(meta, "description", None):
                docs[name] = meta.description
    return docs


def toml_value(v: Any) -> str:
    """A TOML value: floats by their shortest exact repr, strings as basic strings."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(str(v), ensure_ascii=False).replace("\x7f", "\\u007f")
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML for {v!r}")


def preset(name: str) -> Scenario:
    if name not in PRESETS:
        allowed = ", ".join(PRESETS)
        raise ConfigError(f"preset {name!r}", [f"preset = {name!r}: allowed are {allowed}"])
    description, overrides = PRESETS[name]
    return Scenario(name, description, validate(overrides, f"preset {name}"))


def read_table(path: Path) -> dict[str, Any]:
    """The table of a scenario file, or ConfigError (never another exception)."""
    source = str(path)
    try:
        with path.open("rb") as file:
            raw = file.read(MAX_FILE_BYTES + 1)
    except OSError as error:
        raise ConfigError(source, [f"cannot read it: {error.strerror}"]) from None
    return parse_table(raw, path.suffix.lower().removeprefix("."), source)


class _NoAliasLoader(yaml.SafeLoader):
    """YAML without aliases (`*name`): a scenario needs none, and a few nested aliases
    expand to billions of values."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            raise yaml.composer.ComposerError(
                None, None, "aliases (*name) are not allowed", self.peek_event().start_mark
            )
        return super().compose_node(parent, index)


def parse_table(raw: bytes | str, fmt: str, source: str) -> dict[str, Any]:
    """The table of a scenario's text in `fmt` ("toml", "json", "yaml" or "yml"), checked
    for size, encoding, syntax, nesting depth and a table at the top level."""
    if fmt not in FORMATS:
        raise ConfigError(source, [f"file type {fmt!r}: use .toml, .json, .yaml or .yml"])
    size = len(raw.encode("utf-8", "surrogatepass") if isinstance(raw, str) else raw)
    if size > MAX_FILE_BYTES:
        raise ConfigError(source, [f"more than {MAX_FILE_BYTES:,} bytes: not a scenario"])
    try:
        data = _parse(raw.decode("utf-8") if isinstance(raw, bytes) else raw, fmt)
    except UnicodeDecodeError as error:
        problem = f"not UTF-8 text ({error.reason} at byte {error.start})"
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, yaml.YAMLError) as error:
        problem = f"not valid {fmt.upper()}: {error}"
    except RecursionError:
        problem = f"nested too deeply to read (a scenario has at most {MAX_DEPTH} levels)"
    except ValueError as error:  # an integer over 4,300 digits, ...
        problem = f"not readable {fmt.upper()}: {shown_value(str(error))}"
    else:
        problem = _shape_problem(data)
    if problem:
        raise ConfigError(source, [problem])
    return data


def _parse(text: str, fmt: str) -> Any:
    if fmt == "toml":
        return tomllib.loads(text)
    if fmt == "json":
        return json.loads(text)
    return yaml.load(text, _NoAliasLoader) or {}


def _shape_problem(data: Any) -> str:
    if not isinstance(data, dict):
        return "the top level must be a table of sections"
    depth = _depth(data)
    if depth > MAX_DEPTH:
        return f"nested {depth}+ levels deep; a scenario has at most {MAX_DEPTH}"
    return ""


def _depth(data: Any) -> int:
    """Nesting depth of tables and arrays, counted without recursion; stops past MAX_DEPTH."""
    deepest, stack = 0, [(data, 1)]
    while stack and deepest <= MAX_DEPTH:
        node, level = stack.pop()
        deepest = max(deepest, level)
        children = node.values() if isinstance(node, dict) else node
        stack += [(c, level + 1) for c in children if isinstance(c, dict | list)]
    return deepest


def load_file(path: str | Path) -> Scenario:
    """The scenario of a file (by its suffix), or ConfigError."""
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
    return scenario_of(read_table(path), str(path), path.stem)


def load_text(text: bytes | str, fmt: str, source: str = "upload") -> Scenario:
    """The scenario of a file's content (e.g. an upload) in `fmt`: "toml", "json", "yaml"
    or "yml" (a file name's suffix without the dot). Raises ConfigError naming every bad
    field; the same checks as `load_file`."""
    return scenario_of(parse_table(text, fmt.lower().removeprefix("."), source), source, "upload")


def scenario_of(data: dict[str, Any], source: str, default_name: str) -> Scenario:
    """The scenario of a file's table: `preset` (default "paper") with the file's fields
    merged over it. A results file (metrics.json) holds its scenario in `scenario`."""
    if isinstance(data.get("scenario"), dict):
        data = data["scenario"]
    data = dict(data)
    base_name = data.pop("preset", "paper")
    if not isinstance(base_name, str) or base_name not in PRESETS:
        allowed = ", ".join(PRESETS)
        raise ConfigError(source, [f"preset = {shown_value(base_name)}: allowed are {allowed}"])
    name = _text_field(data, "name", default_name, source)
    description = _text_field(data, "description", f"from {Path(source).name}", source)
    params = validate(_merge(to_dict(preset(base_name).params), data), source)
    return Scenario(name, description, params)


def _text_field(data: dict[str, Any], key: str, default: str, source: str) -> str:
    value = data.pop(key, default)
    if not isinstance(value, str):
        raise ConfigError(source, [f"{key} = {shown_value(value)}: must be a string"])
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        raise ConfigError(source, [f"{key} = {shown_value(value)}: not valid Unicode"]) from None
    return value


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
