"""Late peer data (a documented addition, docs/algorithm.md "Late peer data"): batch-first, pure.

Separation and the braking limit act on where a neighbour *was* when it broadcast. At the
nominal age (one broadcast period plus one tick: every agent broadcasts each tick and uses what
it heard at the next) that is as today. Data older than `late_after_s` (latency, lost
messages) is *late*: it says less, and for its whole age `late` the rule makes up for it in two
ways:
- **Where the neighbour may be.** A vehicle with velocity v and acceleration at most A is, `late`
  seconds on, in the ball of radius A late^2 / 2 around p + v late. The neighbour's position is
  carried forward to that centre, and for that neighbour the exclusion radius (which also fills
  the collision-risk table, so the agent enters avoidance sooner) and the braking margin are
  widened by the ball's radius, at most `reach_m`: the agent keeps from the nearest point the
  neighbour may have reached the distance it keeps from a neighbour heard on time.
- **How fast it may move meanwhile.** While a neighbour is late, the agent's speed relative to its
  slot's velocity (the formation's own motion, which every agent shares) is capped at
  `reach_m / late`: in the age of its data, no agent moves more than `reach_m` relative to the
  formation. Every agent applies the same cap, so that bound holds for the late neighbour too,
  and it is what keeps the ball's radius within `reach_m` whatever A is.
`A` is `[algorithm] peer_accel_m_s2` (0 switches the rule off), `reach_m` is
`[algorithm] late_reach_m`, the threshold `late_after_s` (`late_s`). Neighbours that are not
late are returned bit for bit (positions, masks), and a tick where no neighbour is late gives
None for the spread and the cap: the kernel then flies exactly as without the rule.

Shapes: own positions (B, 3); neighbours (B, K, 3) and (B, K). Numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Late", "late_s", "widen"]


@dataclass(frozen=True)
class Late:
    """What the rule hands the kernel for B agents with K neighbours each."""

    peer_pos_m: np.ndarray  # (B, K, 3) neighbours, the late ones carried forward
    risk_agents: np.ndarray  # (B, K) the collision-risk table, widened for late neighbours
    spread_m: np.ndarray | None  # (B, K) metres added to their margins; None: none late
    speed_cap_m_s: np.ndarray | None  # (B,) speed relative to the slot (inf: none late)


def late_s(now_s: float, stamp_s: np.ndarray, dt_s: float, after_s: float) -> np.ndarray:
    """(B, K) the age `now_s - stamp_s` of each entry's data where it is late, 0 elsewhere.
    Late: older than `after_s`, and than one broadcast period and one tick in any case (with
    half a tick more for the rounding of stamps: 2.5 `dt_s`)."""
    age = now_s - stamp_s
    return np.where(age > max(2.5 * dt_s, after_s), age, 0.0)


def widen(
    pos_m: np.ndarray,
    peer_pos_m: np.ndarray,
    peer_vel_m_s: np.ndarray,
    neighbours: np.ndarray,
    risk_agents: np.ndarray,
    late: np.ndarray,
    accel_m_s2: float,
    reach_m: float,
    exclusion_radius_m: float,
) -> Late:
    """The neighbours as the kernel should see them, given how late each one's data is.

    Late neighbours are carried forward by `late` at their broadcast velocity and belong to the
    collision-risk table within `exclusion_radius_m` plus their spread; the others keep their
    position and mask as given (the inputs themselves when no neighbour is late)."""
    on = neighbours & (late > 0.0)
    if accel_m_s2 <= 0.0 or not on.any():
        return Late(peer_pos_m, risk_agents, None, None)
    t = np.where(on, late, 0.0)
    pos = np.where(on[..., None], peer_pos_m + peer_vel_m_s * t[..., None], peer_pos_m)
    spread = np.minimum(0.5 * accel_m_s2 * t * t, reach_m)
    d = np.linalg.norm(pos - pos_m[:, None, :], axis=-1)
    risk = np.where(on, d <= exclusion_radius_m + spread, risk_agents) & neighbours
    worst = t.max(axis=1)
    cap = np.where(worst > 0.0, reach_m / np.maximum(worst, 1e-9), np.inf)
    return Late(pos, risk, spread, cap)
