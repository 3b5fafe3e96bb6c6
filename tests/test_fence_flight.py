"""Flights against the ground and the fence, in-process and as processes: the agents keep above
the floor where the avoidance would send them down, fly around keep-out volumes, fit a small
keep-in, and hold a ceiling in wind."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deploy.outputs import fence_text, fly, scenario_metrics
from protocol.scenario import Scenario
from protocol.scenario_file import parse_scenario
from world.world import RunResult

# Six agents at 4 m towards a 20 m high wall standing on the ground: the escape sends odd slots
# down. Without the ground, they pass 17 m below it (measured before the ground existed).
GROUND_WALL = """
name = "ground-wall"
seed = 2
[agents]
count = {count}
start_centre_m = [0.0, 0.0, 4.0]
start_extent_m = [20.0, 20.0, 1.0]
min_start_separation_m = 4.0
[route]
destination_m = [120.0, 0.0, 4.0]
[[obstacles]]
kind = "box"
centre_m = [60.0, 0.0, 0.0]
size_m = [6.0, 30.0, 20.0]
[run]
max_duration_s = {duration}
"""

KEEP_OUT = """
name = "keep-out"
seed = 3
[agents]
count = 6
[formation]
shape = "circle"
[route]
destination_m = [150.0, 0.0, 20.0]
[fence]
enabled = true
max_altitude_m = 60.0
[[fence.keep_out]]
kind = "box"
centre_m = [75.0, 0.0, 30.0]
size_m = [20.0, 20.0, 60.0]
"""

KEEP_IN = """
name = "keep-in"
seed = 4
[agents]
count = 8
start_centre_m = [0.0, 0.0, 20.0]
start_extent_m = [14.0, 14.0, 4.0]
min_start_separation_m = 3.5
[formation]
shape = "circle"
spacing_m = 8.0
[route]
destination_m = [0.0, 0.0, 20.0]
[fence]
enabled = true
[[fence.keep_in]]
kind = "box"
centre_m = [0.0, 0.0, 20.0]
size_m = [{side}, {side}, 30.0]
[run]
max_duration_s = {duration}
"""

CEILING_WIND = """
name = "ceiling-wind"
seed = 5
[agents]
count = 6
start_centre_m = [0.0, 0.0, 21.0]
start_extent_m = [30.0, 30.0, 2.0]
[route]
destination_m = [150.0, 0.0, 23.0]
[wind]
enabled = true
axis = "z"
intensity_m_s = 12.0
turbulence = 0.5
[fence]
enabled = {enabled}
max_altitude_m = 24.0
margin_m = 0.5
[run]
max_duration_s = 90.0
"""


def flown(s: Scenario, **kwargs: Any) -> tuple[RunResult, dict[str, Any]]:
    run = fly(s, **kwargs)
    return run, scenario_metrics(run)


def test_an_obstacle_on_the_ground_is_passed_above_or_around_never_below() -> None:
    run, m = flown(parse_scenario(GROUND_WALL.format(count=6, duration=80.0)))
    assert m["outcome"] == "arrived" and m["collisions"]["total"] == 0
    assert m["collisions"]["ground_impacts"] == 0
    # The agents the floor stops turn their detour up (agent.fence.floor_stopped): none is held
    # at the floor's 1 m margin (before that rule the lowest was 1.00 m, clearance 3.75 m).
    assert m["min_height_above_ground_m"] > 2.0
    assert m["min_obstacle_clearance_m"] > 1.0
    # Every agent got past the wall: above its top or beside it, since below is the ground.
    pos = run.recording.positions_m
    at_wall = np.abs(pos[..., 0] - 60.0) < 3.0
    assert at_wall.any(axis=0).all()
    over_or_beside = (pos[..., 2] > 10.0) | (np.abs(pos[..., 1]) > 15.0)
    assert over_or_beside[at_wall].all()
    assert "ground: lowest" in fence_text(m) and "0 impacts" in fence_text(m)


def test_a_keep_out_volume_in_the_route_is_flown_around_with_no_breach() -> None:
    run, m = flown(parse_scenario(KEEP_OUT))
    assert m["outcome"] == "arrived" and m["collisions"]["total"] == 0
    assert m["fence"]["enabled"] and m["fence"]["breaches"] == 0
    assert m["fence"]["fit"]["status"] == "shifted"
    assert "route led around keep-out volumes" in fence_text(m)
    xy = run.recording.positions_m[..., :2]
    inside = (np.abs(xy[..., 0] - 75.0) < 10.0) & (np.abs(xy[..., 1]) < 10.0)
    assert not inside.any()


def test_a_keep_in_smaller_than_the_formation_reshapes_it() -> None:
    run, m = flown(parse_scenario(KEEP_IN.format(side=22.0, duration=60.0)))
    fit = m["fence"]["fit"]
    assert fit["status"] == "reshaped" and 3.0 <= fit["spacing_m"] < 8.0
    assert run.scenario.formation.spacing_m == fit["spacing_m"]  # what the agents flew
    assert m["outcome"] == "arrived" and m["collisions"]["total"] == 0
    assert m["fence"]["breaches"] == 0
    assert np.abs(run.recording.positions_m[..., :2]).max() < 11.0


def test_a_keep_in_far_too_small_says_it_cannot_fit() -> None:
    _, m = flown(parse_scenario(KEEP_IN.format(side=8.0, duration=2.0)))
    assert m["fence"]["fit"]["status"] == "cannot_fit"
    assert "formation cannot fit: the formation needs a radius of" in fence_text(m)


@pytest.mark.parametrize("enabled", [True, False])
def test_wind_towards_the_ceiling_breaches_no_more_than_the_margin(enabled: bool) -> None:
    run, m = flown(parse_scenario(CEILING_WIND.format(enabled=str(enabled).lower())))
    top = float(run.recording.positions_m[..., 2].max())
    assert m["outcome"] == "arrived" and m["collisions"]["total"] == 0
    if enabled:
        assert m["fence"]["breaches"] == 0 and top <= 24.0
    else:
        assert not m["fence"]["enabled"] and top > 24.0  # the wind does push past it


@pytest.mark.slow
def test_processes_keep_the_floor_like_inproc(tmp_path: Path) -> None:
    s = parse_scenario(GROUND_WALL.format(count=3, duration=70.0))
    _, procs = flown(s, backend="processes", out_dir=tmp_path / "p")
    _, inproc = flown(s, backend="inproc")
    for m in (procs, inproc):
        assert m["outcome"] == "arrived" and m["collisions"]["total"] == 0
        assert m["min_height_above_ground_m"] > 0.5
    assert procs["frames"] == pytest.approx(inproc["frames"], rel=0.1)
