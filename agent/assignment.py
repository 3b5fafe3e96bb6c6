"""Slot assignment: which agent flies to which slot of the formation (docs/algorithm.md,
"Slot assignment").

`id` (the paper's reading of Eqs 4-13): slot i is the agent's rank among the member ids. `swap`:
the agents start from that ranking (one permutation every member computes alike from the member
set) and improve it by pairwise exchanges that each strictly decrease the objective, decided from
each agent's own tables only, with no central assigner and no extra message:

- A peer's slot is read off what it broadcasts anyway (`peer_slots`): its position plus its
  formation error is its ideal position; turned into its own structure's frame (its centre and
  heading) that is one of the shape's slot offsets.
- Exchanges happen in rounds of four phases on the shared clock (`SwapTiming`). A hash of
  (id, round) makes every agent an initiator or a receiver for the round, alike in every view.
  Phase 0: an initiator whose exchange with a heard receiver lowers the objective (in its own
  view, by more than a margin: the hysteresis) claims that receiver's slot. Phase 1: a receiver
  whose slot an initiator claims takes the initiator's former slot (the lowest initiator id
  wins). Phase 2: an initiator whose receiver did not take its former slot returns to it.
  Phase 3: a receiver whose initiator returned goes back too. Each exchange is pairwise, so the
  assignment stays a permutation; each lowers the objective, so exchanges stop (no oscillation).
- Objectives (`SlotObjective`): `sum-squares`, the sum of squared distances to the slots (the
  minimum of which gives straight paths that do not cross), and `bottleneck`, the largest
  distance first, the sum of squares breaking ties (the sorted distances fall lexically).
- On a membership change after the structure exists (`reslot`): a departure closes the gap in
  slot order (each survivor keeps its rank among the survivors' slots), from the departed
  agents' last slots; a join, or a departure whose slot the row never heard, re-ranks by id. A
  shape or spacing change keeps every slot index; the exchanges then re-optimise.
- Two agents on one slot (one missed a departure and the rejoin after it, so it kept its old
  slot while the others re-ranked) are parted (`_resolve_clash`): after two rounds of hearing a
  lower id on its slot, the higher id takes the nearest slot nobody it hears holds.

The centralised optima and the time bound the benchmarks compare against are in
deploy.slot_bound. Batch-first: B rows, the peer tables (B, C).

It is about 560 lines: the rounds' phases share one state and are one protocol, read together.
This module imports numpy, the standard library, agent's pure modules and protocol's pure type
modules only.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agent.formation import nearest_slot, slot_offsets
from agent.order import unique_first
from agent.tables import PeerTable
from protocol.scenario import FormationConfig, LineAxis, Shape, SlotObjective
from protocol.types import Mode

__all__ = [
    "assign_tick",
    "members_changed",
    "SlotFrame",
    "SwapState",
    "SwapTiming",
    "exchange_gain",
    "initiators",
    "peer_slots",
    "stamped_since",
    "phase_length",
    "reslot",
    "swap_tick",
]

NONE, INITIATOR, RECEIVER = 0, 1, 2
_READ_ONCE_FROM = 256  # peer entries above which `peer_slots` reads each broadcast once
PHASES = 4
CLASH_ROUNDS = 2  # rounds a clash lasts before the higher id moves (`_resolve_clash`)


@dataclass(frozen=True)
class SwapTiming:
    """The exchange rounds: `phase_s` per phase (a round is four), the objective, the margins an
    exchange must beat (m for the bottleneck, m^2 for the sum of squares), and how many rounds
    to sit out after a membership change (the tables settle on the new slots first)."""

    phase_s: float = 0.02
    objective: SlotObjective = SlotObjective.SUM_SQUARES
    margin_m: float = 0.5
    margin_m2: float = 1.0
    holdoff_rounds: int = 2


def phase_length(slot_phase_s: float, dt_s: float, latency_s: float) -> float:
    """The phase the agents use (s): `slot_phase_s`, but at least the ticks a broadcast needs to
    arrive over a link of `latency_s` (the next tick, one more per tick of latency, counting
    half a tick of margin for the transport's own delay and the sender's step, so that a
    latency just under a whole tick does not leave the claim one tick late on a real bus), so
    that a claim made in one phase is heard in the next. Alike in every agent of one
    configuration."""
    ticks = 1 + int(np.floor(max(latency_s, 0.0) / dt_s + 0.5 + 1e-9))
    return max(slot_phase_s, ticks * dt_s)


def stamped_since(stamp_s: np.ndarray, phase_index: int | np.ndarray, phase_s: float) -> np.ndarray:
    """Whether messages stamped `stamp_s` were sent in phase `phase_index` or later: the one
    rule every decision of the rounds rests on. The tolerance absorbs the rounding of
    `phase_index * phase_s` against stamps that are whole ticks of simulated time."""
    return np.asarray(stamp_s) >= np.asarray(phase_index) * phase_s - 1e-9


@dataclass(frozen=True)
class SwapState:
    """Per row: the slot held before the current exchange (`prev`), the row's role in it, its
    partner's id and the phase index the exchange began in, the last phase index acted on, the
    rounds still to sit out, and the peers' slots as they were at the round's start (by sender
    id, (B, C))."""

    prev: np.ndarray
    role: np.ndarray
    partner: np.ndarray
    start_k: np.ndarray
    phase: np.ndarray
    holdoff: np.ndarray
    sat_round: np.ndarray
    clashes: np.ndarray
    snap_sender: np.ndarray
    snap_slot: np.ndarray

    @classmethod
    def empty(cls, rows: int, capacity: int) -> SwapState:
        return cls(
            prev=np.zeros(rows, dtype=np.int64),
            role=np.zeros(rows, dtype=np.int8),
            partner=np.full(rows, -1, dtype=np.int64),
            start_k=np.zeros(rows, dtype=np.int64),
            phase=np.full(rows, -1, dtype=np.int64),
            holdoff=np.zeros(rows, dtype=np.int64),
            sat_round=np.full(rows, -1, dtype=np.int64),
            clashes=np.zeros(rows, dtype=np.int64),
            snap_sender=np.full((rows, capacity), -1, dtype=np.int64),
            snap_slot=np.full((rows, capacity), -1, dtype=np.int64),
        )


def assign_tick(
    state: SwapState,
    slot: np.ndarray,
    now_s: float,
    timing: SwapTiming,
    ids: np.ndarray,
    pos_m: np.ndarray,
    centre_m: np.ndarray,
    heading_rad: np.ndarray,
    started: np.ndarray,
    offsets_m: np.ndarray,
    formation: FormationConfig,
    peers: PeerTable,
    formation_mode: np.ndarray,
) -> tuple[SwapState, np.ndarray]:
    """The agent's tick of `swap` assignment: (B,) rows with their structure's centre (B, 3) and
    heading (B,), `started` rows that have one, `offsets_m` (N, 3) every slot's offset in
    `formation`, the
    peer tables and (B,) whether each row was in formation mode last tick (an agent avoiding an
    obstacle starts no exchange, and none is started with it; it still answers one, so that the
    assignment stays a permutation). Cheap on the ticks between phases."""
    k = int(np.floor(now_s / timing.phase_s + 1e-9))
    if not (state.phase != k).any():
        return state, slot
    f = formation
    claims = peer_slots(peers, f.shape, offsets_m.shape[0], f.spacing_m, f.line_axis)
    world = SlotFrame(centre_m, heading_rad, offsets_m)
    return swap_tick(
        state,
        slot,
        now_s,
        timing,
        ids,
        pos_m,
        world,
        peers,
        claims,
        started & formation_mode,
        peers.entries.mode == Mode.FORMATION,
    )


@dataclass(frozen=True)
class SlotFrame:
    """Each row's structure (centre (B, 3), heading (B,)) and every slot's offset (N, 3): where
    a row places any slot, computed for the slots asked for only."""

    centre_m: np.ndarray
    heading_rad: np.ndarray
    offsets_m: np.ndarray

    def world(self, rows: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """(..., 3) slot `slots` of row `rows` (broadcast together) in the world frame."""
        c, s = np.cos(self.heading_rad)[rows], np.sin(self.heading_rad)[rows]
        o, centre = self.offsets_m[slots], self.centre_m[rows]
        ox, oy = o[..., 0], o[..., 1]
        out = np.empty(np.broadcast(rows, slots).shape + (3,))
        out[..., 0] = (c * ox - s * oy) + centre[..., 0]
        out[..., 1] = (s * ox + c * oy) + centre[..., 1]
        out[..., 2] = o[..., 2] + centre[..., 2]
        return out


def members_changed(
    state: SwapState,
    slot: np.ndarray,
    old_members: np.ndarray,
    new_members: np.ndarray,
    ids: np.ndarray,
    started: np.ndarray,
    timing: SwapTiming,
) -> tuple[SwapState, np.ndarray]:
    """A membership (or shape, spacing) change: re-slot (`reslot`) and sit out
    `holdoff_rounds` rounds. Where the slots keep their order, an exchange under way goes on in
    the new numbering (both partners map both slots alike); a re-ranking by id ends it."""
    args = (old_members, new_members, ids, state.snap_sender, state.snap_slot, started)
    new_slot, keep = reslot(slot, *args)
    new_prev, _ = reslot(state.prev, *args)
    return (
        replace(
            state,
            prev=np.where(keep, new_prev, new_slot),
            role=np.where(keep, state.role, NONE).astype(np.int8),
            holdoff=np.full(slot.shape[0], timing.holdoff_rounds, dtype=np.int64),
        ),
        new_slot,
    )


def initiators(ids: np.ndarray, round_index: int) -> np.ndarray:
    """(..) bool: whose turn it is to initiate in `round_index`, the same in every view."""
    x = (np.asarray(ids, dtype=np.uint64) + np.uint64(1)) * np.uint64(0x9E3779B97F4A7C15)
    x ^= np.uint64((round_index * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF)
    x ^= x >> np.uint64(29)
    x *= np.uint64(0x94D049BB133111EB)
    return ((x >> np.uint64(31)) & np.uint64(1)).astype(np.bool_)


def peer_slots(
    peers: PeerTable,
    shape: Shape,
    count: int,
    spacing_m: float,
    line_axis: LineAxis = LineAxis.LATERAL,
) -> np.ndarray:
    """(B, C) the slot (of `count`) each peer flies to, read off its broadcast; -1 where it has
    no structure or its ideal position is farther than D/2 from every slot (slots are at least
    D apart, so at most one is that near). Entries of one broadcast (a sender's sequence
    number) hold the same values in every row that heard it: each is read once."""
    e = peers.entries
    ok = peers.valid & e.structure_ok
    out = np.full(ok.shape, -1, dtype=np.int64)
    if not ok.any() or count < 1:
        return out
    at = np.flatnonzero(ok)
    inverse: np.ndarray | None = None
    if at.shape[0] > _READ_ONCE_FROM:
        sender, seq = e.sender.reshape(-1)[at], e.seq.reshape(-1)[at]
        key = sender * (int(seq.max()) + 1) + seq
        first, inverse = unique_first(key)
        at = at[first]
    pos, err, centre = (x.reshape(-1, 3)[at] for x in (e.pos_m, e.error_m, e.centre_m))
    rel = pos + err - centre
    h = e.heading_rad.reshape(-1)[at]
    c, s = np.cos(h), np.sin(h)
    local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], -1)
    idx = nearest_slot(shape, local, count, spacing_m, line_axis)
    near = slot_offsets(shape, idx, np.full(idx.shape, count), spacing_m, line_axis)
    hit = ((local - near) ** 2).sum(-1) <= (0.5 * spacing_m) ** 2
    slots = np.where(hit, idx, -1)
    out[ok] = slots if inverse is None else slots[inverse.reshape(-1)]
    return out


def exchange_gain(
    objective: SlotObjective,
    own_m: np.ndarray,
    own_slot_m: np.ndarray,
    peer_m: np.ndarray,
    peer_slot_m: np.ndarray,
    margin_m: float,
    margin_m2: float,
) -> np.ndarray:
    """(B, C) how much exchanging slots with each peer lowers the objective; <= 0: not worth it.

    Shapes: own (B, 3), peers (B, C, 3). Sum of squares: the fall of the pair's sum, less the
    margin. Bottleneck: the fall of the pair's larger distance (it must not rise), or, where it
    falls by less than the margin, the fall of the sum if that beats its margin (tie-break)."""
    d_own = np.linalg.norm(own_m - own_slot_m, axis=-1)[:, None]
    d_peer = np.linalg.norm(peer_m - peer_slot_m, axis=-1)
    x_own = np.linalg.norm(own_m[:, None, :] - peer_slot_m, axis=-1)
    x_peer = np.linalg.norm(peer_m - own_slot_m[:, None, :], axis=-1)
    sum_fall = d_own**2 + d_peer**2 - x_own**2 - x_peer**2
    if objective == SlotObjective.SUM_SQUARES:
        return sum_fall - margin_m2
    max_fall = np.maximum(d_own, d_peer) - np.maximum(x_own, x_peer)
    tie = (max_fall >= 0.0) & (max_fall <= margin_m) & (sum_fall > margin_m2)
    # A fall of the maximum ranks before any tie-break (the scale of a metre against a m^2).
    return np.where(max_fall > margin_m, 1e3 * max_fall, np.where(tie, 1e-3 * sum_fall, 0.0))


def _lookup(senders: np.ndarray, keys: np.ndarray, values: np.ndarray) -> np.ndarray:
    """(B, C): per row, values[b, k] at the first k where keys[b, k] == senders[b, c] (keys < 0
    are no entry); -1 if none. The keys, tagged by row and column, are sorted once, and so are
    the senders; one binary search of the sorted senders in the sorted keys finds each match:
    O(B (C + K) log) instead of the (B, C, K) comparison."""
    rows, width = keys.shape
    cols = senders.shape[1]
    out = np.full(senders.shape, -1, dtype=np.result_type(values.dtype, -1))
    valid = keys >= 0
    if not valid.any() or senders.size == 0:
        return out
    at = np.flatnonzero(valid)
    k = keys.reshape(-1)[at]
    lo, hi = int(k.min()), int(k.max())
    s = senders.reshape(-1)
    if rows * (hi - lo + 1) * max(width, cols) >= 2**62:  # the tags would overflow: rank first
        u, inv = np.unique(k, return_inverse=True)
        k, lo, hi = inv.reshape(-1).astype(np.int64), 0, u.shape[0] - 1
        s = np.searchsorted(u, s)
        s = np.where(
            (s < u.shape[0]) & (u[np.minimum(s, u.shape[0] - 1)] == senders.reshape(-1)), s, -1
        )
    else:
        s = np.where((s >= lo) & (s <= hi), s - lo, -1)
    span = hi - lo + 1
    # Entry (b, key, k) as one integer, sorted: equal keys of a row sort by column, first first.
    have = np.sort(((at // width) * span + (k - lo)) * width + at % width)
    ask = np.flatnonzero(s >= 0)
    want = np.sort(((ask // cols) * span + s[ask]) * cols + ask % cols)
    key = want // cols
    pos = np.minimum(np.searchsorted(have, key * width), have.shape[0] - 1)
    hit = have[pos] // width == key
    b, c = key[hit] // span, want[hit] % cols
    out[b, c] = values[b, have[pos[hit]] % width]
    return out


def swap_tick(
    state: SwapState,
    slot: np.ndarray,
    now_s: float,
    timing: SwapTiming,
    ids: np.ndarray,
    pos_m: np.ndarray,
    slots_world_m: SlotFrame,
    peers: PeerTable,
    claims: np.ndarray,
    may_initiate: np.ndarray,
    peer_may_swap: np.ndarray,
) -> tuple[SwapState, np.ndarray]:
    """One tick of the exchange rounds; returns the new state and the (B,) slots.

    `slots_world_m`: every slot in each row's own structure (`SlotFrame`); `claims` (B, C) the
    peers' slots (`peer_slots`); `may_initiate` (B,) rows that may start an exchange (structure
    up, not avoiding); `peer_may_swap` (B, C) peers that may take part (in formation mode). A
    row acts on its first tick in each phase; a tick late enough to skip a phase is safe: each
    decision rests on messages stamped after the phase that makes it final (`_settle`)."""
    k = int(np.floor(now_s / timing.phase_s + 1e-9))
    act = state.phase != k
    if not act.any():
        return state, slot
    rnd, phase = divmod(k, PHASES)
    state = replace(state, phase=np.where(act, k, state.phase))
    live = peers.valid & (claims >= 0)
    state, slot = _settle(state, slot, act, k, timing.phase_s, peers, live, claims)
    if phase == 0:
        state, slot = _resolve_clash(
            state, slot, act, k, timing.phase_s, ids, pos_m, slots_world_m, peers, live, claims
        )
        return _initiate(
            state,
            slot,
            act,
            rnd,
            timing,
            ids,
            pos_m,
            slots_world_m,
            peers,
            claims,
            live & peer_may_swap,
            may_initiate,
        )
    if phase == 1:
        fresh = stamped_since(peers.entries.stamp_s, k - 1, timing.phase_s)
        return _respond(state, slot, act, k, ids, peers.entries.sender, live & fresh, claims)
    return state, slot


def _settle(
    state: SwapState,
    slot: np.ndarray,
    act: np.ndarray,
    k: int,
    phase_s: float,
    peers: PeerTable,
    live: np.ndarray,
    claims: np.ndarray,
) -> tuple[SwapState, np.ndarray]:
    """Make pending exchanges final or undo them.

    An initiator decides on its first tick from the exchange's phase 2 on: it keeps the
    receiver's slot if a message the receiver stamped in phase 1 or later shows it on the
    initiator's former slot, else it returns. What it broadcasts from then on shows the decision.
    A receiver decides once it holds a message its initiator stamped in phase 2 or later: it
    keeps the initiator's slot if that message shows the initiator on the receiver's former
    slot, else it returns; until then it waits (and starts nothing)."""
    heard = live & (peers.entries.sender == state.partner[:, None])
    rows = np.arange(slot.shape[0])
    col = heard.argmax(axis=1)
    partner_slot = np.where(heard.any(axis=1), claims[rows, col], -2)
    stamp = np.where(heard.any(axis=1), peers.entries.stamp_s[rows, col], -np.inf)
    begun = state.start_k
    initiator = act & (state.role == INITIATOR) & (k >= begun + 2)
    followed = (partner_slot == state.prev) & stamped_since(stamp, begun + 1, phase_s)
    receiver = act & (state.role == RECEIVER) & stamped_since(stamp, begun + 2, phase_s)
    kept = np.where(initiator, followed, partner_slot == state.prev)
    done = initiator | receiver
    slot = np.where(done & ~kept, state.prev, slot)
    role = np.where(done, NONE, state.role)
    return replace(state, role=role, prev=np.where(done, slot, state.prev)), slot


def _resolve_clash(
    state: SwapState,
    slot: np.ndarray,
    act: np.ndarray,
    k: int,
    phase_s: float,
    ids: np.ndarray,
    pos_m: np.ndarray,
    slots_world_m: SlotFrame,
    peers: PeerTable,
    live: np.ndarray,
    claims: np.ndarray,
) -> tuple[SwapState, np.ndarray]:
    """Phase 0: two agents on one slot (an agent that missed a departure and the rejoin that
    followed keeps its old slot while the others re-rank) are parted: a row that hears a lower
    id on its own slot, at the start of `CLASH_ROUNDS` rounds running while it takes part in
    no exchange (an exchange holds a slot twice for a phase or two, never a whole round), takes
    the nearest slot that neither it nor any peer it hears holds. The lower id keeps the slot;
    two rows that take the same free slot part again the same way, so the slots end one
    permutation, and the exchanges then re-optimise it."""
    sender = peers.entries.sender
    recent = live & stamped_since(peers.entries.stamp_s, k - 1, phase_s)
    clash = (recent & (claims == slot[:, None]) & (sender < ids[:, None])).any(axis=1)
    idle = act & (state.role == NONE) & (state.holdoff == 0)
    clashes = np.where(act, np.where(idle & clash, state.clashes + 1, 0), state.clashes)
    move = clashes >= CLASH_ROUNDS
    if not move.any():
        return replace(state, clashes=clashes), slot
    rows = np.flatnonzero(move)
    n = slots_world_m.offsets_m.shape[0]
    held = np.zeros((rows.shape[0], n), dtype=np.bool_)
    r, c = np.nonzero(live[rows])
    held[r, claims[rows][r, c]] = True
    held[np.arange(rows.shape[0]), slot[rows]] = True
    dist = np.linalg.norm(
        slots_world_m.world(rows[:, None], np.arange(n)[None, :]) - pos_m[rows, None, :], axis=-1
    )
    dist = np.where(held, np.inf, dist)
    best = dist.argmin(axis=1)
    found = np.isfinite(dist[np.arange(rows.shape[0]), best])
    slot = slot.copy()
    slot[rows[found]] = best[found]
    clashes[rows[found]] = 0
    return replace(state, clashes=clashes), slot


def _initiate(
    state: SwapState,
    slot: np.ndarray,
    act: np.ndarray,
    rnd: int,
    timing: SwapTiming,
    ids: np.ndarray,
    pos_m: np.ndarray,
    slots_world_m: SlotFrame,
    peers: PeerTable,
    claims: np.ndarray,
    eligible: np.ndarray,
    may_initiate: np.ndarray,
) -> tuple[SwapState, np.ndarray]:
    """Phase 0: note the peers' slots; an initiator claims its best receiver's slot, among the
    receivers heard in the last phase (a link slower than a phase exchanges nothing)."""
    sender = peers.entries.sender
    waiting = act & (state.holdoff > 0)
    free = act & (state.role == NONE)
    s = replace(
        state,
        prev=np.where(free, slot, state.prev),
        holdoff=np.where(waiting, state.holdoff - 1, state.holdoff),
        sat_round=np.where(waiting, rnd, state.sat_round),
        snap_sender=np.where(act[:, None], np.where(peers.valid, sender, -1), state.snap_sender),
        snap_slot=np.where(act[:, None], claims, state.snap_slot),
    )
    go = free & ~waiting & may_initiate & initiators(ids, rnd)
    if not go.any():
        return s, slot
    # Only the rows that may start an exchange (`g`): every value is per row.
    g = np.flatnonzero(go)
    sender_g, claims_g = sender[g], claims[g]
    cand = eligible[g] & ~initiators(sender_g, rnd) & (claims_g != slot[g, None])
    # A receiver whose latest message is older than a phase would answer too late for this
    # round: claiming its slot would only be undone (the claimant's target flickering).
    cand &= stamped_since(peers.entries.stamp_s[g], rnd * PHASES - 1, timing.phase_s)
    own_slot = slots_world_m.world(g, slot[g])
    peer_slot = slots_world_m.world(g[:, None], np.maximum(claims_g, 0))
    gain = exchange_gain(
        timing.objective,
        pos_m[g],
        own_slot,
        peers.entries.pos_m[g],
        peer_slot,
        timing.margin_m,
        timing.margin_m2,
    )
    gain = np.where(cand, gain, 0.0)
    best_g = gain.argmax(axis=1)
    go = go.copy()
    go[g] = gain[np.arange(g.shape[0]), best_g] > 0.0
    rows = np.arange(slot.shape[0])
    best = np.zeros(slot.shape[0], dtype=best_g.dtype)
    best[g] = best_g
    slot = np.where(go, claims[rows, best], slot)
    s = replace(
        s,
        role=np.where(go, INITIATOR, s.role),
        partner=np.where(go, sender[rows, best], s.partner),
        start_k=np.where(go, rnd * PHASES, s.start_k),
    )
    return s, slot


def _respond(
    state: SwapState,
    slot: np.ndarray,
    act: np.ndarray,
    k: int,
    ids: np.ndarray,
    sender: np.ndarray,
    live: np.ndarray,
    claims: np.ndarray,
) -> tuple[SwapState, np.ndarray]:
    """Phase 1: a receiver whose slot an initiator claims (in a message of this round) takes
    that initiator's former slot, as the receiver heard it at the round's start (not in the
    rounds it sits out after a membership change)."""
    rnd = k // PHASES
    # Not while sitting out a membership change: the claim and the snapshot may be in the old
    # numbering. A row sits out as receiver exactly the rounds it sits out as initiator (the
    # count falls at phase 0, so the round it reaches zero in is still one sat out).
    idle = (state.role == NONE) & (state.holdoff == 0) & (state.sat_round != rnd)
    # Only the rows that may take a slot (`r`): every value is per row.
    r = np.flatnonzero(act & ~initiators(ids, rnd) & idle)
    if not r.shape[0]:
        return state, slot
    sender_r = sender[r]
    before = _lookup(sender_r, state.snap_sender[r], state.snap_slot[r])
    asks = live[r] & (claims[r] == slot[r, None]) & initiators(sender_r, rnd)
    asks &= (before >= 0) & (before != slot[r, None])
    take = np.zeros(slot.shape[0], dtype=np.bool_)
    take[r] = asks.any(axis=1)
    if not take.any():
        return state, slot
    first = np.where(asks, sender_r, np.iinfo(np.int64).max).argmin(axis=1)
    at = np.arange(r.shape[0])
    partner = np.zeros(slot.shape[0], dtype=sender.dtype)
    partner[r] = sender_r[at, first]
    taken = np.zeros(slot.shape[0], dtype=before.dtype)
    taken[r] = before[at, first]
    s = replace(
        state,
        prev=np.where(take, slot, state.prev),
        role=np.where(take, RECEIVER, state.role),
        partner=np.where(take, partner, state.partner),
        start_k=np.where(take, rnd * PHASES, state.start_k),
    )
    return s, np.where(take, taken, slot)


def reslot(
    slot: np.ndarray,
    old_members: np.ndarray,
    new_members: np.ndarray,
    ids: np.ndarray,
    known_sender: np.ndarray,
    known_slot: np.ndarray,
    started: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(B,) slots among `new_members` after a membership change, and (B,) whether each row kept
    its order (False: it re-ranked by id).

    A row whose structure has not `started` ranks by id (at the start every view fills in its own
    order). A departure only: each survivor keeps its rank among the survivors' slots, the
    departed agents' slots taken from what the row last heard of them (`known_sender`,
    `known_slot` (B, C)), or, if it missed one, the old slots no one it heard held, when there
    are exactly as many as departed agents. A row left without them, or any join, re-ranks by
    id."""
    by_id = np.searchsorted(new_members, ids)
    departed = np.setdiff1d(old_members, new_members)
    joined = np.setdiff1d(new_members, old_members)
    if joined.size or not departed.size:
        same = np.array_equal(old_members, new_members)
        keep = started & same
        return np.where(keep, slot, by_id), keep
    gone = np.isin(known_sender, departed) & (known_slot >= 0)
    rows = slot.shape[0]
    counted = np.array([np.unique(known_sender[b][gone[b]]).size for b in range(rows)])
    below = (gone & (known_slot < slot[:, None])).sum(axis=1)
    held = np.zeros((rows, old_members.size + 1), dtype=np.bool_)
    stays = (known_slot >= 0) & (known_slot < old_members.size) & ~gone & (known_sender >= 0)
    r, c = np.nonzero(stays)
    held[r, known_slot[r, c]] = True
    held[np.arange(rows), np.clip(slot, 0, old_members.size)] = True
    free = ~held[:, : old_members.size]
    guessed = (counted < departed.size) & (free.sum(axis=1) == departed.size)
    below = np.where(guessed, (free & (np.arange(old_members.size) < slot[:, None])).sum(1), below)
    keep = started & ((counted == departed.size) | guessed)
    return np.where(keep, slot - below, by_id), keep
