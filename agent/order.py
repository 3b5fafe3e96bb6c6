"""Sorting integer keys: the stable order and the first occurrences numpy gives, cheaper.

`stable_order(key)` is the permutation `np.argsort(key, kind="stable")` returns, and
`unique_first(key)` the first indices and inverse of `np.unique(key, return_index=True,
return_inverse=True)`: the same arrays, bit for bit. Both sort `key * n + position` (unique
integers, so any sort gives the one stable order) with `np.sort`, whose vectorised int64 sort
is several times faster than numpy's stable argsort (a merge sort), and fall back to numpy's own
where the product could overflow. Pure numpy.
"""

from __future__ import annotations

import numpy as np

__all__ = ["stable_order", "unique_first"]

_LIMIT = 2**62


def stable_order(key: np.ndarray) -> np.ndarray:
    """(n,) int64: the indices that sort the 1-D integer `key` stably (equal keys keep their
    order), as `np.argsort(key, kind="stable")`."""
    key = np.asarray(key)
    n = key.shape[0]
    if n < 2:
        return np.arange(n, dtype=np.intp)
    lo, hi = int(key.min()), int(key.max())
    if (hi - lo + 1) * n >= _LIMIT:
        return np.argsort(key, kind="stable")
    tagged = (key.astype(np.int64) - lo) * n + np.arange(n, dtype=np.int64)
    return (np.sort(tagged) % n).astype(np.intp)


def unique_first(key: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(index of the first occurrence of each distinct value, in ascending order of the values;
    (n,) the position of each key's value among them), as `np.unique(key, return_index=True,
    return_inverse=True)[1:]` for a 1-D integer `key`."""
    key = np.asarray(key)
    order = stable_order(key)
    ranked = key[order]
    start = np.empty(ranked.shape, dtype=np.bool_)
    start[:1] = True
    np.not_equal(ranked[1:], ranked[:-1], out=start[1:])
    inverse = np.empty(order.shape, dtype=np.intp)
    inverse[order] = np.cumsum(start) - 1
    return order[start], inverse
