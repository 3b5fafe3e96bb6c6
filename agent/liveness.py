"""Liveness rules (documented additions, docs/algorithm.md "Liveness"): batch-first and pure.

- The structure's bounded wait (`[algorithm] bounded_wait`): Eq 18's restore term holds the
  virtual structure back for agents that lag. Once it has been held for `bounded_wait_s`, the
  agents whose formation error exceeds `lag_m` no longer count in the mean error: the
  structure advances with those formed and the others catch up. The wait ends (and its clock
  restarts) when no known agent lags any more. Likewise the first formation: `form_wait_s`
  after the structure exists, the route's target replaces the virtual one (section 3.2) even
  if the formation has not been complete yet.
- Stuck detection and escape (`[algorithm] stuck_escape`): an agent is stuck when, for
  `stuck_after_s`, it has been near an obstacle (a known point within the obstacle boundary)
  without progress towards its slot. Progress is either its distance to the slot dropping
  `stuck_progress_m` below the best since the last progress, or its own displacement since then,
  along the direction to the slot, reaching `stuck_progress_m` (it follows a slot that moves on).
  An agent whose slot is itself blocked, within the obstacle boundary of a known obstacle point
  while the structure carries it on (the slot moves at over `SLOT_MOVING_M_S`), is not stuck:
  the structure moves the slot out and the paper's modes resolve it. A stuck agent follows the
  boundary of one obstacle part (Bug family), first the nearest one's, and keeps it until
  another part comes nearer and within the exclusion radius (`followed_part`: parts closer
  together than that are one obstacle; a wider gap leaves the agent on its own part, so it
  passes the gap instead of circling a ring of parts): horizontally along the surface on one
  turning side, at `escape_standoff_m` from it, at `escape_speed_m_s`. It leaves when its
  slot lies on the open side of that surface (the direction to the slot points away from the
  obstacle, and into none of the other known surfaces within the obstacle boundary) and the
  face where the episode started no longer stands between the agent and its slot. An
  episode that has followed one side for its bound (`escape_max_s` at first) turns round at
  once and follows the other side for twice as long (a doubling search along the boundary, so
  each turn reaches past the farthest point of the one before); it does not hand the agent
  back to the paper's modes in between, since those have already failed there.
- Joining from a wide start (`[algorithm] rally_point`): an agent that has heard no peer since
  its start, once `init_wait_s` has passed (when Eq 3 would otherwise start a structure of its
  own), keeps no structure and heads for the rally point every agent knows from the mission
  (the centre of the start area, `[agents] start_centre_m`), with Algorithm 1's avoidance as
  usual, until it hears a peer; then Eq 3 starts its structure and consensus joins it to the
  group's. If it reaches the rally point (within twice the formation tolerance) and still hears
  nobody, the others have left: it starts its own structure there and flies the route. An
  agent that has heard a peer before and loses them keeps its structure and flies on as
  before: the rally point is for the never-heard only (`never_heard`).

Shapes: ego arrays (B,) and (B, 3); peer arrays (B, K, 3) with a (B, K) mask; obstacle points
(B, O, 3) with a (B, O) mask. No I/O, no clocks, no logging.

This module imports numpy, the standard library and protocol's pure type modules only. It is about
500 lines: the three rules share their geometry (nearest points, surface frames, parts).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from agent.kernel import ControlInput, brake, clamp_speed, separation, smooth
from protocol.scenario import AlgorithmConfig
from protocol.types import Mode

__all__ = [
    "LEAVE_COS",
    "SLOT_MOVING_M_S",
    "EscapeState",
    "WaitState",
    "any_lagging",
    "boundary_velocity",
    "choose_side",
    "escape_command",
    "escape_tick",
    "followed_part",
    "nearest_point",
    "open_toward",
    "past_hit",
    "never_heard",
    "rally_input",
    "restore_error",
    "update_escape",
    "update_wait",
]

_EPS = 1e-9
LEAVE_COS = 0.7
"""An escape ends when the direction to the slot is within acos(0.7) = 46 degrees of the
surface's outward normal: the slot lies clearly on the open side, and the straight way to it
leaves the surface (with 0.3, 73 degrees, agents leaving at a corner cut back past it at 0.9 m)."""
SLOT_MOVING_M_S = 0.5
"""A slot moving faster than this is carried on by the structure (the bounded wait's own
threshold for a structure that is not held)."""


@dataclass(frozen=True)
class WaitState:
    """Per row: how long the structure has been held (s), and whether it has stopped waiting."""

    held_s: np.ndarray
    released: np.ndarray

    @classmethod
    def empty(cls, rows: int) -> WaitState:
        return cls(held_s=np.zeros(rows), released=np.zeros(rows, dtype=np.bool_))


@dataclass(frozen=True)
class EscapeState:
    """Per row: the stuck detector (best distance to the slot since the last progress, the
    agent's position at the last progress, NaN before the first tick, time without progress
    near an obstacle) and the escape episode (side +1 left / -1 right / 0 none, the time on
    that side, the bound after which it turns round, the hit point where it started with
    that surface's horizontal outward normal, and the obstacle part it follows, -1 none)."""

    best_m: np.ndarray
    anchor_m: np.ndarray
    since_s: np.ndarray
    side: np.ndarray
    elapsed_s: np.ndarray
    limit_s: np.ndarray
    hit_m: np.ndarray
    hit_normal: np.ndarray
    part: np.ndarray

    @classmethod
    def empty(cls, rows: int) -> EscapeState:
        return cls(
            best_m=np.full(rows, np.inf),
            anchor_m=np.full((rows, 3), np.nan),
            since_s=np.zeros(rows),
            side=np.zeros(rows, dtype=np.int8),
            elapsed_s=np.zeros(rows),
            limit_s=np.zeros(rows),
            hit_m=np.zeros((rows, 3)),
            hit_normal=np.zeros((rows, 3)),
            part=np.full(rows, -1, dtype=np.int64),
        )


# The bounded wait ----------------------------------------------------------------------------
def restore_error(
    peer_error_m: np.ndarray,
    known: np.ndarray,
    own_error_m: np.ndarray,
    released: np.ndarray,
    lag_m: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(mean formation error Eq 18 restores, whether any counted agent lags): (B, 3), (B,).

    The mean is over the own error and the `known` peers' errors; in a `released` row the
    agents whose error exceeds `lag_m` are left out (the mean of none is zero)."""
    peer_lag, own_lag = _lags(peer_error_m, known, own_error_m, lag_m)
    count_peer = known & ~(released[:, None] & peer_lag)
    count_own = ~(released & own_lag)
    w = count_peer.astype(np.float64)
    total = np.einsum("bk,bki->bi", w, peer_error_m) + np.where(
        count_own[:, None], own_error_m, 0.0
    )
    n = w.sum(axis=1) + count_own
    mean = total / np.maximum(n, 1.0)[:, None]
    return mean, peer_lag.any(axis=1) | own_lag


def any_lagging(
    peer_error_m: np.ndarray, known: np.ndarray, own_error_m: np.ndarray, lag_m: float
) -> np.ndarray:
    """(B,) whether any counted agent lags: `restore_error`'s second value, without its mean."""
    peer_lag, own_lag = _lags(peer_error_m, known, own_error_m, lag_m)
    return peer_lag.any(axis=1) | own_lag


def _lags(
    peer_error_m: np.ndarray, known: np.ndarray, own_error_m: np.ndarray, lag_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """((B, K) known peers whose error exceeds `lag_m`, (B,) whether the own error does)."""
    lag2 = lag_m**2
    peer_lag = known & (np.einsum("bki,bki->bk", peer_error_m, peer_error_m) > lag2)
    return peer_lag, np.einsum("bi,bi->b", own_error_m, own_error_m) > lag2


def update_wait(
    state: WaitState, held: np.ndarray, lagging: np.ndarray, dt_s: float, bound_s: float
) -> WaitState:
    """One tick of the wait clock. `held` (B,): the structure moves at under half the speed
    its target asks; `lagging` (B,): some known agent's error exceeds the lag bound. A row is
    released once it has been held for `bound_s` while agents lag, and stays released until
    none lags; the clock runs only while held and restarts whenever it is not."""
    held_s = np.where(held & lagging, state.held_s + dt_s, 0.0)
    released = (state.released | (held_s >= bound_s)) & lagging
    held_s = np.where(released, 0.0, held_s)
    return WaitState(held_s=held_s, released=released)


# Joining from a wide start ---------------------------------------------------------------------
def never_heard(heard: np.ndarray, members: np.ndarray, enabled: bool) -> np.ndarray:
    """(B,) rows that wait for a peer before starting a structure: the rule is `enabled`, the
    row has heard no peer since its start (`heard` is sticky: a peer lost in mid-flight does
    not clear it) and its formation has other members."""
    return enabled & ~heard & (members > 1)


def rally_input(
    pos_m: np.ndarray,
    error_m: np.ndarray,
    slot_vel_m_s: np.ndarray,
    rallying: np.ndarray,
    rally_m: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """(D_i, V_i) for Algorithm 1: for `rallying` rows the rally point stands in for the slot,
    still (the agent flies Eq 15 to it and avoids as usual); other rows keep theirs."""
    r = rallying[:, None]
    return np.where(r, rally_m - pos_m, error_m), np.where(r, 0.0, slot_vel_m_s)


# Stuck detection and escape --------------------------------------------------------------------
def nearest_point(
    pos_m: np.ndarray, points_m: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(nearest masked point (B, 3), its distance (B,), inf where there is none)."""
    point, d, _ = _nearest(pos_m, points_m, mask)
    return point, d


def _nearest(
    pos_m: np.ndarray, points_m: np.ndarray, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`nearest_point` and the point's column (B,), -1 where there is none."""
    if points_m.shape[1] == 0:
        rows = pos_m.shape[0]
        return np.zeros_like(pos_m), np.full(rows, np.inf), np.full(rows, -1, dtype=np.int64)
    d2 = np.where(mask, ((points_m - pos_m[:, None, :]) ** 2).sum(-1), np.inf)
    k = np.argmin(d2, axis=1)
    rows = np.arange(pos_m.shape[0])
    d = np.sqrt(d2[rows, k])
    return points_m[rows, k], d, np.where(np.isfinite(d), k, -1)


def followed_part(
    part: np.ndarray,
    pos_m: np.ndarray,
    points_m: np.ndarray,
    mask: np.ndarray,
    nearest: np.ndarray,
    d_nearest_m: np.ndarray,
    join_m: float,
) -> np.ndarray:
    """(B,) the obstacle part (column) an escaping row follows: the one it followed (`part`)
    while that part is still known, unless another part comes nearer than it and within
    `join_m`. Parts between which the followed boundary passes closer than `join_m` are
    thereby one obstacle, followed as one (Bug family); through a wider gap the agent keeps
    following its own part round, out of a ring of parts whose gaps it can pass. A row that
    follows nothing (-1), or whose part is no longer known, takes the nearest (`nearest`, at
    `d_nearest_m`)."""
    if points_m.shape[1] == 0:  # no obstacle points at all: nothing to keep following
        return np.asarray(nearest)
    rows = np.arange(pos_m.shape[0])
    k = np.clip(part, 0, None)
    known = (part >= 0) & mask[rows, k]
    d_part = np.where(known, np.linalg.norm(points_m[rows, k] - pos_m, axis=-1), np.inf)
    switch = ~known | ((nearest != part) & (d_nearest_m < np.minimum(d_part, join_m)))
    return np.where(switch, nearest, part)


def _surface_frame(pos_m: np.ndarray, point_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(horizontal unit normal away from the surface point, horizontal distance to it)."""
    diff = pos_m - point_m
    diff[:, 2] = 0.0
    d = np.linalg.norm(diff, axis=-1)
    return diff / np.maximum(d, _EPS)[:, None], d


def choose_side(
    pos_m: np.ndarray, point_m: np.ndarray, goal_m: np.ndarray, preferred: np.ndarray
) -> np.ndarray:
    """The turning side (B,) int8, +1 left (counter-clockwise seen from above around the
    obstacle) or -1 right: the side on which the tangent leads toward the goal vector
    `goal_m`; head on (tangent component under a fifth of it), the side of `preferred`."""
    n, _ = _surface_frame(pos_m, point_m)
    left = np.stack([-n[:, 1], n[:, 0], np.zeros_like(n[:, 0])], -1)
    g = goal_m.copy()
    g[:, 2] = 0.0
    along = (left * g).sum(-1)
    head_on = np.abs(along) < 0.2 * np.linalg.norm(g, axis=-1)
    along = np.where(head_on, (left * preferred).sum(-1), along)
    return np.where(along >= 0.0, 1, -1).astype(np.int8)


def boundary_velocity(
    pos_m: np.ndarray,
    point_m: np.ndarray,
    goal_m: np.ndarray,
    side: np.ndarray,
    speed_m_s: float,
    standoff_m: float,
    gain: float,
) -> np.ndarray:
    """Boundary following (B, 3): `speed_m_s` along the surface's horizontal tangent on `side`,
    plus `gain` (standoff - distance) along the normal (clamped to the speed) to keep the
    standoff; vertically `gain` times the goal vector's height, clamped to the speed. A row
    right above or below its point (no horizontal normal) heads for the goal instead."""
    n, d = _surface_frame(pos_m, point_m)
    left = np.stack([-n[:, 1], n[:, 0], np.zeros_like(n[:, 0])], -1)
    radial = np.clip(gain * (standoff_m - d), -speed_m_s, speed_m_s)
    v = speed_m_s * side[:, None] * left + radial[:, None] * n
    v[:, 2] = np.clip(gain * goal_m[:, 2], -speed_m_s, speed_m_s)
    g_norm = np.linalg.norm(goal_m, axis=-1)
    toward = goal_m * (speed_m_s / np.maximum(g_norm, _EPS))[:, None]
    return np.where((d > 1e-3)[:, None], v, toward)


def open_toward(
    pos_m: np.ndarray, goal_m: np.ndarray, points_m: np.ndarray, mask: np.ndarray, radius_m: float
) -> np.ndarray:
    """(B,) whether the goal vector `goal_m` leaves the obstacles: horizontally, it lies within
    acos(LEAVE_COS) of the nearest known point's outward normal and heads into none of the
    other known points within `radius_m` (in a concave corner the nearest face alone would
    call the way into the other face open). True where no point is known."""
    _, d_near = nearest_point(pos_m, points_m, mask)
    away = pos_m[:, None, :] - points_m
    away[..., 2] = 0.0
    g = goal_m.copy()
    g[:, 2] = 0.0
    d = np.linalg.norm(away, axis=-1)
    cos = np.einsum("bki,bi->bk", away, g) / np.maximum(
        d * np.linalg.norm(g, axis=-1)[:, None], _EPS
    )
    d3 = np.linalg.norm(pos_m[:, None, :] - points_m, axis=-1)
    nearest = mask & (d3 <= d_near[:, None])
    around = mask & (d3 <= radius_m)
    leaves = (nearest & (cos > LEAVE_COS)).any(axis=1)
    into = (around & (cos < 0.0)).any(axis=1)
    return ~np.isfinite(d_near) | (leaves & ~into)


def past_hit(state: EscapeState, pos_m: np.ndarray, goal_m: np.ndarray) -> np.ndarray:
    """(B,) for escaping rows, whether the surface that stopped the agent (its hit point and
    normal) no longer stands between it and its slot: the goal vector `goal_m` no longer points
    into that face (horizontally), or the agent has passed beyond the face's plane. True for
    rows that are not escaping. Without it, a face met in a concave corner, or a wall a little
    farther than the obstacle boundary, would let the agent leave towards the face it came from."""
    n = state.hit_normal
    g = goal_m.copy()
    g[:, 2] = 0.0
    clear = np.einsum("bi,bi->b", g, n) >= 0.0
    beyond = np.einsum("bi,bi->b", pos_m - state.hit_m, n) <= 0.0
    return (state.side == 0) | clear | beyond


def update_escape(
    state: EscapeState,
    pos_m: np.ndarray,
    error_m: np.ndarray,
    near: np.ndarray,
    open_side: np.ndarray,
    start_side: np.ndarray,
    active: np.ndarray,
    slot_blocked: np.ndarray,
    dt_s: float,
    cfg: AlgorithmConfig,
) -> EscapeState:
    """One tick of the stuck detector and the escape episodes.

    `pos_m` (B, 3): the agent's position; `error_m` (B, 3): from it to its slot; `near` (B,):
    an obstacle point within the obstacle boundary; `open_side` (B,): the slot lies on the open
    side of the nearest surface; `start_side` (B,): the side an episode starting now takes (its
    geometry's choice); `active` (B,): rows with a structure; `slot_blocked` (B,): the slot is
    itself within an obstacle's boundary and moving on. Progress (module docstring): the
    distance to the slot `stuck_progress_m` below the best since the last progress, or the
    displacement since then along the direction to the slot `stuck_progress_m` or more. An
    agent within twice the formation tolerance of its slot, away from obstacles, or with a
    blocked slot, is never stuck."""
    dist_m = np.linalg.norm(error_m, axis=-1)
    toward = error_m / np.maximum(dist_m, _EPS)[:, None]
    advance = np.einsum("bi,bi->b", pos_m - state.anchor_m, toward)
    progress = (dist_m < state.best_m - cfg.stuck_progress_m) | ~(
        advance < cfg.stuck_progress_m  # NaN before the first tick: progress
    )
    calm = ~near | (dist_m <= 2.0 * cfg.formation_tolerance_m) | ~active | slot_blocked
    fresh = progress | calm
    best = np.where(fresh, dist_m, state.best_m)
    anchor = np.where(fresh[:, None], pos_m, state.anchor_m)
    since = np.where(fresh, 0.0, state.since_s + dt_s)
    escaping = state.side != 0
    elapsed = np.where(escaping, state.elapsed_s + dt_s, 0.0)
    done = escaping & (open_side | ~np.isfinite(dist_m) | ~active)
    turn = escaping & ~done & (elapsed >= state.limit_s)
    start = ~escaping & (since >= cfg.stuck_after_s) & near & ~open_side
    side = np.where(start, start_side, np.where(done, 0, np.where(turn, -state.side, state.side)))
    limit = np.where(start, cfg.escape_max_s, np.where(turn, 2.0 * state.limit_s, state.limit_s))
    reset = start | done
    return EscapeState(
        best_m=np.where(reset, dist_m, best),
        anchor_m=np.where(reset[:, None], pos_m, anchor),
        since_s=np.where(reset, 0.0, since),
        side=side.astype(np.int8),
        elapsed_s=np.where(reset | turn, 0.0, elapsed),
        limit_s=np.where(done, 0.0, limit),
        hit_m=state.hit_m,
        hit_normal=state.hit_normal,
        part=np.where(side == 0, -1, state.part),
    )


def escape_command(
    cmd_m_s: np.ndarray,
    mode: np.ndarray,
    side: np.ndarray,
    vel_m_s: np.ndarray,
    pos_m: np.ndarray,
    point_m: np.ndarray,
    goal_m: np.ndarray,
    peer_pos_m: np.ndarray,
    peer_vel_m_s: np.ndarray,
    neighbours: np.ndarray,
    risk_agents: np.ndarray,
    obstacle_points_m: np.ndarray,
    sensed: np.ndarray,
    cfg: AlgorithmConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Replace the command of escaping rows (side != 0) by boundary following plus Boids
    separation, smoothed, clamped and braked as Algorithm 1's own command; their mode is
    avoidance. Other rows keep `cmd_m_s` and `mode`."""
    on = side != 0
    if not on.any():
        return cmd_m_s, mode
    v_new = boundary_velocity(
        pos_m,
        point_m,
        goal_m,
        side,
        cfg.escape_speed_m_s,
        cfg.escape_standoff_m,
        cfg.w_from,
    )
    v_new = v_new + separation(
        pos_m, peer_pos_m, risk_agents, cfg.exclusion_radius_m, cfg.w_separation
    )
    v = clamp_speed(smooth(vel_m_s, v_new, cfg.alpha), cfg.v_min_m_s, cfg.v_max_m_s)
    if cfg.brake_accel_m_s2 > 0.0:
        v = brake(
            v,
            pos_m,
            peer_pos_m,
            neighbours,
            peer_vel_m_s,
            cfg.brake_accel_m_s2,
            cfg.brake_margin_agent_m,
        )
        v = brake(
            v, pos_m, obstacle_points_m, sensed, None, cfg.brake_accel_m_s2, cfg.brake_margin_m
        )
        v = clamp_speed(v, 0.0, cfg.v_max_m_s)
    out_mode = np.where(on, np.int8(Mode.AVOIDANCE), mode).astype(np.int8)
    return np.where(on[:, None], v, cmd_m_s), out_mode


def escape_tick(
    state: EscapeState,
    k: ControlInput,
    cmd_m_s: np.ndarray,
    mode: np.ndarray,
    active: np.ndarray,
    dt_s: float,
    cfg: AlgorithmConfig,
) -> tuple[EscapeState, np.ndarray, np.ndarray]:
    """One tick of the rule for the rows of `k` (Algorithm 1's input; `cmd_m_s`, `mode` its
    output): the new state, and the commands and modes with the escaping rows replaced."""
    if not k.sensed_obstacles.any() and not (state.side != 0).any():
        # No obstacle known and no escape under way: nothing is near, every way is open, no
        # episode starts and no command changes; only the progress clock runs.
        none, rows = np.zeros(k.pos_m.shape[0], dtype=np.bool_), k.pos_m.shape[0]
        state = update_escape(
            state, k.pos_m, k.error_m, none, ~none, np.zeros(rows, np.int8), active, none, dt_s, cfg
        )
        return state, cmd_m_s, mode
    point, d_obs, nearest = _nearest(k.pos_m, k.obstacle_points_m, k.sensed_obstacles)
    near = d_obs <= cfg.obstacle_radius_m
    _, d_slot = nearest_point(k.pos_m + k.error_m, k.obstacle_points_m, k.sensed_obstacles)
    moving = np.linalg.norm(k.structure_vel_m_s, axis=-1) > SLOT_MOVING_M_S
    slot_blocked = (d_slot <= cfg.obstacle_radius_m) & moving
    open_side = open_toward(
        k.pos_m, k.error_m, k.obstacle_points_m, k.sensed_obstacles, cfg.obstacle_radius_m
    ) & past_hit(state, k.pos_m, k.error_m)
    was = state.side != 0
    start_side = choose_side(k.pos_m, point, k.error_m, k.escape_preference)
    state = update_escape(
        state, k.pos_m, k.error_m, near, open_side, start_side, active, slot_blocked, dt_s, cfg
    )
    started = (~was & (state.side != 0))[:, None]
    if started.any():
        normal, _ = _surface_frame(k.pos_m, point)
        state = replace(
            state,
            hit_m=np.where(started, point, state.hit_m),
            hit_normal=np.where(started, normal, state.hit_normal),
            part=np.where(started[:, 0], nearest, state.part),
        )
    follow = point
    escaping = state.side != 0
    if escaping.any():
        part = followed_part(
            state.part,
            k.pos_m,
            k.obstacle_points_m,
            k.sensed_obstacles,
            nearest,
            d_obs,
            cfg.exclusion_radius_m,
        )
        part = np.where(escaping, part, -1)
        state = replace(state, part=part)
        rows = np.arange(part.shape[0])
        held = (part >= 0)[:, None]
        follow = np.where(held, k.obstacle_points_m[rows, np.clip(part, 0, None)], point)
    cmd, out_mode = escape_command(
        cmd_m_s,
        mode,
        state.side,
        k.vel_m_s,
        k.pos_m,
        follow,
        k.error_m,
        k.peer_pos_m,
        k.peer_vel_m_s,
        k.neighbours,
        k.risk_agents,
        k.obstacle_points_m,
        k.sensed_obstacles,
        cfg,
    )
    return state, cmd, out_mode
