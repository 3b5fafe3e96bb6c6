"""A whole flight over MAVLink: router, world posing as ArduPilot and PX4 autopilots on UDP,
one agent process per vehicle flying its own autopilot; scored like the bus-vehicle flight."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from deploy.outputs import fly, scenario_metrics
from protocol.scenario import (
    AgentsConfig,
    AutopilotKind,
    FenceVolume,
    FenceVolumeKind,
    ObstacleConfig,
    ObstacleKind,
    RouteConfig,
    RunConfig,
    Scenario,
)
from protocol.scenario_file import load_scenario

pytestmark = pytest.mark.slow


def pole_scenario() -> Scenario:
    s = load_scenario("formation")
    pole = ObstacleConfig(
        kind=ObstacleKind.CYLINDER,
        name="pole",
        centre_m=(55.0, 0.0, 0.0),
        radius_m=2.0,
        height_m=40.0,
    )
    return replace(
        s,
        name="pole",
        agents=AgentsConfig(
            count=4, start_centre_m=(0.0, 0.0, 8.0), start_extent_m=(24.0, 24.0, 4.0)
        ),
        route=RouteConfig(destination_m=(100.0, 0.0, 8.0)),
        obstacles=(pole,),
        run=RunConfig(max_duration_s=60.0, stop_on_arrival=True),
        mavlink=replace(s.mavlink, autopilots=(AutopilotKind.ARDUPILOT, AutopilotKind.PX4)),
    )


def test_mixed_ardupilot_and_px4_swarm_flies_like_the_bus_flight(tmp_path: Path) -> None:
    s = pole_scenario()
    # The bus-vehicle reference flown in-process: tests/test_processes.py shows the two backends
    # agree; bench/equivalence.py --pair processes mavlink compares with the processes backend.
    bus = scenario_metrics(fly(s, backend="inproc"))
    mav = scenario_metrics(
        fly(s, backend="processes", out_dir=tmp_path / "mav", vehicles="mavlink")
    )
    for m in (bus, mav):
        assert m["collisions"]["total"] == 0
        assert m["arrived"]
        assert m["formation_frames"] is not None
        assert m["min_obstacle_clearance_m"] > 0.5
    assert abs(mav["formation_frames"] - bus["formation_frames"]) <= 0.15 * bus["formation_frames"]
    assert abs(mav["frames"] - bus["frames"]) <= 0.15 * bus["frames"]
    logs = tmp_path / "mav" / "logs"
    summaries = [
        json.loads(line.removeprefix("agent summary "))
        for f in sorted(logs.glob("agent-*.log"))
        for line in f.read_text().splitlines()
        if line.startswith("agent summary ")
    ]
    assert [r["vehicle_status"] for r in summaries] == ["ok"] * 4
    world = (logs / "world.log").read_text()
    assert "4 of 4 vehicles flying" in world and "4 of 4 vehicles landed and disarmed" in world
    for i in range(4):
        text = (logs / f"agent-{i}.log").read_text()
        flavour = "ardupilot" if i % 2 == 0 else "px4"
        assert f"{flavour} autopilot, system {i + 1}" in text
        assert "landed" in text


def test_a_fenced_swarm_over_mavlink_keeps_inside_both_fences(tmp_path: Path) -> None:
    """`[fence]` on: the world's autopilots get their backstop fence (parameters and a fence
    item), every agent reads it and flies the mission's fence, with no breach and no fence
    action, as the bus flight does."""
    s = pole_scenario()
    keep_in = FenceVolume(
        FenceVolumeKind.BOX, centre_m=(50.0, 0.0, 10.0), size_m=(160.0, 60.0, 20.0)
    )
    fence = replace(s.fence, enabled=True, min_altitude_m=3.0, max_altitude_m=12.0)
    s = replace(s, name="fenced-pole", fence=replace(fence, keep_in=(keep_in,)))
    bus = scenario_metrics(fly(s, backend="inproc"))
    mav = scenario_metrics(
        fly(s, backend="processes", out_dir=tmp_path / "mav", vehicles="mavlink")
    )
    for m in (bus, mav):
        assert m["collisions"]["total"] == 0 and m["arrived"]
        assert m["fence"]["breaches"] == 0
    assert abs(mav["frames"] - bus["frames"]) <= 0.15 * bus["frames"]
    logs = tmp_path / "mav" / "logs"
    assert "fence breach" not in (logs / "world.log").read_text()
    for i in range(4):
        text = (logs / f"agent-{i}.log").read_text()
        assert "the autopilot's fence: ceiling z" in text and "1 inclusion" in text
        assert "fence breach" not in text and "not under the agent" not in text


def test_a_signed_swarm_flies_and_its_autopilots_refuse_nothing(tmp_path: Path) -> None:
    """`--mavlink-key`: the world's autopilots require signing, every agent signs; the smallest
    swarm (one ArduPilot, one PX4) takes off, flies a short route and lands, and no frame is
    refused on either side."""
    from protocol.mavlink_signing import write_key

    s = pole_scenario()
    s = replace(
        s,
        name="signed",
        agents=replace(s.agents, count=2, start_extent_m=(12.0, 12.0, 4.0)),
        route=RouteConfig(destination_m=(30.0, 0.0, 8.0)),
        obstacles=(),
        run=RunConfig(max_duration_s=30.0, stop_on_arrival=True),
    )
    key = write_key(tmp_path / "mavlink.key")
    run = fly(
        s,
        backend="processes",
        out_dir=tmp_path / "mav",
        vehicles="mavlink",
        mavlink_key=Path(key.source),
    )
    m = scenario_metrics(run)
    assert m["arrived"] and m["collisions"]["total"] == 0
    logs = tmp_path / "mav" / "logs"
    world = (logs / "world.log").read_text()
    assert "2 of 2 vehicles flying" in world and "2 of 2 vehicles landed and disarmed" in world
    assert "refused by signing" not in world
    for i in range(2):
        text = (logs / f"agent-{i}.log").read_text()
        assert f"MAVLink signing on (key {key.fingerprint()})" in text
        summary = next(
            json.loads(line.removeprefix("agent summary "))
            for line in text.splitlines()
            if line.startswith("agent summary ")
        )
        assert summary["vehicle_status"] == "ok" and summary["signing_refused"] == {}
        assert key.secret.hex() not in text
