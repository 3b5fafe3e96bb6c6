"""agent.tables: sequence numbers, expiry, capacity, row independence, closest obstacle point,
and the three private tables by radius."""

from __future__ import annotations

import numpy as np
import pytest

from agent.tables import ObstacleTable, PeerState, PeerTable, classify
from protocol.vec import norm

STALE_S = 1.0


def msgs(
    sender: list[int], seq: list[int], pos_m: list[tuple[float, float, float]] | None = None
) -> PeerState:
    m = len(sender)
    pos = np.zeros((m, 3)) if pos_m is None else np.array(pos_m, dtype=np.float64)
    return PeerState(
        sender=np.array(sender, dtype=np.int64),
        seq=np.array(seq, dtype=np.int64),
        stamp_s=np.zeros(m),
        pos_m=pos,
        vel_m_s=pos * 0.5,
        error_m=pos * 0.25,
        centre_m=pos + 1.0,
        heading_rad=np.array(seq, dtype=np.float64) * 0.1,
        mode=np.zeros(m, dtype=np.int8),
        structure_ok=np.ones(m, dtype=np.bool_),
        formed=np.zeros(m, dtype=np.bool_),
    )


def rows(*r: int) -> np.ndarray:
    return np.array(r, dtype=np.int64)


def held(table: PeerTable, r: int) -> dict[int, int]:
    """sender -> seq of row r's valid entries."""
    v = table.valid[r]
    return dict(
        zip(table.entries.sender[r, v].tolist(), table.entries.seq[r, v].tolist(), strict=True)
    )


def entry(table: PeerTable, r: int, sender: int) -> int:
    (col,) = np.flatnonzero(table.valid[r] & (table.entries.sender[r] == sender))
    return int(col)


# --------------------------------------------------------------------------- PeerTable


def test_empty_table() -> None:
    t = PeerTable.empty(3, 4)
    assert (t.rows, t.capacity) == (3, 4)
    np.testing.assert_array_equal(t.count(), [0, 0, 0])
    np.testing.assert_array_equal(t.age_s(5.0), np.full((3, 4), np.inf))


def test_merge_stores_every_field() -> None:
    t = PeerTable.empty(1, 4).merge(rows(0), msgs([7], [3], [(1.0, 2.0, 3.0)]), 2.0, STALE_S)
    c = entry(t, 0, 7)
    e = t.entries
    assert (e.seq[0, c], t.received_s[0, c]) == (3, 2.0)
    np.testing.assert_array_equal(e.pos_m[0, c], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(e.vel_m_s[0, c], [0.5, 1.0, 1.5])
    np.testing.assert_array_equal(e.centre_m[0, c], [2.0, 3.0, 4.0])
    assert e.heading_rad[0, c] == 0.30000000000000004
    assert e.structure_ok[0, c]


def test_newer_seq_wins() -> None:
    t = PeerTable.empty(1, 4).merge(rows(0), msgs([1], [5], [(1.0, 0.0, 0.0)]), 0.0, STALE_S)
    t = t.merge(rows(0), msgs([1], [6], [(2.0, 0.0, 0.0)]), 0.1, STALE_S)
    assert held(t, 0) == {1: 6}
    np.testing.assert_array_equal(t.entries.pos_m[0, entry(t, 0, 1)], [2.0, 0.0, 0.0])
    assert t.received_s[0, entry(t, 0, 1)] == 0.1


def test_older_seq_is_ignored() -> None:
    t = PeerTable.empty(1, 4).merge(rows(0), msgs([1], [5], [(1.0, 0.0, 0.0)]), 0.0, STALE_S)
    t = t.merge(rows(0), msgs([1], [3], [(9.0, 0.0, 0.0)]), 0.5, STALE_S)
    assert held(t, 0) == {1: 5}
    c = entry(t, 0, 1)
    np.testing.assert_array_equal(t.entries.pos_m[0, c], [1.0, 0.0, 0.0])
    assert t.received_s[0, c] == 0.0  # the older copy does not refresh the age


def test_newest_of_several_in_one_merge_wins() -> None:
    m = msgs([1, 1, 1], [4, 9, 2], [(4.0, 0, 0), (9.0, 0, 0), (2.0, 0, 0)])
    t = PeerTable.empty(1, 4).merge(rows(0, 0, 0), m, 0.0, STALE_S)
    assert held(t, 0) == {1: 9}
    np.testing.assert_array_equal(t.entries.pos_m[0, entry(t, 0, 1)], [9.0, 0.0, 0.0])


def test_entries_expire_after_stale_after_s() -> None:
    t = PeerTable.empty(1, 4).merge(rows(0), msgs([1], [1]), 0.0, STALE_S)
    t = t.merge(rows(0), msgs([2], [1]), 0.5, STALE_S)
    kept = t.merge(rows(), msgs([], []), 1.0, STALE_S)  # age exactly stale_after_s: kept
    assert held(kept, 0) == {1: 1, 2: 1}
    np.testing.assert_array_equal(np.sort(kept.age_s(1.0)[0, kept.valid[0]]), [0.5, 1.0])
    later = kept.merge(rows(), msgs([], []), 1.25, STALE_S)
    assert held(later, 0) == {2: 1}


def test_refresh_keeps_entry_alive() -> None:
    t = PeerTable.empty(1, 2).merge(rows(0), msgs([1], [1]), 0.0, STALE_S)
    t = t.merge(rows(0), msgs([1], [2]), 0.9, STALE_S)
    t = t.merge(rows(), msgs([], []), 1.8, STALE_S)
    assert held(t, 0) == {1: 2}


def test_capacity_keeps_most_recently_received() -> None:
    t = PeerTable.empty(1, 2)
    for k, sender in enumerate([10, 11, 12]):
        t = t.merge(rows(0), msgs([sender], [1]), 0.1 * k, STALE_S)
    assert held(t, 0) == {11: 1, 12: 1}
    t = t.merge(rows(0), msgs([10], [2]), 0.3, STALE_S)
    assert held(t, 0) == {10: 2, 12: 1}


def test_rows_are_independent() -> None:
    t = PeerTable.empty(3, 4).merge(
        rows(0, 2, 2), msgs([5, 6, 5], [1, 1, 2], [(1.0, 0, 0), (2.0, 0, 0), (3.0, 0, 0)]), 0.0, 1
    )
    assert held(t, 0) == {5: 1}
    assert held(t, 1) == {}
    assert held(t, 2) == {5: 2, 6: 1}
    np.testing.assert_array_equal(t.entries.pos_m[0, entry(t, 0, 5)], [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(t.entries.pos_m[2, entry(t, 2, 5)], [3.0, 0.0, 0.0])
    np.testing.assert_array_equal(t.count(), [1, 0, 2])


def test_message_to_row_zero_never_reaches_row_one() -> None:
    t = PeerTable.empty(2, 4)
    for k in range(5):
        t = t.merge(rows(0), msgs([k], [k]), 0.1 * k, STALE_S)
    assert not t.valid[1].any()
    assert len(held(t, 0)) == 4


def test_drop_senders_removes_from_every_row() -> None:
    t = PeerTable.empty(2, 4).merge(rows(0, 0, 1, 1), msgs([1, 2, 1, 3], [1, 1, 1, 1]), 0.0, 1.0)
    t = t.drop_senders(np.array([1]))
    assert held(t, 0) == {2: 1}
    assert held(t, 1) == {3: 1}


def test_dropped_sender_can_return() -> None:
    t = PeerTable.empty(1, 4).merge(rows(0), msgs([1], [5]), 0.0, STALE_S).drop_senders([1])
    t = t.merge(rows(0), msgs([1], [1]), 0.1, STALE_S)
    assert held(t, 0) == {1: 1}


# --------------------------------------------------------------------------- ObstacleTable


def offer(
    table: ObstacleTable,
    owner: list[tuple[float, float, float]],
    r: list[int],
    points: list[list[tuple[float, float, float]]],
    mask: list[list[bool]],
    now_s: float,
) -> ObstacleTable:
    return table.update(
        np.array(owner, dtype=np.float64),
        np.array(r, dtype=np.int64),
        np.array(points, dtype=np.float64),
        np.array(mask, dtype=np.bool_),
        now_s,
        STALE_S,
    )


O0 = [(0.0, 0.0, 0.0)]


def test_obstacle_update_keeps_closest_point() -> None:
    t = offer(ObstacleTable.empty(1, 2), O0, [0], [[(5.0, 0, 0), (0, 0, 0)]], [[True, False]], 0.0)
    t = offer(t, O0, [0], [[(0.0, 3.0, 0), (0, 0, 0)]], [[True, False]], 0.1)
    np.testing.assert_array_equal(t.point_m[0, 0], [0.0, 3.0, 0.0])
    np.testing.assert_array_equal(t.valid, [[True, False]])
    t = offer(t, O0, [0], [[(0.0, 0.0, 4.0), (0, 0, 0)]], [[True, False]], 0.2)
    np.testing.assert_array_equal(t.point_m[0, 0], [0.0, 3.0, 0.0])
    assert t.received_s[0, 0] == 0.1


def test_obstacle_update_closest_of_several_offers_in_one_call() -> None:
    t = offer(
        ObstacleTable.empty(1, 1),
        O0,
        [0, 0, 0],
        [[(6.0, 0, 0)], [(0, 2.0, 0)], [(0, 0, 1.0)]],
        [[True], [True], [False]],
        0.0,
    )
    np.testing.assert_array_equal(t.point_m[0, 0], [0.0, 2.0, 0.0])


def test_obstacle_distance_is_measured_from_current_owner_position() -> None:
    t = offer(ObstacleTable.empty(1, 1), O0, [0], [[(3.0, 0, 0)]], [[True]], 0.0)
    # The owner moved to (10, 0, 0): the old point is 7 m away, the new one 4 m.
    t = offer(t, [(10.0, 0.0, 0.0)], [0], [[(14.0, 0, 0)]], [[True]], 0.1)
    np.testing.assert_array_equal(t.point_m[0, 0], [14.0, 0.0, 0.0])


def test_obstacle_entries_expire() -> None:
    t = offer(ObstacleTable.empty(1, 2), O0, [0], [[(1.0, 0, 0), (2, 0, 0)]], [[True, True]], 0.0)
    t = offer(t, O0, [0], [[(0, 0, 0), (0, 0, 2.0)]], [[False, True]], 0.5)
    kept = offer(t, O0, [0], [[(0, 0, 0), (0, 0, 0)]], [[False, False]], 1.0)
    np.testing.assert_array_equal(kept.valid, [[True, True]])
    later = offer(kept, O0, [0], [[(0, 0, 0), (0, 0, 0)]], [[False, False]], 1.25)
    np.testing.assert_array_equal(later.valid, [[False, True]])


def test_stale_entry_is_replaced_by_a_farther_fresh_reading() -> None:
    t = offer(ObstacleTable.empty(1, 1), O0, [0], [[(1.0, 0, 0)]], [[True]], 0.0)
    t = offer(t, O0, [0], [[(6.0, 0, 0)]], [[True]], 2.0)
    np.testing.assert_array_equal(t.point_m[0, 0], [6.0, 0.0, 0.0])
    assert t.received_s[0, 0] == 2.0


def test_obstacle_rows_are_independent() -> None:
    owners = [(0.0, 0.0, 0.0), (100.0, 0.0, 0.0)]
    t = offer(ObstacleTable.empty(2, 1), owners, [1], [[(101.0, 0, 0)]], [[True]], 0.0)
    np.testing.assert_array_equal(t.valid, [[False], [True]])


def _update_reference(
    t: ObstacleTable,
    owner: np.ndarray,
    r: np.ndarray,
    pts: np.ndarray,
    mask: np.ndarray,
    now: float,
) -> ObstacleTable:
    """ObstacleTable.update's rule one (row, obstacle) at a time: the closest offer (the first
    among equals) replaces the fresh entry when it is no farther."""
    point, received = t.point_m.copy(), t.received_s.copy()
    valid = t.valid & (now - t.received_s <= STALE_S)
    for b in range(t.valid.shape[0]):
        for o in range(min(t.capacity, pts.shape[1])):
            offers = [(float(norm(pts[m, o] - owner[b])), m) for m in range(r.shape[0])]
            offers = [(d, m) for d, m in offers if r[m] == b and mask[m, o]]
            if not offers:
                continue
            d, m = min(offers)  # the smallest distance, then the first offered
            if not valid[b, o] or d <= float(norm(point[b, o] - owner[b])):
                point[b, o], received[b, o], valid[b, o] = pts[m, o], now, True
    return ObstacleTable(point_m=point, valid=valid, received_s=np.where(valid, received, -np.inf))


@pytest.mark.parametrize("seed", range(8))
def test_obstacle_update_equals_one_offer_at_a_time(seed: int) -> None:
    rng = np.random.default_rng(seed)
    b, cap = int(rng.integers(1, 6)), int(rng.integers(1, 5))
    t = ObstacleTable.empty(b, cap)
    for step in range(4):
        now = 0.4 * step
        owner = rng.uniform(-5.0, 5.0, (b, 3))
        m, width = int(rng.integers(0, 12)), int(rng.integers(1, cap + 2))
        r = rng.integers(0, b, m)
        if step % 2:
            r = np.sort(r)
        # Few distinct points on a coarse grid: equal distances and repeated offers are common.
        # Message j carries broadcast `index[j]`'s readings (one broadcast, several receivers).
        k = int(rng.integers(1, 6))
        index = rng.integers(0, k, m)
        b_pts = rng.integers(-2, 3, (k, width, 3)).astype(np.float64)
        b_mask = rng.random((k, width)) < 0.6
        pts, mask = b_pts[index], b_mask[index]
        want = _update_reference(t, owner, r, pts, mask, now)
        by_index = t.update(owner, r, b_pts, b_mask, now, STALE_S, index)
        t = t.update(owner, r, pts, mask, now, STALE_S)
        for got in (t, by_index):
            np.testing.assert_array_equal(got.point_m, t.point_m)
            np.testing.assert_array_equal(got.received_s, t.received_s)
        np.testing.assert_array_equal(t.valid, want.valid)
        np.testing.assert_array_equal(t.point_m[t.valid], want.point_m[want.valid])
        np.testing.assert_array_equal(t.received_s[t.valid], want.received_s[want.valid])


# --------------------------------------------------------------------------- classify


def _peer_table(positions: list[tuple[float, float, float]]) -> PeerTable:
    n = len(positions)
    return PeerTable.empty(1, n + 1).merge(
        np.zeros(n, np.int64), msgs(list(range(1, n + 1)), [1] * n, positions), 0.0, STALE_S
    )


def _obstacle_table(points: list[tuple[float, float, float]]) -> ObstacleTable:
    n = len(points)
    return offer(ObstacleTable.empty(1, n), O0, [0], [points], [[True] * n], 0.0)


PEERS = [(3.0, 0.0, 0.0), (0.0, 3.5, 0.0), (0.0, 0.0, 20.0), (20.5, 0.0, 0.0)]


def _by_sender(table: PeerTable, mask: np.ndarray) -> list[int]:
    return sorted(table.entries.sender[0, mask[0]].tolist())


def test_classify_peers_boundary_inclusive() -> None:
    peers = _peer_table(PEERS)
    obs = _obstacle_table([(8.0, 0, 0)])
    p = classify(np.zeros((1, 3)), peers, obs, 20.0, 3.0, 8.0)
    assert _by_sender(peers, p.neighbours) == [1, 2, 3]
    assert _by_sender(peers, p.risk_agents) == [1]
    assert not (p.neighbours & ~peers.valid).any()


def test_classify_obstacles_by_obstacle_radius_inclusive() -> None:
    obs = _obstacle_table([(8.0, 0, 0), (0, 8.5, 0), (0, 0, -2.0)])
    p = classify(np.zeros((1, 3)), PeerTable.empty(1, 1), obs, 20.0, 3.0, 8.0)
    np.testing.assert_array_equal(p.risk_obstacles, [[True, False, True]])


def test_classify_obstacles_by_exclusion_radius_when_larger() -> None:
    obs = _obstacle_table([(9.0, 0, 0), (0, 10.0, 0), (0, 0, 10.5)])
    p = classify(np.zeros((1, 3)), PeerTable.empty(1, 1), obs, 20.0, 10.0, 8.0)
    np.testing.assert_array_equal(p.risk_obstacles, [[True, True, False]])


def test_classify_relative_to_owner_position() -> None:
    peers = _peer_table(PEERS)
    p = classify(np.array([[0.0, 0.0, 20.0]]), peers, _obstacle_table([(8.0, 0, 0)]), 20, 3, 8)
    assert _by_sender(peers, p.risk_agents) == [3]
    np.testing.assert_array_equal(p.risk_obstacles, [[False]])


def test_classify_ignores_invalid_entries() -> None:
    peers = _peer_table(PEERS).drop_senders([1])
    p = classify(np.zeros((1, 3)), peers, ObstacleTable.empty(1, 2), 20.0, 3.0, 8.0)
    assert _by_sender(peers, p.risk_agents) == []
    np.testing.assert_array_equal(p.risk_obstacles, [[False, False]])
