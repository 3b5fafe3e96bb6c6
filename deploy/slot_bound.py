"""The centralised optima of slot assignment and the formation time bound, for the benchmarks
and `skyflock paper formation` (agent.assignment is what the agents run; this is what they are
measured against): `min_sum_assignment` (least sum of squared distances), `bottleneck_assignment`
(least largest distance) and `rest_to_rest_s` (the least time at the vehicle limits).
scipy's assignment solver; never loaded by an agent process.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["bottleneck_assignment", "min_sum_assignment", "rest_to_rest_s"]


def min_sum_assignment(start_m: np.ndarray, slots_m: np.ndarray) -> np.ndarray:
    """(N,) slot of each agent minimising the sum of squared distances. (N, 3), (N, 3)."""
    cost = ((start_m[:, None, :] - slots_m[None, :, :]) ** 2).sum(-1)
    rows, cols = linear_sum_assignment(cost)
    out = np.empty(start_m.shape[0], dtype=np.int64)
    out[rows] = cols
    return out


def bottleneck_assignment(start_m: np.ndarray, slots_m: np.ndarray) -> tuple[np.ndarray, float]:
    """(N,) slot of each agent minimising the largest distance (ties: the least sum of squares),
    and that distance (m). A search over the sorted distances with a perfect matching as the
    test (scipy's assignment solver on the allowed pairs)."""
    dist = np.linalg.norm(start_m[:, None, :] - slots_m[None, :, :], axis=-1)
    levels = np.unique(dist)
    big = 1e9

    def feasible(limit: float) -> np.ndarray | None:
        cost = np.where(dist <= limit, dist**2, big)
        rows, cols = linear_sum_assignment(cost)
        if (cost[rows, cols] >= big).any():
            return None
        out = np.empty(dist.shape[0], dtype=np.int64)
        out[rows] = cols
        return out

    lo, hi = 0, levels.size - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if feasible(float(levels[mid])) is None:
            lo = mid + 1
        else:
            hi = mid
    best = feasible(float(levels[lo]))
    assert best is not None
    return best, float(levels[lo])


def rest_to_rest_s(
    distance_m: np.ndarray | float, v_max_m_s: float, a_max_m_s2: float, tolerance_m: float
) -> np.ndarray:
    """The least time to cover `distance_m` less `tolerance_m` from rest to rest at the speed and
    acceleration limits (accelerate, cruise, brake; a triangle profile if the distance is short)."""
    d = np.maximum(np.asarray(distance_m, dtype=np.float64) - tolerance_m, 0.0)
    short = d <= v_max_m_s**2 / a_max_m_s2
    return np.where(short, 2.0 * np.sqrt(d / a_max_m_s2), d / v_max_m_s + v_max_m_s / a_max_m_s2)
