"""The paper's control law, one rule per function: formation motion (Eqs 14-17), avoidance
(Eqs 19-23), mode selection and the velocity update (Algorithm 1).

Batch-first and pure: ego arrays (B, 3); peer arrays (B, K, 3) with a (B, K) mask for padding,
staleness and membership of the private table in question; obstacle points (B, O, 3) with a
(B, O) mask. No I/O, no clocks, no logging. An agent process calls `control` with B = 1, the
in-process runner with B = N: there is no second implementation.

Velocities are m/s in the world frame (ENU); gains multiplying a distance have unit 1/s.
Readings of the printed equations are documented in docs/algorithm.md.

This module imports numpy, the standard library and protocol's pure type modules only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.scenario import AlgorithmConfig, AvoidanceLaw, FormationLaw, ObstacleRepulsion
from protocol.types import Mode
from protocol.vec import dot, norm

__all__ = [
    "ControlInput",
    "alignment",
    "avoidance_velocity",
    "brake",
    "clamp_speed",
    "cohesion",
    "control",
    "escape",
    "formation_velocity",
    "late_speed_cap",
    "obstacle_repulsion",
    "select_mode",
    "separation",
    "smooth",
]

_EPS = 1e-9
_BRAKE_PASSES = 12


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(unit vectors, norms) of (..., 3); a zero vector gives a zero unit vector."""
    n = norm(v)
    return v / np.maximum(n, _EPS)[..., None], n


def _fallback_direction(ids: np.ndarray | None, peer_ids: np.ndarray | None, k: int) -> np.ndarray:
    """(B or 1, k, 3) horizontal unit vectors standing in for unit(P_j - P_i) when the two
    points coincide. With ids the direction depends on the pair and flips with its order, so
    both agents of a coincident pair are pushed apart; without them, on the column alone."""
    if ids is None or peer_ids is None:
        a = np.arange(k)[None, :] * 2.399963229728653  # golden angle
        sign = np.ones_like(a)
    else:
        lo = np.minimum(ids[:, None], peer_ids)
        hi = np.maximum(ids[:, None], peer_ids)
        a = (lo * 7919 + hi).astype(np.float64) * 2.399963229728653
        sign = np.where(ids[:, None] < peer_ids, 1.0, -1.0)
    return sign[..., None] * np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], -1)


def formation_velocity(
    law: FormationLaw,
    vel_m_s: np.ndarray,
    error_m: np.ndarray,
    structure_vel_m_s: np.ndarray,
    dest_error_m: np.ndarray,
    cfg: AlgorithmConfig,
) -> np.ndarray:
    """Eqs 14-17. `error_m` is D_i = P_ideal - P (Eq 14), `dest_error_m` is Eq 16's D_dest.

    `structure`: V_new = (1 - W_vector)(V_c + W_from D_i) + W_vector V_i (damped: V_c is the
    virtual structure's velocity; the destination acts on the structure, see agent.structure).
    `paper`: V_new = (1 - W_vector)(V_i + W_from D_i) + W_vector V_i + W_dest D_dest, as printed.
    """
    wv = cfg.w_vector
    if law == FormationLaw.STRUCTURE:
        return (1.0 - wv) * (structure_vel_m_s + cfg.w_from * error_m) + wv * vel_m_s
    temp = vel_m_s + cfg.w_from * error_m
    return (1.0 - wv) * temp + wv * vel_m_s + cfg.w_destination * dest_error_m


def obstacle_repulsion(
    pos_m: np.ndarray,
    points_m: np.ndarray,
    mask: np.ndarray,
    radius_m: float,
    weight: float,
    mode: ObstacleRepulsion,
) -> np.ndarray:
    """Eqs 19-21 with the direction Eq 21 omits (docs/algorithm.md, note 8): (B, 3).

    `mean`: f = W (R - |P_av - P|) unit(P_av - P), P_av the mean of the points (Eq 19).
    `sum`: f = sum_k W (R - |p_k - P|) unit(p_k - P) (no cancelling between two obstacles).
    W is negative, so f points away. Points beyond R contribute nothing.
    """
    m = mask[..., None]
    if mode == ObstacleRepulsion.MEAN:
        n = mask.sum(axis=1)
        p_av = (points_m * m).sum(axis=1) / np.maximum(n, 1)[:, None]
        u, d = _unit(p_av - pos_m)
        gain = np.where(n > 0, weight * np.clip(radius_m - d, 0.0, None), 0.0)
        return gain[:, None] * u
    u, d = _unit(points_m - pos_m[:, None, :])
    gain = weight * np.clip(radius_m - d, 0.0, None) * mask
    return (gain[..., None] * u).sum(axis=1)


def separation(
    pos_m: np.ndarray,
    peer_pos_m: np.ndarray,
    mask: np.ndarray,
    radius_m: float | np.ndarray,
    weight: float,
    ids: np.ndarray | None = None,
    peer_ids: np.ndarray | None = None,
) -> np.ndarray:
    """Boids separation from collision-risk agents, as a negative potential field: (B, 3).

    F = sum_j W_sep (r - |P_j - P|) unit(P_j - P) over agents inside the exclusion radius r
    (one for all, or one per peer (B, K): widened for late data, agent.peer_age).
    Coincident agents are parted along fallback directions, never NaN; given the agents' `ids`
    (B,) and `peer_ids` (B, K), the two agents of a coincident pair get opposite pushes.
    """
    diff = peer_pos_m - pos_m[:, None, :]
    u, d = _unit(diff)
    coincident = d < 1e-6
    if coincident.any():
        fb = _fallback_direction(ids, peer_ids, diff.shape[1])
        u = np.where(coincident[..., None], fb, u)
    gain = weight * np.clip(radius_m - d, 0.0, None) * mask
    return (gain[..., None] * u).sum(axis=1)


def cohesion(
    pos_m: np.ndarray, peer_pos_m: np.ndarray, mask: np.ndarray, weight: float
) -> np.ndarray:
    """Boids cohesion: W_coh (mean neighbour position - P); zero without neighbours. (B, 3)."""
    n = mask.sum(axis=1)
    mean = (peer_pos_m * mask[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    return np.where((n > 0)[:, None], weight * (mean - pos_m), 0.0)


def alignment(
    vel_m_s: np.ndarray, peer_vel_m_s: np.ndarray, mask: np.ndarray, weight: float
) -> np.ndarray:
    """Boids alignment: W_ali (mean neighbour velocity - V); zero without neighbours. (B, 3)."""
    n = mask.sum(axis=1)
    mean = (peer_vel_m_s * mask[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]
    return np.where((n > 0)[:, None], weight * (mean - vel_m_s), 0.0)


def escape(
    goal_vel_m_s: np.ndarray, repulsion: np.ndarray, preferred: np.ndarray, weight: float
) -> np.ndarray:
    """Tangential escape (a documented addition, docs/algorithm.md): (B, 3).

    A potential field stalls an agent whose goal lies straight behind an obstacle face. Keep the
    part of the goal velocity that does not push into the obstacle; where little is left (head
    on), add the agent's preferred detour direction projected onto the obstacle's tangent plane,
    at the goal speed. Zero where there is no repulsion.
    """
    n_hat, f = _unit(repulsion)
    into = np.minimum(dot(goal_vel_m_s, n_hat), 0.0)
    tangential = goal_vel_m_s - into[:, None] * n_hat
    speed = norm(goal_vel_m_s)
    blocked = np.clip(1.0 - norm(tangential) / np.maximum(speed, _EPS), 0, 1)
    pref_t = preferred - dot(preferred, n_hat)[:, None] * n_hat
    pref_u, _ = _unit(pref_t)
    out = weight * (tangential + (blocked * speed)[:, None] * pref_u)
    return np.where((f > _EPS)[:, None], out, 0.0)


def brake(
    vel_m_s: np.ndarray,
    pos_m: np.ndarray,
    points_m: np.ndarray,
    mask: np.ndarray,
    points_vel_m_s: np.ndarray | None,
    accel_m_s2: float,
    margin_m: float | np.ndarray,
) -> np.ndarray:
    """Braking-distance limit (a documented addition, docs/algorithm.md): (B, 3).

    Toward each masked point (B, K, 3), the closing speed may not exceed sqrt(2 a (d - margin)),
    the speed from which the vehicle can still stop before `margin_m`; any excess is removed
    along that direction. `points_vel_m_s` (B, K, 3) makes the limit apply to the relative
    velocity (moving peers); `margin_m` may be one per point (B, K). The potential field alone
    is blind to the vehicle's inertia: an agent entering the obstacle boundary fast cannot turn
    in time.
    """
    # Only points some row masks can bind; the rest never change the result (a column whose
    # mask is all False has zero excess): drop them first, an agent process has few that count.
    cols = np.flatnonzero(mask.any(axis=0))
    v = vel_m_s
    if cols.size == 0:
        return v
    if cols.size < mask.shape[1]:
        points_m, mask = points_m[:, cols], mask[:, cols]
        if isinstance(margin_m, np.ndarray):
            margin_m = margin_m[:, cols]
        if points_vel_m_s is not None:
            points_vel_m_s = points_vel_m_s[:, cols]
    diff = points_m - pos_m[:, None, :]
    n_hat, d = _unit(diff)
    allowed = np.sqrt(2.0 * accel_m_s2 * np.clip(d - margin_m, 0.0, None))
    other: np.ndarray | float = 0.0
    if points_vel_m_s is not None:
        other = dot(points_vel_m_s, n_hat)
    # Alternating projections onto the half-spaces {v : v.n_k - other_k <= allowed_k}: each
    # pass removes the largest remaining excess of every row; a few passes settle them all.
    # A row with no excess left keeps its velocity in every later pass: it leaves the passes
    # (`act`, its rows of `v`; `sub_*`, the arrays of those rows).
    v = v.copy()
    act = np.arange(v.shape[0])
    sub_v, sub_n, sub_mask, sub_allowed, sub_other = v, n_hat, mask, allowed, other
    for _ in range(_BRAKE_PASSES):
        closing = dot(sub_v[:, None, :], sub_n)
        excess = np.where(sub_mask, closing - sub_other - sub_allowed, 0.0)
        worst = np.argmax(excess, axis=1)
        rows = np.arange(act.shape[0])
        amount = np.clip(excess[rows, worst], 0.0, None)
        if not (amount > 1e-12).any():
            break
        sub_v = sub_v - amount[:, None] * sub_n[rows, worst]
        v[act] = sub_v
        going = amount > 0.0
        if not going.all():
            act, sub_v, sub_n = act[going], sub_v[going], sub_n[going]
            sub_mask, sub_allowed = sub_mask[going], sub_allowed[going]
            if isinstance(sub_other, np.ndarray):
                sub_other = sub_other[going]
    # Projections converge slowly between nearly opposed faces: scale what is still too fast.
    closing = dot(v[:, None, :], n_hat)
    over = mask & (closing - other - allowed > 1e-12) & (closing > 0)
    if over.any():
        ratio = np.where(over, (allowed + other) / np.maximum(closing, _EPS), 1.0)
        v = v * np.clip(ratio.min(axis=1), 0.0, 1.0)[:, None]
    return v


def avoidance_velocity(
    law: AvoidanceLaw,
    vel_m_s: np.ndarray,
    f_obstacle: np.ndarray,
    f_separation: np.ndarray,
    f_cohesion: np.ndarray,
    f_alignment: np.ndarray,
    f_escape: np.ndarray,
    w_adjust: float,
) -> np.ndarray:
    """Eqs 22-23: V_new = (1 - W_adj) V_i + W_adj (F_avoid + F_sep + F_coh + F_ali).

    `momentum` (as printed): F_avoid = f_oc + V_i, so V_new = V_i + W_adj (sum of the forces):
    the agent keeps its momentum and turns away. `damped` (docs/algorithm.md, note 9: V_i once):
    F_avoid = f_oc, so the velocity relaxes toward the forces. The escape term joins the forces.
    """
    forces = f_obstacle + f_separation + f_cohesion + f_alignment + f_escape
    f_avoid_v = vel_m_s if law == AvoidanceLaw.MOMENTUM else 0.0
    return (1.0 - w_adjust) * vel_m_s + w_adjust * (f_avoid_v + forces)


def select_mode(risk_agents: np.ndarray, risk_obstacles: np.ndarray) -> np.ndarray:
    """Algorithm 1, lines 8-14: avoidance if any collision-risk agent or obstacle. (B,) int8."""
    avoid = risk_agents.any(axis=1) | risk_obstacles.any(axis=1)
    return np.where(avoid, Mode.AVOIDANCE, Mode.FORMATION).astype(np.int8)


def smooth(vel_m_s: np.ndarray, new_vel_m_s: np.ndarray, alpha: float) -> np.ndarray:
    """Algorithm 1, line 16: v = (1 - alpha) v + alpha v_new."""
    return (1.0 - alpha) * vel_m_s + alpha * new_vel_m_s


def clamp_speed(vel_m_s: np.ndarray, v_min_m_s: float, v_max_m_s: float) -> np.ndarray:
    """Algorithm 1, line 17: scale each velocity so its speed lies in [v_min, v_max].

    A zero velocity stays zero (it has no direction to scale along); non-finite rows become zero.
    """
    finite = np.isfinite(vel_m_s)
    v = vel_m_s if finite.all() else np.where(finite.all(-1, keepdims=True), vel_m_s, 0.0)
    speed = norm(v)
    target = np.minimum(np.maximum(speed, v_min_m_s), v_max_m_s)
    scale = np.where(speed > _EPS, target / np.maximum(speed, _EPS), 0.0)
    return v * scale[:, None]


def late_speed_cap(
    vel_m_s: np.ndarray, slot_vel_m_s: np.ndarray, cap_m_s: np.ndarray
) -> np.ndarray:
    """Late peer data (agent.peer_age): each row's velocity relative to its slot's velocity
    scaled down to at most `cap_m_s` (B,); rows within their cap are returned bit for bit."""
    rel = vel_m_s - slot_vel_m_s
    speed = norm(rel)
    over = speed > cap_m_s
    if not over.any():
        return vel_m_s
    scale = np.where(over, cap_m_s / np.maximum(speed, _EPS), 1.0)
    return np.where(over[:, None], slot_vel_m_s + rel * scale[:, None], vel_m_s)


@dataclass(frozen=True)
class ControlInput:
    """Everything `control` reads for B agents (see the module docstring for shapes)."""

    pos_m: np.ndarray  # (B, 3) own position
    vel_m_s: np.ndarray  # (B, 3) own velocity state v_b (the last commanded velocity)
    error_m: np.ndarray  # (B, 3) D_i = P_ideal - P
    structure_vel_m_s: np.ndarray  # (B, 3) V_c of the agent's virtual-structure estimate
    dest_error_m: np.ndarray  # (B, 3) D_dest of Eq 16 (used by the `paper` law only)
    peer_pos_m: np.ndarray  # (B, K, 3)
    peer_vel_m_s: np.ndarray  # (B, K, 3)
    neighbours: np.ndarray  # (B, K) bool
    risk_agents: np.ndarray  # (B, K) bool
    obstacle_points_m: np.ndarray  # (B, O, 3)
    risk_obstacles: np.ndarray  # (B, O) bool
    sensed_obstacles: np.ndarray  # (B, O) bool: every known obstacle point (for braking)
    escape_preference: np.ndarray  # (B, 3) unit vectors
    ids: np.ndarray | None = None  # (B,) own agent ids (to part coincident pairs)
    peer_ids: np.ndarray | None = None  # (B, K) the peers' ids
    # (B, K) metres added to the exclusion radius and the braking margin of neighbours whose
    # data is older than nominal (agent.peer_age); None: every neighbour is on time.
    peer_spread_m: np.ndarray | None = None
    # (B,) cap on the speed relative to the slot's velocity while a neighbour is late; None: none.
    late_speed_cap_m_s: np.ndarray | None = None


def control(inp: ControlInput, cfg: AlgorithmConfig) -> tuple[np.ndarray, np.ndarray]:
    """One tick of Algorithm 1 for B agents: (new velocity (B, 3), mode (B,) int8)."""
    v_form = formation_velocity(
        cfg.formation_law,
        inp.vel_m_s,
        inp.error_m,
        inp.structure_vel_m_s,
        inp.dest_error_m,
        cfg,
    )
    mode = select_mode(inp.risk_agents, inp.risk_obstacles)
    avoid = mode == Mode.AVOIDANCE
    v_new = v_form
    spread = inp.peer_spread_m
    if avoid.any():
        f_obs = obstacle_repulsion(
            inp.pos_m,
            inp.obstacle_points_m,
            inp.risk_obstacles,
            cfg.obstacle_radius_m,
            cfg.w_obstacle,
            cfg.obstacle_repulsion,
        )
        f_sep = separation(
            inp.pos_m,
            inp.peer_pos_m,
            inp.risk_agents,
            cfg.exclusion_radius_m if spread is None else cfg.exclusion_radius_m + spread,
            cfg.w_separation,
            inp.ids,
            inp.peer_ids,
        )
        f_coh = cohesion(inp.pos_m, inp.peer_pos_m, inp.neighbours, cfg.w_cohesion)
        f_ali = alignment(inp.vel_m_s, inp.peer_vel_m_s, inp.neighbours, cfg.w_alignment)
        f_esc = escape(v_form, f_obs + f_sep, inp.escape_preference, cfg.w_escape)
        v_avoid = avoidance_velocity(
            cfg.avoidance_law, inp.vel_m_s, f_obs, f_sep, f_coh, f_ali, f_esc, cfg.w_adjust
        )
        v_new = np.where(avoid[:, None], v_avoid, v_form)
    v = clamp_speed(smooth(inp.vel_m_s, v_new, cfg.alpha), cfg.v_min_m_s, cfg.v_max_m_s)
    if inp.late_speed_cap_m_s is not None:
        v = late_speed_cap(v, inp.structure_vel_m_s, inp.late_speed_cap_m_s)
    if cfg.brake_accel_m_s2 > 0.0:
        # Peers first, obstacles last: the obstacle limit is the one that must hold.
        v = brake(
            v,
            inp.pos_m,
            inp.peer_pos_m,
            inp.neighbours,
            inp.peer_vel_m_s,
            cfg.brake_accel_m_s2,
            cfg.brake_margin_agent_m if spread is None else cfg.brake_margin_agent_m + spread,
        )
        v = brake(
            v,
            inp.pos_m,
            inp.obstacle_points_m,
            inp.sensed_obstacles,
            None,
            cfg.brake_accel_m_s2,
            cfg.brake_margin_m,
        )
        v = clamp_speed(v, 0.0, cfg.v_max_m_s)  # braking may slow below v_min, never above max
    return v, mode
