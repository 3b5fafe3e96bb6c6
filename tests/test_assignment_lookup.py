"""agent.assignment._lookup (a receiver's view of each initiator's former slot) against the
(B, C, K) comparison it replaced: the same array, dtype and values, on random tables with
repeated keys (the first wins), missing keys, negative keys and senders (no entry), ids that
would overflow a row tag, and empty inputs."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.assignment import _lookup


def reference_lookup(senders: np.ndarray, keys: np.ndarray, values: np.ndarray) -> np.ndarray:
    """The lookup as it was: a comparison of every sender with every key of its row."""
    hit = keys[:, None, :] == senders[:, :, None]
    hit &= keys[:, None, :] >= 0
    found = hit.any(axis=-1)
    return np.where(found, np.take_along_axis(values, hit.argmax(axis=-1), axis=1), -1)


@st.composite
def tables(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = draw(st.integers(0, 5))
    width = draw(st.integers(1, 7))
    cols = draw(st.integers(0, 7))
    top = draw(st.sampled_from([3, 12, 2**40, 2**62]))
    ids = st.one_of(st.integers(-2, 4), st.integers(-1, top))
    seed = draw(st.integers(0, 2**32 - 1))
    pool = np.array(draw(st.lists(ids, min_size=1, max_size=8)), dtype=np.int64)
    rng = np.random.default_rng(seed)
    keys = rng.choice(pool, size=(rows, width))
    senders = rng.choice(pool, size=(rows, cols))
    values = rng.integers(-1, 20, size=(rows, width))
    return senders, keys, values


@settings(max_examples=400, deadline=None)
@given(tables())
def test_lookup_matches_the_comparison(t: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    senders, keys, values = t
    got, want = _lookup(senders, keys, values), reference_lookup(senders, keys, values)
    assert got.dtype == want.dtype and got.shape == want.shape
    np.testing.assert_array_equal(got, want)


def test_lookup_takes_the_first_of_repeated_keys_and_misses_absent_ones() -> None:
    keys = np.array([[5, 7, 5, -1], [-1, 2, 2, 9]])
    values = np.array([[10, 11, 12, 13], [20, 21, 22, 23]])
    senders = np.array([[5, 7, -1, 9], [2, 9, 5, -1]])
    np.testing.assert_array_equal(
        _lookup(senders, keys, values), [[10, 11, -1, -1], [21, 23, -1, -1]]
    )


def test_lookup_of_empty_inputs() -> None:
    none = np.zeros((0, 4), dtype=np.int64)
    assert _lookup(none, none, none).shape == (0, 4)
    keys = np.full((2, 3), -1)
    np.testing.assert_array_equal(_lookup(np.zeros((2, 0), np.int64), keys, keys), np.zeros((2, 0)))
    np.testing.assert_array_equal(_lookup(np.ones((2, 2), np.int64), keys, keys), -np.ones((2, 2)))
    # A missing table: no key at all for any sender.
    empty_keys = np.zeros((1, 0), dtype=np.int64)
    np.testing.assert_array_equal(_lookup(np.array([[3, 4]]), empty_keys, empty_keys), [[-1, -1]])
