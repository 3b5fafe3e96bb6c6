"""The route led round charted obstacles (agent.plan through agent.fence.fit_mission): which legs
are replanned (a pocket the leg enters, judged by geometry), which are left to local avoidance
(the paper's experiments, convex obstacles, walls), and a small trap that now arrives quickly."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.chart import Chart
from agent.fence import FitStatus, fit_change, fit_mission
from agent.plan import find_pocket
from deploy.outputs import fly, scenario_metrics
from protocol.scenario import RouteKind, Scenario
from protocol.scenario_file import load_scenario, parse_scenario

# A U (back wall and two arms, 40 m high, standing on the ground) on the route, open towards
# the swarm (`x_back` > the arms) or away from it; 3 agents in a triangle at 20 m.
TRAP = """
name = "small-trap"
seed = 1
[agents]
count = {count}
start_centre_m = [0.0, 0.0, 20.0]
start_extent_m = [12.0, 12.0, 2.0]
[formation]
shape = "{shape}"
orientation = "travel"
[route]
destination_m = [130.0, 0.0, 20.0]
[algorithm]
chart_route = {plan}
[obstacle_map]
charted = "{charted}"
[fence]
enabled = {fence}
max_altitude_m = 35.0
[[obstacles]]
kind = "union"
name = "trap"
[[obstacles.parts]]
kind = "box"
centre_m = [{x_back}, 0.0, 20.0]
size_m = [4.0, 32.0, 40.0]
[[obstacles.parts]]
kind = "box"
centre_m = [70.0, -14.0, 20.0]
size_m = [20.0, 4.0, 40.0]
[[obstacles.parts]]
kind = "box"
centre_m = [70.0, 14.0, 20.0]
size_m = [20.0, 4.0, 40.0]
[run]
max_duration_s = 150.0
"""

WALL = """
name = "wall-gap"
[agents]
count = 6
[route]
destination_m = [150.0, 0.0, 20.0]
[[obstacles]]
kind = "union"
name = "wall"
[[obstacles.parts]]
kind = "box"
centre_m = [75.0, -{south}, 20.0]
size_m = [4.0, 100.0, 40.0]
[[obstacles.parts]]
kind = "box"
centre_m = [75.0, 70.0, 20.0]
size_m = [4.0, 100.0, 40.0]
"""


def trap(
    *,
    x_back: float = 80.0,
    plan: bool = True,
    charted: str = "all",
    fence: bool = False,
    count: int = 3,
    shape: str = "triangle",
) -> Scenario:
    text = TRAP.format(
        x_back=x_back,
        plan=str(plan).lower(),
        fence=str(fence).lower(),
        count=count,
        shape=shape,
        charted=charted,
    )
    return parse_scenario(text)


def route_path(s: Scenario) -> list[np.ndarray]:
    r = s.route
    pts = [r.destination_m] if r.kind is RouteKind.POINT else list(r.waypoints_m)
    start = np.asarray(s.agents.start_centre_m, dtype=np.float64)
    return [start, *(np.asarray(p, dtype=np.float64) for p in pts)]


def entered_pockets(s: Scenario) -> list[float]:
    """How far each leg of `s`'s route runs inside a charted group's hull before meeting it."""
    field = Chart.from_scenario(s).field
    path = route_path(s)
    out = []
    for p, q in zip(path, path[1:], strict=False):
        found = find_pocket(field, p, q, 0.0, s.algorithm.obstacle_radius_m, 6.0)
        out.append(0.0 if found is None else found[0].depth_m)
    return out


# --- the criterion ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name", ["demo", "cross", "cross-upright", "recovery", "obstacles", "narrow-gap"]
)
def test_the_paper_obstacles_are_charted_and_their_routes_left_to_avoidance(name: str) -> None:
    s = load_scenario(name)
    assert len(Chart.from_scenario(s)) > 0  # every obstacle charted by default
    fit = fit_mission(s)
    assert fit.status is FitStatus.FITS and fit.route == s.route


def test_a_u_open_towards_the_swarm_is_a_pocket_the_straight_leg_enters() -> None:
    s = trap()
    (depth,) = entered_pockets(s)
    assert depth > s.algorithm.obstacle_radius_m  # about the U's depth less its back wall: 16 m
    assert depth == pytest.approx(16.0, abs=2.0)


def test_a_u_open_towards_the_swarm_is_led_round_and_the_new_legs_enter_no_pocket() -> None:
    s = trap()
    fit = fit_mission(s)
    assert fit.status is FitStatus.SHIFTED and "charted obstacles" in fit.reason
    planned = fit.apply(s)
    assert planned.route.waypoints_m[-1] == s.route.destination_m  # the same destination
    assert all(d <= s.algorithm.obstacle_radius_m for d in entered_pockets(planned))
    assert fit_mission(planned).route == planned.route  # planning its own result changes nothing
    assert fit_mission(s).route == fit.route  # every agent computes the same route


def test_a_u_open_away_from_the_swarm_is_left_to_avoidance() -> None:
    s = trap(x_back=60.0)  # the back wall now faces the swarm, the arms trail behind it
    (depth,) = entered_pockets(s)
    assert depth == 0.0
    assert fit_mission(s).route == s.route


@pytest.mark.parametrize("south", [52.0, 30.0])  # the route through a 22 m gap, or into the wall
def test_a_wall_is_left_to_avoidance_whether_or_not_the_route_meets_its_gap(south: float) -> None:
    s = parse_scenario(WALL.format(south=south))
    assert fit_mission(s).route == s.route


def test_sensor_only_or_the_rule_off_plans_nothing() -> None:
    for s in (trap(charted="none"), trap(plan=False)):
        assert fit_mission(s).route == s.route


def test_under_a_low_ceiling_the_route_goes_around_wide_enough_for_the_structure() -> None:
    s = trap(fence=True, count=6, shape="circle")  # 35 m ceiling: no way over a 40 m U
    fit = fit_mission(s)
    assert "around" in fit.reason
    path = route_path(fit.apply(s))
    assert max(p[2] for p in path) <= 35.0
    field = Chart.from_scenario(s).field
    reach = 6.0 * 1.0  # the 6-agent circle's radius at 6 m spacing is about 6 m
    samples = np.concatenate(
        [
            p + np.linspace(0, 1, 200)[:, None] * (q - p)
            for p, q in zip(path, path[1:], strict=False)
        ]
    )
    assert field.min_clearance(samples).min() >= reach + s.algorithm.obstacle_radius_m - 2.0


def test_over_a_u_when_the_ceiling_allows_and_shorter() -> None:
    s = trap(count=10, shape="line")  # a 54 m line: round the U is far longer
    fit = fit_mission(s)
    assert "over" in fit.reason
    top = max(p[2] for p in route_path(fit.apply(s)))
    assert top >= 40.0 + s.algorithm.obstacle_radius_m  # above the U's top by R at least


def test_a_mission_changed_in_flight_is_planned_from_where_the_structure_is() -> None:
    s = trap(plan=True)
    fit = fit_change(s, [20.0, 0.0, 20.0], destination_m=(130.0, 0.0, 20.0))
    assert "charted obstacles" in fit.reason
    past = fit_change(s, [100.0, 0.0, 20.0], destination_m=(130.0, 0.0, 20.0))
    assert past.route.kind is RouteKind.POINT  # beyond the U: nothing in the way


# --- a flight -----------------------------------------------------------------------------------


def test_a_small_trap_is_flown_round_and_arrives_quickly() -> None:
    """Three agents: planned, about 1.1 x the obstacle-free time (1904 against 1706 frames);
    the straight route into the U took 2807 frames (1.65 x)."""
    s = trap()
    run = fly(s)
    m = scenario_metrics(run)
    free = scenario_metrics(fly(replace(s, obstacles=())))
    assert m["outcome"] == "arrived" and free["outcome"] == "arrived"
    assert m["collisions"]["total"] == 0 and m["min_obstacle_clearance_m"] >= 1.0
    assert m["frames"] <= 1.3 * free["frames"]
