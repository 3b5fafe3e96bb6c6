"""`skyflock paper`'s figures and checks (deploy/paper_figures.py): the options that make a sweep
affordable, the checks of the paper's claims, the cross read with the paper's axes, and the
smallest run of every command that draws a figure."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from deploy import cli
from deploy.paper import EXPERIMENTS, Job, formation_jobs, recovery_jobs
from deploy.paper_figures import (
    GAP_AFTER_FRAMES,
    cap_duration,
    gap_check,
    growth_trend,
    select_agents,
    snapshot_frames,
)
from protocol.errors import ConfigError
from protocol.scenario_file import load_scenario
from world.obstacles import ObstacleField

# --- options -----------------------------------------------------------------------------------


def test_cap_duration_shortens_a_run_and_never_lengthens_it() -> None:
    s = load_scenario("recovery")  # 200 s
    assert cap_duration(s, None) is s
    assert cap_duration(s, 20.0).run.max_duration_s == 20.0
    assert cap_duration(s, 20.0).frames == 1000
    assert cap_duration(s, 500.0).run.max_duration_s == 200.0
    assert cap_duration(s, 20.0).algorithm == s.algorithm


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_cap_duration_refuses_a_bad_cap_by_name(bad: float) -> None:
    with pytest.raises(ConfigError, match="max_duration_s"):
        cap_duration(load_scenario("recovery"), bad)


def test_select_agents_keeps_only_those_n_of_a_sweep() -> None:
    jobs = formation_jobs(2)
    kept = select_agents(jobs, [3, 9])
    assert {j.key["agents"] for j in kept} == {3, 9}
    assert len(kept) == 2 * 2 * 3 * 2  # assignments x N x shapes x seeds
    assert all(j.scenario.agents.count == j.key["agents"] for j in kept)
    assert select_agents(jobs, None) is jobs


def test_select_agents_keeps_jobs_without_n_and_the_gap_run() -> None:
    s = load_scenario("wind")
    plain = Job({"wind": "none"}, s)
    kept = select_agents([plain, *recovery_jobs(1)], [4])
    assert plain in kept
    assert any(j.key.get("gap") for j in kept)  # Fig 19's 10-agent line stays
    assert {j.key["agents"] for j in kept if not j.key.get("gap") and "agents" in j.key} == {4}


def test_select_agents_refuses_a_bad_count() -> None:
    with pytest.raises(ConfigError, match="agents"):
        select_agents(formation_jobs(1), [0])


# --- checks --------------------------------------------------------------------------------------


def test_growth_trend_of_a_growing_series() -> None:
    t = growth_trend({3: 10.0, 6: 20.0, 9: 30.0, 12: None, 15: 50.0})
    assert t is not None
    assert t["points"] == 4
    assert t["slope_frames_per_agent"] == pytest.approx(3.333, abs=0.01)
    assert t["spearman_rho"] == pytest.approx(1.0)
    assert t["pearson_r"] > 0.99


def test_growth_trend_of_a_falling_and_of_a_flat_series() -> None:
    t = growth_trend({3: 50.0, 4: 40.0, 5: 45.0, 6: 20.0})
    assert t is not None and t["slope_frames_per_agent"] < 0 and t["spearman_rho"] < 0
    flat = growth_trend({3: 5.0, 4: 5.0, 5: 5.0})
    assert flat is not None and flat["slope_frames_per_agent"] == pytest.approx(0.0, abs=1e-9)
    assert flat["pearson_r"] is None  # no correlation of a constant
    assert growth_trend({3: 1.0, 4: None, 5: 2.0}) is None


def test_gap_check_reads_the_gap_at_leaving_and_150_frames_later() -> None:
    gap = np.concatenate([np.full(100, 8.0), 8.0 * np.exp(-np.arange(400) / 40.0)])
    c = gap_check(gap.tolist(), 100)
    assert c["gap_at_leave_m"] == pytest.approx(8.0)
    assert c["gap_after_m"] == pytest.approx(8.0 * np.exp(-GAP_AFTER_FRAMES / 40.0))
    # 8 exp(-k/40) < 0.1 first at k = ceil(40 ln 80) = 176
    assert c["frames_to_zero"] == 176


def test_gap_check_without_leaving_or_without_settling() -> None:
    assert gap_check([1.0] * 10, None)["gap_at_leave_m"] is None
    c = gap_check([1.0] * 100, 10)
    assert c["frames_to_zero"] is None and c["gap_after_m"] is None  # the run ends first


def test_snapshot_frames_are_the_papers_four_time_nodes() -> None:
    assert snapshot_frames(300) == [0, 100, 200, 300]
    assert snapshot_frames(0) == [0, 0, 0, 0]


# --- the cross read with the paper's axes ---------------------------------------------------------


def test_the_upright_cross_is_the_papers_numbers_with_y_up() -> None:
    flat = ObstacleField.from_configs(load_scenario("cross").obstacles)
    upright_s = load_scenario("cross-upright")  # validated like every shipped scenario
    upright = ObstacleField.from_configs(upright_s.obstacles)
    lo_f, hi_f = flat.bounds()
    lo_u, hi_u = upright.bounds()
    np.testing.assert_allclose(hi_f - lo_f, [34.0, 50.0, 4.0])  # z up: a plate on the path
    np.testing.assert_allclose(hi_u - lo_u, [34.0, 4.0, 50.0])  # y up: a sheet standing
    np.testing.assert_allclose((lo_u + hi_u) / 2, [51.0, 20.0, 20.0])  # 20 m beside the path
    cross = load_scenario("cross")
    assert replace(upright_s, name=cross.name, description=cross.description, obstacles=()) == (
        replace(cross, obstacles=())
    )


# --- the smallest run of each command ------------------------------------------------------------


def _paper(tmp_path: Path, *argv: str) -> dict:
    assert (
        cli.main(["paper", *argv, "--seeds", "1", "--jobs", "1", "--out", str(tmp_path), "--quiet"])
        == 0
    )
    return json.loads((tmp_path / f"{argv[0]}.json").read_text())


def test_form_up_writes_figs_4_to_6(tmp_path: Path) -> None:
    doc = _paper(tmp_path, "form-up", "--max-duration-s", "1")
    assert doc["max_duration_s"] == 1.0
    for name in ("formup_fig4_line", "formup_fig5_circle", "formup_fig6_triangle"):
        assert (tmp_path / f"{name}.png").stat().st_size > 0
    line = doc["table"]["line"]
    assert line["runs"] == 1 and line["formed"] == 0  # 1 s is too short to form
    assert line["snapshot_frames_seed0"] == [0, 17, 33, 50]


def test_recovery_shapes_writes_figs_16_and_19(tmp_path: Path) -> None:
    doc = _paper(tmp_path, "recovery-shapes", "--max-duration-s", "1")
    assert (tmp_path / "recovery_shapes_fig16.png").is_file()
    assert (tmp_path / "recovery_shapes_fig19.png").is_file()
    assert set(doc["table"]) == {"line", "circle", "triangle"}
    assert doc["table"]["line"]["recovery_frames"] == []  # the cross is not reached in 1 s


def test_braking_writes_its_table_and_plot(tmp_path: Path) -> None:
    doc = _paper(tmp_path, "braking", "--agents", "4", "--max-duration-s", "0.5")
    assert (tmp_path / "braking_recovery.png").is_file()
    assert list(doc["table"]) == [f"brake {b} m/s^2" for b in ("0", "2", "4", "6", "10")]
    assert {r["agents"] for r in doc["runs"]} == {4}
    assert all(v["runs"] == 3 for v in doc["table"].values())  # 3 shapes x 1 seed


def test_braking_refuses_a_preset_that_would_override_what_it_varies(tmp_path: Path) -> None:
    from deploy.paper import run_experiments

    with pytest.raises(ConfigError, match="algorithm_preset"):
        run_experiments("braking", tmp_path, seeds=1, quiet=True, algorithm_preset="printed")
    assert not (tmp_path / "braking.json").exists()


def test_obstacles_flies_both_cross_readings_and_draws_fig15_separation(tmp_path: Path) -> None:
    doc = _paper(tmp_path, "obstacles", "--max-duration-s", "1")
    assert {k.split("/")[0] for k in doc["table"]} == {"cross", "cross-upright", "obstacles"}
    for name in ("obstacles_cross-upright_side_fig13", "obstacles_fig15_separation"):
        assert (tmp_path / f"{name}.png").is_file()


def test_figure_eight_draws_fig10(tmp_path: Path) -> None:
    _paper(tmp_path, "figure-eight", "--max-duration-s", "2")
    assert (tmp_path / "figure_eight_fig10.png").is_file()


def test_recovery_with_some_n_has_only_those_and_a_trend(tmp_path: Path) -> None:
    doc = _paper(tmp_path, "recovery", "--agents", "3", "4", "5", "--max-duration-s", "1")
    line = doc["table"]["line"]
    assert set(line["per_agents"]) == {"3", "4", "5"}
    assert line["trend"] is None  # nothing recovered in 1 s: no points
    assert doc["agents"] == [3, 4, 5]


def test_every_new_experiment_is_registered() -> None:
    assert {"form-up", "recovery-shapes", "braking"} <= set(EXPERIMENTS)
    assert tuple(EXPERIMENTS) == cli.EXPERIMENT_NAMES
