"""Riding through a router loss on the in-memory bus and a fake clock: departures held for a
grace period of bus-up time (`protocol.bus.Departures`), agent membership that does not flap
when every token vanishes at once, and the agent's lost state (hold with no bus, resume when it
is back). No test here sleeps in wall time."""

from __future__ import annotations

from dataclasses import replace

import pytest

from agent.node import AgentNode
from protocol.bus import Departures, MemoryHub
from protocol.cells import cell_of, cell_size_for
from protocol.clock import FakeClock, Pacing
from protocol.keys import Keys
from protocol.messages import AgentBroadcast, VehicleState, decode, encode
from protocol.scenario import AgentsConfig, Scenario

SWARM = "t"
KEYS = Keys(SWARM)
POS = (10.0, 5.0, 20.0)


def test_departures_count_bus_up_time_only() -> None:
    d = Departures(1.0)
    d.vanished(3, 10.0)
    assert d.due(10.5, up=True) == []
    assert d.due(12.0, up=False) == []  # down: the wait starts again
    assert d.due(12.9, up=True) == []
    assert d.due(13.0, up=True) == [3]
    assert d.pending() == []
    d.vanished(4, 20.0)
    assert d.returned(4) and not d.returned(4)
    assert d.due(30.0, up=True) == []
    with pytest.raises(ValueError, match="grace_s"):
        Departures(-1.0)


def test_an_outage_tells_every_watch_and_drops_what_is_sent() -> None:
    hub = MemoryHub()
    a, b = hub.client(), hub.client()
    tok = a.token("s/alive/1")
    watch = b.watch("s/alive/*")
    sub = b.subscribe("s/x")
    assert watch.drain() == [("s/alive/1", True)] and b.up()
    hub.outage(True)
    a.put("s/x", b"lost")
    assert not b.up() and sub.drain() == []
    assert watch.drain() == [("s/alive/1", False)]
    hub.outage(False)
    assert watch.drain() == [("s/alive/1", True)]
    tok.close()
    assert watch.drain() == [("s/alive/1", False)]


def state(tick: int) -> VehicleState:
    return VehicleState(
        vehicle=0, seq=tick, tick=tick, stamp_s=0.0, pos_m=POS, vel_m_s=(0.0, 0.0, 0.0)
    )


def broadcast(seq: int, stamp_s: float) -> AgentBroadcast:
    pos = (POS[0] + 3.0, POS[1], POS[2])
    return AgentBroadcast(
        sender=1,
        seq=seq,
        tick=seq,
        stamp_s=stamp_s,
        pos_m=pos,
        vel_m_s=(1.0, 0.0, 0.0),
        error_m=(0.0, 0.0, 0.0),
        centre_m=pos,
        heading_rad=0.0,
        mode=0,
        structure_ok=False,
        formed=False,
        status="ok",
    )


class Flight:
    """Agent 0 (realtime, fake clock) with peers 1 and 2 alive; peer 1 speaks every tick."""

    def __init__(self, grace_s: float = 1.0, lost_timeout_s: float = 2.0) -> None:
        self.hub = MemoryHub()
        self.clock = FakeClock(Pacing.REALTIME)
        s = replace(Scenario(), agents=AgentsConfig(count=3))
        self.peer = self.hub.client()
        self.tokens = [self.peer.token(KEYS.alive(i)) for i in (1, 2)]
        self.node = AgentNode(
            0,
            s,
            self.hub.client(),
            swarm=SWARM,
            clock=self.clock,
            membership_grace_s=grace_s,
            lost_timeout_s=lost_timeout_s,
        )
        self.cell = cell_of(
            (POS[0] + 3.0, POS[1], POS[2]), cell_size_for(s.comms.broadcast_radius_m)
        )
        self.monitor = self.hub.client().subscribe(KEYS.peer_cell_sub(self.cell))
        self.holds, self.resumes, self.member_sets = 0, 0, 0
        node = self.node

        def hold() -> None:
            self.holds += 1

        def resume() -> None:
            self.resumes += 1

        node.vehicle.hold, node.vehicle.resume = hold, resume  # type: ignore[method-assign]
        set_members = node.brains.set_members

        def counted(members: object) -> None:
            self.member_sets += 1
            set_members(members)  # type: ignore[arg-type]

        node.brains.set_members = counted  # type: ignore[method-assign]
        self.tick = 0

    def fly(self, seconds: float) -> list[tuple[float, ...]]:
        """Tick for `seconds`, peer 1 speaking before each tick; the commands flown."""
        out = []
        for _ in range(round(seconds / self.node.dt_s)):
            self.tick += 1
            self.peer.put(KEYS.peer(self.cell, 1), encode(broadcast(self.tick, self.clock.wall())))
            out.append(self.node.step(state(self.tick)).vel_m_s)
            self.clock.advance(self.node.dt_s)
        return out

    def own_status(self) -> str:
        """The status in agent 0's latest broadcast."""
        msgs = [decode(d, AgentBroadcast) for k, d in self.monitor.drain() if k.endswith("/0")]
        return msgs[-1].status


def test_a_router_loss_re_slots_nobody() -> None:
    f = Flight(grace_s=1.0)
    f.fly(0.5)
    assert f.node.link.members == {0, 1, 2}
    sets = f.member_sets
    f.hub.outage(True)
    f.fly(3.0)  # longer than the grace: the bus is down, so nobody leaves
    f.hub.outage(False)
    f.fly(1.5)
    assert f.node.link.members == {0, 1, 2}
    assert f.member_sets == sets  # no re-slot, neither on the loss nor on the return
    # A real departure (bus up) still counts, after the grace period.
    f.tokens[1].close()
    f.fly(0.9)
    assert f.node.link.members == {0, 1, 2}
    f.fly(0.2)
    assert f.node.link.members == {0, 1}
    assert f.member_sets == sets + 1


def test_no_bus_and_no_peer_holds_then_resumes() -> None:
    f = Flight(lost_timeout_s=2.0)
    flown = f.fly(1.0)
    assert any(v != (0.0, 0.0, 0.0) for v in flown) and not f.node.lost
    assert f.own_status() == "ok"
    f.hub.outage(True)
    flown = f.fly(1.9)  # not yet: it flies on its own estimate
    assert not f.node.lost and f.holds == 0
    flown = f.fly(1.0)
    assert f.node.lost and f.holds == 1
    assert flown[-1] == (0.0, 0.0, 0.0)  # braked to a hover
    f.hub.outage(False)
    f.monitor.drain()
    f.fly(0.1)
    assert not f.node.lost and f.resumes == 1
    assert f.own_status() == "ok"


def test_lost_is_told_to_the_peers_and_not_entered_with_the_bus_up() -> None:
    f = Flight(lost_timeout_s=0.5)
    f.fly(0.2)
    f.hub.outage(True)
    f.fly(1.0)
    assert f.node.lost and f.node._status() == "lost"
    f.hub.outage(False)
    f.fly(0.1)
    # Peers out of range with the bus up: not lost (the agent flies on as before).
    for _ in range(100):
        f.tick += 1
        f.node.step(state(f.tick))
        f.clock.advance(f.node.dt_s)
    assert not f.node.lost and f.holds == 1


def test_an_agent_that_never_heard_anyone_is_not_lost() -> None:
    f = Flight(lost_timeout_s=0.5)
    f.hub.outage(True)
    for t in range(1, 100):
        f.node.step(state(t))
        f.clock.advance(f.node.dt_s)
    assert not f.node.lost and f.holds == 0
