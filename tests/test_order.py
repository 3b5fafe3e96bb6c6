"""agent.order against the numpy calls it stands for: `np.argsort(kind="stable")` and
`np.unique(return_index=True, return_inverse=True)`, the same arrays and dtypes on random
integer keys with many repeats, keys wide enough to overflow the tagged sort, and empty ones."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.order import stable_order, unique_first

keys = st.sampled_from([3, 50, 2**40, 2**62]).flatmap(
    lambda top: st.lists(st.integers(-top, top), max_size=40)
)


@settings(max_examples=300, deadline=None)
@given(keys, st.integers(1, 6))
def test_stable_order_is_numpys_stable_argsort(values: list[int], repeat: int) -> None:
    key = np.array(values * repeat, dtype=np.int64)
    got, want = stable_order(key), np.argsort(key, kind="stable")
    assert got.dtype == want.dtype
    np.testing.assert_array_equal(got, want)


@settings(max_examples=300, deadline=None)
@given(keys, st.integers(1, 6))
def test_unique_first_is_numpys_unique(values: list[int], repeat: int) -> None:
    key = np.array(values * repeat, dtype=np.int64)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    got_first, got_inverse = unique_first(key)
    assert (got_first.dtype, got_inverse.dtype) == (first.dtype, inverse.dtype)
    np.testing.assert_array_equal(got_first, first)
    np.testing.assert_array_equal(got_inverse, inverse.reshape(-1))
    assert got_inverse.shape == key.shape


def test_equal_keys_keep_their_order() -> None:
    key = np.array([2, 1, 2, 1, 0, 2])
    np.testing.assert_array_equal(stable_order(key), [4, 1, 3, 0, 2, 5])
    first, inverse = unique_first(key)
    np.testing.assert_array_equal(first, [4, 1, 0])
    np.testing.assert_array_equal(inverse, [2, 1, 2, 1, 0, 2])
