"""Entry points of the swarm's processes: `skyflock router`, `skyflock world`, `skyflock agent`,
and the operator's `skyflock mission`. Each is a typed function returning an exit code."""

from __future__ import annotations

import json
import logging
import signal
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from protocol.errors import ConfigError
from protocol.keys import Keys
from protocol.messages import Mission, encode
from protocol.scenario_file import load_scenario
from protocol.zenoh_bus import ZenohBus, open_router

__all__ = ["run_agent", "run_mission", "run_router", "run_world"]

log = logging.getLogger(__name__)


def _stop_event() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def run_router(listen: Sequence[str]) -> int:
    """A Zenoh router (no zenohd binary needed) until SIGTERM or Ctrl-C."""
    stop = _stop_event()
    session = open_router(listen)
    print(f"skyflock router listening on {', '.join(listen)} (multicast scouting off)", flush=True)
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


def run_world(
    scenario_ref: str, *, connect: Sequence[str], swarm: str, clock: str, out: Path, quiet: bool
) -> int:
    """The simulated world; writes OUT/trajectories.npz and OUT/world_result.json."""
    from world.node import WorldNode

    scenario = load_scenario(scenario_ref)
    out.mkdir(parents=True, exist_ok=True)
    bus = ZenohBus(connect)
    progress_file = out / "progress.json"
    last = [0.0]

    def progress(frame: int, frames: int) -> None:
        now = time.monotonic()
        if now - last[0] > 0.25 or frame == frames:
            last[0] = now
            tmp = progress_file.with_suffix(".tmp")
            tmp.write_text(json.dumps({"frame": frame, "frames": frames}))
            tmp.replace(progress_file)
            if not quiet:
                print(f"world: frame {frame}/{frames}", flush=True)

    try:
        node = WorldNode(scenario, bus, swarm=swarm, clock=clock, progress=progress)
        result = node.run()
        result.recording.save(out / "trajectories.npz")
        (out / "world_result.json").write_text(
            json.dumps(
                {
                    "arrived": result.arrived,
                    "drops": result.drops,
                    "frames": result.recording.frames,
                    "wall_s": result.wall_s,
                }
            )
        )
        time.sleep(0.2)  # let the "done" reach the agents before the session closes
    finally:
        bus.close()
    return 0


def run_agent(
    agent_id: int, scenario_ref: str, *, connect: Sequence[str], swarm: str, clock: str
) -> int:
    """One UAV: its own tables, fed only by what it receives; until the world says done."""
    from agent.node import AgentNode

    scenario = load_scenario(scenario_ref)
    if not 0 <= agent_id < scenario.agents.count:
        raise ConfigError("--id", f"an agent id in 0..{scenario.agents.count - 1}", agent_id)
    bus = ZenohBus(connect)
    try:
        node = AgentNode(
            agent_id,
            scenario,
            bus,
            swarm=swarm,
            clock=clock,
            obstacle_capacity=max(1, scenario.obstacle_parts),
        )

        def leave(*_: object) -> None:
            node.done = True  # SIGTERM: finish the tick, report, close the token

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, leave)
        node.run()
        st = node.stats
        summary = {
            "agent": agent_id,
            "ticks": st.ticks,
            "received": st.received,
            "beyond_radius": st.beyond_radius,
            "impaired_drops": node.inbox.dropped,
            "drops": dict(st.drops),
            "in_radius_received": st.in_radius_received,
            "in_radius_gaps": st.in_radius_gaps,
            "age_p50_s": float(np.percentile(st.ages_s, 50)) if st.ages_s else None,
            "age_p99_s": float(np.percentile(st.ages_s, 99)) if st.ages_s else None,
        }
        print("agent summary " + json.dumps(summary), flush=True)
        node.close()
    finally:
        bus.close()
    return 0


def run_mission(
    *,
    connect: Sequence[str],
    swarm: str,
    formation: str | None,
    spacing_m: float | None,
    destination_m: tuple[float, float, float] | None,
) -> int:
    """Publish one mission message to a flying swarm."""
    bus = ZenohBus(connect)
    try:
        time.sleep(0.3)  # let the session's declarations reach the router
        msg = Mission(
            seq=int(time.time() * 1000),
            formation=formation,
            spacing_m=spacing_m,
            destination_m=destination_m,
        )
        bus.put(Keys(swarm).mission(), encode(msg))
        time.sleep(0.3)
    finally:
        bus.close()
    print(f"mission sent to swarm {swarm!r}: {msg}")
    return 0
