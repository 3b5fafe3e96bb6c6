"""Row norms of 3-vectors, the arithmetic of `np.linalg.norm(x, axis=-1)` without its overhead.

`norm(x)` is sqrt(x0^2 + x1^2 + x2^2) summed in the same order as numpy's `linalg.norm`, so it
returns the same floats (tests/test_vec.py); it skips the argument checks and dispatch that cost
more than the arithmetic on the small arrays of one agent's tick.

This module imports numpy only.
"""

from __future__ import annotations

import numpy as np

__all__ = ["norm"]


def norm(x: np.ndarray) -> np.ndarray:
    """The Euclidean norm of `x` (..., K) along its last axis, float64."""
    return np.sqrt(np.add.reduce(x * x, axis=-1))
