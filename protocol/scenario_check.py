"""Scenario validation: data to `protocol.scenario` types by their schema, errors by field path.

This module owns how a scenario (or one of its tables) is checked, and nothing else: the rules
themselves are the annotations of `protocol.scenario` (types, `msgspec.Meta` bounds, defaults),
read by `msgspec.convert(..., strict=True)`, plus the few rules that tie several fields together
(`_check_*` below, the only ones written here). Files, overrides and shipped scenarios live in
`protocol.scenario_file`; the world's modules call `check_section` on the configs they are given.

Errors: every failure is a `ConfigError` whose path starts at the caller's root (`scenario.` for a
file) and uses `[i]` for array indices: `scenario.obstacles[1].radius_m: expected number > 0,
got -2`. `got` is the value as it was written, not as it was converted; `expected` is derived
from the field's annotation. A float field accepts an int; an int field rejects bools and floats
(`10.0` is not a count); NaN and infinities are rejected everywhere; enums take their string
values. msgspec does not refuse unknown keys of a dataclass, so `_prescan` does, first,
with a "did you mean" suggestion (a typo must never turn silently into a default).
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import functools
import math
import re
from collections.abc import Callable, Mapping
from typing import Annotated, Any, TypeVar, get_args, get_origin, get_type_hints

import msgspec

from protocol.errors import ConfigError
from protocol.limits import (
    FLOAT_MAX,
    INT64_MAX,
    MAX_FRAMES,
    MAX_OBSTACLE_PARTS,
    max_bursty_dropout,
)
from protocol.scenario import (
    ALGORITHM_PRESETS,
    OBSTACLE_KIND_FIELDS,
    AlgorithmConfig,
    AlgorithmPreset,
    CommsConfig,
    FenceConfig,
    FenceVolume,
    FenceVolumeKind,
    GroundConfig,
    GroundKind,
    ObstacleConfig,
    ObstacleKind,
    RouteConfig,
    RouteKind,
    Scenario,
)

__all__ = [
    "check_section",
    "check_value",
    "convert_scenario",
    "describe",
    "message_error",
    "resolve_preset",
    "to_plain",
]

T = TypeVar("T")


class _Missing:
    """The `got` of a required key that is absent."""

    def __repr__(self) -> str:
        return "nothing"


_MISSING = _Missing()


def message_error(path: str, expected: str, got: object, message: str) -> ConfigError:
    """A ConfigError whose text is `message` instead of the `expected ..., got ...` form."""
    err = ConfigError(path, expected, got)
    err.args = (message,)  # str(err) is args[0]; path, expected and got stay as attributes
    return err


# --- reading the schema ------------------------------------------------------------------------


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls, include_extras=True)


def _unwrap(tp: Any) -> tuple[Any, list[msgspec.Meta]]:
    """The type under `Annotated[...]` and its Meta constraints."""
    metas: list[msgspec.Meta] = []
    while get_origin(tp) is Annotated:
        tp, *extra = get_args(tp)
        metas.extend(m for m in extra if isinstance(m, msgspec.Meta))
    return tp, metas


def _is_table(tp: object) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _variadic_item(tp: object) -> object | None:
    """The item type of `tuple[X, ...]`, else None."""
    args = get_args(tp)
    if get_origin(tp) is tuple and len(args) == 2 and args[1] is Ellipsis:
        return args[0]
    return None


def _child(tp: Any, step: str | int) -> Any:
    """The type one step (a field name or an array index) below `tp`, or None."""
    base, _ = _unwrap(tp)
    if isinstance(step, str):
        return _hints(base).get(step) if _is_table(base) else None
    item = _variadic_item(base)
    if item is not None:
        return item
    args = get_args(base)
    return args[step] if get_origin(base) is tuple and step < len(args) else None


def _num(x: float) -> str:
    if x == INT64_MAX:
        return "2**63 - 1"
    return str(x) if isinstance(x, int) else f"{x:g}"


def _bounds(metas: list[msgspec.Meta]) -> str:
    """` >= 0`, ` in (0, 1]`, ... ; the finite bounds +-FLOAT_MAX go without saying."""
    lo = next(((m.gt, "(") for m in metas if m.gt is not None), None)
    lo = lo or next(((m.ge, "[") for m in metas if m.ge is not None), None)
    hi = next(((m.lt, ")") for m in metas if m.lt is not None), None)
    hi = hi or next(((m.le, "]") for m in metas if m.le is not None), None)
    lo = None if lo is not None and lo[0] == -FLOAT_MAX else lo
    hi = None if hi is not None and hi[0] == FLOAT_MAX else hi
    if lo is not None and hi is not None:
        return f" in {lo[1]}{_num(lo[0])}, {_num(hi[0])}{hi[1]}"
    if lo is not None:
        return f" {'>' if lo[1] == '(' else '>='} {_num(lo[0])}"
    if hi is not None:
        return f" {'<' if hi[1] == ')' else '<='} {_num(hi[0])}"
    return ""


def describe(tp: Any) -> str:
    """What a value of type `tp` looks like in a scenario file, with its bounds."""
    base, metas = _unwrap(tp)
    described = next((m.description for m in metas if m.description), None)
    if described:
        return described
    if _is_table(base):
        return "table"
    if isinstance(base, type) and issubclass(base, enum.StrEnum):
        return "one of " + ", ".join(repr(m.value) for m in base)
    simple = {bool: "bool", str: "string", int: "int", float: "number"}
    if base in simple:
        return simple[base] + _bounds(metas)
    item = _variadic_item(base)
    if item is not None:
        return (
            "array of tables" if _is_table(_unwrap(item)[0]) else f"array (each {describe(item)})"
        )
    args = get_args(base)
    if get_origin(base) is tuple and len(args) == 3 and all(_unwrap(a)[0] is float for a in args):
        bounds = _bounds(_unwrap(args[0])[1])
        return f"3 numbers{bounds}" if bounds else "3 numbers [x, y, z]"
    return f"array of {len(args)} values"


# --- msgspec's errors as ConfigErrors ----------------------------------------------------------

_AT = re.compile(r"^(?P<what>.*?)(?: - at `\$(?P<path>.*)`)?$", re.DOTALL)
_STEP = re.compile(r"\.([^.\[\]]+)|\[(\d+)\]")
_FIELD = re.compile(r"`([^`]*)`")


def _steps(path: str) -> list[str | int]:
    return [name if name else int(index) for name, index in _STEP.findall(path)]


def _join(root: str, steps: list[str | int]) -> str:
    return root + "".join(f"[{s}]" if isinstance(s, int) else f".{s}" for s in steps)


def _raw_at(raw: object, steps: list[str | int]) -> object:
    for step in steps:
        if isinstance(step, str) and isinstance(raw, Mapping):
            raw = raw.get(step, _MISSING)
        elif isinstance(step, int) and isinstance(raw, list | tuple) and step < len(raw):
            raw = raw[step]
        else:
            return _MISSING
    return raw


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _config_error(err: msgspec.ValidationError, raw: object, tp: Any, root: str) -> ConfigError:
    match = _AT.match(str(err))
    what, steps = (match["what"], _steps(match["path"] or "")) if match else (str(err), [])
    types = [tp]
    for step in steps:
        types.append(_child(types[-1], step))
    if what.startswith("Object missing required field"):
        name = _FIELD.findall(what)[0]
        return ConfigError(
            _join(root, [*steps, name]), f"{describe(_child(types[-1], name))} (required)", _MISSING
        )
    value = _raw_at(raw, steps)
    # Past its type, an element of a bounded vector breaks the vector's rule: name the vector.
    finite = _is_number(value) and math.isfinite(value)  # type: ignore[arg-type]
    if steps and isinstance(steps[-1], int) and finite:
        parent = _unwrap(types[-2])[0]
        if _variadic_item(parent) is None and _bounds(_unwrap(types[-1])[1]):
            steps, types = steps[:-1], types[:-1]
            value = _raw_at(raw, steps)
    if steps and isinstance(steps[-1], int) and _variadic_item(_unwrap(types[-2])[0]) is None:
        types[-1] = _unwrap(types[-1])[0]  # an element of a vector: its type, not its bounds
    expected = describe(types[-1]) if types[-1] is not None else "a valid value"
    if isinstance(value, float) and not math.isfinite(value):
        expected = f"finite {expected}"
    return ConfigError(_join(root, steps), expected, value)


def _unknown_key(path: str, key: str, known: list[str]) -> ConfigError:
    message = f"{path}: unknown key; known keys: {', '.join(known)}"
    close = difflib.get_close_matches(key, known, n=1)
    if close:
        message += f"; did you mean {close[0]!r}?"
    return message_error(path, "one of the known keys " + ", ".join(known), key, message)


def _prescan(raw: object, tp: Any, path: str) -> None:
    """What msgspec does not refuse by path: a key that names no field (in tables and arrays of
    tables), and an int too large for a float field (msgspec raises a bare OverflowError)."""
    base, _ = _unwrap(tp)
    if _is_table(base) and isinstance(raw, Mapping):
        known = [f.name for f in dataclasses.fields(base)]
        for key in raw:
            if key not in known:
                raise _unknown_key(f"{path}.{key}", str(key), known)
        for name in known:
            if name in raw:
                _prescan(raw[name], _hints(base)[name], f"{path}.{name}")
    elif get_origin(base) is tuple and isinstance(raw, list | tuple):
        for i, item in enumerate(raw):
            child = _child(base, i)
            if child is not None:
                _prescan(item, child, f"{path}[{i}]")
    elif base is float and isinstance(raw, int) and not isinstance(raw, bool):
        try:
            float(raw)
        except OverflowError:
            raise ConfigError(path, f"finite {describe(base)}", raw) from None


def check_value(path: str, raw: object, tp: Any) -> Any:
    """`raw` converted to the (annotated) type `tp`, or a ConfigError naming `path`."""
    _prescan(raw, tp, path)
    try:
        value = msgspec.convert(raw, tp, strict=True)
    except msgspec.ValidationError as err:
        raise _config_error(err, raw, tp, path) from None
    _fill(value)
    return value


def _fill(value: object) -> None:
    """Store every field in the instance: `msgspec.convert` leaves a field that takes its
    default to the class attribute, so an instance's `__dict__` would not be the whole config."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        for f in dataclasses.fields(value):
            item = getattr(value, f.name)
            if f.name not in value.__dict__:
                object.__setattr__(value, f.name, item)
            _fill(item)
    elif isinstance(value, tuple):
        for item in value:
            _fill(item)


def to_plain(value: object) -> Any:
    """A config as plain data (enums as strings, tuples as lists), as a file would hold it."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, list | tuple):
        return [to_plain(v) for v in value]
    if hasattr(value, "tolist"):  # numpy scalars and arrays
        return to_plain(value.tolist())
    return value


# --- rules that tie several fields together ----------------------------------------------------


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
    if c.burst > 1.0 and c.dropout > max_bursty_dropout(c.burst):
        limit = max_bursty_dropout(c.burst)
        raise ConfigError(
            f"{path}.dropout", f"number <= {limit:.3f} with burst = {c.burst:g}", c.dropout
        )


def _segments_cross(
    a: tuple[float, float], b: tuple[float, float], c: tuple[float, float], d: tuple[float, float]
) -> bool:
    """Whether the closed segments ab and cd meet (collinear overlaps included)."""

    def orient(p: tuple[float, float], q: tuple[float, float], r: tuple[float, float]) -> float:
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    def within(p: tuple[float, float], q: tuple[float, float], r: tuple[float, float]) -> bool:
        return min(p[0], q[0]) <= r[0] <= max(p[0], q[0]) and min(p[1], q[1]) <= r[1] <= max(
            p[1], q[1]
        )

    o1, o2, o3, o4 = orient(a, b, c), orient(a, b, d), orient(c, d, a), orient(c, d, b)
    if (o1 > 0) != (o2 > 0) and (o3 > 0) != (o4 > 0) and 0 not in (o1, o2, o3, o4):
        return True
    return any(
        o == 0 and within(p, q, r)
        for o, p, q, r in ((o1, a, b, c), (o2, a, b, d), (o3, c, d, a), (o4, c, d, b))
    )


def _check_fence_volume(v: FenceVolume, path: str) -> None:
    if v.kind is FenceVolumeKind.BOX:
        return
    if not v.floor_m < v.ceiling_m:
        raise ConfigError(f"{path}.floor_m", f"number < ceiling_m ({v.ceiling_m:g})", v.floor_m)
    pts = v.vertices_m
    if len(pts) < 3:
        raise ConfigError(
            f"{path}.vertices_m", "at least 3 [x, y] vertices for kind 'polygon'", to_plain(pts)
        )
    n = len(pts)
    area2 = sum(pts[i][0] * pts[(i + 1) % n][1] - pts[(i + 1) % n][0] * pts[i][1] for i in range(n))
    if not abs(area2) > 1e-9:
        raise ConfigError(f"{path}.vertices_m", "a polygon of non-zero area", to_plain(pts))
    for i in range(n):
        for j in range(i + 1, n):
            if j == i + 1 or (i == 0 and j == n - 1):
                continue  # neighbouring edges share a vertex
            if _segments_cross(pts[i], pts[(i + 1) % n], pts[j], pts[(j + 1) % n]):
                raise message_error(
                    f"{path}.vertices_m",
                    "a simple polygon",
                    to_plain(pts),
                    f"{path}.vertices_m: expected a simple polygon, got edges {i} and {j} "
                    f"crossing in {to_plain(pts)}",
                )


def _check_fence(f: FenceConfig, path: str) -> None:
    if not f.min_altitude_m < f.max_altitude_m:
        raise ConfigError(
            f"{path}.min_altitude_m",
            f"number < max_altitude_m ({f.max_altitude_m:g})",
            f.min_altitude_m,
        )
    for name in ("keep_in", "keep_out"):
        for i, v in enumerate(getattr(f, name)):
            _check_fence_volume(v, f"{path}.{name}[{i}]")


def _check_ground(g: GroundConfig, path: str) -> None:
    if g.kind is GroundKind.HEIGHTMAP and not g.file:
        raise ConfigError(f"{path}.file", "a .npy or .csv file when kind = 'heightmap'", g.file)


def _check_obstacle(
    o: ObstacleConfig, path: str, raw: object = None, in_union: bool = False
) -> None:
    """The rules of `o`'s kind; `raw` is `o` as written, if known (errors quote it)."""
    if in_union and o.kind is ObstacleKind.UNION:
        raise ConfigError(
            f"{path}.kind", "one of 'box', 'sphere', 'cylinder' (a union's part)", o.kind.value
        )
    written = raw if isinstance(raw, Mapping) else {}
    for name, tp in OBSTACLE_KIND_FIELDS[o.kind].items():
        check_value(f"{path}.{name}", written.get(name, to_plain(getattr(o, name))), tp)
    for i, part in enumerate(o.parts):
        _check_obstacle(part, f"{path}.parts[{i}]", _raw_at(written, ["parts", i]), True)


def _check_scenario(s: Scenario, path: str, raw: object = None) -> None:
    _check_route(s.route, f"{path}.route")
    for i, o in enumerate(s.obstacles):
        _check_obstacle(o, f"{path}.obstacles[{i}]", _raw_at(raw, ["obstacles", i]))
    _check_comms(s.comms, f"{path}.comms")
    _check_ground(s.ground, f"{path}.ground")
    _check_fence(s.fence, f"{path}.fence")
    _check_algorithm(s.algorithm, f"{path}.algorithm")
    if s.sensed_parts > MAX_OBSTACLE_PARTS:
        raise ConfigError(
            f"{path}.obstacles",
            f"at most {MAX_OBSTACLE_PARTS - 1} convex parts (a union counts its parts; "
            "the ground is one more reading)",
            s.obstacle_parts,
        )
    if not s.run.max_duration_s * s.run.control_rate_hz <= MAX_FRAMES:  # inf and NaN fail too
        raise ConfigError(
            f"{path}.run.max_duration_s",
            f"at most {MAX_FRAMES} frames at control_rate_hz = {s.run.control_rate_hz}",
            s.run.max_duration_s,
        )


_CHECKS: dict[type, Callable[[Any, str], None]] = {
    Scenario: _check_scenario,
    AlgorithmConfig: _check_algorithm,
    RouteConfig: _check_route,
    ObstacleConfig: _check_obstacle,
    CommsConfig: _check_comms,
    FenceConfig: _check_fence,
    FenceVolume: _check_fence_volume,
    GroundConfig: _check_ground,
}


def resolve_preset(algorithm: object, path: str) -> object:
    """An `[algorithm]` table as written, with its `preset`'s fields filled in: the preset sets
    every field it names, a field the table also gives wins. `path` names the table."""
    if not isinstance(algorithm, Mapping) or "preset" not in algorithm:
        return algorithm
    preset = check_value(f"{path}.preset", algorithm["preset"], AlgorithmPreset)
    return {**to_plain(ALGORITHM_PRESETS[preset]), **algorithm}


def convert_scenario(data: object, path: str = "scenario") -> Scenario:
    """Decode and validate parsed scenario data (a TOML or JSON object); an `[algorithm]`
    table's `preset` is resolved first (`resolve_preset`)."""
    if isinstance(data, Mapping) and "algorithm" in data:
        data = {**data, "algorithm": resolve_preset(data["algorithm"], f"{path}.algorithm")}
    scenario: Scenario = check_value(path, data, Scenario)
    _check_scenario(scenario, path, data)
    return scenario


def check_section(cfg: T, path: str) -> T:
    """`cfg` (a table of `protocol.scenario`, usually built in code) checked by the schema's rules
    and returned normalised (ints in float fields become floats); `path` names it in errors,
    e.g. `scenario.wind`."""
    checked: T = check_value(path, to_plain(cfg), type(cfg))
    check = _CHECKS.get(type(cfg))
    if check is not None:
        check(checked, path)
    return checked
