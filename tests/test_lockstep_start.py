"""Lockstep agents hear what the in-process runner gives them, whatever order their ticks run in.

On the in-memory bus a subscription takes effect at once, so a race of the processes backend
becomes an order: agent 0 finishes its tick before agent 1 has begun its own. The in-process
runner gives every agent, at tick k + 1, every in-radius broadcast of tick k; so must the nodes:
at the first tick (before a node knows its position, hence its cells) and when a node moves
into a new cell. No test here sleeps in wall time.
"""

from __future__ import annotations

from dataclasses import replace

from agent.node import AgentNode
from protocol.bus import MemoryHub
from protocol.cells import cell_size_for
from protocol.clock import FakeClock, Pacing
from protocol.messages import VehicleState
from protocol.scenario import AgentsConfig, Scenario

SWARM = "t"
RADIUS_M = 60.0


def scenario(count: int) -> Scenario:
    s = Scenario()
    return replace(
        s,
        agents=AgentsConfig(count=count),
        comms=replace(s.comms, broadcast_radius_m=RADIUS_M),
    )


def state(i: int, tick: int, pos: tuple[float, float, float]) -> VehicleState:
    return VehicleState(
        vehicle=i,
        seq=tick + 1,
        tick=tick,
        stamp_s=tick * 0.02,
        pos_m=pos,
        vel_m_s=(0.0, 0.0, 0.0),
    )


def nodes(count: int) -> list[AgentNode]:
    hub = MemoryHub()
    s = scenario(count)
    return [
        AgentNode(i, s, hub.client(), swarm=SWARM, clock=FakeClock(Pacing.LOCKSTEP))
        for i in range(count)
    ]


def heard_at(node: AgentNode, tick: int, pos: tuple[float, float, float]) -> int:
    before = node.stats.in_radius_received
    node.step(state(node.id, tick, pos))
    return node.stats.in_radius_received - before


def test_every_agent_hears_every_first_broadcast_whichever_ticks_first() -> None:
    pos = [(float(10 * i), 0.0, 20.0) for i in range(4)]  # all within R of each other
    swarm = nodes(4)
    try:
        for node in swarm:  # agent 0 broadcasts tick 0 before agent 3 has begun its tick 0
            node.step(state(node.id, 0, pos[node.id]))
        for node in reversed(swarm):
            assert heard_at(node, 1, pos[node.id]) == 3, f"agent {node.id} at tick 1"
        for node in swarm:
            assert heard_at(node, 2, pos[node.id]) == 3, f"agent {node.id} at tick 2"
    finally:
        for node in swarm:
            node.close()


def test_a_cell_crossing_loses_no_in_radius_broadcast() -> None:
    size = cell_size_for(RADIUS_M)
    # Agent 1 sits just inside the next cell but one in x from agent 0, farther than R; agent 0
    # crosses from its cell into the next, coming within R of agent 1 at its new position.
    x0 = size - 0.05
    swarm = nodes(2)
    a, b = swarm
    far = (2 * size + 0.01, 0.0, 20.0)
    try:
        for k in range(4):  # past the first ticks, which hear every broadcast
            a.step(state(0, k, (x0 - 0.1, 0.0, 20.0)))
            b.step(state(1, k, far))
        a.step(state(0, 4, (x0, 0.0, 20.0)))
        b.step(state(1, 4, far))
        b.step(state(1, 5, far))  # its tick-5 broadcast: before agent 0 follows its new cell
        a.step(state(0, 5, (x0 + 0.06, 0.0, 20.0)))  # over the border
        near = (x0 + 0.12, 0.0, 20.0)
        assert far[0] - near[0] < RADIUS_M
        assert heard_at(a, 6, near) == 1  # agent 1's tick-5 broadcast, now within R
    finally:
        for node in swarm:
            node.close()
