"""Radius-limited delivery is exact: every agent receives the broadcast of every peer within R and
of no peer beyond it, through spatial-cell keys and the distance check, on a real Zenoh router
and on the in-memory bus."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest

from agent.node import AgentNode
from agent.peers import FIRST_TICKS
from deploy.launcher import free_port
from protocol.bus import Bus, MemoryHub
from protocol.clock import Pacing, SystemClock
from protocol.messages import AgentBroadcast, encode
from protocol.scenario import AgentsConfig, CommsConfig, Scenario
from protocol.zenoh_bus import ZenohBus, open_router

RADIUS_M = 30.0


def broadcast(i: int, pos: np.ndarray) -> AgentBroadcast:
    return AgentBroadcast(
        sender=i,
        seq=1,
        tick=0,
        stamp_s=0.0,
        pos_m=tuple(map(float, pos)),  # type: ignore[arg-type]
        vel_m_s=(0.0, 0.0, 0.0),
        error_m=(0.0, 0.0, 0.0),
        centre_m=(0.0, 0.0, 0.0),
        heading_rad=0.0,
        mode=0,
        structure_ok=False,
        formed=False,
        status="ok",
    )


def deliver(buses: list[Bus], positions: np.ndarray, settle_s: float) -> list[set[int]]:
    s = replace(
        Scenario(),
        agents=AgentsConfig(count=len(buses)),
        comms=CommsConfig(broadcast_radius_m=RADIUS_M),
    )
    realtime = SystemClock(Pacing.REALTIME)
    nodes = [AgentNode(i, s, bus, clock=realtime) for i, bus in enumerate(buses)]
    ids = set(range(len(nodes)))
    for node, pos in zip(nodes, positions, strict=True):
        node.link.members = ids
        node.link.follow_cell(pos)
        for _ in range(FIRST_TICKS):  # past the first ticks, which hear every broadcast
            node.link.receive(0.0, pos, 0)
    time.sleep(settle_s)  # let subscriptions reach the router
    for i, (node, pos) in enumerate(zip(nodes, positions, strict=True)):
        assert node.link.publisher is not None
        node.link.publisher.put(encode(broadcast(i, pos)))
    time.sleep(settle_s)
    got = [
        {m.sender for m in node.link.receive(0.0, pos, 0)}
        for node, pos in zip(nodes, positions, strict=True)
    ]
    for node in nodes:
        node.close()
    return got


def truth(positions: np.ndarray) -> list[set[int]]:
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    return [
        {j for j in range(len(positions)) if j != i and d[i, j] <= RADIUS_M}
        for i in range(len(positions))
    ]


def positions(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    # A 4R x 4R x R slab straddling cell borders (negative cells too), plus a pair exactly R apart.
    pos = rng.uniform(
        [-2 * RADIUS_M, -2 * RADIUS_M, 0.0], [2 * RADIUS_M, 2 * RADIUS_M, RADIUS_M], size=(n, 3)
    )
    pos[0], pos[1] = (0.0, 0.0, 5.0), (RADIUS_M, 0.0, 5.0)
    return pos


@pytest.mark.parametrize("seed", range(5))
def test_memory_bus_delivers_exactly_the_peers_within_r(seed: int) -> None:
    hub = MemoryHub()
    pos = positions(seed, 16)
    got = deliver([hub.client() for _ in pos], pos, settle_s=0.0)
    assert got == truth(pos)
    # The cells limit delivery in the transport already: fewer than all-to-all.
    assert hub.deliveries < len(pos) * (len(pos) - 1)


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router([endpoint])
    try:
        yield endpoint
    finally:
        session.close()


@pytest.mark.slow
def test_zenoh_delivers_exactly_the_peers_within_r(router: str) -> None:
    pos = positions(11, 12)
    buses: list[Bus] = [ZenohBus([router]) for _ in pos]
    try:
        got = deliver(buses, pos, settle_s=0.8)
    finally:
        for b in buses:
            b.close()
    expected = truth(pos)
    assert sum(len(s) for s in expected) > 10  # the case is not trivial
    assert got == expected


def test_a_zenoh_subscription_with_a_wake_event_sets_it_and_queues_like_a_ring(
    router: str,
) -> None:
    """The lockstep wait's subscription (`wake`): each sample sets the event; the queue keeps
    the newest `capacity` samples in order, as the ring channel does."""
    sender, receiver = ZenohBus([router]), ZenohBus([router])
    event = threading.Event()
    try:
        sub = receiver.subscribe("wake/test/*", capacity=3, wake=event)
        time.sleep(0.5)  # the subscription reaches the router
        assert not event.wait(0.1)
        for i in range(5):
            sender.put(f"wake/test/{i}", bytes([i]))
        assert event.wait(5.0)
        queue = sub._queue  # type: ignore[attr-defined]  # wait for the last, not draining
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and not (queue and str(queue[-1].key_expr)[-1] == "4"):
            time.sleep(0.02)
        assert sub.drain() == [(f"wake/test/{i}", bytes([i])) for i in (2, 3, 4)]  # a ring of 3
        sub.close()
    finally:
        sender.close()
        receiver.close()
