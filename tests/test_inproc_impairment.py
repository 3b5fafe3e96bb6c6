"""The in-process runner's link impairment: the receive path's decisions, delivered on time."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from agent.records import TickOutput
from agent.tables import PeerState
from deploy.inproc import Deliveries, cell_pairs, due_ticks, radius_pairs, run_inproc
from protocol.cells import cell_size_for
from protocol.impairment import ANCHOR_EVERY, DelayLine, LinkImpairment
from protocol.impairment_batch import BatchImpairment
from protocol.scenario import AgentsConfig, CommsConfig, RunConfig, Scenario
from protocol.scenario_file import load_scenario

ALMOST_ALL = float(np.nextafter(1.0, 0.0))  # the schema's dropout is in [0, 1)


@pytest.mark.parametrize(
    "comms",
    [
        {"dropout": 0.3},
        {"dropout": 0.4, "burst": 5.0},
        {"latency_ms": 100.0, "jitter_ms": 40.0},
        {"latency_ms": 20.0, "jitter_ms": 30.0, "dropout": 0.2, "burst": 3.0},
    ],
)
def test_batch_decisions_are_the_receive_paths(comms: dict[str, float]) -> None:
    """Message by message, the same answer as LinkImpairment (the agent process's receive
    path), across an anchor, a gap longer than the anchor spacing and pairs seen now and then."""
    cfg = CommsConfig(**comms)
    ids = np.array([0, 1, 2, 7, -3])
    batch = BatchImpairment(cfg, 11, ids)
    one = LinkImpairment.from_config(cfg, 11)
    recv, send = np.nonzero(~np.eye(ids.shape[0], dtype=np.bool_))
    seqs = [*range(1, ANCHOR_EVERY + 40), 3 * ANCHOR_EVERY + 5, 3 * ANCHOR_EVERY + 6]
    lost = 0
    for seq in seqs:
        some = (np.arange(recv.shape[0]) + seq) % 3 != 0
        got = batch.decide(recv[some], send[some], seq)
        want = [
            one.decide(int(ids[s]), int(ids[r]), seq)
            for r, s in zip(recv[some], send[some], strict=True)
        ]
        assert np.array_equal(got, [np.nan if w is None else w for w in want], equal_nan=True)
        lost += int(np.isnan(got).sum())
    assert (lost > 0) == ("dropout" in comms)


def test_sequence_numbers_must_not_go_backwards_for_bursty_loss() -> None:
    batch = BatchImpairment(CommsConfig(dropout=0.2, burst=4.0), 0, np.arange(3))
    batch.decide(np.array([0]), np.array([1]), 10)
    with pytest.raises(ValueError, match="backwards"):
        batch.decide(np.array([0]), np.array([1]), 9)


def test_due_ticks_round_up_to_the_next_tick() -> None:
    dt = 0.05
    delays = np.array([0.0, 0.001, 0.02, 0.049, 0.051, 0.12, 0.99])
    assert due_ticks(7, delays, dt).tolist() == [7, 8, 8, 8, 9, 10, 27]


@pytest.mark.parametrize("dt", [0.05, 0.02, 0.1])
def test_due_ticks_are_the_delay_heaps(dt: float) -> None:
    """The tick at which an agent process's delay heap (offered at tick * dt, popped at the
    first tick whose time is at or after the due time) releases the message, float for float:
    a delay of exactly k ticks may round up to k + 1 there, and does here too."""
    delays = np.concatenate([np.arange(0, 12) * dt, np.linspace(0.0, 1.0, 97)])
    for tick in (0, 1, 7, 123, 4567):
        want = []
        for d in delays:
            line: DelayLine[int] = DelayLine()
            line.push(0, tick * dt, float(d))
            j = tick
            while not line.pop_due(j * dt):
                j += 1
            want.append(j)
        assert due_ticks(tick, delays, dt).tolist() == want


def _outbox(n: int, seq: int) -> TickOutput:
    state = PeerState(
        sender=np.arange(n),
        seq=np.full(n, seq),
        stamp_s=np.zeros(n),
        pos_m=np.zeros((n, 3)),
        vel_m_s=np.zeros((n, 3)),
        error_m=np.zeros((n, 3)),
        centre_m=np.zeros((n, 3)),
        heading_rad=np.zeros(n),
        mode=np.zeros(n, dtype=np.int8),
        structure_ok=np.ones(n, dtype=np.bool_),
        formed=np.zeros(n, dtype=np.bool_),
    )
    z = np.zeros((n, 3))
    return TickOutput(z, state.mode, z, state, np.zeros((n, 2, 3)), np.zeros((n, 2), bool))


def test_latency_delays_delivery_by_whole_ticks() -> None:
    """140 ms at 50 ms ticks: offered at tick 5, used at tick 8, not before."""
    cfg = CommsConfig(latency_ms=140.0)
    line = Deliveries(BatchImpairment(cfg, 0, np.arange(3)), 0.05, 60.0)
    rows, cols = np.array([0, 0, 1, 1, 2, 2]), np.array([1, 2, 0, 2, 0, 1])
    line.offer(_outbox(3, seq=4), rows, cols, tick=5)
    line.offer(_outbox(3, seq=5), rows, cols, tick=6)
    pos = np.zeros((3, 3))
    for tick in (5, 6, 7):
        assert line.take(tick, pos)[0].shape[0] == 0
    got_rows, idx, out = line.take(8, pos)
    assert out is not None
    assert got_rows.tolist() == rows.tolist() and out.broadcast.seq[idx].tolist() == [4] * 6
    got_rows, idx, out = line.take(9, pos)
    assert out is not None and out.broadcast.seq[idx].tolist() == [5] * 6
    assert len(line) == 0


def test_a_delayed_message_from_beyond_the_radius_is_not_used() -> None:
    line = Deliveries(BatchImpairment(CommsConfig(latency_ms=50.0), 0, np.arange(2)), 0.05, 10.0)
    line.offer(_outbox(2, seq=1), np.array([0, 1]), np.array([1, 0]), tick=1)
    pos = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]])  # receiver 1 moved away in flight
    assert line.take(2, pos)[0].tolist() == [0]  # both were sent from the origin


def test_messages_are_offered_through_neighbour_cells() -> None:
    """Every pair within R, a pair 1.5 R apart in neighbouring cells too (it may come within R
    while in flight), not a pair two cells apart."""
    r = 10.0
    size = cell_size_for(r)
    send = np.array([[0.05, 0.5, 0.5], [0.9, 0.5, 0.5], [1.95, 0.5, 0.5]]) * size
    recv = np.array([[0.9, 0.5, 0.5], [0.05, 0.5, 0.5], [2.5, 0.5, 0.5]]) * size
    pairs = set(zip(*(a.tolist() for a in cell_pairs(send, recv, r)), strict=True))
    assert {(0, 1), (1, 0)} <= pairs  # within R
    assert (1, 2) in pairs and np.linalg.norm(send[2] - recv[1]) > r  # neighbours beyond R
    assert (2, 0) not in pairs  # two cells apart
    near = set(zip(*(a.tolist() for a in radius_pairs(send, recv, r)), strict=True))
    assert near <= pairs


def _small(**comms: float) -> Scenario:
    s = load_scenario("formation")
    return replace(
        s,
        name="small",
        agents=AgentsConfig(count=4, start_extent_m=(16.0, 16.0, 4.0)),
        run=RunConfig(max_duration_s=4.0, stop_on_arrival=False),
        comms=replace(s.comms, **comms),
    )


def _same_flight(a: Scenario, b: Scenario) -> bool:
    ra, rb = run_inproc(a).recording, run_inproc(b).recording
    return ra.frames == rb.frames and np.array_equal(ra.positions_m, rb.positions_m)


def test_almost_total_dropout_isolates_every_agent() -> None:
    """With every message lost the agents fly as if nobody were within radio range."""
    alone = _small(broadcast_radius_m=1e-6)
    assert not _same_flight(_small(), alone)  # hearing the peers matters in this flight
    assert _same_flight(_small(dropout=ALMOST_ALL), alone)


def test_impairment_changes_the_flight_and_nothing_is_unchanged() -> None:
    """A burst length alone impairs nothing (the direct path, bit for bit); latency and loss
    change the flight, reproducibly."""
    assert _same_flight(_small(), _small(burst=4.0))
    assert not _same_flight(_small(), _small(latency_ms=200.0))
    assert not _same_flight(_small(), _small(dropout=0.5, burst=3.0))
    assert _same_flight(_small(dropout=0.5, burst=3.0), _small(dropout=0.5, burst=3.0))


def test_a_lockstep_delay_counts_from_the_tick_after_sending_however_early_it_came() -> None:
    """A peer's tick-k broadcast drained at the receiver's tick k (a faster peer) or k + 1 is
    due at the same tick: due_ticks(k + 1, delay), the in-process runner's."""
    from agent.peers import PeerLink
    from agent.report import NodeStats
    from protocol.bus import MemoryHub
    from protocol.cells import cell_of, cell_size_for
    from protocol.clock import FakeClock, Pacing
    from protocol.keys import Keys
    from protocol.messages import AgentBroadcast, encode
    from protocol.scenario import AgentsConfig, CommsConfig, Scenario

    s = Scenario(agents=AgentsConfig(count=3), comms=CommsConfig(latency_ms=100.0))
    hub, keys = MemoryHub(), Keys("t")
    pos = np.array([0.0, 0.0, 20.0])
    cell = cell_of(pos, cell_size_for(s.comms.broadcast_radius_m))
    peer = hub.client()
    tokens = [peer.token(keys.alive(i)) for i in (1, 2)]
    link = PeerLink(
        0,
        s,
        hub.client(),
        keys,
        FakeClock(Pacing.LOCKSTEP),
        NodeStats(),
        extent_m=1e6,
        drop=lambda reason, detail: None,
    )
    link.membership()
    link.follow_cell(pos)
    dt, k = s.dt_s, 20

    def send(sender: int, tick: int) -> None:
        msg = AgentBroadcast(
            sender=sender,
            seq=tick,
            tick=tick,
            stamp_s=tick * dt,
            pos_m=(1.0, 0.0, 20.0),
            vel_m_s=(0.0, 0.0, 0.0),
            error_m=(0.0, 0.0, 0.0),
            centre_m=(1.0, 0.0, 20.0),
            heading_rad=0.0,
            mode=0,
            structure_ok=False,
            formed=False,
            status="ok",
        )
        peer.put(keys.peer(cell, sender), encode(msg))

    used: dict[int, int] = {}
    send(1, k)  # in before the receiver's own tick k
    for t in range(k, k + 12):
        if t == k + 1:
            send(2, k)  # in after it
        for m in link.receive(t * dt, pos, t):
            used.setdefault(m.sender, t)
    want = int(due_ticks(k + 1, np.array([0.1]), dt)[0])
    assert used == {1: want, 2: want}
    for tok in tokens:
        tok.close()
