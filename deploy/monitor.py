"""`skyflock monitor`: a live table of every agent of a flying swarm.

It listens to the agents' `AgentStatus` messages (about one a second each) and the world's run
control, and redraws the table once per `interval_s`: mode, formation error, neighbours, table
size, age of the agent's last status, messages received and dropped.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path

from protocol.errors import PeerMessageError
from protocol.keys import Keys
from protocol.messages import AgentStatus, RunControl, decode
from protocol.security import SecureProfile
from protocol.types import Mode
from protocol.zenoh_bus import ZenohBus

__all__ = ["render", "run_monitor"]

HEADER = (
    f"{'agent':>5} {'mode':<9} {'error m':>8} {'neigh':>5} {'peers':>5} {'age s':>6} "
    f"{'tick':>7} {'recv':>8} {'drops':>6} {'lost':>6} status"
)


def render(latest: dict[int, tuple[AgentStatus, float]], now_s: float) -> str:
    rows = [HEADER]
    for agent in sorted(latest):
        st, seen = latest[agent]
        rows.append(
            f"{agent:>5} {Mode(st.mode).name.lower():<9} {st.error_m:>8.2f} {st.neighbours:>5} "
            f"{st.peers:>5} {now_s - seen:>6.1f} {st.tick:>7} {st.received:>8} {st.drops:>6} "
            f"{st.impaired_drops:>6} {st.status}"
        )
    return "\n".join(rows)


def run_monitor(
    *,
    connect: Sequence[str],
    swarm: str,
    interval_s: float,
    duration_s: float | None,
    zenoh_config: Path | None = None,
    secure: SecureProfile | None = None,
) -> int:
    keys = Keys(swarm)
    bus = ZenohBus(connect, config_file=zenoh_config, secure=secure)
    latest: dict[int, tuple[AgentStatus, float]] = {}
    bad = 0
    sub = bus.subscribe(keys.monitor(), capacity=4096)
    control = bus.subscribe(keys.control_all(), capacity=16)
    start = time.monotonic()
    tty = sys.stdout.isatty()
    try:
        while duration_s is None or time.monotonic() - start < duration_s:
            time.sleep(interval_s)
            now = time.monotonic()
            for _, data in sub.drain():
                try:
                    st = decode(data, AgentStatus)
                except PeerMessageError:
                    bad += 1
                    continue
                latest[st.agent] = (st, now)
            done = False
            for _, data in control.drain():
                try:
                    done |= decode(data, RunControl).state == "done"
                except PeerMessageError:
                    bad += 1
            text = render(latest, now)
            if tty:
                sys.stdout.write("\x1b[H\x1b[2J")
            print(f"swarm {swarm!r}: {len(latest)} agents, {bad} bad messages\n{text}", flush=True)
            if done:
                print("the world says the run is done")
                break
    except KeyboardInterrupt:
        pass
    finally:
        bus.close()
    return 0
