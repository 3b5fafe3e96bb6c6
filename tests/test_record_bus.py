"""`skyflock record` (deploy.record_bus) and the replay of what it wrote (deploy.replay_bus).

On an in-memory bus: every message type lands on its topic with its receive time and sender
stamp, a bad payload is counted and not written, and broadcasts alone (MAVLink vehicles) replay
with the agents' own estimates named. With real processes: a recording of a short flight, made
by the `skyflock record` command, replays to the world's own metrics.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bench.record_loss import RecordedLauncher
from deploy.foxglove_wire import viewer_schema_problem
from deploy.outputs import scenario_metrics
from deploy.record_bus import BUS_TOPICS, BusRecorder, _schema_of
from deploy.record_mcap import viewer_schema
from deploy.replay import iter_json, read_flight, replay_metrics, run_replay
from protocol.bus import MemoryHub
from protocol.keys import Keys
from protocol.messages import (
    MESSAGE_TYPES,
    AgentBroadcast,
    RunControl,
    VehicleState,
    VelocityCommand,
    encode,
)
from protocol.scenario import (
    AgentsConfig,
    ObstacleConfig,
    ObstacleKind,
    RouteConfig,
    RunConfig,
    Scenario,
)
from protocol.scenario_file import load_scenario, scenario_to_dict
from world.recording import Recording
from world.world import RunResult


def _broadcast(sender: int, tick: int, x: float) -> AgentBroadcast:
    return AgentBroadcast(
        sender=sender,
        seq=tick + 1,
        tick=tick,
        stamp_s=tick * 0.02,
        pos_m=(x, 2.0 * sender, 20.0),
        vel_m_s=(1.0, 0.0, 0.0),
        error_m=(0.5, 0.0, 0.0),
        centre_m=(x, 0.0, 20.0),
        heading_rad=0.0,
        mode=0,
        structure_ok=True,
        formed=False,
        status="ok",
    )


def test_every_message_lands_on_its_topic_with_both_times(tmp_path: Path) -> None:
    hub = MemoryHub()
    keys = Keys("t1")
    clock = iter(float(100 + i) for i in range(100))
    path = tmp_path / "bus.mcap"
    rec = BusRecorder(hub.client(), keys, path, scenario=Scenario(), wall_clock=lambda: next(clock))
    pub = hub.client()
    pub.put(keys.peer((0, 0, 0), 1), encode(_broadcast(1, 3, 5.0)))
    state = VehicleState(
        vehicle=1, seq=1, tick=3, stamp_s=0.06, pos_m=(5, 2, 20), vel_m_s=(1, 0, 0)
    )
    pub.put(keys.vehicle_state(1), encode(state))
    cmd = VelocityCommand(
        vehicle=1,
        seq=1,
        tick=3,
        stamp_s=0.06,
        vel_m_s=(1, 0, 0),
        mode=1,
        ideal_m=(6, 2, 20),
        centre_m=(5, 0, 20),
        heading_rad=0.0,
    )
    pub.put(keys.vehicle_cmd(1), encode(cmd))
    pub.put(keys.world_control(), encode(RunControl(seq=2, state="done", tick=3, stamp_s=0.06)))
    pub.put(keys.mission(), b"\x93garbage")
    hub.liveliness(keys.alive(1), True)
    assert rec.poll() == 5
    rec.close()
    got = {topic: (t, msg) for topic, t, msg in iter_json(path)}
    t, b = got[BUS_TOPICS["AgentBroadcast"]]
    assert b["recv_s"] == 101.0 and t == 101 * 10**9 and b["stamp_s"] == 0.06
    assert b["key"] == keys.peer((0, 0, 0), 1) and b["pos_m"] == [5.0, 2.0, 20.0]
    assert got[BUS_TOPICS["VelocityCommand"]][1]["mode"] == 1
    assert got[BUS_TOPICS["VehicleState"]][1]["tick"] == 3
    assert got[BUS_TOPICS["RunControl"]][1]["state"] == "done" and rec.done_at == 101.0
    assert got[BUS_TOPICS["membership"]][1] == {
        "recv_s": 101.0,
        "key": keys.alive(1),
        "agent": 1,
        "alive": True,
    }
    assert BUS_TOPICS["Mission"] not in got  # the garbage was not written ...
    stats = got[BUS_TOPICS["stats"]][1]
    assert sum(stats["dropped"].values()) == 1  # ... but counted
    # one drain took the five bus samples (the garbage too); the ring never filled
    assert stats["largest_drain"] == 5 and stats["ring_capacity"] == 1 << 16
    assert "/run/scenario" in got


def test_broadcasts_alone_replay_on_the_agents_own_estimates(tmp_path: Path) -> None:
    hub = MemoryHub()
    keys = Keys("t2")
    path = tmp_path / "mavlink.mcap"
    s = replace(Scenario(), agents=AgentsConfig(count=2))
    rec = BusRecorder(hub.client(), keys, path, scenario=s)
    pub = hub.client()
    for tick in range(6):
        for agent in (0, 1):
            if agent == 1 and tick > 3:
                continue  # agent 1 stops talking after tick 3
            pub.put(keys.peer((0, 0, 0), agent), encode(_broadcast(agent, tick, float(tick))))
    rec.poll()
    rec.close()
    flight = read_flight(path)
    r = flight.recording
    assert flight.source == "bus: broadcasts" and r.positions_m.shape == (6, 2, 3)
    np.testing.assert_array_equal(r.positions_m[:, 0, 0], np.arange(6.0))
    np.testing.assert_array_equal(r.ideal_m[:, 0, 0], np.arange(6.0) + 0.5)
    assert r.alive[:, 1].tolist() == [True] * 4 + [False] * 2
    metrics = replay_metrics(flight)
    assert metrics["replay"]["verdict"] == "recomputed"
    assert any("agents' own" in e for e in metrics["replay"]["estimates"])
    assert metrics["frames"] == 5


def test_a_bus_recording_replays_to_a_flight_with_its_3d_scene(tmp_path: Path) -> None:
    """`skyflock replay` of a bus recording writes OUT/flight.mcap in a run's format: the scene
    topics a viewer draws, and the same frames read back as from the bus file."""
    from mcap.reader import make_reader

    from deploy.foxglove_scene import TOPICS

    hub = MemoryHub()
    keys = Keys("t3")
    path = tmp_path / "bus.mcap"
    rec = BusRecorder(
        hub.client(), keys, path, scenario=replace(Scenario(), agents=AgentsConfig(count=2))
    )
    pub = hub.client()
    for tick in range(6):
        for agent in (0, 1):
            pub.put(keys.peer((0, 0, 0), agent), encode(_broadcast(agent, tick, float(tick))))
    rec.poll()
    rec.close()
    out = tmp_path / "replay"
    assert run_replay(path, out=out, plots=False, scenario_ref=None) == 0
    with (out / "flight.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert schemas[TOPICS["agents"]] == "foxglove.SceneUpdate"
    assert schemas[TOPICS["obstacles"]] == "foxglove.SceneUpdate"
    again = read_flight(out / "flight.mcap")
    assert again.source == "run"
    np.testing.assert_array_equal(
        again.recording.positions_m, read_flight(path).recording.positions_m
    )
    assert run_replay(path, out=tmp_path / "bare", plots=False, scenario_ref=None, mcap=False) == 0
    assert not (tmp_path / "bare" / "flight.mcap").exists()


def recovery() -> Scenario:
    """Three agents past one pillar: formation and one obstacle encounter in about 12 s."""
    s = load_scenario("formation")
    return replace(
        s,
        name="recorded",
        agents=AgentsConfig(count=3, start_extent_m=(8.0, 8.0, 2.0)),
        route=RouteConfig(destination_m=(45.0, 0.0, 20.0)),
        obstacles=(
            ObstacleConfig(
                kind=ObstacleKind.CYLINDER, centre_m=(25.0, 0.0, 0.0), radius_m=2.0, height_m=40.0
            ),
        ),
        run=RunConfig(max_duration_s=14.0, stop_on_arrival=False),
    )


@pytest.mark.slow
def test_a_recorded_processes_flight_replays_to_the_worlds_metrics(tmp_path: Path) -> None:
    s = recovery()
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    launcher = RecordedLauncher(path, s.agents.count, tmp_path)
    launcher.recording = tmp_path / "bus.mcap"
    try:
        with launcher:
            launcher.wait_world(300.0)
        assert launcher.recorder is not None
        out, _ = launcher.recorder.communicate(timeout=60.0)
        assert launcher.recorder.returncode == 0, out.decode()
    finally:
        if launcher.recorder is not None and launcher.recorder.poll() is None:
            launcher.recorder.send_signal(signal.SIGTERM)
            launcher.recorder.wait(30.0)
    world = scenario_metrics(
        RunResult.from_summary(
            s,
            Recording.load(tmp_path / "trajectories.npz"),
            json.loads((tmp_path / "world_result.json").read_text()),
        )
    )
    flight = read_flight(launcher.recording)
    assert flight.source == "bus: vehicle states"
    replayed = replay_metrics(flight)
    assert world["formation_frames"] is not None and world["recovery_frames"]
    assert abs(replayed["formation_frames"] - world["formation_frames"]) <= 2
    assert len(replayed["recovery_frames"]) == len(world["recovery_frames"])
    for got, want in zip(replayed["recovery_frames"], world["recovery_frames"], strict=True):
        assert got["obstacle"] == want["obstacle"]
        assert abs(got["recovery_frames"] - want["recovery_frames"]) <= 2
    assert replayed["frames"] == world["frames"]
    assert replayed["collisions"]["total"] == world["collisions"]["total"]
    assert replayed["min_separation_m"] == pytest.approx(world["min_separation_m"], abs=0.05)
    assert replayed["arrived"] == world["arrived"]
    # Every state and command crossed the bus and was recorded: the frames are the world's own.
    npz = Recording.load(tmp_path / "trajectories.npz")
    for key in ("positions_m", "velocities_m_s", "ideal_m", "modes", "alive"):
        np.testing.assert_array_equal(getattr(flight.recording, key), getattr(npz, key))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_recorder_with_the_file_finalised(tmp_path: Path, signum: int) -> None:
    from deploy.launcher import free_port
    from protocol.zenoh_bus import ZenohBus, open_router

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    path = tmp_path / "stopped.mcap"
    argv = ["record", "--connect", endpoint, "--swarm", "sig", "--out", str(path)]
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", *argv], stdout=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60.0
        while not path.exists():
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        bus = ZenohBus([endpoint])
        try:
            keys = Keys("sig")
            for _ in range(40):  # until the recorder has seen it: it is subscribed already
                bus.put(
                    keys.operator_control(),
                    encode(RunControl(seq=1, state="hold", tick=0, stamp_s=0)),
                )
                time.sleep(0.05)
        finally:
            bus.close()
        proc.send_signal(signum)
        out, _ = proc.communicate(timeout=30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        router.close()
    assert proc.returncode == 0
    assert b"RunControl 40" in out
    controls = [m for topic, _, m in iter_json(path) if topic == BUS_TOPICS["RunControl"]]
    assert len(controls) == 40 and controls[0]["state"] == "hold"


@pytest.mark.parametrize("name", sorted(MESSAGE_TYPES))
def test_every_bus_topic_is_one_the_viewers_can_type(name: str) -> None:
    """The wire schemas (msgspec's: tuples, enums, optionals, `$ref`s) fail the viewers' JSON
    reader as they are; the recorder writes them in the part it reads, leaving out only what it
    cannot type (the obstacle points, arrays of arrays)."""
    raw = _schema_of(name)
    assert viewer_schema_problem(raw) is not None
    schema = viewer_schema(raw)
    assert viewer_schema_problem(schema) is None
    dropped = set(raw["properties"]) - set(schema["properties"])
    assert dropped == ({"obstacles"} if name in ("AgentBroadcast", "VehicleState") else set())
