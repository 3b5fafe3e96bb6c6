"""A secured flight on real processes (`Launcher(secure=DIR)`: every process on TLS with its own
certificate, the router with the swarm's access control) flies like the clean in-process one,
also while a stranger floods it: an authenticated monitor replaying the swarm's own recorded
messages and sending junk on every key (the access control drops them at the router, so no
agent and not the world counts a single bad message), and a node of another authority trying
to join (it cannot connect)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from deploy.keys import init_keys
from deploy.launcher import Launcher
from deploy.outputs import fly, scenario_metrics
from protocol.keys import Keys
from protocol.scenario_file import scenario_to_dict
from protocol.security import client_profile
from protocol.zenoh_bus import ZenohBus, zenoh_config
from tests.test_processes import _junk, _summaries, _wait_frame, small
from world.recording import Recording
from world.world import RunResult

pytestmark = pytest.mark.slow


def test_a_secured_flight_flooded_by_strangers_flies_like_the_clean_one(tmp_path: Path) -> None:
    s = small(n=4, duration_s=16.0)
    creds, other = tmp_path / "creds", tmp_path / "other"
    init_keys(creds, s.agents.count)
    init_keys(other, s.agents.count)
    clean = scenario_metrics(fly(s, backend="inproc"))
    out = tmp_path / "run"
    out.mkdir()
    path = out / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    with Launcher(path, s.agents.count, out, secure=creds) as launcher:
        keys = Keys(launcher.swarm)
        _wait_frame(out, 20, 120.0)
        conf = zenoh_config(
            "client", connect=[launcher.endpoint], secure=client_profile(other, "agent-1")
        )
        conf.insert_json5("connect/timeout_ms", "2000")
        with pytest.raises(Exception, match="connect"):
            zenoh.open(conf).close()
        bus = ZenohBus([launcher.endpoint], secure=client_profile(creds, "monitor"))
        try:
            tap = bus.subscribe(f"{keys.prefix}/**")
            recorded: list[tuple[str, bytes]] = []
            deadline = time.monotonic() + 20.0  # the subscription reaches the router, then traffic
            while len(recorded) < 50 and time.monotonic() < deadline:
                time.sleep(0.25)
                recorded += tap.drain()
            assert recorded  # the monitor sees the swarm: its replay is the real traffic
            junk = _junk(keys, np.asarray(s.agents.start_centre_m), s.comms.broadcast_radius_m)
            for _ in range(3):
                for key, payload in [*junk, *recorded[:200]]:
                    bus.put(key, payload)
                time.sleep(0.5)
        finally:
            bus.close()
        launcher.wait_world(240.0)
    rows = _summaries(out)
    assert len(rows) == s.agents.count
    assert [r["drops"] for r in rows] == [{}] * s.agents.count  # nothing reached an agent
    world = json.loads((out / "world_result.json").read_text())
    assert sum(world["drops"].values()) == 0
    rec = Recording.load(out / "trajectories.npz")
    run = scenario_metrics(RunResult.from_summary(s, rec, world))
    assert run["frames"] == clean["frames"]
    assert run["collisions"]["total"] == 0 == clean["collisions"]["total"]
    assert run["formation_frames"] == pytest.approx(clean["formation_frames"], abs=3)
    assert run["final_formation_error_m"] < 1.0
