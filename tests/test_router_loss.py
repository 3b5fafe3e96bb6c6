"""Integration: the router killed with SIGKILL mid-flight and restarted on the same endpoint a
few seconds later, or the primary of two meshed routers killed for good; the flight goes on
(real router, world and agent processes on 127.0.0.1, each started and stopped by PID through
`deploy.launcher.Launcher`)."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from deploy.launcher import Launcher
from protocol.scenario import AgentsConfig, RouteConfig, RunConfig, Scenario
from protocol.scenario_file import load_scenario, scenario_to_dict
from world.recording import Recording

pytestmark = pytest.mark.slow

OUTAGE_S = 3.0  # the router is down this long (then the clients need up to a second more)


def _frame(out: Path) -> int:
    try:
        return int(json.loads((out / "progress.json").read_text())["frame"])
    except (OSError, ValueError, KeyError):
        return -1


def _scenario() -> Scenario:
    s = load_scenario("formation")
    return replace(
        s,
        name="router-loss",
        agents=AgentsConfig(count=3, start_extent_m=(12.0, 12.0, 4.0)),
        route=RouteConfig(destination_m=(30.0, 0.0, 20.0)),
        run=RunConfig(max_duration_s=40.0, stop_on_arrival=True),
    )


def _fly(tmp_path: Path, routers: int, restart: bool) -> tuple[int, Recording, list[str]]:
    """Fly, kill the primary router at frame 300 (restart it OUTAGE_S later if `restart`):
    (the frame of the kill, the recording, each agent's log); the world must arrive."""
    s = _scenario()
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    with Launcher(path, 3, tmp_path, clock="realtime", routers=routers) as launcher:
        deadline = time.monotonic() + 90.0
        while _frame(tmp_path) < 300:  # 6 s into the flight
            assert time.monotonic() < deadline, "the flight did not start"
            assert launcher.procs["world"].poll() is None, "the world ended early"
            time.sleep(0.05)
        killed_at = _frame(tmp_path)
        launcher.kill("router")
        if restart:
            time.sleep(OUTAGE_S)
            launcher.restart_router()
        launcher.wait_world(120.0)
    result = json.loads((tmp_path / "world_result.json").read_text())
    rec = Recording.load(tmp_path / "trajectories.npz")
    assert result["outcome"] == "arrived", result
    assert rec.alive.all()  # no agent was marked dead, not even for one frame
    d = np.linalg.norm(rec.positions_m[:, :, None] - rec.positions_m[:, None], axis=-1)
    d[:, np.arange(3), np.arange(3)] = np.inf
    assert d.min() > s.metrics.collision_distance_m
    logs = [(tmp_path / "logs" / f"agent-{i}.log").read_text() for i in range(3)]
    assert all(text.count("agent summary ") == 1 for text in logs)  # each exited cleanly
    return killed_at, rec, logs


def test_a_router_restart_mid_flight_loses_no_agent_and_the_flight_arrives(
    tmp_path: Path,
) -> None:
    killed_at, rec, logs = _fly(tmp_path, routers=1, restart=True)
    assert rec.frames > killed_at + OUTAGE_S / rec.dt_s  # it flew on well past the loss
    assert all("lost: no bus" in text for text in logs)  # they held meanwhile
    assert all("the bus is back; resuming" in text for text in logs)


def test_the_flight_goes_on_through_the_second_router(tmp_path: Path) -> None:
    killed_at, rec, logs = _fly(tmp_path, routers=2, restart=False)
    assert rec.frames > killed_at + 50
    # The clients moved to the second router at once: nobody was ever lost.
    assert not any("lost: no bus" in text for text in logs)
