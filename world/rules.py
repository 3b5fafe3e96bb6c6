"""The run's rules, each written once: when the formation is complete, when the swarm has arrived,
and how a run ended.

They read one frame of what every agent reported that tick (its ideal position, its estimate of
the structure's centre, whether its route is done) beside the vehicles' true positions, so the
world decides them while it flies and `world.metrics` reads the same frame from a `Recording`
afterwards. Only agents with `alive` count. Numpy only.
"""

from __future__ import annotations

import enum

import numpy as np
import numpy.typing as npt

__all__ = ["Outcome", "arrived", "formation_complete"]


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


def formation_complete(
    pos_m: npt.ArrayLike, ideal_m: npt.ArrayLike, alive: npt.ArrayLike, tolerance_m: float
) -> bool:
    """Some agent alive and every alive agent within `tolerance_m` of its own ideal position."""
    live = np.asarray(alive, dtype=np.bool_)
    if not live.any():
        return False
    err = np.linalg.norm(np.asarray(ideal_m)[live] - np.asarray(pos_m)[live], axis=-1)
    return bool(err.max() <= tolerance_m)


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
