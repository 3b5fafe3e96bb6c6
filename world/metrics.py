"""Run metrics: what a `Recording` says about formation, recovery, separation and safety.

This module owns every number a run report states (formation time, recovery time per obstacle
encounter, minimum separation, obstacle clearance, collisions, arrival, jitter; the ground and the
fence through `world.fence_pass`) and their
per-frame series. It reads a `world.recording.Recording` and an obstacle field (anything with
`__len__` and `signed_distance`, e.g. `world.obstacles.ObstacleField`) and returns plain
JSON-able values. Numpy, scipy and the standard library only; it must not import `agent` or
`deploy`, and it does no I/O.

Definitions (frame k is the state after k ticks of `dt_s`; only agents with `alive[k]` count):
the world's own rules, `world.rules`, applied to the recorded frames:
- formation complete at k: `world.rules.formation_complete_frames` (the paper: "within 1 unit").
- encounter with obstacle j and its recovery: `world.rules.Recovery`, over the near flags of
  `world.encounters` (which also holds the clearance series); recovery frames = the frame it
  recovered at, minus the encounter's end (the frame `run.stop_after_recovery` stops at).
- arrived: `world.rules.arrived` at the last frame, the rule the world stopped on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from protocol.geofence import Geofence
from protocol.scenario import FenceConfig
from protocol.types import Mode
from world.encounters import (
    ObstaclePass,
    SignedDistanceField,
    clearance_series,
    obstacle_encounters,
    obstacle_pass,
)
from world.fence_pass import fence_metrics, fence_pass
from world.recording import Recording
from world.rules import MERGE_GAP_FRAMES, arrived, formation_complete_frames, recoveries

__all__ = [
    "MERGE_GAP_FRAMES",
    "SignedDistanceField",
    "clearance_series",
    "compute_metrics",
    "formation_complete_series",
    "formation_error_series",
    "obstacle_encounters",
    "separation_series",
]

_MAX_EXAMPLES = 10


# --------------------------------------------------------------------------- per-frame series


def formation_error_series(rec: Recording) -> np.ndarray:
    """(F, 2): max and mean formation error (m) over alive agents per frame; NaN if none alive."""
    err = rec.formation_error_m
    alive = rec.alive.astype(bool)
    count = alive.sum(axis=1)
    out = np.full((err.shape[0], 2), np.nan)
    has = count > 0
    out[has, 0] = np.where(alive, err, -np.inf).max(axis=1)[has]
    out[has, 1] = np.where(alive, err, 0.0).sum(axis=1)[has] / count[has]
    return out


def formation_complete_series(rec: Recording, formation_tolerance_m: float) -> np.ndarray:
    """(F,) bool: the world's formation-complete rule at every recorded frame."""
    return formation_complete_frames(rec.positions_m, rec.ideal_m, rec.alive, formation_tolerance_m)


@dataclass(frozen=True)
class _SeparationPass:
    series_m: np.ndarray  # (F,) min pairwise distance of alive agents, NaN if < 2 alive
    pairs: dict[tuple[int, int], tuple[int, float]]  # (i, j) -> (first frame, distance)


def _separation_pass(rec: Recording, collision_distance_m: float) -> _SeparationPass:
    """One KD-tree per frame: min separation, and pairs closer than collision_distance_m."""
    positions = rec.positions_m
    alive = rec.alive.astype(bool)
    series = np.full(positions.shape[0], np.nan)
    pairs: dict[tuple[int, int], tuple[int, float]] = {}
    for k in range(positions.shape[0]):
        idx = np.flatnonzero(alive[k])
        if idx.size < 2:
            continue
        pts = positions[k, idx]
        tree = cKDTree(pts)
        dist, _ = tree.query(pts, k=2)
        series[k] = float(dist[:, 1].min())
        if series[k] >= collision_distance_m:
            continue  # no pair can be closer: skip the pair search on almost every frame
        close = tree.query_pairs(collision_distance_m, output_type="ndarray")
        d = np.linalg.norm(pts[close[:, 0]] - pts[close[:, 1]], axis=1)
        hit = d < collision_distance_m  # query_pairs is inclusive; a collision is strict
        for (a, b), dab in zip(close[hit], d[hit], strict=True):
            key = (int(min(idx[a], idx[b])), int(max(idx[a], idx[b])))
            if key not in pairs:
                pairs[key] = (k, float(dab))
    return _SeparationPass(series, pairs)


def separation_series(rec: Recording) -> np.ndarray:
    """(F,): minimum pairwise distance (m) between alive agents; NaN where fewer than 2 alive."""
    return _separation_pass(rec, 0.0).series_m


# --------------------------------------------------------------------------- scalar helpers


def _next_true(flags: np.ndarray) -> np.ndarray:
    """(F + 1,): index of the first True at or after k, or -1; entry F is -1."""
    F = flags.shape[0]
    idx = np.where(flags, np.arange(F), F)
    nxt = np.minimum.accumulate(idx[::-1])[::-1]
    nxt = np.append(nxt, F)
    return np.where(nxt >= F, -1, nxt)


# --------------------------------------------------------------------------- scalar metrics


def _num(x: float | np.floating[Any] | None) -> float | None:
    """A finite Python float, or None (JSON has no inf or NaN)."""
    if x is None:
        return None
    v = float(x)
    return v if math.isfinite(v) else None


def _nanmin(series: np.ndarray) -> float | None:
    finite = series[np.isfinite(series)]
    return float(finite.min()) if finite.size else None


def _centre_spread(rec: Recording, from_frame: int) -> float | None:
    """Max over frames >= from_frame of the largest distance of an alive agent's centre estimate
    from the mean of the alive agents' estimates."""
    alive = rec.alive[from_frame:].astype(bool)
    centre = rec.centre_m[from_frame:]
    count = alive.sum(axis=1)
    has = count > 0
    if not has.any():
        return None
    mean = np.where(alive[:, :, None], centre, 0.0).sum(axis=1) / np.maximum(count, 1)[:, None]
    dist = np.linalg.norm(centre - mean[:, None, :], axis=-1)
    return float(np.where(alive, dist, -np.inf)[has].max())


def _jitter(rec: Recording, formation_frames: int | None, complete: np.ndarray) -> dict[str, Any]:
    """Oscillation in formation flight; see `compute_metrics` for the definition."""
    empty: dict[str, Any] = {
        "formation_accel_rms_m_s2": None,
        "formation_error_overshoot_m": None,
        "frames": 0,
    }
    F = rec.alive.shape[0]
    if formation_frames is None or formation_frames + 1 >= F:
        return empty
    alive = rec.alive.astype(bool)
    in_formation = (rec.modes == int(Mode.FORMATION)) | ~alive
    k = np.arange(1, F)
    valid = (
        (k - 1 >= formation_frames)
        & (alive[1:] == alive[:-1]).all(axis=1)
        & alive[1:].any(axis=1)
        & in_formation[1:].all(axis=1)
        & in_formation[:-1].all(axis=1)
    )
    if not valid.any():
        return empty
    overshoot = float(np.where(alive[k[valid]], rec.formation_error_m[k[valid]], -np.inf).max())
    valid &= complete[1:] & complete[:-1]
    if not valid.any():
        return {**empty, "formation_error_overshoot_m": overshoot}
    frames = k[valid]
    mask = alive[frames]  # (V, N): same alive set at k and k - 1
    accel = (rec.velocities_m_s[frames] - rec.velocities_m_s[frames - 1]) / rec.dt_s
    count = mask.sum(axis=1)
    mean_accel = np.where(mask[:, :, None], accel, 0.0).sum(axis=1) / count[:, None]
    rel_sq = np.sum((accel - mean_accel[:, None, :]) ** 2, axis=-1)
    rms = math.sqrt(float(rel_sq[mask].sum()) / float(mask.sum()))
    return {
        "formation_accel_rms_m_s2": rms,
        "formation_error_overshoot_m": overshoot,
        "frames": int(frames.size),
    }


def _mode_counts(rec: Recording) -> tuple[int, int]:
    """(formation<->avoidance switches over all agents, agent-frames in avoidance)."""
    alive = rec.alive.astype(bool)
    modes = rec.modes.astype(np.int64)
    both = alive[1:] & alive[:-1]
    changes = int(((modes[1:] != modes[:-1]) & both).sum())
    avoidance = int(((modes == int(Mode.AVOIDANCE)) & alive).sum())
    return changes, avoidance


def _arrived(
    rec: Recording, destination_m: np.ndarray | None, arrive_radius_m: float, tolerance_m: float
) -> bool | None:
    if destination_m is None:
        return None
    return arrived(
        rec.positions_m[-1],
        rec.ideal_m[-1],
        rec.centre_m[-1],
        rec.route_done[-1],
        rec.alive[-1],
        end_m=destination_m,
        arrive_radius_m=arrive_radius_m,
        tolerance_m=tolerance_m,
    )


def _collisions(sep: _SeparationPass, obs: ObstaclePass, ground: dict[str, Any]) -> dict[str, Any]:
    pairs = sorted(sep.pairs.items(), key=lambda kv: (kv[1][0], kv[0]))
    first_pairs = [[i, j, k, d] for (i, j), (k, d) in pairs[:_MAX_EXAMPLES]]
    agent, ob = np.nonzero(obs.first_penetration >= 0)
    pens = sorted(
        (int(obs.first_penetration[a, o]), int(a), int(o), float(obs.penetration_depth_m[a, o]))
        for a, o in zip(agent, ob, strict=True)
    )
    first_pens = [[a, o, k, d] for k, a, o, d in pens[:_MAX_EXAMPLES]]
    return {
        "agent_pairs": len(pairs),
        "first_pairs": first_pairs,
        "obstacle_penetrations": len(pens),
        "first_penetrations": first_pens,
        "ground_impacts": ground["agents"],
        "first_ground_impacts": ground["first"],
        "total": len(pairs) + len(pens) + ground["agents"],
    }


def compute_metrics(
    rec: Recording,
    field: SignedDistanceField,
    *,
    formation_tolerance_m: float,
    obstacle_radius_m: float,
    collision_distance_m: float,
    destination_m: np.ndarray | None,
    arrive_radius_m: float,
    geofence: Geofence | None = None,
) -> dict[str, Any]:
    """Every run metric as a JSON-able dict (None where a value does not exist).

    Keys: `agents`, `frames` (ticks, F - 1), `dt_s`, `duration_s`; `formation_frames` /
    `formation_s` (first complete frame); `formation_complete_final`; `recovery_frames` (one
    entry per encounter: obstacle, start_frame, end_frame, recovery_frames, recovery_s);
    `min_separation_m`; `min_separation_formed_m` (from formation_frames on);
    `min_obstacle_clearance_m` (None without obstacles); `collisions`
    (distinct agent pairs closer than collision_distance_m and distinct agent-obstacle pairs with
    signed distance < 0, with the first examples as [i, j, frame, distance] and
    [agent, obstacle, frame, signed distance], and agents below the ground, `ground_impacts`,
    with [agent, first frame, lowest height]); `min_height_above_ground_m` and `fence` (breaches
    of `geofence`, default: the flat ground only; `world.fence_pass`); `arrived`;
    `final_formation_error_m`; `centre_spread_m`; `jitter`; `mode_changes`; `avoidance_frames`;
    `alive_final`.

    `jitter` is measured on the transitions k - 1 -> k with k - 1 >= formation_frames, the same
    alive set at k - 1 and k, and every alive agent in Mode.FORMATION at both;
    `formation_error_overshoot_m` is the max formation error at those frames k. The RMS is taken
    over the subset where the formation is also complete at k - 1 and k (steady formation
    flight, not convergence): each agent's acceleration a_i = (v_i[k] - v_i[k-1]) / dt, minus
    the structure's acceleration (the mean of a_i); `formation_accel_rms_m_s2` is the RMS of its
    norm over those agent-transitions (0 for a rigid formation, however it accelerates), and
    `frames` their number. Values are None when there is no such frame.
    """
    F = rec.alive.shape[0]
    complete = formation_complete_series(rec, formation_tolerance_m)
    next_complete = _next_true(complete)
    formation_frames = int(next_complete[0]) if next_complete[0] >= 0 else None

    sep = _separation_pass(rec, collision_distance_m)
    obs = obstacle_pass(rec, field, obstacle_radius_m)

    recovery: list[dict[str, Any]] = []
    for enc in recoveries(obs.near, complete):
        end = enc.end
        assert end is not None
        frames = None if enc.recovered is None else enc.recovered - end
        recovery.append(
            {
                "obstacle": enc.obstacle,
                "start_frame": enc.start,
                "end_frame": end,
                "recovery_frames": frames,
                "recovery_s": None if frames is None else frames * rec.dt_s,
            }
        )

    geo = geofence if geofence is not None else Geofence.from_config(FenceConfig())
    fenced = fence_metrics(fence_pass(rec, geo), float(rec.dt_s), geo.enabled)
    err = formation_error_series(rec)
    mode_changes, avoidance_frames = _mode_counts(rec)
    complete_final = bool(complete[-1])
    return {
        "agents": rec.agents,
        "frames": rec.frames,
        "dt_s": float(rec.dt_s),
        "duration_s": rec.frames * float(rec.dt_s),
        "formation_frames": formation_frames,
        "formation_s": None if formation_frames is None else formation_frames * float(rec.dt_s),
        "formation_complete_final": complete_final,
        "recovery_frames": recovery,
        "min_separation_m": _nanmin(sep.series_m),
        "min_separation_formed_m": (
            None if formation_frames is None else _nanmin(sep.series_m[formation_frames:])
        ),
        "min_obstacle_clearance_m": None if len(field) == 0 else _nanmin(obs.clearance_m),
        "min_height_above_ground_m": fenced["min_height_above_ground_m"],
        "collisions": _collisions(sep, obs, fenced["ground_impacts"]),
        "fence": fenced["fence"],
        "arrived": _arrived(rec, destination_m, arrive_radius_m, formation_tolerance_m),
        "final_formation_error_m": _num(err[-1, 0]),
        "centre_spread_m": _centre_spread(rec, formation_frames or 0),
        "jitter": _jitter(rec, formation_frames, complete),
        "mode_changes": mode_changes,
        "avoidance_frames": avoidance_frames,
        "alive_final": int(rec.alive[F - 1].sum()),
    }
