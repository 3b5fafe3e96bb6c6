"""The scenario schema: every bound it declares is enforced, by path, from files and from code."""

from __future__ import annotations

import dataclasses
import math
import re
from typing import Annotated, Any, get_args, get_origin, get_type_hints

import msgspec
import pytest

from protocol.errors import ConfigError
from protocol.limits import FLOAT_MAX, INT64_MAX, MAX_AGENTS, MAX_OBSTACLE_PARTS, max_bursty_dropout
from protocol.scenario import (
    OBSTACLE_KIND_FIELDS,
    AlgorithmConfig,
    CommsConfig,
    ObstacleConfig,
    ObstacleKind,
    Scenario,
    VehicleConfig,
    WindConfig,
)
from protocol.scenario_check import check_section, to_plain
from protocol.scenario_file import parse_scenario, scenario_from_dict, shipped_scenarios


def unwrap(tp: Any) -> tuple[Any, list[msgspec.Meta]]:
    metas: list[msgspec.Meta] = []
    while get_origin(tp) is Annotated:
        tp, *extra = get_args(tp)
        metas += [m for m in extra if isinstance(m, msgspec.Meta)]
    return tp, metas


def outside(base: type, meta: msgspec.Meta) -> list[Any]:
    """Values just outside each finite bound of `meta`, for a field of type `base`."""
    out: list[Any] = []
    if base is int:
        out += [meta.ge - 1] if meta.ge is not None else []
        out += [meta.gt] if meta.gt is not None else []
        out += [meta.le + 1] if meta.le is not None else []
        out += [meta.lt] if meta.lt is not None else []
        return out
    if meta.ge is not None and meta.ge != -FLOAT_MAX:
        out.append(math.nextafter(float(meta.ge), -math.inf))
    if meta.gt is not None:
        out.append(float(meta.gt))
    if meta.le is not None and meta.le != FLOAT_MAX:
        out.append(math.nextafter(float(meta.le), math.inf))
    if meta.lt is not None:
        out.append(float(meta.lt))
    return out


def numeric_cases(cls: type, path: list[str]) -> list[tuple[list[str], Any, Any]]:
    """(path, value, default) for every bounded numeric field under table `cls`."""
    cases: list[tuple[list[str], Any, Any]] = []
    defaults = cls() if cls is not ObstacleConfig else None
    for name, tp in get_type_hints(cls, include_extras=True).items():
        base, metas = unwrap(tp)
        if dataclasses.is_dataclass(base):
            cases += numeric_cases(base, [*path, name])
        elif base in (int, float):
            cases += [([*path, name], v, None) for m in metas for v in outside(base, m)]
        elif get_origin(base) is tuple and len(get_args(base)) == 3:
            default = getattr(defaults, name)
            for m in unwrap(get_args(base)[0])[1]:
                for v in outside(float, m):
                    cases.append(([*path, name], [default[0], v, default[2]], default))
    return cases


SCENARIO_CASES = numeric_cases(Scenario, [])


def test_the_schema_has_bounds_to_test() -> None:
    paths = {".".join(p) for p, _, _ in SCENARIO_CASES}
    assert {"agents.count", "wind.frequency_hz", "vehicle.response_time_s", "seed"} <= paths
    assert {"comms.dropout", "mavlink.origin_lat_deg", "agents.start_extent_m"} <= paths
    assert len(paths) >= 40


@pytest.mark.parametrize(
    ("path", "value"),
    [(p, v) for p, v, _ in SCENARIO_CASES],
    ids=[f"{'.'.join(p)}={v}" for p, v, _ in SCENARIO_CASES],
)
def test_a_value_just_outside_a_bound_is_rejected_with_its_path(
    path: list[str], value: Any
) -> None:
    data: dict[str, Any] = {}
    table = data
    for step in path[:-1]:
        table = table.setdefault(step, {})
    table[path[-1]] = value
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data)
    assert info.value.path == "scenario." + ".".join(path)
    assert info.value.got == value


def float_fields(cls: type, path: list[str]) -> list[list[str]]:
    out: list[list[str]] = []
    for name, tp in get_type_hints(cls, include_extras=True).items():
        base, _ = unwrap(tp)
        if dataclasses.is_dataclass(base) and base is not ObstacleConfig:
            out += float_fields(base, [*path, name])
        elif base is float:
            out.append([*path, name])
    return out


@pytest.mark.parametrize("path", float_fields(Scenario, []), ids=".".join)
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_every_float_field_is_finite(path: list[str], bad: float) -> None:
    data: dict[str, Any] = {path[0]: {path[1]: bad}}
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data)
    assert info.value.path == "scenario." + ".".join(path)
    assert info.value.expected.startswith("finite ")


KIND_CASES = [
    (kind, name, v)
    for kind, rules in OBSTACLE_KIND_FIELDS.items()
    for name, tp in rules.items()
    for v in (
        outside(float, unwrap(tp)[1][0])
        if unwrap(tp)[0] is float
        else [[1.0, m.gt, 1.0] for m in unwrap(get_args(unwrap(tp)[0])[0])[1] if m.gt is not None]
        if get_origin(unwrap(tp)[0]) is tuple and len(get_args(unwrap(tp)[0])) == 3
        else []
    )
]


@pytest.mark.parametrize(("kind", "name", "value"), KIND_CASES)
def test_an_obstacle_field_its_kind_bounds_is_checked(
    kind: ObstacleKind, name: str, value: Any
) -> None:
    data = {"obstacles": [{"kind": kind.value, name: value}]}
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data)
    assert info.value.path == f"scenario.obstacles[0].{name}"


def test_kind_cases_cover_every_kind() -> None:
    assert {k for k, _, _ in KIND_CASES} == {
        ObstacleKind.BOX,
        ObstacleKind.SPHERE,
        ObstacleKind.CYLINDER,
    }


# --- the world's modules read the same rules ----------------------------------------------------


@pytest.mark.parametrize(
    ("cfg", "path"),
    [
        (WindConfig(frequency_hz=0.0), "scenario.wind.frequency_hz"),  # > 0, as in a file
        (VehicleConfig(response_time_s=0.0), "scenario.vehicle.response_time_s"),
        (CommsConfig(dropout=1.0), "scenario.comms.dropout"),
        (CommsConfig(dropout=0.7, burst=2.0), "scenario.comms.dropout"),
        (AlgorithmConfig(v_min_m_s=11.0), "scenario.algorithm.v_min_m_s"),
    ],
)
def test_check_section_applies_the_files_rules(cfg: Any, path: str) -> None:
    with pytest.raises(ConfigError) as info:
        check_section(cfg, path.rsplit(".", 1)[0])
    assert info.value.path == path
    with pytest.raises(ConfigError) as from_file:
        scenario_from_dict({path.split(".")[1]: to_plain(cfg)})
    assert from_file.value.path == path


def test_an_int_too_large_for_a_float_names_its_path() -> None:
    with pytest.raises(ConfigError) as info:
        scenario_from_dict({"agents": {"start_centre_m": [0, 2**1100, 0]}})
    assert info.value.path == "scenario.agents.start_centre_m[1]"
    assert info.value.expected == "finite number"


def int_fields(cls: type, path: list[str]) -> list[tuple[str, list[msgspec.Meta]]]:
    out: list[tuple[str, list[msgspec.Meta]]] = []
    for name, tp in get_type_hints(cls, include_extras=True).items():
        base, metas = unwrap(tp)
        if dataclasses.is_dataclass(base) and base is not ObstacleConfig:
            out += int_fields(base, [*path, name])
        elif base is int:
            out.append((".".join([*path, name]), metas))
    return out


def test_every_int_field_fits_in_int64() -> None:
    fields = dict(int_fields(Scenario, []))
    assert {"seed", "agents.count", "route.laps", "comms.table_capacity"} <= set(fields)
    for path, metas in fields.items():
        highs = [m.le for m in metas if m.le is not None]
        assert highs and max(highs) <= INT64_MAX, path


@pytest.mark.parametrize(
    ("text", "path", "got"),
    [
        ("[agents]\ncount = 100000000000000000000", "scenario.agents.count", 10**20),
        (f"[agents]\ncount = {MAX_AGENTS + 1}", "scenario.agents.count", MAX_AGENTS + 1),
        (f"seed = {INT64_MAX + 1}", "scenario.seed", INT64_MAX + 1),
        (f"[route]\nlaps = {INT64_MAX + 1}", "scenario.route.laps", INT64_MAX + 1),
        ("[comms]\ntable_capacity = 10000000000", "scenario.comms.table_capacity", 10**10),
    ],
)
def test_a_huge_int_in_a_file_is_a_config_error(text: str, path: str, got: int) -> None:
    with pytest.raises(ConfigError) as info:
        parse_scenario(text)
    assert (info.value.path, info.value.got) == (path, got)
    assert str(info.value).startswith(f"{path}: expected int ")


def test_the_agent_count_cap_is_allowed() -> None:
    assert parse_scenario(f"[agents]\ncount = {MAX_AGENTS}").agents.count == MAX_AGENTS


def test_check_section_normalises_ints_to_floats() -> None:
    checked = check_section(WindConfig(intensity_m_s=2), "scenario.wind")  # type: ignore[arg-type]
    assert checked == WindConfig(intensity_m_s=2.0) and type(checked.intensity_m_s) is float


@pytest.mark.parametrize("burst", [1.5, 2.0, 5.0, 40.0])
def test_the_gilbert_elliott_bound_is_exact(burst: float) -> None:
    limit = max_bursty_dropout(burst)
    assert limit / (burst * (1.0 - limit)) == pytest.approx(1.0)  # P(good -> bad) = 1 at the bound
    check_section(CommsConfig(dropout=limit, burst=burst), "scenario.comms")
    with pytest.raises(ConfigError):
        check_section(CommsConfig(dropout=math.nextafter(limit, 1.0), burst=burst), "c")


def test_one_obstacle_cap_for_files_and_the_wire() -> None:
    """A message carries MAX_OBSTACLE_PARTS readings: the obstacles' parts and the ground's."""
    spheres = [{"kind": "sphere"}] * (MAX_OBSTACLE_PARTS - 1)
    s = scenario_from_dict({"obstacles": spheres})
    assert len(s.obstacles) == MAX_OBSTACLE_PARTS - 1 and s.sensed_parts == MAX_OBSTACLE_PARTS
    union = {"kind": "union", "parts": [{"kind": "box"}] * 2}
    with pytest.raises(ConfigError) as info:
        scenario_from_dict({"obstacles": [*spheres[:-1], union]})
    assert info.value.path == "scenario.obstacles"
    assert info.value.got == MAX_OBSTACLE_PARTS


# --- the shipped files ---------------------------------------------------------------------------

_CRUISE = re.compile(r"at the default (?:structure speed of )?(?P<speed>[\d.]+) m/s")


def test_shipped_comments_quote_the_default_cruise_speed() -> None:
    quoted = {
        name: [float(m["speed"]) for m in _CRUISE.finditer(f.read_text(encoding="utf-8"))]
        for name, f in shipped_scenarios().items()
    }
    assert sum(len(q) for q in quoted.values()) >= 6
    speed = AlgorithmConfig().structure_speed_m_s
    assert all(s == speed for q in quoted.values() for s in q), quoted


def test_a_loaded_scenario_stores_every_field() -> None:
    """A field that took its default is stored too, so `vars()` and pickling see the whole table."""
    s = scenario_from_dict({"agents": {"count": 3}, "obstacles": [{"kind": "sphere"}]})
    for table in (s, s.agents, s.formation, s.obstacles[0], s.mavlink):
        assert set(vars(table)) == {f.name for f in dataclasses.fields(table)}
