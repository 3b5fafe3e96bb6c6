"""Scenario files: load TOML into `protocol.scenario.Scenario`, validate it, write it as a dict.

This module owns the file format of a scenario and nothing else; the types and their defaults live
in `protocol.scenario`. It must not import `agent` or `world`; it finds the shipped scenarios in
`deploy/scenarios/` at call time, without importing anything else from `deploy`.

Rules:
- The decoder is generic: it walks the dataclass type hints of `protocol.scenario`, so a new field
  there is a new key here with no code change (give it a value rule in `_RULES` if it has a range).
- A missing key takes the dataclass default; an unknown key is an error (a typo must never turn
  silently into a default).
- Every error is a `ConfigError` whose path starts at `scenario.` and uses `[i]` for array
  indices: `scenario.obstacles[1].radius_m: expected number > 0, got -2`. `got` is the value as it
  was written, not as it was converted.
- Types are strict: a float field accepts an int; an int field rejects bools and floats (`10.0`
  is not a count); NaN and infinities are rejected everywhere; enums take their string values.
- Value rules run after type decoding: one rule per field (`_RULES`, `_OBSTACLE_RULES`), then a
  check per table for rules that tie several fields together (`_CHECKS`).
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import functools
import json
import math
import os
import re
import tomllib
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, get_args, get_origin, get_type_hints

from protocol.errors import ConfigError
from protocol.scenario import (
    AgentsConfig,
    AlgorithmConfig,
    CommsConfig,
    FormationConfig,
    MavlinkConfig,
    MetricsConfig,
    ObstacleConfig,
    ObstacleKind,
    RouteConfig,
    RouteKind,
    RunConfig,
    Scenario,
    SensorConfig,
    VehicleConfig,
    WindConfig,
)

__all__ = [
    "describe_scenarios",
    "load_scenario",
    "parse_scenario",
    "scenario_from_dict",
    "scenario_to_dict",
    "shipped_scenarios",
    "validate_scenario",
    "with_overrides",
]

_ROOT = "scenario"


class _Missing:
    """The `got` of a required key that is absent."""

    def __repr__(self) -> str:
        return "nothing"


_MISSING = _Missing()


def _error(path: str, expected: str, got: object, message: str) -> ConfigError:
    """A ConfigError whose text is `message` instead of the `expected ..., got ...` form."""
    err = ConfigError(path, expected, got)
    err.args = (message,)  # str(err) is args[0]; path, expected and got stay as attributes
    return err


# --- value rules -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Rule:
    """A range a decoded value must lie in; `expected` is also the text of a type error."""

    expected: str
    ok: Callable[[Any], bool]


_POSITIVE = _Rule("number > 0", lambda v: v > 0)
_NON_NEGATIVE = _Rule("number >= 0", lambda v: v >= 0)
_PROBABILITY = _Rule("number in [0, 1]", lambda v: 0 <= v <= 1)
_UNIT_OPEN_BELOW = _Rule("number in (0, 1]", lambda v: 0 < v <= 1)
_UNIT_OPEN_ABOVE = _Rule("number in [0, 1)", lambda v: 0 <= v < 1)
_AT_LEAST_ONE = _Rule("int >= 1", lambda v: v >= 1)
_SEED = _Rule("int >= 0", lambda v: v >= 0)
_VEC_NON_NEGATIVE = _Rule("3 numbers >= 0", lambda v: all(c >= 0 for c in v))
_VEC_POSITIVE = _Rule("3 numbers > 0", lambda v: all(c > 0 for c in v))
_NO_PARTS = _Rule("no parts (only a union has parts)", lambda v: len(v) == 0)

# Fields absent here only have to be finite numbers (or of the right type). Signs of the Boids
# weights are left free on purpose: Table 1 makes two of them negative, experiments may flip them.
_RULES: dict[tuple[type, str], _Rule] = {
    (Scenario, "seed"): _SEED,
    (AgentsConfig, "count"): _AT_LEAST_ONE,
    (AgentsConfig, "start_extent_m"): _VEC_NON_NEGATIVE,
    (AgentsConfig, "start_speed_max_m_s"): _NON_NEGATIVE,
    (AgentsConfig, "min_start_separation_m"): _NON_NEGATIVE,
    (FormationConfig, "spacing_m"): _POSITIVE,
    (FormationConfig, "max_turn_rate_deg_s"): _POSITIVE,
    (RouteConfig, "radius_m"): _POSITIVE,
    (RouteConfig, "laps"): _AT_LEAST_ONE,
    (RouteConfig, "arrive_radius_m"): _POSITIVE,
    (RouteConfig, "waypoint_radius_m"): _POSITIVE,
    (WindConfig, "intensity_m_s"): _NON_NEGATIVE,
    (WindConfig, "turbulence"): _PROBABILITY,
    (WindConfig, "frequency_hz"): _POSITIVE,
    (VehicleConfig, "max_speed_m_s"): _POSITIVE,
    (VehicleConfig, "max_accel_m_s2"): _POSITIVE,
    (VehicleConfig, "response_time_s"): _POSITIVE,
    (VehicleConfig, "command_timeout_s"): _POSITIVE,
    (SensorConfig, "range_m"): _POSITIVE,
    (CommsConfig, "broadcast_radius_m"): _POSITIVE,
    (CommsConfig, "stale_after_s"): _POSITIVE,
    (CommsConfig, "table_capacity"): _AT_LEAST_ONE,
    (CommsConfig, "latency_ms"): _NON_NEGATIVE,
    (CommsConfig, "jitter_ms"): _NON_NEGATIVE,
    (CommsConfig, "dropout"): _UNIT_OPEN_ABOVE,
    (CommsConfig, "burst"): _NON_NEGATIVE,
    (MavlinkConfig, "autopilots"): _Rule("a non-empty array", lambda v: len(v) > 0),
    (MavlinkConfig, "origin_lat_deg"): _Rule("a latitude in [-89, 89]", lambda v: -89 <= v <= 89),
    (MavlinkConfig, "origin_lon_deg"): _Rule(
        "a longitude in [-180, 180]", lambda v: -180 <= v <= 180
    ),
    (MavlinkConfig, "origin_alt_m"): _Rule(
        "an altitude in [-500, 10000]", lambda v: -500 <= v <= 10000
    ),
    (MavlinkConfig, "preflight_timeout_s"): _POSITIVE,
    (AlgorithmConfig, "neighbour_radius_m"): _POSITIVE,
    (AlgorithmConfig, "exclusion_radius_m"): _POSITIVE,
    (AlgorithmConfig, "obstacle_radius_m"): _POSITIVE,
    (AlgorithmConfig, "w_adjust"): _UNIT_OPEN_BELOW,
    (AlgorithmConfig, "alpha"): _UNIT_OPEN_BELOW,
    (AlgorithmConfig, "w_vector"): _UNIT_OPEN_ABOVE,
    (AlgorithmConfig, "v_min_m_s"): _NON_NEGATIVE,
    (AlgorithmConfig, "v_max_m_s"): _POSITIVE,
    (AlgorithmConfig, "structure_speed_m_s"): _POSITIVE,
    (AlgorithmConfig, "virtual_target_radius_m"): _NON_NEGATIVE,
    (AlgorithmConfig, "formation_tolerance_m"): _POSITIVE,
    (AlgorithmConfig, "consensus_gain"): _NON_NEGATIVE,
    (AlgorithmConfig, "init_wait_s"): _NON_NEGATIVE,
    (RunConfig, "control_rate_hz"): _POSITIVE,
    (RunConfig, "max_duration_s"): _POSITIVE,
    (MetricsConfig, "collision_distance_m"): _POSITIVE,
}

# An obstacle's fields are checked only where its kind uses them (`kind` is decoded first).
_OBSTACLE_RULES: dict[ObstacleKind, dict[str, _Rule]] = {
    ObstacleKind.BOX: {"size_m": _VEC_POSITIVE, "parts": _NO_PARTS},
    ObstacleKind.SPHERE: {"radius_m": _POSITIVE, "parts": _NO_PARTS},
    ObstacleKind.CYLINDER: {"radius_m": _POSITIVE, "height_m": _POSITIVE, "parts": _NO_PARTS},
    ObstacleKind.UNION: {},
}


def _rule_for(cls: type, name: str, decoded: Mapping[str, Any]) -> _Rule | None:
    if cls is ObstacleConfig and "kind" in decoded:
        return _OBSTACLE_RULES[decoded["kind"]].get(name)
    return _RULES.get((cls, name))


def _check_algorithm(a: AlgorithmConfig, path: str) -> None:
    if not a.exclusion_radius_m < a.neighbour_radius_m:
        raise ConfigError(
            f"{path}.exclusion_radius_m",
            f"number < neighbour_radius_m ({a.neighbour_radius_m})",
            a.exclusion_radius_m,
        )
    if not a.v_min_m_s <= a.v_max_m_s:
        raise ConfigError(f"{path}.v_min_m_s", f"number <= v_max_m_s ({a.v_max_m_s})", a.v_min_m_s)


def _check_route(r: RouteConfig, path: str) -> None:
    if r.kind is RouteKind.WAYPOINTS and not r.waypoints_m:
        raise ConfigError(f"{path}.waypoints_m", "at least 1 waypoint when kind = 'waypoints'", [])


def _check_comms(c: CommsConfig, path: str) -> None:
    # Gilbert-Elliott: P(good -> bad) = dropout / (burst (1 - dropout)) must be a probability.
    if c.burst > 1.0 and c.dropout > 0.0 and c.dropout / (c.burst * (1.0 - c.dropout)) > 1.0:
        limit = c.burst / (1.0 + c.burst)
        raise ConfigError(
            f"{path}.dropout", f"number <= {limit:.3f} with burst = {c.burst:g}", c.dropout
        )


_UNION_PART = re.compile(r"\.parts\[\d+\]$")


def _check_obstacle(o: ObstacleConfig, path: str) -> None:
    if o.kind is not ObstacleKind.UNION:
        return
    # Parts are decoded (and checked) before their union, so a nested union is caught by its path.
    if _UNION_PART.search(path):
        raise ConfigError(
            f"{path}.kind", "one of 'box', 'sphere', 'cylinder' (a union's part)", o.kind.value
        )
    if not o.parts:
        raise ConfigError(f"{path}.parts", "at least 1 part for kind 'union'", [])


def _check_scenario(s: Scenario, path: str) -> None:
    if s.obstacle_parts > MAX_OBSTACLE_PARTS:
        raise ConfigError(
            f"{path}.obstacles",
            f"at most {MAX_OBSTACLE_PARTS} convex parts (a union counts its parts)",
            s.obstacle_parts,
        )


MAX_OBSTACLE_PARTS = 64  # one wire message carries at most this many obstacle readings

_CHECKS: dict[type, Callable[[Any, str], None]] = {
    Scenario: _check_scenario,
    AlgorithmConfig: _check_algorithm,
    RouteConfig: _check_route,
    ObstacleConfig: _check_obstacle,
    CommsConfig: _check_comms,
}


# --- the generic decoder -----------------------------------------------------------------------


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)


def _is_dataclass_type(tp: object) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _is_enum_type(tp: object) -> bool:
    return isinstance(tp, type) and issubclass(tp, enum.StrEnum)


def _variadic_item(tp: object) -> object | None:
    """The item type of `tuple[X, ...]`, else None."""
    args = get_args(tp)
    if get_origin(tp) is tuple and len(args) == 2 and args[1] is Ellipsis:
        return args[0]
    return None


def _describe(tp: Any) -> str:
    """What a value of type `tp` looks like in a scenario file."""
    if _is_dataclass_type(tp):
        return "table"
    if _is_enum_type(tp):
        return "one of " + ", ".join(repr(m.value) for m in tp)
    simple = {float: "number", int: "int", bool: "bool", str: "string"}
    if tp in simple:
        return simple[tp]
    item = _variadic_item(tp)
    if item is not None:
        return "array of tables" if _is_dataclass_type(item) else f"array (each {_describe(item)})"
    args = get_args(tp)
    if get_origin(tp) is tuple and args == (float, float, float):
        return "3 numbers [x, y, z]"
    if get_origin(tp) is tuple:
        return f"array of {len(args)} values"
    raise TypeError(f"protocol.scenario_file cannot describe {tp!r}")


def _decode(tp: Any, raw: object, path: str, expected: str | None = None) -> Any:
    """Decode `raw` as type `tp`; `expected` replaces the type's description in a type error."""
    want = expected or _describe(tp)
    if _is_dataclass_type(tp):
        return _decode_table(tp, raw, path)
    if _is_enum_type(tp):
        values = [m.value for m in tp]
        if not isinstance(raw, str) or raw not in values:
            raise ConfigError(path, want, raw)
        return tp(raw)
    if tp is bool or tp is str:
        if not isinstance(raw, tp):
            raise ConfigError(path, want, raw)
        return raw
    if tp is int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ConfigError(path, want, raw)
        return raw
    if tp is float:
        return _decode_number(raw, path, want)
    if get_origin(tp) is tuple:
        return _decode_array(tp, raw, path, want)
    raise TypeError(f"protocol.scenario_file cannot decode {tp!r} at {path}")


def _decode_number(raw: object, path: str, want: str) -> float:
    if isinstance(raw, bool) or not isinstance(raw, int | float):
        raise ConfigError(path, want, raw)
    try:
        value = float(raw)
    except OverflowError:  # an int too large for a float
        value = math.inf
    if not math.isfinite(value):
        raise ConfigError(path, f"finite {want}", raw)
    return value


def _decode_array(tp: Any, raw: object, path: str, want: str) -> tuple[Any, ...]:
    if not isinstance(raw, list | tuple):
        raise ConfigError(path, want, raw)
    item = _variadic_item(tp)
    if item is not None:
        return tuple(_decode(item, v, f"{path}[{i}]") for i, v in enumerate(raw))
    args = get_args(tp)
    if len(raw) != len(args):
        raise ConfigError(path, want, raw)
    return tuple(
        _decode(t, v, f"{path}[{i}]") for i, (t, v) in enumerate(zip(args, raw, strict=True))
    )


def _decode_field(cls: type, name: str, raw: object, path: str, decoded: Mapping[str, Any]) -> Any:
    """One field: its type, then its value rule; errors report `raw` as written."""
    rule = _rule_for(cls, name, decoded)
    value = _decode(_hints(cls)[name], raw, path, rule.expected if rule else None)
    if rule is not None and not rule.ok(value):
        raise ConfigError(path, rule.expected, raw)
    return value


def _unknown_key(path: str, key: str, known: list[str]) -> ConfigError:
    message = f"{path}: unknown key; known keys: {', '.join(known)}"
    close = difflib.get_close_matches(key, known, n=1)
    if close:
        message += f"; did you mean {close[0]!r}?"
    return _error(path, "one of the known keys " + ", ".join(known), key, message)


def _decode_table(cls: type, raw: object, path: str) -> Any:
    if not isinstance(raw, Mapping):
        raise ConfigError(path, "table", raw)
    fields = dataclasses.fields(cls)
    known = [f.name for f in fields]
    for key in raw:
        if key not in known:
            raise _unknown_key(f"{path}.{key}", str(key), known)
    decoded: dict[str, Any] = {}
    for f in fields:
        sub = f"{path}.{f.name}"
        if f.name in raw:
            decoded[f.name] = _decode_field(cls, f.name, raw[f.name], sub, decoded)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(sub, f"{_describe(_hints(cls)[f.name])} (required)", _MISSING)
    obj = cls(**decoded)
    check = _CHECKS.get(cls)
    if check is not None:
        check(obj, path)
    return obj


# --- public API --------------------------------------------------------------------------------


def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Decode and validate a parsed scenario (the dict `tomllib` returns, or a JSON object)."""
    scenario: Scenario = _decode_table(Scenario, data, _ROOT)
    return scenario


_TOML_POSITION = re.compile(r"\(at line (?P<line>\d+), column (?P<col>\d+)\)")


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse TOML `text` into a Scenario; `source` names the text in a syntax error."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        detail = str(exc)
        match = _TOML_POSITION.search(detail)
        where = f"{source}:{match['line']}:{match['col']}" if match else source
        raise _error(where, "valid TOML", detail, f"{where}: invalid TOML: {detail}") from None
    try:
        return scenario_from_dict(data)
    except ConfigError as exc:
        exc.add_note(f"in scenario file {source}")
        raise


def shipped_scenarios() -> dict[str, Path]:
    """Name -> path of every `deploy/scenarios/NAME.toml`, sorted by name."""
    import deploy  # at call time: `protocol` must not need `deploy` to import

    folder = Path(deploy.__file__ or "").resolve().parent / "scenarios"
    return {p.stem: p for p in sorted(folder.glob("*.toml"))}


def load_scenario(ref: str | os.PathLike[str]) -> Scenario:
    """Load a shipped scenario by name (`"demo"`) or a scenario file by path."""
    shipped = shipped_scenarios()
    if isinstance(ref, str) and ref in shipped:
        path = shipped[ref]
    else:
        path = Path(ref)
        if path.suffix not in (".toml", ".json") and not path.exists():
            expected = f"a shipped scenario ({', '.join(shipped)}) or a path to a .toml file"
            raise ConfigError(_ROOT, expected, os.fspath(ref))
        if not path.is_file():
            raise ConfigError(_ROOT, "an existing scenario file", os.fspath(ref))
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(_ROOT, "a readable UTF-8 scenario file", f"{path}: {exc}") from exc
    if path.suffix == ".json":  # a resolved scenario as written to OUT/scenario.json
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise ConfigError(str(path), "valid JSON", str(exc)) from exc
        return scenario_from_dict(data)
    return parse_scenario(text, source=str(path))


def describe_scenarios() -> list[tuple[str, str]]:
    """(name, one-line description) of every shipped scenario, sorted by name."""
    return [(name, load_scenario(name).description) for name in shipped_scenarios()]


def _to_plain(value: object) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, list | tuple):
        return [_to_plain(v) for v in value]
    return value


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """Every field of `s` as plain JSON-able data (enums as strings, tuples as lists).

    `scenario_from_dict(scenario_to_dict(s)) == s` for every valid scenario.
    """
    plain: dict[str, Any] = _to_plain(s)
    return plain


def validate_scenario(s: Scenario) -> Scenario:
    """Check a Scenario built in code by the rules of a file; returns it normalised (ints in float
    fields become floats)."""
    return scenario_from_dict(scenario_to_dict(s))


def _override(section: Any, name: str, raw: object, path: str) -> Any:
    cls = type(section)
    decoded = {f.name: getattr(section, f.name) for f in dataclasses.fields(cls)}
    value = _decode_field(cls, name, raw, f"{path}.{name}", decoded)
    new = dataclasses.replace(section, **{name: value})
    check = _CHECKS.get(cls)
    if check is not None:
        check(new, path)
    return new


def with_overrides(
    scenario: Scenario,
    agents: int | None = None,
    shape: str | None = None,
    seed: int | None = None,
) -> Scenario:
    """The scenario with command-line overrides applied, each checked like the file's field:
    `agents` is `scenario.agents.count`, `shape` `scenario.formation.shape`, `seed` `scenario.seed`.
    """
    s = scenario
    if agents is not None:
        s = dataclasses.replace(s, agents=_override(s.agents, "count", agents, f"{_ROOT}.agents"))
    if shape is not None:
        formation = _override(s.formation, "shape", shape, f"{_ROOT}.formation")
        s = dataclasses.replace(s, formation=formation)
    if seed is not None:
        s = _override(s, "seed", seed, _ROOT)
    return s
