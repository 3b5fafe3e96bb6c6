"""Every `[run]` option behaves the same on both backends: in-process, and real processes (a Zenoh
router, the world and one process per agent, through deploy.outputs).

Three agents, the shortest flights that still show each option. For each run, metrics.json's
`arrived` and `outcome` are the world's verdict, and world.metrics, reading the same arrival rule
from the recording, must agree with it.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from deploy.outputs import fly_and_report
from protocol.scenario import (
    AgentsConfig,
    ObstacleConfig,
    ObstacleKind,
    RouteConfig,
    RunConfig,
    Scenario,
)
from protocol.scenario_file import load_scenario
from world.metrics import compute_metrics
from world.obstacles import ObstacleField
from world.recording import Recording
from world.rules import arrived

BACKENDS = ["inproc", pytest.param("processes", marks=pytest.mark.slow)]


def three(run: RunConfig, *obstacles: ObstacleConfig) -> Scenario:
    s = load_scenario("formation")
    return replace(
        s,
        name="options",
        agents=AgentsConfig(count=3, start_extent_m=(8.0, 8.0, 2.0)),
        route=RouteConfig(destination_m=(30.0, 0.0, 20.0)),  # arrives after about 9 s
        obstacles=obstacles,
        run=run,
    )


def arrival_series(s: Scenario, rec: Recording) -> np.ndarray:
    return np.array(
        [
            arrived(
                rec.positions_m[k],
                rec.ideal_m[k],
                rec.centre_m[k],
                rec.route_done[k],
                rec.alive[k],
                end_m=s.route.end_m,
                arrive_radius_m=s.route.arrive_radius_m,
                tolerance_m=s.algorithm.formation_tolerance_m,
            )
            for k in range(rec.frames + 1)
        ]
    )


def check_arrival(s: Scenario, rec: Recording, m: dict[str, Any]) -> None:
    arr = arrival_series(s, rec)
    assert m["arrived"] and m["outcome"] == "arrived"
    assert rec.frames < s.frames
    assert arr[-1] and not arr[:-1].any()  # stopped on the first frame that arrived


def check_no_stop_on_arrival(s: Scenario, rec: Recording, m: dict[str, Any]) -> None:
    arr = arrival_series(s, rec)
    assert rec.frames == s.frames
    assert arr.any() and int(np.argmax(arr)) < rec.frames - 100  # flew on well past arrival
    assert m["arrived"] and m["outcome"] == "arrived"  # and still there at the end


def check_timeout(s: Scenario, rec: Recording, m: dict[str, Any]) -> None:
    assert rec.dt_s == pytest.approx(1.0 / 25.0)
    assert rec.frames == 75 == m["frames"]  # 3 s at 25 Hz
    assert not m["arrived"] and m["outcome"] == "timed_out"


def check_formation(s: Scenario, rec: Recording, m: dict[str, Any]) -> None:
    assert m["formation_frames"] is not None and m["formation_frames"] > 10
    assert rec.frames == m["formation_frames"]  # stopped on the first complete frame
    assert not m["arrived"] and m["outcome"] == "stopped"


def check_recovery(s: Scenario, rec: Recording, m: dict[str, Any]) -> None:
    (enc,) = m["recovery_frames"]  # passed the box once, then formed again
    assert enc["recovery_frames"] is not None
    assert rec.frames == enc["end_frame"] + enc["recovery_frames"]
    assert rec.frames < s.frames
    assert not m["arrived"] and m["outcome"] == "stopped"
    assert m["collisions"]["total"] == 0


BOX = ObstacleConfig(kind=ObstacleKind.BOX, centre_m=(15.0, 0.0, 20.0), size_m=(2.0, 4.0, 4.0))
CASES: dict[str, tuple[Scenario, Callable[[Scenario, Recording, dict[str, Any]], None]]] = {
    "stop_on_arrival": (three(RunConfig(max_duration_s=12.0)), check_arrival),
    "no_stop_on_arrival": (
        three(RunConfig(max_duration_s=12.0, stop_on_arrival=False)),
        check_no_stop_on_arrival,
    ),
    "max_duration_and_rate": (
        three(RunConfig(max_duration_s=3.0, control_rate_hz=25.0)),
        check_timeout,
    ),
    "stop_on_formation": (
        three(RunConfig(max_duration_s=12.0, stop_on_formation=True)),
        check_formation,
    ),
    "stop_after_recovery": (
        three(RunConfig(max_duration_s=12.0, stop_after_recovery=True), BOX),
        check_recovery,
    ),
}


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", list(CASES))
def test_run_option_on_both_backends(case: str, backend: str, tmp_path: Path) -> None:
    s, check = CASES[case]
    fly_and_report(s, tmp_path, backend=backend, plots=False, quiet=True)
    m = json.loads((tmp_path / "metrics.json").read_text())
    rec = Recording.load(tmp_path / "trajectories.npz")
    assert m["backend"] == backend and m["frames"] == rec.frames
    check(s, rec, m)
    recomputed = compute_metrics(
        rec,
        ObstacleField.from_configs(s.obstacles),
        formation_tolerance_m=s.algorithm.formation_tolerance_m,
        obstacle_radius_m=s.algorithm.obstacle_radius_m,
        collision_distance_m=s.metrics.collision_distance_m,
        destination_m=np.asarray(s.route.end_m),
        arrive_radius_m=s.route.arrive_radius_m,
    )
    assert recomputed["arrived"] == m["arrived"]  # the world's verdict, read back
