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


def _record(env_id: str, family: str, mode: str, success: bool) -> dict[str, object]:
    return {
        "id": env_id,
        "preset": "defaults",
        "obstacles": mode,
        "family": family,
        "difficulty": 0.3,
        "outcome": "arrived" if success else "timed_out",
        "arrived": success,
        "collisions": 0,
        "success": success,
        "time_ratio": 1.2 if success else None,
        "stuck_agent_s": 0.0 if success else 40.0,
        "stuck_agents": 0 if success else 2,
        "min_clearance_m": 2.5,
        "min_separation_m": 3.0,
        "wall_s": 1.0,
        "free_wall_s": 1.0,
        "summary": "arrived" if success else "did not arrive (timed_out)",
    }


def test_each_obstacle_mode_flies_its_map_and_the_toml_says_so(tmp_path: Path) -> None:
    from bench.environments import MAP_RANGE_M, flown_scenario, write_tomls

    env = environment("trap", 0, 0)
    charted = flown_scenario(env, "defaults", "map")
    blind = flown_scenario(env, "defaults", "sensor")
    assert charted.charted == tuple(range(len(env.scenario.obstacles))) and blind.charted == ()
    assert charted.obstacle_map.range_m == MAP_RANGE_M
    assert replace(charted, obstacle_map=blind.obstacle_map) == blind  # nothing else differs
    write_tomls([env], tmp_path, "defaults", ["map", "sensor"], 0)
    assert load_scenario(tmp_path / f"{env.id}-sensor.toml") == blind
    assert load_scenario(tmp_path / f"{env.id}-map.toml") == charted


def test_a_finished_run_resumes_to_its_tables_and_plots_without_flying(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bench.environments import main, save_results

    ids = [("wall-0-0", "wall"), ("trap-0-0", "trap")]
    records = [
        _record(i, f, m, m == "map" or f == "wall") for i, f in ids for m in ("map", "sensor")
    ]
    save_results(tmp_path / "results.json", records)
    assert main(["--count", "2", "--families", "wall,trap", "--out", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert "0 to fly" in err
    assert "obstacles map" in out and "obstacles sensor" in out
    side = out.split("side by side")[1]
    assert "| trap | 1 | 1/1 (100 %) / 0/1 (0 %) |" in side
    assert "| **all** | 2 | 2/2 (100 %) / 1/2 (50 %) |" in side
    assert (tmp_path / "plots" / "wall.png").stat().st_size > 0
    assert (tmp_path / "plots" / "trap.png").stat().st_size > 0


def test_the_progress_line_counts_and_names_each_mode() -> None:
    from bench.environments import progress_line

    recs = [_record("wall-0-3", "wall", "map", True), _record("wall-0-3", "wall", "sensor", False)]
    line = progress_line(12, 300, 120.0, recs)
    assert line.startswith("[12/300] wall-0-3: map ok 1.20, sensor timed_out, 0 collisions;")
    assert line.endswith("2 min, about 48 min left")


def test_the_table_gives_the_lowest_height_and_old_records_count_as_unknown() -> None:
    from bench.env_report import table

    low = {**_record("wall-0-0", "wall", "map", True), "min_height_m": 4.25}
    high = {**_record("wall-0-1", "wall", "map", True), "min_height_m": 11.0}
    old = _record("trap-0-0", "trap", "map", True)  # written before the ground existed
    rows = table([low, high, old], ("wall", "trap")).splitlines()
    head = [c.strip() for c in rows[0].strip("|").split("|")]
    col = head.index("min height m")
    cells = {r.split("|")[1].strip(): r.strip("|").split("|")[col].strip() for r in rows[2:]}
    assert cells == {"wall": "4.25", "trap": "-", "**all**": "4.25"}


def test_the_backend_comparison_takes_small_environments_and_compares_outcomes() -> None:
    """bench/env_processes.py: the first environments with at most N agents, families in turn;
    two backends agree when the outcome and the collision count do."""
    from bench.env_processes import same, small_environments

    envs = small_environments(4, 8)
    assert len(envs) == 4 and all(e.scenario.agents.count <= 8 for e in envs)
    assert len({e.id for e in envs}) == 4
    a = {"outcome": "arrived", "collisions": 0, "time_s": 60.0}
    assert same({"inproc": a, "processes": {**a, "time_s": 60.4}})
    assert not same({"inproc": a, "processes": {**a, "outcome": "timed_out"}})
