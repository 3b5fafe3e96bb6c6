"""Row norms and dot products of 3-vectors, the arithmetic of `np.linalg.norm(x, axis=-1)` and
`(a * b).sum(-1)` without their overhead.

`norm(x)` is sqrt(x0^2 + x1^2 + x2^2) summed in the same order as numpy's `linalg.norm`
((x0^2 + x1^2) + x2^2, as its `add.reduce` over a last axis of length 3 sums), so it returns the
same floats (tests/test_vec.py); it skips the argument checks and dispatch that cost more than the
arithmetic on the small arrays of one agent's tick, and for 3-vectors the reduction over a short
last axis (several times slower than three elementwise products and two sums, from about 64
vectors on; below, the reduction's fewer calls are the cheaper). `dot(a, b)` is `(a * b).sum(-1)`
the same way.

This module imports numpy only.
"""

from __future__ import annotations

import numpy as np

__all__ = ["dot", "norm"]


_SPLIT_FROM = 192  # elements from which the three-term form is the cheaper (64 vectors)


def norm(x: np.ndarray) -> np.ndarray:
    """The Euclidean norm of `x` (..., K) along its last axis, float64."""
    if x.shape[-1] == 3 and x.size >= _SPLIT_FROM:
        a, b, c = x[..., 0], x[..., 1], x[..., 2]
        return np.sqrt(a * a + b * b + c * c)
    return np.sqrt(np.add.reduce(x * x, axis=-1))


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`(a * b).sum(-1)` of 3-vectors (..., 3) broadcast together: (a0 b0 + a1 b1) + a2 b2."""
    if max(a.size, b.size) < _SPLIT_FROM:
        return np.add.reduce(a * b, axis=-1)
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]
