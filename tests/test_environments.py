"""The benchmark's environment generator: the passage it promises, its TOML files, and one tiny
flight through the benchmark's record (bench/env_generator.py, bench/environments.py)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bench.env_generator import (
    FAMILIES,
    PassageError,
    check_passage,
    environment,
    formation_half_width_m,
    scenario_toml,
)
from deploy.outputs import fly, scenario_metrics
from protocol.scenario import (
    AgentsConfig,
    ObstacleConfig,
    ObstacleKind,
    RouteConfig,
    RunConfig,
    Shape,
)
from protocol.scenario_file import load_scenario
from world.obstacles import ObstacleField

SEEDS = range(4)


def _samples(passage: np.ndarray, step_m: float = 0.25) -> np.ndarray:
    out = []
    for a, b in zip(passage[:-1], passage[1:], strict=True):
        k = int(np.ceil(np.linalg.norm(b - a) / step_m))
        out.append(a + (b - a) * (np.arange(k + 1) / k)[:, None])
    return np.vstack(out)


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("seed", SEEDS)
def test_every_environment_keeps_a_passage_3_d_wide(family: str, seed: int) -> None:
    for index in range(3):
        env = environment(family, index, seed)
        s, d = env.scenario, env.scenario.formation.spacing_m
        passage = np.asarray(env.passage_m)
        assert np.allclose(passage[0], s.agents.start_centre_m)
        assert np.allclose(passage[-1], s.route.end_m)
        if s.obstacles:
            # Checked here independently of the generator's own check, on a finer sampling.
            clearance = ObstacleField.from_configs(s.obstacles).min_clearance(_samples(passage))
            assert clearance.min() >= 1.5 * d
        assert 3 <= s.agents.count <= 50
        assert env.id == s.name


def test_environments_are_seeded_and_the_families_differ() -> None:
    a, b = environment("forest", 2, 5), environment("forest", 2, 5)
    assert a.scenario == b.scenario
    assert environment("forest", 2, 6).scenario != a.scenario
    assert {environment(f, 0, 0).family for f in FAMILIES} == set(FAMILIES)
    shapes = {environment(f, i, 0).scenario.formation.shape for f in FAMILIES for i in range(4)}
    assert len(shapes) == 3


def test_wall_gaps_run_from_3_d_to_wider_than_the_formation() -> None:
    gaps = []
    for i in range(12):
        env = environment("wall", i, 0)
        gaps.append(env.params["gap_m"] / env.params["formation_width_m"])
        assert env.params["gap_m"] >= 3 * env.scenario.formation.spacing_m
    assert max(gaps) > 1.0


def test_check_passage_rejects_an_obstacle_on_the_passage() -> None:
    env = environment("spread", 0, 0)
    x = float(np.mean([p[0] for p in env.passage_m]))
    block = ObstacleConfig(kind=ObstacleKind.SPHERE, centre_m=(x, 0.0, 20.0), radius_m=5.0)
    bad = replace(env, scenario=replace(env.scenario, obstacles=(block,)))
    with pytest.raises(PassageError, match="passage clearance"):
        check_passage(bad)


@pytest.mark.parametrize("family", FAMILIES)
def test_the_toml_file_loads_to_the_same_scenario(family: str, tmp_path: Path) -> None:
    env = environment(family, 1, 3)
    path = tmp_path / f"{env.id}.toml"
    path.write_text(scenario_toml(env.scenario, f"{env.id}\nmore"))
    assert path.read_text().startswith(f"# {env.id}\n# more\n")
    assert load_scenario(path) == env.scenario


def test_formation_half_width() -> None:
    assert formation_half_width_m(Shape.LINE, 5, 6.0) == pytest.approx(12.0)
    assert formation_half_width_m(Shape.CIRCLE, 4, 6.0) == pytest.approx(6.0 / np.sqrt(2.0))


def test_a_tiny_flight_reports_its_outcome_and_no_stuck_agent() -> None:
    env = environment("wall", 0, 0)
    s = replace(
        env.scenario,
        agents=AgentsConfig(count=3, start_extent_m=(20.0, 20.0, 4.0)),
        route=RouteConfig(destination_m=(40.0, 0.0, 20.0)),
        obstacles=(),
        run=RunConfig(max_duration_s=60.0),
    )
    m = scenario_metrics(fly(s))
    assert m["outcome"] == "arrived"
    assert m["stuck"] == []
