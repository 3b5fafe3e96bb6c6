"""agent.tables.PeerTable.merge, in place or copying, against the merge it replaced (one
scatter per field into copies of every array): the same arrays, bit for bit, on random tables
and random broadcasts, with duplicates, old sequence numbers, expiry and eviction."""

from __future__ import annotations

from dataclasses import fields, replace

import numpy as np
import pytest

from agent.tables import PeerState, PeerTable

_STATE_FIELDS = tuple(f.name for f in fields(PeerState))
_XYZ = np.arange(3)


def reference_merge(
    self: PeerTable,
    rows: np.ndarray,
    msgs: PeerState,
    now_s: float,
    stale_after_s: float,
    index: np.ndarray | None = None,
) -> PeerTable:
    """The merge as it was before it could write in place (the reference).

    Add broadcasts `msgs` received by `rows` (M,) at `now_s`; expire old entries.

    With `index` (M,), message m is `msgs[index[m]]`: one broadcast delivered to many rows
    is then not copied once per receiver.

    Per (row, sender) the highest sequence number wins (an equal one refreshes the entry).
    When a row holds more senders than its capacity, the most recently received are kept.
    Known senders are updated in place and new ones take free columns.
    """
    rows = np.asarray(rows, dtype=np.int64)
    b, c = self.valid.shape
    valid = self.valid & (now_s - self.received_s <= stale_after_s)
    if rows.shape[0] == 0:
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
    er, ec = np.nonzero(valid)
    ekey = er * span + self.entries.sender[er, ec]
    eorder = np.argsort(ekey, kind="stable")
    ekey_sorted = ekey[eorder]
    pos = np.searchsorted(ekey_sorted, key[inc])
    if ekey_sorted.shape[0]:
        pos_c = np.minimum(pos, ekey_sorted.shape[0] - 1)
        found = (pos < ekey_sorted.shape[0]) & (ekey_sorted[pos_c] == key[inc])
    else:
        pos_c, found = pos, np.zeros(pos.shape, dtype=np.bool_)
    # Known senders: write where the message is at least as new.
    upd = inc[found]
    at = eorder[pos_c[found]]
    ur, uc = er[at], ec[at]
    newer = seq[upd] >= self.entries.seq[ur, uc]
    upd, ur, uc = upd[newer], ur[newer], uc[newer]
    # New senders: the q-th new message of a row takes that row's q-th free column. A row
    # without room first evicts its least recently received entries not refreshed now;
    # messages that still do not fit are dropped (capacity keeps the most recently heard).
    new = inc[~found]
    valid = valid.copy()
    if new.shape[0]:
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
        fr, fc = np.nonzero(~valid)
        fstart = np.searchsorted(fr, np.arange(b))
        fits = q < np.bincount(fr, minlength=b)[nr]
        new, nr, q = new[fits], nr[fits], q[fits]
        ncol = fc[fstart[nr] + q]
        all_msg = pick[np.concatenate([upd, new])]
        flat = np.concatenate([ur, nr]) * c + np.concatenate([uc, ncol])
    else:  # every message from a known sender (steady flight)
        all_msg = pick[upd]
        flat = ur * c + uc
    # One flat index per element written: numpy's 1-D put is several times cheaper than a
    # scatter of rows.
    flat3 = (flat[:, None] * 3 + _XYZ).reshape(-1)
    entries = {}
    for name in _STATE_FIELDS:
        arr = getattr(self.entries, name).copy()
        src = getattr(msgs, name).take(all_msg, axis=0)
        arr.put(flat3 if src.ndim == 2 else flat, src)
        entries[name] = arr
    valid.reshape(-1)[flat] = True
    received = self.received_s.copy()
    received.reshape(-1)[flat] = now_s
    return PeerTable(entries=PeerState(**entries), valid=valid, received_s=received)


def _broadcasts(rng: np.random.Generator, m: int, senders: int, seq_hi: int) -> PeerState:
    def vec() -> np.ndarray:
        return rng.normal(size=(m, 3))

    return PeerState(
        sender=rng.integers(0, senders, m),
        seq=rng.integers(0, seq_hi, m),
        stamp_s=rng.normal(size=m),
        pos_m=vec(),
        vel_m_s=vec(),
        error_m=vec(),
        centre_m=vec(),
        heading_rad=rng.normal(size=m),
        mode=rng.integers(0, 3, m).astype(np.int8),
        structure_ok=rng.random(m) < 0.5,
        formed=rng.random(m) < 0.5,
    )


def _arrays(t: PeerTable) -> dict[str, np.ndarray]:
    out = {f"entries.{n}": getattr(t.entries, n) for n in _STATE_FIELDS}
    return {**out, "valid": t.valid, "received_s": t.received_s}


def _copy(t: PeerTable) -> PeerTable:
    e = PeerState(**{n: getattr(t.entries, n).copy() for n in _STATE_FIELDS})
    return PeerTable(entries=e, valid=t.valid.copy(), received_s=t.received_s.copy())


def _assert_same(a: PeerTable, b: PeerTable) -> None:
    for (name, x), y in zip(_arrays(a).items(), _arrays(b).values(), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape, name
        np.testing.assert_array_equal(x, y, err_msg=name, strict=True)


@pytest.mark.parametrize("seed", range(40))
def test_merge_equals_the_reference_on_random_broadcasts(seed: int) -> None:
    rng = np.random.default_rng(seed)
    b, c, senders = int(rng.integers(1, 7)), int(rng.integers(1, 9)), int(rng.integers(1, 14))
    ref = PeerTable.empty(b, c)
    copying, in_place = _copy(ref), _copy(ref)
    for tick in range(12):
        now_s = 0.1 * tick
        m = int(rng.integers(0, 3 * b * c + 1))
        n_sent = int(rng.integers(1, 2 * senders + 1))
        msgs = _broadcasts(rng, n_sent, senders, 4 + tick)
        rows = np.sort(rng.integers(0, b, m))
        index = rng.integers(0, n_sent, m) if rng.random() < 0.5 else None
        if index is None:
            msgs = _broadcasts(rng, m, senders, 4 + tick)
        if rng.random() < 0.3:  # one broadcast per (row, sender), sorted: the runner's case
            keep = np.unique(
                rows * senders + msgs.sender[index if index is not None else np.arange(m)],
                return_index=True,
            )[1]
            rows = rows[keep]
            index = keep if index is None else index[keep]
        stale = float(rng.choice([0.15, 0.35, 10.0]))
        prev, snapshot = copying, _copy(copying)
        ref = reference_merge(ref, rows, msgs, now_s, stale, index)
        copying = copying.merge(rows, msgs, now_s, stale, index)
        _assert_same(prev, snapshot)  # a copying merge leaves its table as it was
        in_place = in_place.merge(rows, msgs, now_s, stale, index, in_place=True)
        _assert_same(copying, ref)
        _assert_same(in_place, ref)
        if rng.random() < 0.2:
            gone = rng.integers(0, senders, 2)
            ref, copying = ref.drop_senders(gone), copying.drop_senders(gone)
            in_place = in_place.drop_senders(gone)


def test_copying_merge_leaves_the_table_as_it_was() -> None:
    rng = np.random.default_rng(7)
    t = PeerTable.empty(3, 4).merge(np.array([0, 1, 2]), _broadcasts(rng, 3, 5, 3), 0.0, 1.0)
    kept = _copy(t)
    t.merge(np.array([0, 0, 2]), _broadcasts(rng, 3, 5, 9), 0.1, 1.0)
    _assert_same(t, kept)
