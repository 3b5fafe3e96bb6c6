"""A process started on its own from a scenario file (`skyflock agent`, `skyflock world`, as on a
companion computer) flies the mission fitted like `skyflock run` fits it: keep-out routing and the
route led round charted pockets, the same route on every process, and one log line saying how."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

import agent.node
import deploy.nodes
import world.node
from agent.fence import fit_mission
from agent.node import AgentNode
from deploy.nodes import load_mission, run_agent, run_world
from protocol.bus import MemoryHub
from protocol.clock import FakeClock, Pacing
from protocol.scenario_file import load_scenario, scenario_to_dict

# Three agents flying +x at 20 m; a keep-out box straddles the straight line at x = 75 m.
KEEP_OUT = """
name = "keep-out-on-route"
[agents]
count = 3
[route]
destination_m = [150.0, 0.0, 20.0]
[fence]
enabled = true
[[fence.keep_out]]
kind = "box"
centre_m = [75.0, 0.0, 20.0]
size_m = [20.0, 20.0, 60.0]
"""


@pytest.fixture
def mission_file(tmp_path: Path) -> Path:
    path = tmp_path / "keep-out.toml"
    path.write_text(KEEP_OUT)
    return path


def led_round(points_m: np.ndarray) -> bool:
    """Whether a route's points leave the straight line y = 0 by more than the box's half width."""
    return bool(np.abs(np.asarray(points_m)[:, 1]).max() > 10.0)


def test_an_agent_built_from_the_file_flies_the_route_led_round_the_keep_out(
    mission_file: Path, caplog: pytest.LogCaptureFixture
) -> None:
    raw = load_scenario(str(mission_file))
    with caplog.at_level(logging.INFO, logger="deploy.nodes"):
        s = load_mission(str(mission_file), "agent 0")
    assert s.route == fit_mission(raw).route != raw.route  # the same route on every agent
    node = AgentNode(0, s, MemoryHub().client(), clock=FakeClock(Pacing.LOCKSTEP))
    assert led_round(node.brains.route.points_m)
    node.close()
    [record] = caplog.records  # once, and loud: the route flown is not the file's
    assert record.levelno == logging.WARNING
    assert "agent 0: mission keep-out-on-route, fence fit shifted" in record.getMessage()
    assert "keep-out" in record.getMessage()


def test_a_resolved_scenario_fits_as_it_is_and_says_so_quietly(
    mission_file: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """`skyflock run` hands its processes the fitted `scenario.json`: fitting it again changes
    nothing (the fit is idempotent), and the line is informational."""
    import json

    fitted = load_mission(str(mission_file), "run")
    resolved = tmp_path / "scenario.json"
    resolved.write_text(json.dumps(scenario_to_dict(fitted)))
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="deploy.nodes"):
        again = load_mission(str(resolved), "agent 1")
    assert again == fitted
    [record] = caplog.records
    assert record.levelno == logging.INFO and "fence fit fits" in record.getMessage()


class _BuiltError(Exception):
    """Raised by the stand-ins below once the entry point has built its node."""


def test_skyflock_agent_and_world_build_their_nodes_on_the_fitted_mission(
    mission_file: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen: dict[str, object] = {}

    def built(name: str):  # type: ignore[no-untyped-def]
        def make(*args: object, **kwargs: object) -> None:
            seen[name] = next(a for a in args if hasattr(a, "route"))
            raise _BuiltError

        return make

    hub = MemoryHub()
    monkeypatch.setattr(deploy.nodes, "ZenohBus", lambda *a, **k: hub.client())
    monkeypatch.setattr(agent.node, "AgentNode", built("agent"))
    monkeypatch.setattr(world.node, "WorldNode", built("world"))
    with pytest.raises(_BuiltError):
        run_agent(0, str(mission_file), connect=[], swarm="s", clock="lockstep")
    with pytest.raises(_BuiltError):
        run_world(
            str(mission_file),
            connect=[],
            swarm="s",
            clock="lockstep",
            out=tmp_path / "w",
            quiet=True,
            bus=hub.client(),
        )
    want = fit_mission(load_scenario(str(mission_file))).route
    assert seen["agent"].route == want  # type: ignore[attr-defined]
    assert seen["world"].route == want  # type: ignore[attr-defined]
