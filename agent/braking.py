"""Braking first (a documented addition, docs/algorithm.md "Braking first"): batch-first and pure.

The braking-distance limit (agent.kernel.brake) bounds the *command's* closing speed towards
each known obstacle point by sqrt(2 a (d - margin)). A vehicle follows its command through a lag
and with a bounded acceleration whose norm is shared by every axis: a command that also asks for
a large change along the surface (the tangential escape's dive, a turn towards the slot) takes
most of that acceleration, and the vehicle brakes towards the surface far more slowly than the
limit assumes. Measured on the benchmark's `trap-0-0` (37 agents, a U): an agent closing on the
back wall at 3.2 m/s was commanded 0 m/s towards it and a 9.6 m/s dive along it; the vehicle
spent its acceleration on the dive, braked at 2-5 m/s^2 and stopped 0.45 m off the wall.

The rule: where the vehicle itself (its measured velocity) closes on a known obstacle point
faster than the braking limit allows there, the command asks for no change along that surface
until it no longer does: its part perpendicular to the direction of the point is replaced by
the measured velocity's, so that the whole change the command asks for, and the vehicle's whole
acceleration, goes to braking. Its part along the direction (already braked) is kept. Of several
such points, the one closed on fastest beyond its limit counts. Rows where the vehicle keeps to
the limit are returned bit for bit.

The sideways part so taken from the vehicle is braked in its turn (agent.kernel.brake, towards
every known point): it is the vehicle's own motion, which may close on a second surface faster
than that surface's limit. In an inner corner (measured on the paper's cross read upright, the
line's agent 1 under the junction of its two bars, closing on the upright's face at 5 m/s and on
the horizontal bar's underside at 4.4 m/s) the rule otherwise alternates between the two points,
and the one it does not brake keeps the measured closing speed: 0.81-0.82 m of clearance (two
seeds), 1.29-1.30 m with the second brake (docs/results.md, "Braking first in a corner").

That second brake is one projection over the obstacle points and the neighbours together
(`brake_joint`: every half-space {v : v.n_k - u_k <= sqrt(2 a (d_k - margin_k))}, the obstacle
points with the obstacle margin and u = 0, the peers with the agent margin and their measured
velocity u), not one after the other: the kept sideways part is the vehicle's own motion, and it
may point at a peer as well as at a surface (measured on `trap-0-0`, sensor only: two agents
escaping along one face of the U, the one behind closing on the face above its limit and on the
stopped one ahead, 0.98 m apart). Braked towards the obstacles and then the peers, the second
projection undoes the first (the same flight: three obstacle penetrations); in one projection
each pass removes the largest excess of either kind.

Shapes: (B, 3) rows, obstacle points (B, O, 3) with a (B, O) mask. Numpy only.
"""

from __future__ import annotations

import numpy as np

from agent.kernel import brake

__all__ = ["brake_first", "brake_joint"]

_EPS = 1e-9


def brake_joint(
    vel_m_s: np.ndarray,
    pos_m: np.ndarray,
    points_m: np.ndarray,
    mask: np.ndarray,
    margin_m: float,
    peer_pos_m: np.ndarray,
    peer_mask: np.ndarray,
    peer_vel_m_s: np.ndarray,
    peer_margin_m: float | np.ndarray,
    accel_m_s2: float,
) -> np.ndarray:
    """(B, 3) `vel_m_s` braked towards the masked obstacle points (B, O, 3) with `margin_m` and
    the masked peers (B, K, 3), moving at `peer_vel_m_s`, with `peer_margin_m` (one, or (B, K)),
    in one projection (agent.kernel.brake over both tables at once, each point its margin)."""
    rows, n_obs = pos_m.shape[0], points_m.shape[1]
    margins = np.empty((rows, n_obs + peer_pos_m.shape[1]))
    margins[:, :n_obs] = margin_m
    margins[:, n_obs:] = peer_margin_m
    return brake(
        vel_m_s,
        pos_m,
        np.concatenate([points_m, peer_pos_m], axis=1),
        np.concatenate([mask, peer_mask], axis=1),
        np.concatenate([np.zeros_like(points_m), peer_vel_m_s], axis=1),
        accel_m_s2,
        margins,
    )


def brake_first(
    cmd_m_s: np.ndarray,
    vel_m_s: np.ndarray,
    pos_m: np.ndarray,
    points_m: np.ndarray,
    mask: np.ndarray,
    accel_m_s2: float,
    margin_m: float,
    peers: tuple[np.ndarray, np.ndarray, np.ndarray, float | np.ndarray] | None = None,
) -> np.ndarray:
    """(B, 3) commands: `cmd_m_s` where the measured velocity `vel_m_s` keeps within the braking
    limit of every masked point; elsewhere its sideways part replaced by the measured one's,
    braked again towards every point and, given `peers` (positions (B, K, 3), mask (B, K),
    velocities (B, K, 3), margin), towards those peers in the same projection."""
    if points_m.shape[1] == 0 or not mask.any():
        return cmd_m_s
    diff = points_m - pos_m[:, None, :]
    d = np.linalg.norm(diff, axis=-1)
    n_hat = diff / np.maximum(d, _EPS)[..., None]
    allowed = np.sqrt(2.0 * accel_m_s2 * np.clip(d - margin_m, 0.0, None))
    closing = np.einsum("bki,bi->bk", n_hat, vel_m_s)
    excess = np.where(mask & (d > _EPS), closing - allowed, 0.0)
    worst = np.argmax(excess, axis=1)
    rows = np.arange(cmd_m_s.shape[0])
    over = excess[rows, worst] > 0.0
    if not over.any():
        return cmd_m_s
    n = n_hat[rows, worst]
    along = np.einsum("bi,bi->b", cmd_m_s, n)[:, None] * n
    sideways = vel_m_s - np.einsum("bi,bi->b", vel_m_s, n)[:, None] * n
    rule = np.flatnonzero(over)  # only these rows change; the others stay bit for bit
    out = cmd_m_s.copy()
    if peers is None:
        out[rule] = brake(
            (along + sideways)[rule],
            pos_m[rule],
            points_m[rule],
            mask[rule],
            None,
            accel_m_s2,
            margin_m,
        )
        return out
    peer_pos, peer_mask, peer_vel, peer_margin = peers
    if isinstance(peer_margin, np.ndarray):
        peer_margin = peer_margin[rule]
    out[rule] = brake_joint(
        (along + sideways)[rule],
        pos_m[rule],
        points_m[rule],
        mask[rule],
        margin_m,
        peer_pos[rule],
        peer_mask[rule],
        peer_vel[rule],
        peer_margin,
        accel_m_s2,
    )
    return out
