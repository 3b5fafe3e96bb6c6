"""The ground and the fence over a recorded run: height above ground, impacts, breaches.

One rule each, read from a `Recording` and a `protocol.geofence.Geofence` (the same geometry the
agents limit their commands with); only agents with `alive[k]` count at frame k:
- height above ground at k: z minus the ground's height under the agent;
- a ground impact: an agent below the ground (height < 0) at some frame; it counts once per agent
  among the run's collisions, with its first frame and its lowest height;
- a breach: a maximal run of frames in which an agent is outside the fence (some boundary's signed
  distance < 0; with the fence off, the only boundary is the ground); a breach's duration is its
  frames times `dt_s`, its depth the largest distance beyond the boundary.
Numpy and protocol only; no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from protocol.geofence import Geofence
from world.recording import Recording

__all__ = ["FencePass", "fence_metrics", "fence_pass"]

_CHUNK_FRAMES = 2048  # frames evaluated at once (the boundaries are (frames * agents, C, 3))
_MAX_EXAMPLES = 10


@dataclass(frozen=True)
class FencePass:
    height_m: np.ndarray  # (F, N) above ground, NaN where not alive
    outside_m: np.ndarray  # (F, N) distance beyond the fence (> 0 outside, <= 0 inside), NaN dead


def fence_pass(rec: Recording, geo: Geofence) -> FencePass:
    f, n = rec.alive.shape
    pos = rec.positions_m
    height = np.full((f, n), np.nan)
    outside = np.full((f, n), np.nan)
    for k0 in range(0, f, _CHUNK_FRAMES):
        k1 = min(f, k0 + _CHUNK_FRAMES)
        p = pos[k0:k1].reshape(-1, 3)
        s, _ = geo.boundaries(p)
        alive = rec.alive[k0:k1]
        height[k0:k1] = np.where(alive, geo.height_above_ground_m(p).reshape(k1 - k0, n), np.nan)
        outside[k0:k1] = np.where(alive, -s.min(axis=1).reshape(k1 - k0, n), np.nan)
    return FencePass(height, outside)


def _runs(flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per agent: the number of maximal runs of True frames, and the True frames. flags (F, N)."""
    starts = flags & ~np.vstack([np.zeros((1, flags.shape[1]), dtype=np.bool_), flags[:-1]])
    return starts.sum(axis=0), flags.sum(axis=0)


def fence_metrics(fp: FencePass, dt_s: float, enabled: bool) -> dict[str, Any]:
    """`min_height_above_ground_m`, `ground_impacts` (the collisions' part: count and the first
    examples as [agent, frame, lowest height]) and `fence` (enabled, breaches, breach_agents,
    breach_s per agent id, max_breach_depth_m)."""
    h = fp.height_m
    below = np.nan_to_num(h, nan=np.inf) < 0.0
    impacts = []
    for a in np.flatnonzero(below.any(axis=0)):
        first = int(np.argmax(below[:, a]))
        impacts.append([int(a), first, float(np.nanmin(h[:, a]))])
    impacts.sort(key=lambda e: (e[1], e[0]))
    out = np.nan_to_num(fp.outside_m, nan=-np.inf)
    breached = out > 0.0
    episodes, frames = _runs(breached)
    per_agent = {str(a): float(frames[a] * dt_s) for a in np.flatnonzero(frames)}
    finite = np.isfinite(h)
    return {
        "min_height_above_ground_m": float(np.min(h[finite])) if finite.any() else None,
        "ground_impacts": {"agents": len(impacts), "first": impacts[:_MAX_EXAMPLES]},
        "fence": {
            "enabled": enabled,
            "breaches": int(episodes.sum()),
            "breach_agents": len(per_agent),
            "breach_s": per_agent,
            "max_breach_depth_m": float(out.max()) if breached.any() else None,
        },
    }
