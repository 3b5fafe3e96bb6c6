"""Obstacle encounters and clearance: what a `Recording` says about the agents and the obstacles.

It reads a `world.recording.Recording` and an obstacle field (anything with `__len__` and
`signed_distance`, e.g. `world.obstacles.ObstacleField`); `world.metrics` states its numbers.
Numpy and the standard library only; no I/O.

An encounter with obstacle j (paper section 5.5) and its recovery are `world.rules`' (the rule the
world stops on with `run.stop_after_recovery`); this module gives that rule the per-frame
"near" flags of a recording: some alive agent has signed distance <= obstacle_radius_m to j's
surface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from world.recording import Recording
from world.rules import MERGE_GAP_FRAMES, recoveries

__all__ = [
    "MERGE_GAP_FRAMES",
    "ObstaclePass",
    "SignedDistanceField",
    "clearance_series",
    "obstacle_encounters",
    "obstacle_pass",
]

CHUNK_POINTS = 200_000  # points per signed-distance call: bounds memory at N = 1000


class SignedDistanceField(Protocol):
    """The part of `world.obstacles.ObstacleField` the metrics use."""

    def __len__(self) -> int: ...

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """(M, 3) points -> (M, n_obstacles) signed distances in metres, negative inside."""
        ...


@dataclass(frozen=True)
class ObstaclePass:
    clearance_m: np.ndarray  # (F,) min signed distance over alive agents and obstacles
    near: np.ndarray  # (F, n_obs) bool: some alive agent within the risk radius
    first_penetration: np.ndarray  # (N, n_obs) int: first frame with sd < 0, -1 if never
    penetration_depth_m: np.ndarray  # (N, n_obs) signed distance at that first frame


def obstacle_pass(
    rec: Recording, field: SignedDistanceField, obstacle_radius_m: float
) -> ObstaclePass:
    """Signed distances of every alive agent-frame to every obstacle, in chunks of frames."""
    F, N = rec.alive.shape
    n_obs = len(field)
    clearance = np.full(F, np.inf if n_obs == 0 else np.nan)
    near = np.zeros((F, n_obs), dtype=bool)
    first = np.full((N, n_obs), -1, dtype=np.int64)
    depth = np.full((N, n_obs), np.nan)
    if n_obs == 0:
        clearance[~rec.alive.any(axis=1)] = np.nan
        return ObstaclePass(clearance, near, first, depth)
    step = max(1, CHUNK_POINTS // max(N, 1))
    for k0 in range(0, F, step):
        k1 = min(F, k0 + step)
        alive = rec.alive[k0:k1].astype(bool)
        sd = field.signed_distance(rec.positions_m[k0:k1].reshape(-1, 3))
        sd = np.where(alive[:, :, None], sd.reshape(k1 - k0, N, n_obs), np.inf)
        per_frame = sd.min(axis=(1, 2))
        clearance[k0:k1] = np.where(alive.any(axis=1), per_frame, np.nan)
        near[k0:k1] = (sd <= obstacle_radius_m).any(axis=1)
        inside = sd < 0.0
        hit = inside.any(axis=0) & (first < 0)
        if hit.any():
            k_first = inside.argmax(axis=0)  # (N, n_obs) first True within the chunk
            first[hit] = k0 + k_first[hit]
            agent, obs = np.nonzero(hit)
            depth[hit] = sd[k_first[hit], agent, obs]
    return ObstaclePass(clearance, near, first, depth)


def clearance_series(rec: Recording, field: SignedDistanceField) -> np.ndarray:
    """(F,): min over alive agents and obstacles of the signed distance (m, negative inside).

    +inf on every frame when there are no obstacles; NaN on frames with no agent alive.
    """
    return obstacle_pass(rec, field, 0.0).clearance_m


def obstacle_encounters(
    rec: Recording,
    field: SignedDistanceField,
    obstacle_radius_m: float,
    *,
    merge_gap_frames: int = MERGE_GAP_FRAMES,
) -> list[tuple[int, int, int]]:
    """Encounters as (obstacle index, start frame, end frame), sorted by start.

    An encounter is a maximal run of frames in which at least one alive agent has signed distance
    <= obstacle_radius_m to the obstacle; `end` is the first frame after the run (equal to the
    number of recorded frames if the run lasts to the end). Runs with the same obstacle whose gap
    (next start - previous end) is below merge_gap_frames are merged.
    """
    near = obstacle_pass(rec, field, obstacle_radius_m).near
    found = recoveries(near, None, merge_gap_frames)
    return [(e.obstacle, e.start, e.end) for e in found if e.end is not None]  # every one ends
