"""Cost of one agent process's tick, without the transport: where an agent's CPU goes.

Run: python bench/agent_tick.py [--agents 10 30] [--ticks 200] [--profile]
                                 [--against DIR [--rounds K]]
It builds N agent nodes (the same `AgentNode` an agent process runs, each with its own B = 1
kernel and tables) on the in-memory bus in this one process, starts them spread so that every
agent has its peers within R, and ticks them together for `--ticks` ticks, each on its own
vehicle state (a first-order vehicle integrating the agent's command), after a 20-tick warm-up
it continues from. It prints the mean peers received per tick and the CPU time (this thread) per
agent tick, so that the machine's other load does not count:
in total, in the receive path (drain, decode, checks, impairment), in `Brains.tick` (table
merge and classification, structure, kernel), in the in-memory bus (the hub copying each message
into its subscribers' queues, and the cell subscriptions declared as an agent moves: a real
process's transport does this instead) and the node's own work, the rest (membership, mission
and control drains, the peers' arrays, the obstacle readings and the chart, the broadcast, the
command and the status, their encoding). `--profile`
adds a cProfile table of the hottest functions. `--against DIR` measures every row in fresh
processes taking turns, K turns each: this tree's agent code, then the agent code of the tree at
DIR (this script either way), and prints the median of each and their ratio. Nothing here is a
test.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import platform
import pstats
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from processes_scale import scale_scenario

from agent.node import AgentNode
from agent.peers import PeerLink
from protocol.bus import MemoryBus, MemoryHub
from protocol.messages import VehicleState
from world.spawn import spawn


def build(n: int) -> tuple[list[AgentNode], np.ndarray]:
    s = scale_scenario(n, 1e6, 20.0)
    hub = MemoryHub()
    nodes = [AgentNode(i, s, hub.client(), swarm="bench") for i in range(n)]
    return nodes, spawn(s.agents, np.random.default_rng(s.seed))[0]


class Flight:
    """The agents' vehicles: first-order, integrating each agent's command."""

    def __init__(self, nodes: list[AgentNode], pos: np.ndarray) -> None:
        self.nodes, self.pos, self.vel, self.tick = nodes, pos, np.zeros_like(pos), 0

    def fly(self, ticks: int) -> tuple[float, dict[str, float]]:
        """Continue for `ticks` ticks: (peers received per agent tick, seconds per agent tick)."""
        nodes, pos, vel = self.nodes, self.pos, self.vel
        n, dt = len(nodes), nodes[0].dt_s
        phases = {"receive": 0.0, "brains": 0.0, "bus": 0.0, "total": 0.0}
        recv0, publish0, subscribe0 = PeerLink.receive, MemoryHub.publish, MemoryBus.subscribe
        brains_cls = type(nodes[0].brains)
        tick0 = brains_cls.tick

        def timed(fn: Callable[..., Any], phase: str) -> Callable[..., Any]:
            def run(*a: Any) -> Any:
                t = time.thread_time()
                try:
                    return fn(*a)
                finally:
                    phases[phase] += time.thread_time() - t

            return run

        got0 = sum(nd.stats.in_radius_received for nd in nodes)
        PeerLink.receive = timed(recv0, "receive")  # type: ignore[method-assign]
        brains_cls.tick = timed(tick0, "brains")  # type: ignore[method-assign]
        MemoryHub.publish = timed(publish0, "bus")  # type: ignore[method-assign]
        MemoryBus.subscribe = timed(subscribe0, "bus")  # type: ignore[method-assign]
        try:
            for k in range(self.tick, self.tick + ticks):
                cmds = np.zeros_like(pos)
                for i, node in enumerate(nodes):
                    state = VehicleState(
                        vehicle=i,
                        seq=k + 1,
                        tick=k,
                        stamp_s=k * dt,
                        pos_m=tuple(map(float, pos[i])),  # type: ignore[arg-type]
                        vel_m_s=tuple(map(float, vel[i])),  # type: ignore[arg-type]
                    )
                    t = time.thread_time()
                    cmd = node.step(state)
                    phases["total"] += time.thread_time() - t
                    cmds[i] = cmd.vel_m_s
                vel += (cmds - vel) * min(1.0, dt / 0.3)
                pos += vel * dt
        finally:
            PeerLink.receive = recv0  # type: ignore[method-assign]
            brains_cls.tick = tick0  # type: ignore[method-assign]
            MemoryHub.publish = publish0  # type: ignore[method-assign]
            MemoryBus.subscribe = subscribe0  # type: ignore[method-assign]
        self.tick += ticks
        peers = (sum(nd.stats.in_radius_received for nd in nodes) - got0) / (n * ticks)
        return peers, {k: v / (n * ticks) for k, v in phases.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 30, 60])
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--profile", action="store_true", help="print a cProfile table as well")
    ap.add_argument("--against", type=Path, help="a second tree's agent code to measure too")
    ap.add_argument("--rounds", type=int, default=1, help="turns per tree with --against")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, numpy {np.__version__}"
    )
    print(
        f"{'agents':>6} {'peers':>5} {'tick ms':>8} {'receive':>8} {'brains':>8} {'bus':>8} "
        f"{'node':>8}"
    )
    if args.against is not None:
        against(args)
        return
    for n in args.agents:
        nodes, pos = build(n)
        flight = Flight(nodes, pos)
        flight.fly(20)  # warm up: membership, subscriptions, the first broadcasts
        prof = cProfile.Profile() if args.profile else None
        if prof:
            prof.enable()
        peers, per = flight.fly(args.ticks)
        if prof:
            prof.disable()
        rest = per["total"] - per["receive"] - per["brains"] - per["bus"]
        print(
            f"{n:>6} {peers:>5.1f} {1e3 * per['total']:>8.3f} {1e3 * per['receive']:>8.3f} "
            f"{1e3 * per['brains']:>8.3f} {1e3 * per['bus']:>8.3f} {1e3 * rest:>8.3f}",
            flush=True,
        )
        if prof:
            pstats.Stats(prof).sort_stats("tottime").print_stats(25)
        for node in nodes:
            node.close()


def against(args: argparse.Namespace) -> None:
    """`--against DIR`: each row in fresh processes, this tree and DIR taking turns."""
    here = Path(__file__).resolve().parent.parent
    for n in args.agents:
        turns: dict[str, list[list[float]]] = {"this": [], "against": []}
        for _ in range(max(args.rounds, 1)):
            for label, tree in (("this", here), ("against", args.against.resolve())):
                env = dict(os.environ, PYTHONPATH=str(tree))
                cmd = [sys.executable, __file__, "--agents", str(n), "--ticks", str(args.ticks)]
                out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True)
                turns[label].append([float(x) for x in out.stdout.strip().splitlines()[-1].split()])
        for label in ("this", "against"):
            rows = sorted(turns[label], key=lambda r: r[2])  # the median by tick ms
            r = rows[len(rows) // 2]
            print(f"{int(r[0]):>6} {r[1]:>5.1f} " + " ".join(f"{x:>8.3f}" for x in r[2:]), label)
        mid = {k: sorted(v, key=lambda r: r[2])[len(v) // 2] for k, v in turns.items()}
        print(
            f"{'':>6} tick {mid['against'][2] / mid['this'][2]:.2f} x faster, Brains.tick "
            f"{mid['against'][4] / mid['this'][4]:.2f} x (median of {len(turns['this'])})",
            flush=True,
        )


if __name__ == "__main__":
    main()
