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

This module imports numpy, the standard library and protocol's pure type modules only.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

__all__ = ["ObstacleTable", "PeerState", "PeerTable", "PrivateTables", "classify"]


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

    def take(self, index: np.ndarray) -> PeerState:
        """The broadcasts at `index` (an int array or a boolean mask)."""
        return PeerState(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


def _empty_like_state(shape: tuple[int, ...]) -> dict[str, np.ndarray]:
    return {
        "sender": np.full(shape, -1, dtype=np.int64),
        "seq": np.full(shape, -1, dtype=np.int64),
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
        self, rows: np.ndarray, msgs: PeerState, now_s: float, stale_after_s: float
    ) -> PeerTable:
        """Add broadcasts `msgs` received by `rows` (M,) at `now_s`; expire old entries.

        Per (row, sender) the highest sequence number wins. When a row holds more senders than
        its capacity, the most recently received are kept.
        """
        b, c = self.valid.shape
        old_rows, old_cols = np.nonzero(self.valid)
        old = self.entries
        cand = {
            f.name: np.concatenate(
                [getattr(old, f.name)[old_rows, old_cols], getattr(msgs, f.name)]
            )
            for f in fields(PeerState)
        }
        cand_rows = np.concatenate([old_rows, np.asarray(rows, dtype=np.int64)])
        cand_recv = np.concatenate([self.received_s[old_rows, old_cols], np.full(len(msgs), now_s)])
        # Newest sequence first within each (row, sender); ties keep the later-received copy.
        order = np.lexsort((-cand_recv, -cand["seq"], cand["sender"], cand_rows))
        r, s = cand_rows[order], cand["sender"][order]
        first = np.ones(order.shape, dtype=np.bool_)
        first[1:] = (r[1:] != r[:-1]) | (s[1:] != s[:-1])
        keep = order[first]
        keep = keep[now_s - cand_recv[keep] <= stale_after_s]
        # Rank within row by receive time (newest first) and cut at capacity.
        order2 = np.lexsort((-cand_recv[keep], cand_rows[keep]))
        keep = keep[order2]
        kr = cand_rows[keep]
        starts = np.searchsorted(kr, np.arange(b))
        col = np.arange(kr.shape[0]) - starts[kr]
        fit = col < c
        keep, kr, col = keep[fit], kr[fit], col[fit]
        new = _empty_like_state((b, c))
        for name, arr in new.items():
            arr[kr, col] = cand[name][keep]
        valid = np.zeros((b, c), dtype=np.bool_)
        valid[kr, col] = True
        received = np.full((b, c), -np.inf)
        received[kr, col] = cand_recv[keep]
        return PeerTable(entries=PeerState(**new), valid=valid, received_s=received)

    def drop_senders(self, senders: np.ndarray) -> PeerTable:
        """Forget every entry from `senders` (departed agents), in every row."""
        gone = np.isin(self.entries.sender, np.asarray(senders, dtype=np.int64)) & self.valid
        return replace(self, valid=self.valid & ~gone)

    def count(self) -> np.ndarray:
        """(B,) number of known peers."""
        return self.valid.sum(axis=1)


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
    ) -> ObstacleTable:
        """Offer readings `points_m` (M, O, 3) with `mask` (M, O) to `rows` (M,).

        Readings come from the owner's own sensor or from peers' broadcasts. Per (row, obstacle),
        among the fresh entry and the offered points the one closest to the owner wins.
        """
        fresh = self.valid & (now_s - self.received_s <= stale_after_s)
        point = self.point_m.copy()
        received = np.where(fresh, self.received_s, -np.inf)
        best = np.where(fresh, np.linalg.norm(point - owner_pos_m[:, None, :], axis=-1), np.inf)
        rows = np.asarray(rows, dtype=np.int64)
        for o in range(min(self.capacity, points_m.shape[1])):
            m = mask[:, o]
            if not m.any():
                continue
            r, p = rows[m], points_m[m, o]
            d = np.linalg.norm(p - owner_pos_m[r], axis=-1)
            order = np.lexsort((d, r))
            r, p, d = r[order], p[order], d[order]
            first = np.ones(r.shape, dtype=np.bool_)
            first[1:] = r[1:] != r[:-1]
            r, p, d = r[first], p[first], d[first]
            better = d <= best[r, o]
            r, p, d = r[better], p[better], d[better]
            point[r, o], best[r, o], received[r, o] = p, d, now_s
        return ObstacleTable(point_m=point, valid=np.isfinite(best), received_s=received)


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
    boundary (paper-notes 11).
    """
    d_peer = np.linalg.norm(peers.entries.pos_m - pos_m[:, None, :], axis=-1)
    d_obs = np.linalg.norm(obstacles.point_m - pos_m[:, None, :], axis=-1)
    radius_obs = max(obstacle_radius_m, exclusion_radius_m)
    return PrivateTables(
        neighbours=peers.valid & (d_peer <= neighbour_radius_m),
        risk_agents=peers.valid & (d_peer <= exclusion_radius_m),
        risk_obstacles=obstacles.valid & (d_obs <= radius_obs),
    )
