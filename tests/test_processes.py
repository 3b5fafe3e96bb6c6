"""Integration: a real Zenoh router, the world and one OS process per agent on 127.0.0.1.

Each test starts its processes through `deploy.launcher.Launcher` and stops them by PID, also
when it fails. Scenarios are small and short so the file stays within about a minute.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest

from deploy.launcher import Launcher
from deploy.outputs import fly, scenario_metrics
from protocol.cells import cell_of, cell_size_for, neighbour_cells
from protocol.keys import Keys
from protocol.messages import AgentBroadcast, encode
from protocol.scenario import AgentsConfig, Orientation, RouteConfig, RunConfig, Scenario
from protocol.scenario_file import load_scenario, scenario_to_dict
from protocol.zenoh_bus import ZenohBus
from world.recording import Recording
from world.world import RunResult

pytestmark = pytest.mark.slow


def small(n: int = 4, duration_s: float = 25.0, destination_x: float = 40.0) -> Scenario:
    s = load_scenario("formation")
    return replace(
        s,
        name="small",
        agents=AgentsConfig(count=n, start_extent_m=(24.0, 24.0, 6.0)),
        route=RouteConfig(destination_m=(destination_x, 0.0, 20.0)),
        run=RunConfig(max_duration_s=duration_s, stop_on_arrival=False),
    )


def _summaries(out: Path) -> list[dict]:
    rows = []
    for log in sorted((out / "logs").glob("agent-*.log")):
        for line in log.read_text().splitlines():
            if line.startswith("agent summary "):
                rows.append(json.loads(line.removeprefix("agent summary ")))
    return rows


def test_processes_and_inproc_give_the_same_flight(tmp_path: Path) -> None:
    s = small()
    run_p, run_i = fly(s, backend="processes", out_dir=tmp_path / "p"), fly(s, backend="inproc")
    # Lockstep: frame for frame the same flight (every agent hears every first broadcast).
    np.testing.assert_allclose(
        run_p.recording.positions_m, run_i.recording.positions_m, rtol=0, atol=1e-9
    )
    procs, inproc = scenario_metrics(run_p), scenario_metrics(run_i)
    assert procs["collisions"]["total"] == inproc["collisions"]["total"] == 0
    assert procs["formation_frames"] is not None and inproc["formation_frames"] is not None
    assert abs(procs["formation_frames"] - inproc["formation_frames"]) <= max(
        2, 0.1 * inproc["formation_frames"]
    )
    assert procs["frames"] == inproc["frames"]
    assert procs["final_formation_error_m"] < 1.0
    assert len(_summaries(tmp_path / "p")) == s.agents.count  # every agent exited cleanly


def _wait_frame(out: Path, frame: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if json.loads((out / "progress.json").read_text())["frame"] >= frame:
                return
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    raise AssertionError(f"the world did not reach frame {frame}")


def _launch(s: Scenario, out: Path) -> Launcher:
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    return Launcher(path, s.agents.count, out)


def test_a_killed_agent_is_dropped_and_the_rest_reform(tmp_path: Path) -> None:
    s = small(n=5, duration_s=30.0, destination_x=60.0)
    with _launch(s, tmp_path) as launcher:
        _wait_frame(tmp_path, 400, 120.0)  # formed by now (about 250 frames)
        launcher.kill("agent-2")
        launcher.wait_world(240.0)
    rec = Recording.load(tmp_path / "trajectories.npz")
    alive_end = rec.alive[-1]
    assert not alive_end[2] and alive_end[[0, 1, 3, 4]].all()
    err = rec.formation_error_m[-1][alive_end]
    assert err.max() < 1.0  # re-formed as a line of four
    ideal = rec.ideal_m[-1][alive_end]
    gaps = np.sort(np.linalg.norm(ideal[:, None] - ideal[None], axis=-1)[np.triu_indices(4, 1)])
    np.testing.assert_allclose(gaps[:3], s.formation.spacing_m, atol=0.2)
    d = np.linalg.norm(rec.positions_m[:, :, None] - rec.positions_m[:, None], axis=-1)
    d[:, np.arange(5), np.arange(5)] = np.inf
    both_alive = rec.alive[:, :, None] & rec.alive[:, None, :]  # a dead vehicle is not flown
    assert d[both_alive].min() > s.metrics.collision_distance_m
    survivors = _summaries(tmp_path)
    assert sorted(r["agent"] for r in survivors) == [0, 1, 3, 4]


def _junk(keys: Keys, centre: np.ndarray, radius_m: float) -> list[tuple[str, bytes]]:
    good = AgentBroadcast(
        sender=3,
        seq=10**6,
        tick=0,
        stamp_s=0.0,
        pos_m=(0.0, 0.0, 20.0),
        vel_m_s=(0.0, 0.0, 0.0),
        error_m=(0.0, 0.0, 0.0),
        centre_m=(0.0, 0.0, 20.0),
        heading_rad=0.0,
        mode=0,
        structure_ok=True,
        formed=True,
        status="ok",
    )
    valid = msgpack.unpackb(encode(good))
    payloads = [
        b"\xff\x00garbage",
        encode(good)[:20],  # truncated
        msgpack.packb([1, 2, 3]),
        msgpack.packb({**valid, "v": 99}),
        msgpack.packb({**valid, "seq": "ten"}),
        msgpack.packb({**valid, "vel_m_s": [math.nan, 0.0, 0.0]}),
        msgpack.packb({**valid, "pos_m": [math.inf, 0.0, 0.0]}),
        msgpack.packb({**valid, "obstacles": [[0, 1.0, 2.0, 3.0]] * 500}),
    ]
    out = []
    for cell in neighbour_cells(cell_of(centre, cell_size_for(radius_m))):
        for p in payloads:
            out.append((keys.peer(cell, 7), p))
        out.append((keys.peer(cell, 1), encode(good)))  # spoofed: sender 3 on agent 1's key
    out += [(keys.vehicle_cmd(0), p) for p in payloads]
    out += [(keys.mission(), b"\x00\x01"), (keys.operator_control(), msgpack.packb({"v": 1}))]
    return out


def test_bad_messages_are_dropped_counted_and_change_nothing(tmp_path: Path) -> None:
    s = small(n=4, duration_s=16.0)
    clean = scenario_metrics(fly(s, backend="inproc"))
    with _launch(s, tmp_path) as launcher:
        keys = Keys(launcher.swarm)
        _wait_frame(tmp_path, 20, 120.0)
        bus = ZenohBus([launcher.endpoint])
        try:
            junk = _junk(keys, np.asarray(s.agents.start_centre_m), s.comms.broadcast_radius_m)
            for _ in range(3):
                for key, payload in junk:
                    bus.put(key, payload)
                time.sleep(0.5)
        finally:
            bus.close()
        launcher.wait_world(240.0)
    rows = _summaries(tmp_path)
    assert len(rows) == s.agents.count  # no agent crashed
    drops: dict[str, int] = {}
    for r in rows:
        for reason, count in r["drops"].items():
            drops[reason] = drops.get(reason, 0) + count
    for reason in (
        "malformed",
        "schema_version",
        "wrong_type",
        "non_finite",
        "oversized",
        "spoofed",
    ):
        assert drops.get(reason, 0) > 0, (reason, drops)
    world = json.loads((tmp_path / "world_result.json").read_text())
    assert sum(world["drops"].values()) > 0
    rec = Recording.load(tmp_path / "trajectories.npz")
    assert np.isfinite(rec.positions_m).all() and np.isfinite(rec.commands_m_s).all()
    run = scenario_metrics(RunResult.from_summary(s, rec, world))
    assert run["collisions"]["total"] == 0 == clean["collisions"]["total"]
    assert run["formation_frames"] == pytest.approx(clean["formation_frames"], abs=3)


def test_operator_switches_shape_live_and_monitor_shows_every_agent(tmp_path: Path) -> None:
    s = small(n=4, duration_s=60.0)  # long enough for the mission and monitor to take effect
    with _launch(s, tmp_path) as launcher:
        net = ["--connect", launcher.endpoint, "--swarm", launcher.swarm]
        monitor = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", "monitor", *net, "--duration", "6"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            _wait_frame(tmp_path, 350, 120.0)
            sent = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "deploy.cli",
                    "mission",
                    *net,
                    "--formation",
                    "circle",
                    "--spacing",
                    "8",
                ],
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert sent.returncode == 0, sent.stderr
            out, err = monitor.communicate(timeout=60)
        finally:
            monitor.kill()
            monitor.wait()
        assert monitor.returncode == 0, err
        launcher.wait_world(240.0)
    lines = [ln.split() for ln in out.splitlines() if ln.strip()[:1].isdigit()]
    assert {int(ln[0]) for ln in lines} == {0, 1, 2, 3}
    rec = Recording.load(tmp_path / "trajectories.npz")
    ideal = rec.ideal_m[-1]
    radius = np.linalg.norm(ideal - ideal.mean(axis=0), axis=-1)
    np.testing.assert_allclose(radius, 8.0 / 2 / np.sin(np.pi / 4), atol=0.05)  # Eq 5, N = 4
    assert rec.formation_error_m[-1].max() < 1.0


def test_latency_and_loss_still_form_up_without_collision(tmp_path: Path) -> None:
    s = small(n=4, duration_s=24.0)
    s = replace(
        s,
        comms=replace(s.comms, latency_ms=100.0, jitter_ms=20.0, dropout=0.2),
        formation=replace(s.formation, orientation=Orientation.TRAVEL),  # headings must agree
    )
    m = scenario_metrics(fly(s, backend="processes", out_dir=tmp_path))
    heading = Recording.load(tmp_path / "trajectories.npz").heading_rad[-1]
    assert np.ptp(np.unwrap(heading)) < 0.05
    assert m["collisions"]["total"] == 0
    assert m["formation_frames"] is not None
    assert m["final_formation_error_m"] < 1.0
    rows = _summaries(tmp_path)
    dropped = sum(r["impaired_drops"] for r in rows)
    offered = sum(r["in_radius_received"] for r in rows) + dropped
    assert 0.15 < dropped / offered < 0.25  # the 20 % loss was applied in the receive path
