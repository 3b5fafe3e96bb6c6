"""Process faults on one host, each with its expected outcome (docs/results.md, "Process faults"):
an agent stopped with SIGSTOP for 3 s, an agent killed and started again with the same id, and
the world killed with SIGKILL under `skyflock run`. Real router, world and agent processes on
127.0.0.1, realtime clock, three agents, each process started and stopped by PID."""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from deploy.launcher import Launcher
from protocol.scenario import AgentsConfig, RouteConfig, RunConfig, Scenario
from protocol.scenario_file import load_scenario, scenario_to_dict
from tests.test_launcher import _gone, demo_run
from world.metrics import formation_complete_series
from world.recording import Recording

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent


def _frame(out: Path) -> int:
    try:
        return int(json.loads((out / "progress.json").read_text())["frame"])
    except (OSError, ValueError, KeyError):
        return -1


def _wait_frame(launcher: Launcher, out: Path, frame: int) -> None:
    deadline = time.monotonic() + 90.0
    while _frame(out) < frame:
        assert time.monotonic() < deadline, "the flight did not get there"
        assert launcher.procs["world"].poll() is None, "the world ended early"
        time.sleep(0.05)


def _scenario(destination_x: float = 30.0) -> Scenario:
    s = load_scenario("formation")
    return replace(
        s,
        name="process-faults",
        agents=AgentsConfig(count=3, start_extent_m=(12.0, 12.0, 4.0)),
        route=RouteConfig(destination_m=(destination_x, 0.0, 20.0)),
        run=RunConfig(max_duration_s=40.0, stop_on_arrival=True),
    )


def _write(s: Scenario, out: Path) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    return path


def _min_separation(rec: Recording) -> float:
    p = rec.positions_m
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    d[:, np.arange(p.shape[1]), np.arange(p.shape[1])] = np.inf
    return float(d.min())


def _members(log: str, agent: int) -> list[str]:
    return [
        line.split(": members ", 1)[1]
        for line in log.splitlines()
        if f"agent {agent}: members " in line
    ]


def test_an_agent_stopped_for_3_s_is_not_dropped_and_flies_on(tmp_path: Path) -> None:
    s = _scenario()
    with Launcher(_write(s, tmp_path), 3, tmp_path, clock="realtime") as launcher:
        _wait_frame(launcher, tmp_path, 300)
        stopped_at = _frame(tmp_path)
        pid = launcher.procs["agent-2"].pid
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(3.0)
        finally:
            os.kill(pid, signal.SIGCONT)
        launcher.wait_world(120.0)
    result = json.loads((tmp_path / "world_result.json").read_text())
    rec = Recording.load(tmp_path / "trajectories.npz")
    assert result["outcome"] == "arrived"
    assert rec.frames > stopped_at + 3.0 / rec.dt_s  # it flew through the stop
    assert rec.alive.all()  # nobody dropped: its session outlived the stop (the lease is 10 s)
    assert _min_separation(rec) > s.metrics.collision_distance_m
    logs = [(tmp_path / "logs" / f"agent-{i}.log").read_text() for i in range(3)]
    assert all(_members(text, i) == ["[0, 1, 2]"] for i, text in enumerate(logs))
    assert all(text.count("agent summary ") == 1 for text in logs)


def test_an_agent_restarted_with_the_same_id_rejoins_its_slot(tmp_path: Path) -> None:
    s = _scenario(destination_x=45.0)
    with Launcher(_write(s, tmp_path), 3, tmp_path, clock="realtime") as launcher:
        _wait_frame(launcher, tmp_path, 300)
        launcher.kill("agent-2")
        time.sleep(2.0)  # its token gone for the membership grace: the others drop it
        restarted_at = _frame(tmp_path)
        launcher.restart("agent-2")
        launcher.wait_world(120.0)
    result = json.loads((tmp_path / "world_result.json").read_text())
    rec = Recording.load(tmp_path / "trajectories.npz")
    assert result["outcome"] == "arrived"
    alive = rec.alive.astype(bool)
    assert not alive[restarted_at, 2] and alive[-1].all()  # dropped, then back
    logs = [(tmp_path / "logs" / f"agent-{i}.log").read_text() for i in range(2)]
    for i, text in enumerate(logs):
        assert _members(text, i) == ["[0, 1, 2]", "[0, 1]", "[0, 1, 2]"]
    # Back in its slot: the three in one formation again before the end.
    done = formation_complete_series(rec, s.algorithm.formation_tolerance_m) & alive.all(axis=1)
    assert done[restarted_at:].any()
    assert _min_separation(rec) > s.metrics.collision_distance_m


def test_a_killed_world_ends_the_run_with_an_error_and_stops_everything(
    tmp_path: Path,
) -> None:
    with demo_run(tmp_path) as (parent, children):
        assert parent.poll() is None and len(children) == 5, children
        world = [p for p in children if b"\0world\0" in Path(f"/proc/{p}/cmdline").read_bytes()]
        assert len(world) == 1
        time.sleep(1.0)  # in flight
        os.kill(world[0], signal.SIGKILL)
        _, err = parent.communicate(timeout=60.0)
        assert parent.returncode == 1
        assert "the world exited with -9" in err.decode()
        assert [pid for pid in children if not _gone(pid)] == []  # agents and router stopped
