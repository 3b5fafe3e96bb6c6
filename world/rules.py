"""The run's rules, each written once: when the formation is complete, when the swarm has arrived,
when it has recovered after an obstacle, and how a run ended.

They read what every agent reported (its ideal position, its estimate of the structure's
centre, whether its route is done) beside the vehicles' true positions, so the world decides
them while it flies and `world.metrics` reads the same frames from a `Recording` afterwards.
Only agents with `alive` count. Numpy and the standard library only.

- Formation complete at frame k: some agent alive and every alive agent within
  `formation_tolerance_m` of its own ideal position (`formation_complete_frames`, for any number
  of frames at once; `formation_complete` for one).
- Arrived: `arrived`.
- Recovered (`Recovery`, frame by frame): an encounter with obstacle j is a maximal run of frames
  in which some alive agent is within `obstacle_radius_m` of j's surface; its end is the first
  frame after the run (the last agent has left). Runs with the same obstacle are one encounter
  when the next starts fewer than `MERGE_GAP_FRAMES` frames after the previous ended, or when
  the formation was not complete in between. An encounter has recovered at the first frame
  >= its end at which the formation is complete. The world's `run.stop_after_recovery` stops at
  the first frame at which some encounter recovers; a run's metrics report every encounter.
  (A run with the same obstacle starting within the merge gap after a recovery reopens that
  encounter: a recording that goes on can move an earlier recovery later; a run stopped at the
  recovery cannot.)
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "MERGE_GAP_FRAMES",
    "Encounter",
    "Outcome",
    "Recovery",
    "arrived",
    "formation_complete",
    "formation_complete_frames",
    "recoveries",
]

MERGE_GAP_FRAMES = 5
"""Encounters with one obstacle separated by fewer frames than this are one encounter."""


class Outcome(enum.StrEnum):
    """How a run ended.

    `arrived`: the arrival rule holds at the last frame (the run stopped on arrival, or it held
    when another rule or the time limit ended the run); `stopped`: `run.stop_on_formation` or
    `run.stop_after_recovery` ended it; `agents_lost`: every agent left; `timed_out`: the run
    reached `run.max_duration_s` without arriving.
    """

    ARRIVED = "arrived"
    TIMED_OUT = "timed_out"
    STOPPED = "stopped"
    AGENTS_LOST = "agents_lost"


def formation_complete_frames(
    pos_m: npt.ArrayLike, ideal_m: npt.ArrayLike, alive: npt.ArrayLike, tolerance_m: float
) -> np.ndarray:
    """Formation complete, per frame: positions and ideal positions (..., N, 3), `alive`
    (..., N) give a bool array (...): e.g. (F,) for a whole recording, () for one frame."""
    live = np.asarray(alive, dtype=np.bool_)
    err = np.linalg.norm(np.asarray(pos_m) - np.asarray(ideal_m), axis=-1)
    return ((err <= tolerance_m) | ~live).all(axis=-1) & live.any(axis=-1)


def formation_complete(
    pos_m: npt.ArrayLike, ideal_m: npt.ArrayLike, alive: npt.ArrayLike, tolerance_m: float
) -> bool:
    """Some agent alive and every alive agent within `tolerance_m` of its own ideal position."""
    return bool(formation_complete_frames(pos_m, ideal_m, alive, tolerance_m))


def arrived(
    pos_m: npt.ArrayLike,
    ideal_m: npt.ArrayLike,
    centre_m: npt.ArrayLike,
    route_done: npt.ArrayLike,
    alive: npt.ArrayLike,
    *,
    end_m: npt.ArrayLike,
    arrive_radius_m: float,
    tolerance_m: float,
) -> bool:
    """The swarm has arrived: every alive agent reports its route done, the mean of their centre
    estimates is within `arrive_radius_m` of the route's end, and the formation is complete."""
    live = np.asarray(alive, dtype=np.bool_)
    if not live.any() or not np.asarray(route_done, dtype=np.bool_)[live].all():
        return False
    centre = np.asarray(centre_m)[live].mean(axis=0)
    near = float(np.linalg.norm(centre - np.asarray(end_m, dtype=np.float64))) <= arrive_radius_m
    return near and formation_complete(pos_m, ideal_m, live, tolerance_m)


@dataclass
class Encounter:
    """One encounter with an obstacle (see the module docstring), as far as the frames go."""

    obstacle: int
    start: int  # the first frame some alive agent was within the obstacle boundary
    end: int | None = None  # the first frame after the run; None while an agent is within
    recovered: int | None = None  # the first complete frame >= end; None: not (yet)


class Recovery:
    """The recovery rule, fed one frame at a time: which obstacles some alive agent is within
    the obstacle boundary of, and whether the formation is complete."""

    def __init__(self, obstacles: int, merge_gap_frames: int = MERGE_GAP_FRAMES) -> None:
        self.merge_gap_frames = merge_gap_frames
        self.frame = -1  # the last frame fed
        self.encounters: list[Encounter] = []  # in the order they started
        self._near = np.zeros(obstacles, dtype=np.bool_)
        self._last: list[Encounter | None] = [None] * obstacles
        self._waiting: list[Encounter] = []  # ended, not recovered

    def update(self, near: npt.ArrayLike, complete: bool) -> bool:
        """Feed the next frame; True when some encounter recovers at it."""
        self.frame += 1
        k = self.frame
        now = np.asarray(near, dtype=np.bool_)
        for j in np.flatnonzero(now != self._near).tolist():
            last = self._last[j]
            if not now[j]:  # the last agent left: the encounter ends here
                assert last is not None
                last.end = k
                self._waiting.append(last)
                continue
            if last is not None and last.end is not None:
                soon = k - last.end < self.merge_gap_frames
                if soon or last.recovered is None:  # the same encounter again
                    if last in self._waiting:
                        self._waiting.remove(last)
                    last.end = last.recovered = None
                    continue
            self._last[j] = Encounter(j, k)
            self.encounters.append(self._last[j])  # type: ignore[arg-type]
        self._near = now
        if not (complete and self._waiting):
            return False
        for enc in self._waiting:
            enc.recovered = k
        self._waiting = []
        return True

    def result(self) -> list[Encounter]:
        """Every encounter so far, sorted by (start, obstacle); one still going ends after the
        last frame fed (`frame + 1`), unrecovered."""
        out = [
            Encounter(e.obstacle, e.start, self.frame + 1 if e.end is None else e.end, e.recovered)
            for e in self.encounters
        ]
        return sorted(out, key=lambda e: (e.start, e.obstacle))


def recoveries(
    near: npt.ArrayLike,
    complete: npt.ArrayLike | None = None,
    merge_gap_frames: int = MERGE_GAP_FRAMES,
) -> list[Encounter]:
    """`Recovery` over whole series: `near` (F, n_obstacles), `complete` (F,) bool. Without
    `complete`, runs are merged on the gap alone (and nothing recovers)."""
    near_ = np.asarray(near, dtype=np.bool_)
    rule = Recovery(near_.shape[1], merge_gap_frames)
    flags = np.asarray(complete, dtype=np.bool_) if complete is not None else None
    for k in range(near_.shape[0]):
        rule.update(near_[k], bool(flags[k]) if flags is not None else True)
    out = rule.result()
    if flags is None:
        for e in out:
            e.recovered = None
    return out
