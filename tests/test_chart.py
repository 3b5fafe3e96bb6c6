"""agent.chart, the mission's obstacle map: its readings are the world sensor's (exactly), an
uncharted obstacle is seen by the sensor only, a charted one the sensor also sees is one reading,
an empty map changes nothing, the map reaches an agent process with its scenario, and a bad
`[obstacle_map]` is refused with its path."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from agent.chart import Chart
from agent.node import AgentNode
from deploy.inproc import run_inproc
from protocol.bus import MemoryHub
from protocol.clock import FakeClock, Pacing
from protocol.errors import ConfigError
from protocol.keys import Keys
from protocol.messages import AgentBroadcast, VehicleState, decode
from protocol.scenario import AgentsConfig, ObstacleMapConfig, RunConfig, Scenario
from protocol.scenario_check import convert_scenario
from protocol.scenario_file import load_scenario, scenario_to_dict
from world.world import World

OBSTACLES = [
    {"kind": "sphere", "centre_m": [20.0, 0.0, 20.0], "radius_m": 3.0},
    {"kind": "box", "centre_m": [0.0, 25.0, 20.0], "size_m": [6.0, 4.0, 30.0], "yaw_deg": 30.0},
    {
        "kind": "union",
        "parts": [
            {"kind": "box", "centre_m": [-20.0, 0.0, 20.0], "size_m": [4.0, 20.0, 10.0]},
            {"kind": "cylinder", "centre_m": [-24.0, 8.0, 0.0], "radius_m": 2.0, "height_m": 40.0},
        ],
    },
]


def scenario(charted: object = "all", **extra: object) -> Scenario:
    return convert_scenario(
        {
            "agents": {"count": 40, "start_extent_m": [70.0, 70.0, 20.0]},
            "obstacles": OBSTACLES,
            "obstacle_map": {"charted": charted, **extra},
        }
    )


def test_map_readings_equal_the_world_sensors_exactly() -> None:
    s = scenario()
    world = World(s, {})
    points, mask = world.sense()  # the obstacles' parts, then the ground (not charted)
    k = s.obstacle_parts
    assert mask[:, :k].any() and not mask[:, :k].all()  # parts in range and not: both checked
    map_points, map_mask = Chart.from_scenario(s).readings(world.pos, world.readings)
    np.testing.assert_array_equal(map_mask[:, :k], mask[:, :k])
    np.testing.assert_array_equal(map_points[:, :k], points[:, :k])  # bit for bit
    assert not map_mask[:, k:].any()  # the map holds no ground reading
    merged = Chart.from_scenario(s).merge(world.pos, points, mask)
    np.testing.assert_array_equal(merged[0], points)
    np.testing.assert_array_equal(merged[1], mask)


def test_an_uncharted_obstacle_is_seen_only_by_the_sensor() -> None:
    s = scenario([2])  # the union only: parts 2 and 3
    chart = Chart.from_scenario(s)
    np.testing.assert_array_equal(chart.ids, [2, 3])
    world = World(s, {})
    points, mask = world.sense()  # the obstacles' parts, then the ground (not charted)
    k = s.obstacle_parts
    map_points, map_mask = chart.readings(world.pos, world.readings)
    assert not map_mask[:, :2].any() and mask[:, :2].any()  # parts 0, 1: the sensor's alone
    np.testing.assert_array_equal(map_mask[:, 2:k], mask[:, 2:k])
    assert not map_mask[:, k:].any()
    merged_points, merged_mask = chart.merge(world.pos, points, mask)
    np.testing.assert_array_equal(merged_mask, mask)
    np.testing.assert_array_equal(merged_points, points)
    # An aircraft's autopilot streams nothing: only the charted parts are known.
    blind_points, blind_mask = chart.merge(world.pos, np.zeros_like(points), np.zeros_like(mask))
    assert not blind_mask[:, :2].any() and not blind_mask[:, k:].any()
    np.testing.assert_array_equal(blind_mask[:, 2:k], mask[:, 2:k])
    np.testing.assert_array_equal(blind_points[:, 2:k], points[:, 2:k])


def test_a_charted_part_the_sensor_also_sees_is_one_reading() -> None:
    s = scenario("all", range_m=40.0)  # the map reaches farther than the sensor's 15 m
    world = World(s, {})
    points, mask = world.sense()
    merged_points, merged_mask = Chart.from_scenario(s).merge(world.pos, points, mask)
    far = merged_mask & ~mask
    assert far.any()  # the map adds parts the sensor does not reach
    assert merged_points.shape == points.shape  # one row per part, whoever read it
    np.testing.assert_array_equal(merged_points[mask], points[mask])


def test_an_empty_map_returns_the_sensors_readings_untouched() -> None:
    s = scenario("none")
    chart = Chart.from_scenario(s)
    assert len(chart) == 0
    points, mask = World(s, {}).sense()
    out_points, out_mask = chart.merge(np.zeros((40, 3)), points, mask)
    assert out_points is points and out_mask is mask


def test_the_map_changes_no_trajectory_when_it_reads_what_the_sensor_reads() -> None:
    base = replace(
        load_scenario("obstacles"),
        agents=AgentsConfig(count=4, start_centre_m=(40.0, 0.0, 20.0)),
        run=RunConfig(max_duration_s=6.0),
    )
    runs = [
        run_inproc(replace(base, obstacle_map=ObstacleMapConfig(charted=c)))
        for c in ("all", "none")
    ]
    a, b = (r.recording.positions_m for r in runs)
    assert runs[0].field.min_clearance(a.reshape(-1, 3)).min() < 15.0  # the sensor saw the sphere
    np.testing.assert_array_equal(a, b)


def test_with_the_map_alone_a_swarm_flies_as_with_the_sensor(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An aircraft's autopilot streams no obstacle readings: with every obstacle charted, its
    agents fly exactly as the simulated ones with their sensor and no map."""
    base = replace(
        load_scenario("obstacles"),
        agents=AgentsConfig(count=4, start_centre_m=(40.0, 0.0, 20.0)),
        run=RunConfig(max_duration_s=6.0),
    )
    sensor_only = run_inproc(replace(base, obstacle_map=ObstacleMapConfig(charted="none")))

    def blind(self: World) -> tuple[np.ndarray, np.ndarray]:
        n, p = self.pos.shape[0], len(self.sensed_field)
        return np.zeros((n, p, 3)), np.zeros((n, p), dtype=np.bool_)

    monkeypatch.setattr(World, "sense", blind)
    map_only = run_inproc(replace(base, obstacle_map=ObstacleMapConfig(charted="all")))
    unmapped = run_inproc(replace(base, obstacle_map=ObstacleMapConfig(charted="none")))
    a, b, c = (r.recording.positions_m for r in (sensor_only, map_only, unmapped))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)  # blind and unmapped, the swarm flies another path


def test_the_map_reaches_an_agent_process_with_its_resolved_scenario(tmp_path: Path) -> None:
    """The launcher hands every agent OUT/scenario.json; the agent's node reads its map from it
    and flies with it although its vehicle reports no obstacle at all."""
    s = replace(scenario([0]), agents=AgentsConfig(count=1))
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    loaded = load_scenario(str(path))
    assert loaded.obstacle_map == s.obstacle_map and loaded.charted == (0,)
    bus = MemoryHub().client()
    node = AgentNode(0, loaded, bus, swarm="t", clock=FakeClock(Pacing.LOCKSTEP))
    sub = bus.subscribe(Keys("t").peer_all())
    near = (10.0, 0.0, 20.0)  # 7 m from the sphere's surface: within the map's 15 m
    still = (0.0, 0.0, 0.0)
    node.step(VehicleState(vehicle=0, seq=1, tick=0, stamp_s=0.0, pos_m=near, vel_m_s=still))
    (_, data), *_ = sub.drain()
    sent = decode(data, AgentBroadcast).obstacles
    assert [(p, *np.round(xyz, 9)) for p, *xyz in sent] == [(0, 17.0, 0.0, 20.0)]
    node.close()


@pytest.mark.parametrize(
    ("obstacle_map", "path", "got"),
    [
        ({"charted": "some"}, "scenario.obstacle_map.charted", "some"),
        ({"charted": [3]}, "scenario.obstacle_map.charted[0]", 3),
        ({"charted": [1, 1]}, "scenario.obstacle_map.charted[1]", 1),
        ({"charted": [-1]}, "scenario.obstacle_map.charted", [-1]),
        ({"charted": 2}, "scenario.obstacle_map.charted", 2),
        ({"range_m": 0.0}, "scenario.obstacle_map.range_m", 0.0),
        ({"chartd": "all"}, "scenario.obstacle_map.chartd", "chartd"),
    ],
)
def test_a_bad_obstacle_map_names_the_field_and_the_value(
    obstacle_map: dict[str, object], path: str, got: object
) -> None:
    with pytest.raises(ConfigError) as err:
        convert_scenario({"obstacles": OBSTACLES, "obstacle_map": obstacle_map})
    assert err.value.path == path and err.value.got == got, str(err.value)


def test_the_default_map_charts_every_obstacle() -> None:
    assert Scenario().obstacle_map == ObstacleMapConfig(charted="all", range_m=15.0)
    assert convert_scenario({"obstacles": OBSTACLES}).charted == (0, 1, 2)
    assert convert_scenario({"obstacle_map": {"charted": []}}).charted == ()
