"""Shipped scenarios flown in process: the formation forms, nobody collides, the swarm passes the
cross, recovers and arrives. Each run is bounded by its scenario's (or a shortened) duration."""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest

from deploy.inproc import run_inproc
from deploy.outputs import scenario_metrics
from protocol.scenario import ObstacleRepulsion, Scenario
from protocol.scenario_file import load_scenario, with_overrides


def fly(scenario: Scenario, max_duration_s: float | None = None) -> dict[str, Any]:
    if max_duration_s is not None:
        run = dataclasses.replace(scenario.run, max_duration_s=max_duration_s)
        scenario = dataclasses.replace(scenario, run=run)
    return scenario_metrics(run_inproc(scenario))


@pytest.fixture(scope="module")
def demo() -> dict[str, Any]:
    return fly(load_scenario("demo"))


@pytest.mark.slow
@pytest.mark.parametrize("shape", ["line", "circle", "triangle"])
def test_formation_forms_within_1_m_without_collision(shape: str) -> None:
    s = with_overrides(load_scenario("formation"), shape=shape)
    assert (s.agents.count, s.algorithm.formation_tolerance_m) == (9, 1.0)
    # The formation completes in about 6 s at these settings; 20 s leaves ample margin.
    m = fly(s, max_duration_s=20.0)
    assert m["formation"] == shape
    assert m["formation_frames"] is not None
    assert m["formation_complete_final"]
    assert m["final_formation_error_m"] <= 1.0
    assert m["collisions"]["total"] == 0
    assert m["min_separation_m"] >= s.metrics.collision_distance_m


@pytest.mark.slow
def test_demo_has_no_collision(demo: dict[str, Any]) -> None:
    assert demo["collisions"]["total"] == 0
    assert demo["collisions"]["obstacle_penetrations"] == 0


@pytest.mark.slow
def test_demo_keeps_more_than_1_m_from_the_cross(demo: dict[str, Any]) -> None:
    assert demo["min_obstacle_clearance_m"] > 1.0


@pytest.mark.slow
def test_demo_recovers_after_every_encounter(demo: dict[str, Any]) -> None:
    encounters = demo["recovery_frames"]
    assert len(encounters) >= 1  # the swarm did meet the cross
    assert all(e["recovery_frames"] is not None for e in encounters)


@pytest.mark.slow
def test_demo_arrives(demo: dict[str, Any]) -> None:
    assert demo["arrived"]
    assert demo["formation_complete_final"]


@pytest.mark.slow
def test_cross_with_triangle_no_collision_positive_clearance() -> None:
    m = fly(with_overrides(load_scenario("cross"), shape="triangle"))
    assert m["formation"] == "triangle"
    assert len(m["recovery_frames"]) >= 1
    assert m["collisions"]["total"] == 0
    assert m["min_obstacle_clearance_m"] > 0.0


def test_narrow_gap_sum_centres_the_file_where_the_printed_mean_pushes_it_to_the_walls() -> None:
    """An 8 m slot, obstacle boundary 6 m: within 2 m of the middle an agent sees both walls.
    The per-point sum centres it (clearance near the half-width, 4 m); Eq 19's mean repels it
    from the middle until the far wall leaves its boundary, about 2 m from the nearer wall
    (measured 1.4 m with overshoot, bench/ablation.py)."""
    s = load_scenario("narrow-gap")
    mean = dataclasses.replace(
        s, algorithm=dataclasses.replace(s.algorithm, obstacle_repulsion=ObstacleRepulsion.MEAN)
    )
    by_sum, by_mean = fly(s), fly(mean)
    for m in (by_sum, by_mean):
        assert m["collisions"]["total"] == 0
        assert m["arrived"]
    assert by_sum["min_obstacle_clearance_m"] > 2.5
    assert by_mean["min_obstacle_clearance_m"] < by_sum["min_obstacle_clearance_m"] - 1.0
