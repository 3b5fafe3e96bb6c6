"""Stuck agents: which agents made no progress towards their slot, for how long and where.

One rule, read from a `Recording` (numpy only). Agent i is *stalled* at frame k when, over the
window of the last `window_s` seconds (frames k - W .. k, W = round(window_s / dt)), it was alive
and farther than `far_m` from its own ideal position at every frame of the window, and

- no progress: its distance to that ideal position at k is not `margin_m` smaller than at k - W;
- not going anywhere: it moved less than `creep_m_s * window_s` from where it was at k - W.

Every frame of a window that ends on a stalled frame is a *stuck* frame; a maximal run of
consecutive stuck frames is an *episode*. An agent that detours around an obstacle loses ground on
its slot for many seconds (over the paper's cross up to 12 s), but it flies at several m/s, so it
is not stuck; an agent pressed into a potential-field minimum, or waiting at a wall, barely moves.

`far_m` is the formation tolerance (`algorithm.formation_tolerance_m`) plus `lag_m`: in steady
travel an agent trails its moving slot by a little more than the 1 m tolerance.

The defaults (5 s, 1 m, lag 1 m, 0.5 m/s) were measured on the shipped scenarios: each flies with
zero stuck agents for every margin from 0.25 to 2 m and creep speeds up to 0.75 m/s; at 1 m/s the
single file queueing through `narrow-gap`'s slot counts (3 agents), and without the creep test
the detours over the cross (`demo`, `cross`, `recovery`) count for every window up to 12 s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from world.recording import Recording

__all__ = [
    "STUCK_CREEP_M_S",
    "STUCK_LAG_M",
    "STUCK_MARGIN_M",
    "STUCK_WINDOW_S",
    "StuckAgent",
    "stuck_agents",
    "stuck_frames",
]

STUCK_WINDOW_S = 5.0
"""The window over which an agent must close in on its slot."""
STUCK_MARGIN_M = 1.0
"""How much closer it must get within the window."""
STUCK_LAG_M = 1.0
"""Distance beyond the formation tolerance that still counts as following the slot."""
STUCK_CREEP_M_S = 0.5
"""Mean speed over the window (net displacement / window) below which an agent is not going
anywhere; an agent detouring around an obstacle moves much faster than this."""


@dataclass(frozen=True)
class StuckAgent:
    """One agent's stuck time: total seconds, the longest episode's length and where it was
    (the agent's mean position over that episode, metres ENU)."""

    agent: int
    stuck_s: float
    longest_s: float
    at_m: tuple[float, float, float]

    def as_dict(self) -> dict[str, object]:
        return {
            "agent": self.agent,
            "stuck_s": round(self.stuck_s, 3),
            "longest_s": round(self.longest_s, 3),
            "at_m": [round(v, 1) for v in self.at_m],
        }


def stuck_frames(
    rec: Recording,
    tolerance_m: float,
    *,
    window_s: float = STUCK_WINDOW_S,
    margin_m: float = STUCK_MARGIN_M,
    lag_m: float = STUCK_LAG_M,
    creep_m_s: float = STUCK_CREEP_M_S,
) -> np.ndarray:
    """(F, N) bool: frame k is a stuck frame of agent i (see the module docstring)."""
    err = rec.formation_error_m
    frames, n = err.shape
    w = max(1, int(round(window_s / rec.dt_s)))
    stuck = np.zeros((frames, n), dtype=np.bool_)
    if frames <= w:
        return stuck
    far = (err > tolerance_m + lag_m) & rec.alive
    # far_run[k]: every frame of k - w .. k is far (a sliding window count of far frames).
    csum = np.concatenate([np.zeros((1, n), dtype=np.int64), np.cumsum(far, axis=0)])
    all_far = (csum[w + 1 :] - csum[: frames - w]) == (w + 1)
    no_progress = (err[: frames - w] - err[w:]) < margin_m
    moved = np.linalg.norm(rec.positions_m[w:] - rec.positions_m[: frames - w], axis=-1)
    stalled = (
        all_far & no_progress & (moved < creep_m_s * window_s)
    )  # row j is the window ending at frame j + w
    # Mark every frame of each stalled window: frame k is stuck if a stalled window ends in
    # k .. k + w, a sliding OR over the end frames.
    ends = np.zeros((frames, n), dtype=np.int64)
    ends[w:] = stalled
    cend = np.concatenate([np.zeros((1, n), dtype=np.int64), np.cumsum(ends, axis=0)])
    hi = np.minimum(np.arange(frames) + w + 1, frames)
    stuck = (cend[hi] - cend[np.arange(frames)]) > 0
    return stuck


def _longest_run(flags: np.ndarray) -> tuple[int, int]:
    """(start, length) of the longest run of True in a 1-D bool array ((0, 0) if none)."""
    padded = np.concatenate([[False], flags, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    starts, stops = edges[0::2], edges[1::2]
    if starts.size == 0:
        return 0, 0
    j = int(np.argmax(stops - starts))
    return int(starts[j]), int(stops[j] - starts[j])


def stuck_agents(rec: Recording, tolerance_m: float) -> list[StuckAgent]:
    """Every agent with at least one stuck frame (by `stuck_frames`' rule), by agent index."""
    stuck = stuck_frames(rec, tolerance_m)
    out: list[StuckAgent] = []
    for i in np.flatnonzero(stuck.any(axis=0)):
        col = stuck[:, i]
        start, length = _longest_run(col)
        at = rec.positions_m[start : start + length, i].mean(axis=0)
        out.append(
            StuckAgent(
                agent=int(i),
                stuck_s=float(col.sum()) * rec.dt_s,
                longest_s=length * rec.dt_s,
                at_m=(float(at[0]), float(at[1]), float(at[2])),
            )
        )
    return out
