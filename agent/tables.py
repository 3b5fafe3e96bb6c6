"""The six information tables of the paper (section 2.2), batch-first: B agents, one row each.

Synchronised tables are filled only from received broadcasts: `PeerTable` holds, per row, up to
`capacity` peers keyed by sender id; one entry carries what the sender last said of itself
(position -> the table of positions of all agents, formation error -> the table of formation
errors of all agents, plus velocity, mode and its virtual-structure estimate). Every entry keeps
the sender's sequence number and the time it was received; a newer sequence number wins, entries
older than `stale_after_s` expire, a departed sender is dropped. `ObstacleTable` is the table of
obstacle positions: per obstacle id, the known surface point closest to the owner, from its own
sensor or its peers' broadcasts, expiring likewise.

The three private tables (neighbours, collision-risk agents, collision-risk obstacles) are masks
over those tables, derived each tick from the owner's position by `classify` (Algorithm 1, lines
2-4). A process agent has B = 1; the in-process runner has B = N. There is one implementation.

This module imports numpy, the standard library, agent.order and protocol's pure type modules
only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import numpy as np

from agent.order import stable_order
from protocol.vec import norm

__all__ = ["ObstacleTable", "PeerState", "PeerTable", "PrivateTables", "classify", "compact"]


@dataclass(frozen=True)
class PeerState:
    """M broadcasts (one per row): what a sender says of itself. Shapes (M,), (M, 3).

    `structure_ok` is False while the sender has no virtual-structure estimate yet; its
    `error_m`, `centre_m` and `heading_rad` are then meaningless and not used. `formed` says the
    sender has seen its formation complete once (section 3.2: the real target replaces the
    virtual one); it spreads to every agent that hears it.
    """

    sender: np.ndarray
    seq: np.ndarray
    stamp_s: np.ndarray  # the sender's clock when it broadcast (for the age of its estimates)
    pos_m: np.ndarray
    vel_m_s: np.ndarray
    error_m: np.ndarray
    centre_m: np.ndarray
    heading_rad: np.ndarray
    mode: np.ndarray
    structure_ok: np.ndarray
    formed: np.ndarray

    def __len__(self) -> int:
        return int(self.sender.shape[0])

    @classmethod
    def none(cls) -> PeerState:
        """No broadcasts at all (M = 0)."""
        return cls(**_empty_like_state((0,)))

    def take(self, index: np.ndarray) -> PeerState:
        """The broadcasts at `index` (an int array or a boolean mask)."""
        return PeerState(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


_STATE_FIELDS = tuple(f.name for f in fields(PeerState))


def _empty_like_state(shape: tuple[int, ...]) -> dict[str, np.ndarray]:
    return {
        "sender": np.full(shape, -1, dtype=np.int64),
        "seq": np.full(shape, -1, dtype=np.int64),
        "stamp_s": np.zeros(shape),
        "pos_m": np.zeros(shape + (3,)),
        "vel_m_s": np.zeros(shape + (3,)),
        "error_m": np.zeros(shape + (3,)),
        "centre_m": np.zeros(shape + (3,)),
        "heading_rad": np.zeros(shape),
        "mode": np.zeros(shape, dtype=np.int8),
        "structure_ok": np.zeros(shape, dtype=np.bool_),
        "formed": np.zeros(shape, dtype=np.bool_),
    }


@dataclass(frozen=True)
class PeerTable:
    """Synchronised peer tables: (B, C) entries, `valid` marks the used ones."""

    entries: PeerState  # every array shaped (B, C) or (B, C, 3)
    valid: np.ndarray  # (B, C) bool
    received_s: np.ndarray  # (B, C) receive time, for age and expiry

    @classmethod
    def empty(cls, rows: int, capacity: int) -> PeerTable:
        return cls(
            entries=PeerState(**_empty_like_state((rows, capacity))),
            valid=np.zeros((rows, capacity), dtype=np.bool_),
            received_s=np.full((rows, capacity), -np.inf),
        )

    @property
    def rows(self) -> int:
        return int(self.valid.shape[0])

    @property
    def capacity(self) -> int:
        return int(self.valid.shape[1])

    def age_s(self, now_s: float) -> np.ndarray:
        """(B, C) seconds since each entry was received (inf where empty)."""
        return np.where(self.valid, now_s - self.received_s, np.inf)

    def merge(
        self,
        rows: np.ndarray,
        msgs: PeerState,
        now_s: float,
        stale_after_s: float,
        index: np.ndarray | None = None,
        *,
        in_place: bool = False,
    ) -> PeerTable:
        """Add broadcasts `msgs` received by `rows` (M,) at `now_s`; expire old entries.

        With `index` (M,), message m is `msgs[index[m]]`: one broadcast delivered to many rows
        is then not copied once per receiver.

        Per (row, sender) the highest sequence number wins (an equal one refreshes the entry).
        When a row holds more senders than its capacity, the most recently received are kept.
        Known senders are updated in place and new ones take free columns.

        `in_place`: write into this table's own arrays and return a table that shares them,
        instead of copying every array first (the same values either way). For an owner that
        keeps no other reference to this table (`agent.brain.Brains`): at 1,000 rows the copies
        were a third of the merge.
        """
        rows = np.asarray(rows, dtype=np.int64)
        b, c = self.valid.shape
        valid = self.valid & (now_s - self.received_s <= stale_after_s)
        in_place = in_place and all(a.flags.c_contiguous for a in self._arrays())
        if rows.shape[0] == 0:
            if in_place:
                self.valid[...] = valid
                return self
            return replace(self, valid=valid)
        pick = np.arange(len(msgs)) if index is None else np.asarray(index, dtype=np.int64)
        sender, seq = msgs.sender[pick], msgs.seq[pick]
        span = int(max(self.entries.sender.max(initial=0), sender.max(initial=0))) + 1
        key = rows * span + sender
        if (key[1:] > key[:-1]).all():
            inc = np.arange(key.shape[0])  # already one per (row, sender), sorted by row
        else:
            order = np.lexsort((-seq, key))
            first = np.ones(order.shape, dtype=np.bool_)
            first[1:] = key[order][1:] != key[order][:-1]
            inc = order[first]  # one message per (row, sender), the newest; sorted by row
        found, at = _find_entries(valid, self.entries.sender, key[inc], span)
        # Known senders: write where the message is at least as new (`at`: flat entry index).
        upd = inc[found]
        newer = seq[upd] >= self.entries.seq.reshape(-1)[at]
        upd, flat = upd[newer], at[newer]
        # New senders: the q-th new message of a row takes that row's q-th free column. A row
        # without room first evicts its least recently received entries not refreshed now;
        # messages that still do not fit are dropped (capacity keeps the most recently heard).
        new = inc[~found]
        if new.shape[0]:
            ur, uc = np.divmod(flat, c)
            nr = rows[new]
            q = np.arange(new.shape[0]) - np.searchsorted(nr, np.arange(b))[nr]
            need = np.bincount(nr, minlength=b) - (c - valid.sum(axis=1))
            if (need > 0).any():
                refreshed = np.zeros((b, c), dtype=np.bool_)
                refreshed[ur, uc] = True
                vr, vc = np.nonzero(valid & ~refreshed & (need > 0)[:, None])
                o = np.lexsort((self.received_s[vr, vc], vr))
                vr, vc = vr[o], vc[o]
                rank = np.arange(vr.shape[0]) - np.searchsorted(vr, np.arange(b))[vr]
                out = rank < need[vr]
                valid[vr[out], vc[out]] = False
            # The free columns of the rows that take new senders (`nr` is sorted).
            takers = nr[np.append(True, nr[1:] != nr[:-1])]
            fr, fc = np.nonzero(~valid[takers])
            fr = takers[fr]
            fstart = np.searchsorted(fr, np.arange(b))
            fits = q < np.bincount(fr, minlength=b)[nr]
            new, nr, q = new[fits], nr[fits], q[fits]
            ncol = fc[fstart[nr] + q]
            all_msg = pick[np.concatenate([upd, new])]
            flat = np.concatenate([flat, nr * c + ncol])
        else:  # every message from a known sender (steady flight)
            all_msg = pick[upd]
        # One flat index per entry written, into the flat array (a 3-vector as one 24-byte
        # item): numpy's assignment to a 1-D array at 1-D indices is several times cheaper than
        # `put` or a scatter of rows.
        entries = {}
        for name in _STATE_FIELDS:
            arr = getattr(self.entries, name)
            if not in_place:
                arr = arr.copy()
            # Values, not bytes: a message field of another dtype is converted first.
            src = np.asarray(getattr(msgs, name), dtype=arr.dtype)
            _items(arr, 2)[flat] = _items(src, 1).take(all_msg)
            entries[name] = arr
        valid.reshape(-1)[flat] = True
        received = self.received_s if in_place else self.received_s.copy()
        received.reshape(-1)[flat] = now_s
        if in_place:
            self.valid[...] = valid
            return self
        return PeerTable(entries=PeerState(**entries), valid=valid, received_s=received)

    def _arrays(self) -> list[np.ndarray]:
        return [*(getattr(self.entries, n) for n in _STATE_FIELDS), self.valid, self.received_s]

    def drop_senders(self, senders: np.ndarray) -> PeerTable:
        """Forget every entry from `senders` (departed agents), in every row."""
        gone = np.isin(self.entries.sender, np.asarray(senders, dtype=np.int64)) & self.valid
        return replace(self, valid=self.valid & ~gone)

    def count(self) -> np.ndarray:
        """(B,) number of known peers."""
        return self.valid.sum(axis=1)


def _items(a: np.ndarray, lead: int) -> np.ndarray:
    """A C-contiguous array as a 1-D array over its first `lead` axes, each item the bytes of
    what the other axes hold (a 3-vector: 24 bytes): a view when `a` is C-contiguous, so that
    writing an item writes that part of `a`."""
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    if a.ndim == lead:
        return a if lead == 1 else a.reshape(-1)
    return a.reshape(-1).view(np.dtype((np.void, a.itemsize * math.prod(a.shape[lead:]))))


def _find_entries(
    valid: np.ndarray, sender: np.ndarray, keys: np.ndarray, span: int
) -> tuple[np.ndarray, np.ndarray]:
    """(found (K,), flat entry index of each found key) of the keys row * span + sender among
    the valid entries of a (B, C) table."""
    flat = np.flatnonzero(valid)
    ekey = (flat // valid.shape[1]) * span + sender.reshape(-1)[flat]
    order = stable_order(ekey)  # sorted by row already: nearly sorted
    ekey = ekey[order]
    if ekey.shape[0] == 0:
        return np.zeros(keys.shape, dtype=np.bool_), np.zeros(0, dtype=np.int64)
    pos = np.minimum(np.searchsorted(ekey, keys), ekey.shape[0] - 1)
    found = ekey[pos] == keys
    return found, flat[order[pos[found]]]


@dataclass(frozen=True)
class ObstacleTable:
    """Table of obstacle positions: per row and obstacle id, the closest known surface point."""

    point_m: np.ndarray  # (B, O, 3)
    valid: np.ndarray  # (B, O) bool
    received_s: np.ndarray  # (B, O)

    @classmethod
    def empty(cls, rows: int, capacity: int) -> ObstacleTable:
        return cls(
            point_m=np.zeros((rows, capacity, 3)),
            valid=np.zeros((rows, capacity), dtype=np.bool_),
            received_s=np.full((rows, capacity), -np.inf),
        )

    @property
    def capacity(self) -> int:
        return int(self.valid.shape[1])

    def update(
        self,
        owner_pos_m: np.ndarray,
        rows: np.ndarray,
        points_m: np.ndarray,
        mask: np.ndarray,
        now_s: float,
        stale_after_s: float,
        index: np.ndarray | None = None,
    ) -> ObstacleTable:
        """Offer readings `points_m` (M, O, 3) with `mask` (M, O) to `rows` (M,).

        With `index` (M,), reading m is `points_m[index[m]]`, `mask[index[m]]`: one broadcast's
        readings delivered to many rows are then not copied once per receiver.

        Readings come from the owner's own sensor or from peers' broadcasts. Per (row, obstacle),
        among the fresh entry and the offered points the one closest to the owner wins (the
        first offered among equally close ones; an offer as close as the entry replaces it).
        """
        fresh = self.valid & (now_s - self.received_s <= stale_after_s)
        point = self.point_m.copy()
        received = np.where(fresh, self.received_s, -np.inf)
        best = np.where(fresh, norm(point - owner_pos_m[:, None, :]), np.inf)
        width = min(self.capacity, points_m.shape[1])
        rows = np.asarray(rows, dtype=np.int64)
        m, o, src = _offers(mask[:, :width], rows.shape[0], index)  # (reading, obstacle), by m
        if m.shape[0]:
            r = rows[m]
            p = points_m[src, o]
            d = norm(p - owner_pos_m[r])
            # Per (row, obstacle): the closest offered point, the first offered among equals
            # (a stable sort by key keeps the offer order within a key).
            key = r * width + o
            if (key[1:] > key[:-1]).all():  # one offer per key (an agent's own sensor)
                pick = np.arange(key.shape[0])
            else:
                order = stable_order(key)
                key, d_sorted = key[order], d[order]
                change = key[1:] != key[:-1]
                least = np.minimum.reduceat(d_sorted, np.flatnonzero(np.append(True, change)))
                seg = np.cumsum(np.append(False, change))
                hit = np.flatnonzero(d_sorted == least[seg])
                pick = order[hit[np.append(True, seg[hit][1:] != seg[hit][:-1])]]
            r, o, d = r[pick], o[pick], d[pick]
            better = d <= best[r, o]
            r, o, pick = r[better], o[better], pick[better]
            point[r, o], best[r, o], received[r, o] = p[pick], d[better], now_s
        return ObstacleTable(point_m=point, valid=np.isfinite(best), received_s=received)


def _offers(
    mask: np.ndarray, messages: int, index: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(message m, obstacle o, row of `mask` read) of every offered reading, by message then
    obstacle: `np.nonzero` of the per-message mask, built from the mask's own rows when the
    messages index them."""
    if index is None:
        m, o = np.nonzero(mask)
        return m, o, m
    index = np.asarray(index, dtype=np.int64)
    sm, so = np.nonzero(mask)  # each broadcast's offered obstacles, by broadcast
    count = np.bincount(sm, minlength=mask.shape[0])
    start = np.cumsum(count) - count
    per = count[index]  # offers per message
    total = int(per.sum())
    m = np.repeat(np.arange(messages), per)
    within = np.arange(total) - np.repeat(np.cumsum(per) - per, per)
    at = np.repeat(start[index], per) + within
    return m, so[at], sm[at]


@dataclass(frozen=True)
class PrivateTables:
    """The three private tables as masks over the synchronised ones (Algorithm 1, lines 2-4)."""

    neighbours: np.ndarray  # (B, C): peers inside the neighbour boundary
    risk_agents: np.ndarray  # (B, C): peers inside the exclusion boundary
    risk_obstacles: np.ndarray  # (B, O): obstacle points inside the obstacle boundary


def classify(
    pos_m: np.ndarray,
    peers: PeerTable,
    obstacles: ObstacleTable,
    neighbour_radius_m: float,
    exclusion_radius_m: float,
    obstacle_radius_m: float,
) -> PrivateTables:
    """Sort peers and obstacles into the private tables by distance from the owner (B, 3).

    An obstacle inside the exclusion boundary is inside the obstacle boundary too (the exclusion
    boundary is the smaller one), so the collision-risk obstacles are those of the obstacle
    boundary (docs/algorithm.md, note 11).
    """
    dp = peers.entries.pos_m - pos_m[:, None, :]
    d2_peer = np.einsum("bki,bki->bk", dp, dp)
    do = obstacles.point_m - pos_m[:, None, :]
    d2_obs = np.einsum("bki,bki->bk", do, do)
    radius_obs = max(obstacle_radius_m, exclusion_radius_m)
    return PrivateTables(
        neighbours=peers.valid & (d2_peer <= neighbour_radius_m**2),
        risk_agents=peers.valid & (d2_peer <= exclusion_radius_m**2),
        risk_obstacles=obstacles.valid & (d2_obs <= radius_obs**2),
    )


def compact(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Columns of the True entries of `mask` (B, C), packed left: (index (B, K), valid (B, K)).

    K is the largest count in any row; padding points at column 0 and is not valid. Gathering
    with `index` hands the kernel only a private table's members instead of every peer.
    """
    r, c = np.nonzero(mask)
    count = np.bincount(r, minlength=mask.shape[0])
    k = int(count.max(initial=0))
    rank = np.arange(r.shape[0]) - np.searchsorted(r, np.arange(mask.shape[0]))[r]
    index = np.zeros((mask.shape[0], k), dtype=np.int64)
    valid = np.zeros((mask.shape[0], k), dtype=np.bool_)
    index[r, rank] = c
    valid[r, rank] = True
    return index, valid
