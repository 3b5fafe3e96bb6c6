"""Slot assignment (agent.assignment): the centralised optima, reading a peer's slot off its
broadcast, convergence of the exchanges from partial views with delayed messages, no
oscillation, and re-slotting on a departure and on a shape change."""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.assignment import (
    SwapState,
    SwapTiming,
    assign_tick,
    exchange_gain,
    initiators,
    peer_slots,
    phase_length,
    reslot,
)
from agent.brain import Brains, TickInput
from agent.formation import nearest_slot, rotation_z, slot_offsets, to_world
from agent.tables import PeerState, PeerTable
from deploy.outputs import fly, scenario_metrics
from deploy.slot_bound import bottleneck_assignment, min_sum_assignment, rest_to_rest_s
from protocol.scenario import AgentsConfig, FormationConfig, RunConfig, Shape, SlotObjective
from protocol.scenario_file import load_scenario, with_overrides
from world.kinematics import VehicleLimits, step_vehicles
from world.spawn import spawn

D = 6.0
DT = 0.02


def test_rest_to_rest_accelerates_cruises_and_brakes() -> None:
    # 1 m tolerance; 10 m/s, 10 m/s^2: 36 m left is 3.6 s cruise + 1 s of ramps.
    np.testing.assert_allclose(
        rest_to_rest_s([37.0, 6.0, 0.5], 10.0, 10.0, 1.0), [4.6, 2 * 0.5**0.5, 0.0]
    )


@settings(max_examples=30, deadline=None)
@given(st.integers(2, 5), st.integers(0, 10_000))
def test_bottleneck_and_sum_optima_match_brute_force(n: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    start, slots = rng.uniform(-20, 20, (n, 3)), rng.uniform(-20, 20, (n, 3))
    dist = np.linalg.norm(start[:, None] - slots[None], axis=-1)
    perms = [np.array(p) for p in itertools.permutations(range(n))]
    best_max = min(dist[np.arange(n), p].max() for p in perms)
    best_sum = min((dist[np.arange(n), p] ** 2).sum() for p in perms)
    assign, worst = bottleneck_assignment(start, slots)
    assert sorted(assign) == list(range(n))
    assert worst == pytest.approx(best_max) == dist[np.arange(n), assign].max()
    s = min_sum_assignment(start, slots)
    assert (dist[np.arange(n), s] ** 2).sum() == pytest.approx(best_sum)


def _table(
    pos: np.ndarray,
    slot: np.ndarray,
    offsets: np.ndarray,
    view: np.ndarray,
    stamp_s: float,
    centre: np.ndarray,
    heading: np.ndarray,
) -> PeerTable:
    """Each row's table of the peers it hears (`view` (N, N)), from what they broadcast."""
    n = pos.shape[0]
    ideal = to_world(centre, heading, offsets[slot])
    full = lambda x: np.broadcast_to(x[None], (n,) + x.shape).copy()  # noqa: E731
    entries = PeerState(
        sender=full(np.arange(n)),
        seq=np.zeros((n, n), dtype=np.int64),
        stamp_s=np.full((n, n), stamp_s),
        pos_m=full(pos),
        vel_m_s=np.zeros((n, n, 3)),
        error_m=full(ideal - pos),
        centre_m=full(centre),
        heading_rad=full(heading),
        mode=np.zeros((n, n), dtype=np.int8),
        structure_ok=np.ones((n, n), dtype=np.bool_),
        formed=np.zeros((n, n), dtype=np.bool_),
    )
    valid = view & ~np.eye(n, dtype=np.bool_)
    return PeerTable(entries=entries, valid=valid, received_s=np.where(valid, stamp_s, -np.inf))


def _fly_rounds(
    pos: np.ndarray,
    view: np.ndarray,
    shape: Shape,
    ticks: int,
    objective: SlotObjective,
    delay_ticks: int = 1,
    phase_ticks: int = 2,
    start: np.ndarray | None = None,
    state: SwapState | None = None,
    first_tick: int = 1,
) -> list[np.ndarray]:
    """The exchanges alone: still agents, one structure, each row hearing the rows of `view`
    through messages `delay_ticks` old, phases of `phase_ticks` ticks. Returns the slots after
    every tick."""
    n = pos.shape[0]
    offsets = slot_offsets(shape, np.arange(n), np.full(n, n), D)
    formation = FormationConfig(shape=shape, spacing_m=D)
    centre, heading = np.zeros((n, 3)), np.full(n, 0.3)
    timing = SwapTiming(phase_s=phase_ticks * DT, objective=objective)
    state = SwapState.empty(n, n) if state is None else state
    slot = np.arange(n) if start is None else np.asarray(start, dtype=np.int64).copy()
    sent = [(slot.copy(), 0.0)] * delay_ticks
    history = []
    for t in range(first_tick, ticks + 1):
        seen, stamp = sent[-delay_ticks]
        peers = _table(pos, seen, offsets, view, stamp, centre, heading)
        state, slot = assign_tick(
            state,
            slot,
            t * DT,
            timing,
            np.arange(n),
            pos,
            centre,
            heading,
            np.ones(n, dtype=np.bool_),
            offsets,
            formation,
            peers,
            np.ones(n, dtype=np.bool_),
        )
        sent.append((slot.copy(), t * DT))
        history.append(slot.copy())
    return history


def _connected_view(rng: np.random.Generator, n: int, extra: float) -> np.ndarray:
    """A random connected, symmetric view: a random spanning tree plus some other pairs."""
    view = rng.random((n, n)) < extra
    order = rng.permutation(n)
    for k in range(1, n):
        a, b = order[k], order[rng.integers(0, k)]
        view[a, b] = True
    view = view | view.T
    np.fill_diagonal(view, False)
    return view


@settings(max_examples=25, deadline=None)
@given(
    st.integers(3, 12),
    st.integers(0, 100_000),
    st.floats(0.0, 1.0),
    st.sampled_from(list(Shape)),
    st.sampled_from(list(SlotObjective)),
    st.integers(1, 2),
    st.integers(0, 1),
)
def test_exchanges_from_partial_views_settle_on_one_permutation(
    n: int, seed: int, extra: float, shape: Shape, objective: SlotObjective, delay: int, more: int
) -> None:
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-30, 30, (n, 3)) * [1, 1, 0.2]
    view = _connected_view(rng, n, extra)
    # Phases as long as the messages are old (the agents' `phase_length`), or a tick longer.
    history = _fly_rounds(pos, view, shape, 600, objective, delay, delay + more)
    final = history[-1]
    assert sorted(final) == list(range(n))  # conflict-free
    # Settled: nothing changed over the last 25 rounds (no oscillation).
    assert all(np.array_equal(h, final) for h in history[-200:])
    # No pair that hears each other has an exchange left that beats the margins.
    offsets = slot_offsets(shape, np.arange(n), np.full(n, n), D)
    world = to_world(np.zeros((n, 3)), np.full(n, 0.3), offsets)
    gain = exchange_gain(
        objective,
        pos,
        world[final],
        np.broadcast_to(pos, (n, n, 3)),
        np.broadcast_to(world[final], (n, n, 3)),
        0.5,
        1.0,
    )
    assert not (gain > 0)[view].any()
    # And the assignment is no worse than the ranking by id it started from.
    d_end = np.linalg.norm(pos - world[final], axis=-1)
    d_start = np.linalg.norm(pos - world, axis=-1)
    if objective == SlotObjective.BOTTLENECK:
        assert d_end.max() <= d_start.max() + 1e-9
    else:
        assert (d_end**2).sum() <= (d_start**2).sum() + 1e-9
    changes = sum(int((a != b).sum()) for a, b in zip(history, history[1:], strict=False))
    assert changes <= 4 * n * n  # a bounded number of exchanges


def test_full_view_reaches_near_the_bottleneck_optimum() -> None:
    rng = np.random.default_rng(3)
    n = 12
    pos = rng.uniform(-25, 25, (n, 3)) * [1, 1, 0.2]
    view = ~np.eye(n, dtype=np.bool_)
    final = _fly_rounds(pos, view, Shape.LINE, 600, SlotObjective.BOTTLENECK)[-1]
    offsets = slot_offsets(Shape.LINE, np.arange(n), np.full(n, n), D)
    world = to_world(np.zeros((n, 3)), np.full(n, 0.3), offsets)
    _, best = bottleneck_assignment(pos, world)
    got = np.linalg.norm(pos - world[final], axis=-1).max()
    by_id = np.linalg.norm(pos - world, axis=-1).max()
    assert got <= 1.15 * best < by_id


@pytest.mark.parametrize("shape", list(Shape))
@pytest.mark.parametrize("n", [1, 2, 3, 7, 9, 18, 31])
def test_a_peer_slot_is_read_off_its_broadcast(shape: Shape, n: int) -> None:
    rng = np.random.default_rng(n)
    offsets = slot_offsets(shape, np.arange(n), np.full(n, n), D)
    slot = rng.permutation(n)
    pos = rng.uniform(-20, 20, (n, 3))
    centre, heading = rng.uniform(-5, 5, (n, 3)), rng.uniform(-3, 3, n)  # each its own estimate
    table = _table(pos, slot, offsets, np.ones((n, n), dtype=np.bool_), 0.0, centre, heading)
    claims = peer_slots(table, shape, n, D)
    want = np.where(table.valid, slot[None, :], -1)
    np.testing.assert_array_equal(claims, want)


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(list(Shape)), st.integers(1, 60), st.integers(0, 10_000))
def test_nearest_slot_matches_brute_force_within_half_a_spacing(
    shape: Shape, n: int, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    offsets = slot_offsets(shape, np.arange(n), np.full(n, n), D)
    # Points scattered around the slots, some near one, some between.
    pts = offsets[rng.integers(0, n, 200)] + rng.normal(0.0, D / 3, (200, 3)) * [1, 1, 0.1]
    d2 = ((pts[:, None] - offsets[None]) ** 2).sum(-1)
    near = d2.min(axis=1) <= (D / 2) ** 2
    got = nearest_slot(shape, pts, n, D)
    np.testing.assert_array_equal(got[near], d2.argmin(axis=1)[near])


def test_a_departure_closes_the_gap_in_slot_order() -> None:
    old, new = np.arange(6), np.array([0, 1, 2, 4, 5])
    ids = np.array([0, 1, 2, 4, 5])
    slot = np.array([4, 0, 1, 3, 5])  # agent 3 held slot 2
    sender = np.tile(np.arange(6), (5, 1))
    known = np.tile(np.array([4, 0, 1, 2, 3, 5]), (5, 1))
    got, kept = reslot(slot, old, new, ids, sender, known, np.ones(5, dtype=np.bool_))
    np.testing.assert_array_equal(got, [3, 0, 1, 2, 4])
    assert kept.all()
    # A row that missed the departed agent's slot but heard every other: the one no one held.
    partial = np.where(sender == 3, -1, sender)
    got, kept = reslot(slot, old, new, ids, partial, known, np.ones(5, dtype=np.bool_))
    np.testing.assert_array_equal(got, [3, 0, 1, 2, 4])
    # A row that heard no slot at all, or a join: rank by id.
    got, kept = reslot(slot, old, new, ids, np.full((5, 6), -1), known, np.ones(5, dtype=np.bool_))
    np.testing.assert_array_equal(got, np.arange(5))
    assert not kept.any()
    got, kept = reslot(slot[:5], new, old, np.arange(5), sender, known, np.ones(5, dtype=np.bool_))
    np.testing.assert_array_equal(got, np.arange(5))


# --------------------------------------------------------------------------- in the agent's logic


def _flight(
    n: int, slot_assignment: str, ticks: int, events: dict[int, Any], seed: int = 1
) -> tuple[list[Brains], np.ndarray, np.ndarray]:
    """`n` agents of the formation scenario, one `Brains` (B = 1) each as in agent processes,
    every broadcast delivered the next tick. `events[k](agents, alive)` runs before tick k; a
    dead agent is neither ticked nor heard. Returns the agents, (K, n, 3) positions, alive."""
    s = with_overrides(load_scenario("formation"), agents=n, seed=seed)
    alg = dataclasses.replace(s.algorithm, slot_assignment=slot_assignment)
    pos, vel = spawn(s.agents, np.random.default_rng(s.seed))
    limits = VehicleLimits.from_config(s.vehicle)
    agents = [
        Brains(np.array([i]), alg, s.formation, s.route, s.comms, s.dt_s, 1) for i in range(n)
    ]
    for a in agents:
        a.set_members(np.arange(n))
    alive = np.ones(n, dtype=np.bool_)
    sent: PeerState | None = None
    track = []
    cmd = np.zeros((n, 3))
    for k in range(ticks):
        if k in events:
            events[k](agents, alive)
        outs = []
        for i in np.flatnonzero(alive):
            if sent is None:
                inbox = PeerState.none()
            else:
                near = np.linalg.norm(sent.pos_m - pos[i], axis=-1) <= s.comms.broadcast_radius_m
                inbox = sent.take(near & (sent.sender != i))
            m = len(inbox)
            sl = slice(i, i + 1)
            out = agents[i].tick(
                TickInput(
                    (k + 1) * s.dt_s,
                    pos[sl],
                    vel[sl],
                    np.zeros((1, 1, 3)),
                    np.zeros((1, 1), bool),
                    np.zeros(m, np.int64),
                    inbox,
                    np.zeros((m, 1, 3)),
                    np.zeros((m, 1), bool),
                )
            )
            cmd[i] = out.command_m_s[0]
            outs.append(out.broadcast)
        sent = PeerState(
            **{
                f.name: np.concatenate([getattr(o, f.name) for o in outs])
                for f in dataclasses.fields(PeerState)
            }
        )
        cmd = np.where(alive[:, None], cmd, 0.0)
        pos, vel = step_vehicles(pos, vel, cmd, np.zeros_like(pos), limits, s.dt_s)
        track.append(pos.copy())
    return agents, np.array(track), alive


def _leave(agent: int) -> Any:
    def go(agents: list[Brains], alive: np.ndarray) -> None:
        alive[agent] = False
        for i in np.flatnonzero(alive):
            agents[i].drop_peers(np.array([agent]))
            agents[i].set_members(np.setdiff1d(agents[i].members, [agent]))

    return go


def _formed_permutation(agents: list[Brains], rows: np.ndarray) -> None:
    assert sorted(int(agents[i].slot[0]) for i in rows) == list(range(rows.size))
    assert {int(agents[i].count[0]) for i in rows} == {rows.size}


def test_a_departure_closes_the_gap_in_order_with_about_the_least_motion() -> None:
    n, gone, at = 5, 2, 300
    rest = np.setdiff1d(np.arange(n), [gone])
    before: dict[int, int] = {}

    def leave(agents: list[Brains], alive: np.ndarray) -> None:
        before.update({int(i): int(agents[i].slot[0]) for i in rest})
        _leave(gone)(agents, alive)

    agents, track, _ = _flight(n, "swap", 520, {at: leave})
    _formed_permutation(agents, rest)
    after = [int(agents[i].slot[0]) for i in rest]
    # The survivors kept their order (the gap closed, nobody re-ranked).
    assert np.argsort([before[int(i)] for i in rest]).tolist() == np.argsort(after).tolist()
    step = np.linalg.norm(np.diff(track[at:], axis=0), axis=-1)[:, rest]
    assert step[-50:].max() < 0.05  # settled again
    # And they flew about the least total motion the new slots need (from where they were).
    gap = np.linalg.norm(track[at - 1][rest][:, None] - track[-1][rest][None], axis=-1)
    least = min_sum_distance(gap)
    assert step.sum() <= 1.3 * least + 1.0, (step.sum(), least)


def min_sum_distance(dist: np.ndarray) -> float:
    """The least total of a one-to-one assignment under `dist` (N, N), by brute force."""
    n = dist.shape[0]
    return min(float(dist[np.arange(n), list(p)].sum()) for p in itertools.permutations(range(n)))


def test_a_shape_change_keeps_slots_then_reoptimises_to_a_permutation() -> None:
    n = 4

    def circle(agents: list[Brains], alive: np.ndarray) -> None:
        for a in agents:
            a.apply_mission(shape=Shape.CIRCLE)

    agents, track, _ = _flight(n, "swap", 520, {260: circle})
    _formed_permutation(agents, np.arange(n))
    for a in agents:
        assert a.formation.shape == Shape.CIRCLE
        err = np.linalg.norm(a.peers.entries.error_m[a.peers.valid], axis=-1)
        assert err.max() < 1.0  # every peer reports itself at its circle slot


def _final_slots(run: Any) -> np.ndarray:
    """(N,) the slot index each agent holds at the end, read off the recording."""
    rec, s = run.recording, run.scenario
    n = rec.agents
    offsets = slot_offsets(s.formation.shape, np.arange(n), np.full(n, n), s.formation.spacing_m)
    local = np.einsum(
        "nji,nj->ni",
        rotation_z(rec.heading_rad[-1]),
        rec.ideal_m[-1] - rec.centre_m[-1],
    )
    return np.linalg.norm(local[:, None] - offsets[None], axis=-1).argmin(axis=1)


@pytest.mark.slow
def test_processes_exchange_slots_as_in_process(tmp_path: Path) -> None:
    s = replace(
        load_scenario("formation"),
        name="small",
        seed=2,
        agents=AgentsConfig(count=4, start_extent_m=(30.0, 30.0, 6.0)),
        run=RunConfig(max_duration_s=8.0, stop_on_arrival=False),
    )
    inproc = fly(s)
    procs = fly(s, backend="processes", out_dir=tmp_path)
    want = _final_slots(inproc)
    assert not np.array_equal(want, np.arange(4))  # the swarm exchanged slots
    np.testing.assert_array_equal(_final_slots(procs), want)
    for run in (inproc, procs):
        m = scenario_metrics(run)
        assert m["formation_frames"] is not None and m["collisions"]["total"] == 0


def test_the_paper_formation_table_puts_both_assignments_side_by_side() -> None:
    from deploy.paper import formation_jobs, formation_table

    jobs = formation_jobs(1)
    assert {j.key["assignment"] for j in jobs} == {"id", "swap"}
    assert all(j.scenario.algorithm.slot_assignment == j.key["assignment"] for j in jobs)
    rows = [
        {
            "assignment": a,
            "shape": "line",
            "agents": 4,
            "seed": 0,
            "metrics": {"formation_frames": f, "dt_s": 0.02, "collisions": {"total": 0}},
            "extra": {"bound_s": 2.0},
        }
        for a, f in (("id", 200), ("swap", 110))
    ]
    table = formation_table(rows)
    assert set(table) == {"id/line", "swap/line"}
    assert table["id/line"]["median_ratio_to_bound"] == pytest.approx(2.0)
    assert table["swap/line"]["median_ratio_to_bound"] == pytest.approx(1.1)
    assert table["swap/line"]["per_agents"][4]["median_frames"] == 110


def test_the_phase_is_one_tick_unless_the_link_needs_more() -> None:
    assert phase_length(0.02, DT, 0.0) == pytest.approx(DT)
    assert phase_length(0.0, DT, 0.005) == pytest.approx(DT)  # heard by the next tick
    assert phase_length(0.02, DT, 0.02) == pytest.approx(2 * DT)
    assert phase_length(0.02, DT, 0.045) == pytest.approx(3 * DT)
    assert phase_length(0.1, DT, 0.0) == pytest.approx(0.1)  # a longer phase asked for stays
    # Half a tick of margin: a latency just under a tick leaves the transport's own delay no room.
    assert phase_length(0.02, DT, 0.019) == pytest.approx(2 * DT)
    s = load_scenario("formation")
    comms = replace(s.comms, latency_ms=20.0, jitter_ms=5.0)
    brain = Brains(np.arange(3), s.algorithm, s.formation, s.route, comms, DT, 1)
    assert brain.swap_timing.phase_s == pytest.approx(2 * DT)


def test_messages_older_than_a_phase_start_no_exchange() -> None:
    rng = np.random.default_rng(5)
    n = 8
    pos = rng.uniform(-30, 30, (n, 3)) * [1, 1, 0.2]
    view = ~np.eye(n, dtype=np.bool_)
    fast = _fly_rounds(pos, view, Shape.LINE, 200, SlotObjective.SUM_SQUARES, 1, 1)
    late = _fly_rounds(pos, view, Shape.LINE, 200, SlotObjective.SUM_SQUARES, 3, 1)
    assert not np.array_equal(fast[-1], np.arange(n))  # in time, the swarm exchanges
    for h in late:  # too late to answer: nobody claims a slot it could not keep (no flicker)
        np.testing.assert_array_equal(h, np.arange(n))


@pytest.mark.parametrize("start", [[0, 1, 1], [0, 0, 0], [2, 2, 0, 1, 1]])
def test_two_agents_on_one_slot_part_and_end_on_one_permutation(start: list[int]) -> None:
    # An agent that missed a departure and the rejoin after it keeps its old slot while the
    # others re-rank: the higher id moves to a free slot, and the slots end a permutation.
    n = len(start)
    rng = np.random.default_rng(11)
    pos = rng.uniform(-30, 30, (n, 3)) * [1, 1, 0.2]
    view = ~np.eye(n, dtype=np.bool_)
    history = _fly_rounds(pos, view, Shape.LINE, 300, SlotObjective.SUM_SQUARES, 1, 1, start)
    assert sorted(history[-1]) == list(range(n))
    assert all(np.array_equal(h, history[-1]) for h in history[-100:])


def test_a_receiver_sitting_out_answers_no_claim_in_that_round() -> None:
    # Initiators free, receivers sitting out their last round (the round their count falls to
    # zero in): the claims of round 0 go unanswered, so every initiator returns and no slot has
    # changed when the round ends; from round 1 on the exchanges run.
    n = 8
    rng = np.random.default_rng(5)
    pos = rng.uniform(-30, 30, (n, 3)) * [1, 1, 0.2]
    ids, view = np.arange(n), ~np.eye(n, dtype=np.bool_)
    receivers = ~initiators(ids, 0)
    state = replace(SwapState.empty(n, n), holdoff=receivers.astype(np.int64))
    history = _fly_rounds(
        pos, view, Shape.LINE, 39, SlotObjective.SUM_SQUARES, 1, 1, state=state, first_tick=0
    )
    np.testing.assert_array_equal(history[3], np.arange(n))  # the end of round 0
    assert not np.array_equal(history[-1], np.arange(n))  # then they exchange
    assert sorted(history[-1]) == list(range(n))
