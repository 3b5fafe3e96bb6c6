"""protocol.scenario_file: shipped files load, defaults fill gaps, bad values name their path."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import ConfigError
from protocol.scenario import (
    OBSTACLE_KIND_FIELDS,
    AgentsConfig,
    AlgorithmConfig,
    CommsConfig,
    FormationConfig,
    ObstacleConfig,
    ObstacleKind,
    Orientation,
    RouteConfig,
    RouteKind,
    Scenario,
    Shape,
    WindAxis,
    WindConfig,
)
from protocol.scenario_file import (
    describe_scenarios,
    load_scenario,
    parse_scenario,
    scenario_from_dict,
    scenario_to_dict,
    shipped_scenarios,
    validate_scenario,
    with_overrides,
)

SHIPPED = {
    "demo",
    "formation",
    "figure-eight",
    "cross",
    "cross-upright",
    "obstacles",
    "narrow-gap",
    "recovery",
    "wind",
}


def error_of(text: str) -> str:
    with pytest.raises(ConfigError) as info:
        parse_scenario(text)
    return str(info.value)


# --- shipped scenarios -------------------------------------------------------------------------


def test_shipped_names() -> None:
    assert set(shipped_scenarios()) == SHIPPED
    assert all(p.is_file() and p.name.endswith(".toml") for p in shipped_scenarios().values())


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_every_shipped_scenario_loads(name: str) -> None:
    s = load_scenario(name)
    assert s.name == name
    assert s.description and "\n" not in s.description
    assert s == validate_scenario(s)
    assert load_scenario(shipped_scenarios()[name]) == s  # by path too


def test_describe_scenarios() -> None:
    described = dict(describe_scenarios())
    assert set(described) == SHIPPED
    assert described["demo"] == load_scenario("demo").description


def test_demo_is_the_papers_cross_on_a_220_m_route() -> None:
    s = load_scenario("demo")
    assert s.agents.count == 10
    assert s.agents.start_centre_m == (0.0, 0.0, 20.0)
    assert s.formation.shape is Shape.LINE
    assert s.formation.orientation is Orientation.TRAVEL
    assert s.route.kind is RouteKind.POINT and s.route.destination_m == (220.0, 0.0, 20.0)
    assert s.run.max_duration_s == 120.0
    (cross,) = s.obstacles
    assert cross.kind is ObstacleKind.UNION
    assert [(p.kind, p.centre_m, p.size_m) for p in cross.parts] == [
        (ObstacleKind.BOX, (110.0, 0.0, 20.0), (34.0, 10.0, 4.0)),
        (ObstacleKind.BOX, (110.0, 0.0, 20.0), (10.0, 50.0, 4.0)),
    ]


def test_shipped_experiments_match_the_brief() -> None:
    assert load_scenario("formation").agents.count == 9
    assert load_scenario("formation").obstacles == ()
    assert load_scenario("formation").route.destination_m == (0.0, 0.0, 20.0)
    eight = load_scenario("figure-eight").route
    assert (eight.kind, eight.radius_m, eight.laps) == (RouteKind.FIGURE_EIGHT, 65.0, 1)
    assert load_scenario("cross").obstacles[0].parts[0].centre_m == (51.0, 0.0, 20.0)
    assert load_scenario("recovery").route.destination_m == (500.0, 0.0, 20.0)
    assert load_scenario("recovery").obstacles[0].parts[1].centre_m == (50.0, 0.0, 20.0)
    wind = load_scenario("wind").wind
    assert (wind.enabled, wind.axis, wind.intensity_m_s, wind.turbulence, wind.frequency_hz) == (
        True,
        WindAxis.Y,
        2.0,
        0.5,
        1.0,
    )
    assert load_scenario("wind").obstacles == ()


def test_obstacles_has_a_14_m_pillar_gap() -> None:
    pillars = [o for o in load_scenario("obstacles").obstacles if o.kind is ObstacleKind.CYLINDER]
    a, b = pillars
    gap_m = math.dist(a.centre_m, b.centre_m) - a.radius_m - b.radius_m
    assert gap_m == pytest.approx(14.0)


def test_load_by_path_and_bad_refs(tmp_path: Path) -> None:
    f = tmp_path / "mine.toml"
    f.write_text('name = "mine"\n[agents]\ncount = 3\n', encoding="utf-8")
    assert load_scenario(f).agents.count == 3
    assert load_scenario(str(f)).name == "mine"
    with pytest.raises(ConfigError) as info:
        load_scenario("no-such-scenario")
    assert info.value.path == "scenario"
    assert all(name in str(info.value) for name in SHIPPED)
    with pytest.raises(ConfigError, match="existing scenario file"):
        load_scenario(tmp_path / "missing.toml")


# --- defaults and unknown keys -----------------------------------------------------------------


def test_empty_file_is_the_default_scenario() -> None:
    assert parse_scenario("") == Scenario()


def test_missing_keys_take_the_defaults() -> None:
    s = parse_scenario("seed = 7\n[agents]\ncount = 4\n[comms]\ndropout = 0.1\n")
    assert s.seed == 7
    assert s.agents == AgentsConfig(count=4)
    assert s.comms == CommsConfig(dropout=0.1)
    assert s.formation == FormationConfig()


def test_ints_become_floats() -> None:
    s = parse_scenario("[formation]\nspacing_m = 8\n[agents]\nstart_centre_m = [1, 2, 3]\n")
    assert isinstance(s.formation.spacing_m, float) and s.formation.spacing_m == 8.0
    assert all(isinstance(c, float) for c in s.agents.start_centre_m)


KNOWN_AGENTS = "count, start_centre_m, start_extent_m, start_speed_max_m_s, min_start_separation_m"


def test_unknown_key_top_level() -> None:
    message = error_of('nmae = "x"\n')
    assert message.startswith("scenario.nmae: unknown key; known keys: name, description, seed,")
    assert message.endswith("did you mean 'name'?")


def test_unknown_key_nested() -> None:
    message = error_of("[agents]\ncuont = 10\n")
    assert message == (
        f"scenario.agents.cuont: unknown key; known keys: {KNOWN_AGENTS}; did you mean 'count'?"
    )


def test_unknown_key_in_a_union_part() -> None:
    text = """
[[obstacles]]
kind = "sphere"
[[obstacles]]
kind = "union"
[[obstacles.parts]]
kind = "box"
colour = "red"
"""
    with pytest.raises(ConfigError) as info:
        parse_scenario(text)
    assert info.value.path == "scenario.obstacles[1].parts[0].colour"
    assert str(info.value).startswith("scenario.obstacles[1].parts[0].colour: unknown key; known")


def test_unknown_table() -> None:
    assert error_of("[wnid]\nenabled = true\n").startswith("scenario.wnid: unknown key;")


# --- types -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            '[agents]\ncount = "ten"',
            "scenario.agents.count: expected int in [1, 100000], got 'ten'",
        ),
        ("[agents]\ncount = true", "scenario.agents.count: expected int in [1, 100000], got True"),
        ("[agents]\ncount = 10.0", "scenario.agents.count: expected int in [1, 100000], got 10.0"),
        (
            "[agents]\nstart_centre_m = [1, 2]",
            "scenario.agents.start_centre_m: expected 3 numbers [x, y, z], got [1, 2]",
        ),
        (
            "[agents]\nstart_centre_m = [1, nan, 2]",
            "scenario.agents.start_centre_m[1]: expected finite number, got nan",
        ),
        (
            '[agents]\nstart_centre_m = [1, "2", 3]',
            "scenario.agents.start_centre_m[1]: expected number, got '2'",
        ),
        (
            "[formation]\nspacing_m = inf",
            "scenario.formation.spacing_m: expected finite number > 0, got inf",
        ),
        (
            "[formation]\nheading_deg = true",
            "scenario.formation.heading_deg: expected number, got True",
        ),
        ("[wind]\nenabled = 1", "scenario.wind.enabled: expected bool, got 1"),
        ("name = 3", "scenario.name: expected string, got 3"),
        ("agents = 3", "scenario.agents: expected table, got 3"),
        ("obstacles = 3", "scenario.obstacles: expected array of tables, got 3"),
        ("seed = -1", "scenario.seed: expected int in [0, 2**63 - 1], got -1"),
        (
            "[[obstacles]]\nkind = 'sphere'\n[[obstacles]]\nkind = 'sphere'\nradius_m = -2",
            "scenario.obstacles[1].radius_m: expected number > 0, got -2",
        ),
        (
            "[[obstacles]]\nname = 'rock'",
            "scenario.obstacles[0].kind: expected one of 'box', 'sphere', 'cylinder', 'union'"
            " (required), got nothing",
        ),
    ],
)
def test_type_errors_name_path_and_value(text: str, message: str) -> None:
    assert error_of(text) == message


def test_waypoint_errors_index_the_array() -> None:
    text = "[route]\nkind = 'waypoints'\nwaypoints_m = [[1, 2, 3], [4, 5]]"
    assert (
        error_of(text) == "scenario.route.waypoints_m[1]: expected 3 numbers [x, y, z], got [4, 5]"
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "[formation]\nshape = 'square'",
            "scenario.formation.shape: expected one of 'line', 'circle', 'triangle', got 'square'",
        ),
        (
            "[formation]\nshape = 'LINE'",
            "scenario.formation.shape: expected one of 'line', 'circle', 'triangle', got 'LINE'",
        ),
        (
            "[algorithm]\nformation_law = 1",
            "scenario.algorithm.formation_law: expected one of 'paper', 'structure', got 1",
        ),
        (
            "[wind]\naxis = 'w'",
            "scenario.wind.axis: expected one of 'x', 'y', 'z', got 'w'",
        ),
    ],
)
def test_enum_values_are_checked(text: str, message: str) -> None:
    assert error_of(text) == message


def test_enum_values_decode() -> None:
    s = parse_scenario(
        "[algorithm]\ninitial_formation = 'virtual-target'\nobstacle_repulsion = 'mean'"
    )
    assert s.algorithm.initial_formation.value == "virtual-target"
    assert s.algorithm.obstacle_repulsion.value == "mean"


# --- value rules -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "path"),
    [
        ("[agents]\ncount = 0", "scenario.agents.count"),
        ("[agents]\nstart_extent_m = [1, -1, 0]", "scenario.agents.start_extent_m"),
        ("[formation]\nspacing_m = 0", "scenario.formation.spacing_m"),
        ("[route]\nlaps = 0", "scenario.route.laps"),
        ("[route]\nradius_m = -65", "scenario.route.radius_m"),
        ("[route]\nkind = 'waypoints'", "scenario.route.waypoints_m"),
        ("[wind]\nturbulence = 1.5", "scenario.wind.turbulence"),
        ("[comms]\ndropout = -0.1", "scenario.comms.dropout"),
        ("[comms]\nburst = -1", "scenario.comms.burst"),
        ("[comms]\nbroadcast_radius_m = 0", "scenario.comms.broadcast_radius_m"),
        ("[comms]\ntable_capacity = 0", "scenario.comms.table_capacity"),
        ("[sensor]\nrange_m = 0", "scenario.sensor.range_m"),
        ("[vehicle]\nmax_speed_m_s = 0", "scenario.vehicle.max_speed_m_s"),
        ("[vehicle]\nmax_accel_m_s2 = -1", "scenario.vehicle.max_accel_m_s2"),
        ("[run]\ncontrol_rate_hz = 0", "scenario.run.control_rate_hz"),
        ("[run]\nmax_duration_s = 0", "scenario.run.max_duration_s"),
        ("[algorithm]\nalpha = 0", "scenario.algorithm.alpha"),
        ("[algorithm]\nalpha = 1.01", "scenario.algorithm.alpha"),
        ("[algorithm]\nw_adjust = 0", "scenario.algorithm.w_adjust"),
        ("[algorithm]\nw_vector = 1", "scenario.algorithm.w_vector"),
        ("[algorithm]\nw_vector = -0.1", "scenario.algorithm.w_vector"),
        ("[algorithm]\nexclusion_radius_m = 20", "scenario.algorithm.exclusion_radius_m"),
        ("[algorithm]\nneighbour_radius_m = 2", "scenario.algorithm.exclusion_radius_m"),
        ("[algorithm]\nv_min_m_s = 11", "scenario.algorithm.v_min_m_s"),
        ("[[obstacles]]\nkind = 'box'\nsize_m = [1, 0, 1]", "scenario.obstacles[0].size_m"),
        ("[[obstacles]]\nkind = 'sphere'\nradius_m = 0", "scenario.obstacles[0].radius_m"),
        ("[[obstacles]]\nkind = 'cylinder'\nheight_m = 0", "scenario.obstacles[0].height_m"),
        ("[[obstacles]]\nkind = 'union'", "scenario.obstacles[0].parts"),
        (
            "[[obstacles]]\nkind = 'sphere'\n[[obstacles.parts]]\nkind = 'box'",
            "scenario.obstacles[0].parts",
        ),
        (
            "[[obstacles]]\nkind = 'union'\n[[obstacles.parts]]\nkind = 'union'\n"
            "[[obstacles.parts.parts]]\nkind = 'box'",
            "scenario.obstacles[0].parts[0].kind",
        ),
    ],
)
def test_value_rules(text: str, path: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_scenario(text)
    assert info.value.path == path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "[wind]\nturbulence = 1.5",
            "scenario.wind.turbulence: expected number in [0, 1], got 1.5",
        ),
        ("[algorithm]\nalpha = 0", "scenario.algorithm.alpha: expected number in (0, 1], got 0"),
        (
            "[algorithm]\nw_vector = 1",
            "scenario.algorithm.w_vector: expected number in [0, 1), got 1",
        ),
        (
            "[algorithm]\nexclusion_radius_m = 25",
            "scenario.algorithm.exclusion_radius_m: expected number < neighbour_radius_m (20.0),"
            " got 25.0",
        ),
        (
            "[agents]\nstart_extent_m = [1, -1, 0]",
            "scenario.agents.start_extent_m: expected 3 numbers >= 0, got [1, -1, 0]",
        ),
    ],
)
def test_value_rule_messages(text: str, message: str) -> None:
    assert error_of(text) == message


def test_kind_rules_only_apply_to_the_fields_the_kind_uses() -> None:
    # A box does not use radius_m, so a meaningless radius is not an error of the box.
    (box,) = parse_scenario("[[obstacles]]\nkind = 'box'\nradius_m = 0").obstacles
    assert box.kind is ObstacleKind.BOX


def test_every_kind_rule_names_a_real_field() -> None:
    obstacle_fields = {f.name for f in dataclasses.fields(ObstacleConfig)}
    assert set(OBSTACLE_KIND_FIELDS) == set(ObstacleKind)
    for rules in OBSTACLE_KIND_FIELDS.values():
        assert set(rules) <= obstacle_fields


# --- TOML syntax -------------------------------------------------------------------------------


def test_toml_syntax_error_names_source_and_line() -> None:
    with pytest.raises(ConfigError) as info:
        parse_scenario('name = "x"\n[agents]\ncount = \n', source="my.toml")
    assert info.value.path == "my.toml:3:9"
    assert str(info.value).startswith("my.toml:3:9: invalid TOML: ")
    assert "line 3" in str(info.value)


def test_load_error_carries_the_file_as_a_note(tmp_path: Path) -> None:
    f = tmp_path / "bad.toml"
    f.write_text("[agents]\ncount = 0\n", encoding="utf-8")
    with pytest.raises(ConfigError) as info:
        load_scenario(f)
    assert info.value.path == "scenario.agents.count"
    assert any(str(f) in note for note in info.value.__notes__)


# --- overrides ---------------------------------------------------------------------------------


def test_with_overrides_applies_and_keeps_the_rest() -> None:
    base = load_scenario("demo")
    s = with_overrides(base, agents=5, shape="circle", seed=3)
    assert (s.agents.count, s.formation.shape, s.seed) == (5, Shape.CIRCLE, 3)
    assert s.formation.shape is Shape.CIRCLE
    assert dataclasses.replace(s, agents=base.agents, formation=base.formation, seed=0) == base
    assert with_overrides(base) == base


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"agents": 0}, "scenario.agents.count: expected int in [1, 100000], got 0"),
        ({"agents": True}, "scenario.agents.count: expected int in [1, 100000], got True"),
        (
            {"shape": "hexagon"},
            "scenario.formation.shape: expected one of 'line', 'circle', 'triangle', got 'hexagon'",
        ),
        ({"seed": -5}, "scenario.seed: expected int in [0, 2**63 - 1], got -5"),
    ],
)
def test_with_overrides_validates(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        with_overrides(Scenario(), **kwargs)
    assert str(info.value) == message


def test_validate_scenario_rejects_bad_code_built_scenarios() -> None:
    bad = dataclasses.replace(Scenario(), agents=AgentsConfig(count=0))
    with pytest.raises(ConfigError, match=r"^scenario\.agents\.count: "):
        validate_scenario(bad)


# --- to dict and back --------------------------------------------------------------------------


def test_to_dict_is_plain_json() -> None:
    d = scenario_to_dict(load_scenario("demo"))
    assert d["formation"]["shape"] == "line" and type(d["formation"]["shape"]) is str
    assert d["obstacles"][0]["parts"][1]["size_m"] == [10.0, 50.0, 4.0]
    assert json.loads(json.dumps(d)) == d
    assert scenario_from_dict(d) == load_scenario("demo")


finite = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
positive = st.floats(1e-3, 1e4, allow_nan=False, allow_infinity=False)
unit = st.floats(0.0, 1.0)
vec3 = st.tuples(finite, finite, finite)
positive_vec3 = st.tuples(positive, positive, positive)
names = st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=20)

solids = st.one_of(
    st.builds(ObstacleConfig, kind=st.just(ObstacleKind.SPHERE), centre_m=vec3, radius_m=positive),
    st.builds(
        ObstacleConfig,
        kind=st.just(ObstacleKind.BOX),
        name=names,
        centre_m=vec3,
        size_m=positive_vec3,
        yaw_deg=finite,
    ),
    st.builds(
        ObstacleConfig,
        kind=st.just(ObstacleKind.CYLINDER),
        centre_m=vec3,
        radius_m=positive,
        height_m=positive,
    ),
)
obstacles = st.one_of(
    solids,
    st.builds(
        ObstacleConfig,
        kind=st.just(ObstacleKind.UNION),
        parts=st.lists(solids, min_size=1, max_size=3).map(tuple),
    ),
)

scenarios = st.builds(
    Scenario,
    name=names,
    description=names,
    seed=st.integers(0, 2**63 - 1),
    agents=st.builds(
        AgentsConfig,
        count=st.integers(1, 1000),
        start_centre_m=vec3,
        start_extent_m=st.tuples(unit, unit, unit),
    ),
    formation=st.builds(
        FormationConfig,
        shape=st.sampled_from(Shape),
        spacing_m=positive,
        orientation=st.sampled_from(Orientation),
        heading_deg=finite,
    ),
    route=st.builds(
        RouteConfig,
        kind=st.sampled_from(RouteKind),
        destination_m=vec3,
        waypoints_m=st.lists(vec3, min_size=1, max_size=4).map(tuple),
        laps=st.integers(1, 5),
    ),
    obstacles=st.lists(obstacles, max_size=4).map(tuple),
    wind=st.builds(
        WindConfig,
        enabled=st.booleans(),
        axis=st.sampled_from(WindAxis),
        intensity_m_s=st.floats(0.0, 10.0),
        turbulence=unit,
    ),
    comms=st.builds(
        CommsConfig,
        dropout=st.floats(0.0, 0.5),
        burst=st.floats(0.0, 1.0),
        table_capacity=st.integers(1, 512),
    ),
    algorithm=st.builds(
        AlgorithmConfig,
        exclusion_radius_m=st.floats(0.1, 10.0),
        neighbour_radius_m=st.floats(10.5, 100.0),
        alpha=st.floats(0.0, 1.0, exclude_min=True),
        w_vector=st.floats(0.0, 1.0, exclude_max=True),
        w_obstacle=finite,
        v_min_m_s=st.floats(0.0, 5.0),
        v_max_m_s=st.floats(5.0, 20.0),
    ),
)


@settings(max_examples=200)
@given(scenarios)
def test_round_trip_through_dict_and_json(s: Scenario) -> None:
    d = scenario_to_dict(s)
    assert scenario_from_dict(d) == s
    assert scenario_from_dict(json.loads(json.dumps(d))) == s


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # printable ASCII: JSON and TOML basic strings agree
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    assert isinstance(v, dict)
    return "{" + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + "}"


@settings(max_examples=100)
@given(scenarios)
def test_round_trip_through_toml_text(s: Scenario) -> None:
    text = "\n".join(f"{k} = {_toml_value(v)}" for k, v in scenario_to_dict(s).items())
    assert parse_scenario(text) == s


def test_bursty_loss_beyond_what_the_burst_length_allows_is_rejected() -> None:
    with pytest.raises(ConfigError) as err:
        parse_scenario("[comms]\ndropout = 0.7\nburst = 2")
    assert (
        str(err.value) == "scenario.comms.dropout: expected number <= 0.667 with burst = 2, got 0.7"
    )


@pytest.mark.parametrize(
    ("text", "path"),
    [
        ("[run]\nmax_duration_s = 1e300\n", "scenario.run.max_duration_s"),
        ("[run]\nmax_duration_s = 300000.0\n", "scenario.run.max_duration_s"),
        ("[run]\ncontrol_rate_hz = 1e300\n", "scenario.run.max_duration_s"),
        ('[route]\nkind = "figure-eight"\nlaps = 1000000000\n', "scenario.route.laps"),
    ],
)
def test_a_run_too_long_to_record_is_a_config_error(text: str, path: str) -> None:
    """Frames and laps are allocated whole: a size beyond the limits is refused, by its path."""
    with pytest.raises(ConfigError) as info:
        parse_scenario(text)
    assert info.value.path == path
