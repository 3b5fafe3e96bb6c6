"""The range-limited obstacle sensor of the simulated vehicles.

This module owns what a vehicle may know of the obstacles: for each vehicle and each obstacle, the
obstacle's closest surface point, valid only where that point is within `range_m` (a whole obstacle
is one reading: its closest point, docs/algorithm.md, notes). Entries out
of range are masked and zero-filled, so nothing beyond the sensor's reach leaks to an agent.
A pure kernel: numpy and the standard library only, no I/O, no clocks; it must not import `agent`
or `deploy`.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from protocol.ground import Ground
from world.obstacles import ObstacleField

__all__ = ["horizontal_scan", "sense", "sense_ground"]


def sense(
    field: ObstacleField, pos_m: npt.ArrayLike, range_m: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Read the obstacle sensor of N vehicles at once.

    pos_m (N, 3) metres ENU; `range_m` >= 0 (may be +inf). Returns `(points_m, mask)`:
    points_m (N, n_obs, 3), the closest surface point of obstacle j seen from vehicle i, and
    mask (N, n_obs) bool, True where that point's signed distance is <= `range_m` (a vehicle inside
    an obstacle always sees it). Masked-out points are 0.0.
    """
    if math.isnan(range_m) or range_m < 0.0:
        raise ValueError(f"range_m must be >= 0, got {range_m!r}")
    points_m = field.closest_points(pos_m)
    mask = field.signed_distance(pos_m) <= range_m
    return np.where(mask[..., None], points_m, 0.0), mask


def sense_ground(
    ground: Ground, pos_m: npt.ArrayLike, range_m: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """The ground as one more reading, like an obstacle's: (points_m (N, 1, 3), mask (N, 1)).

    The point is the foot of the vehicle on the ground's tangent plane under it (on flat ground
    the point straight below), valid where the height above ground is <= `range_m` (a vehicle
    below the ground always sees it). Masked-out points are 0.0.
    """
    pos = np.asarray(pos_m, dtype=np.float64).reshape(-1, 3)
    grad = ground.gradient(pos)
    up = np.concatenate([-grad, np.ones((pos.shape[0], 1))], axis=1)
    norm2 = np.einsum("ni,ni->n", up, up)
    agl = pos[:, 2] - ground.height_m(pos)
    foot = pos - (agl / norm2)[:, None] * up
    mask = (agl / np.sqrt(norm2) <= range_m)[:, None]
    return np.where(mask[..., None], foot[:, None, :], 0.0), mask


def horizontal_scan(
    field: ObstacleField, pos_m: npt.ArrayLike, range_m: float, sectors: int = 72
) -> npt.NDArray[np.float64]:
    """A horizontal ranging scan from one vehicle: (sectors,) distances in metres to the first
    surface along each bearing (sector j points `j * 360 / sectors` degrees clockwise from north),
    `inf` where nothing is within `range_m`. Sphere tracing on the signed distance, so it is
    exact to 1 cm for the convex parts the sensor reads. What MAVLink's OBSTACLE_DISTANCE carries.
    """
    if not math.isfinite(range_m) or range_m <= 0.0:
        raise ValueError(f"range_m must be finite and > 0, got {range_m!r}")
    origin = np.asarray(pos_m, dtype=np.float64).reshape(3)
    bearing = np.radians(np.arange(sectors) * 360.0 / sectors)
    direction = np.stack([np.sin(bearing), np.cos(bearing), np.zeros(sectors)], axis=1)
    travelled = np.zeros(sectors)
    hit = np.zeros(sectors, dtype=np.bool_)
    if len(field) == 0:
        return np.full(sectors, np.inf)
    for _ in range(64):
        live = ~hit & (travelled <= range_m)
        if not live.any():
            break
        d = field.min_clearance(origin + direction[live] * travelled[live, None])
        idx = np.flatnonzero(live)
        hit[idx[d <= 0.01]] = True
        travelled[idx] += np.maximum(d, 0.0)
    return np.where(hit & (travelled <= range_m), travelled, np.inf)
