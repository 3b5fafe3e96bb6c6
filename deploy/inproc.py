"""The in-process runner: the whole swarm in one process, each agent fed only what it would
receive in the distributed runtime.

Per frame: every vehicle's sensor is read; every agent receives the broadcasts its peers sent in
the previous frame from within the broadcast radius R (a KD-tree over the senders' broadcast
positions; the same rule the transport applies); the agents' logic runs once for all N rows
(`agent.brain.Brains`, the same code an agent process runs with one row); the world integrates
the commands, the obstacles and the wind. Deterministic for a given scenario and seed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from agent.brain import Brains, TickInput, TickOutput
from agent.tables import PeerState
from protocol.scenario import Scenario
from world.kinematics import VehicleLimits, ground_velocity, step_vehicles
from world.obstacles import ObstacleField
from world.recording import Recorder, Recording
from world.sensor import sense
from world.spawn import spawn
from world.wind import Wind

__all__ = ["InprocRun", "radius_pairs", "run_inproc"]

Progress = Callable[[int, int], None]


def radius_pairs(
    sender_pos_m: np.ndarray, receiver_pos_m: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(receiver rows, sender rows) of every pair within `radius_m`, self-pairs excluded,
    sorted by receiver, then sender."""
    if sender_pos_m.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    recv_tree, send_tree = cKDTree(receiver_pos_m), cKDTree(sender_pos_m)
    csr = recv_tree.sparse_distance_matrix(send_tree, radius_m, output_type="coo_matrix").tocsr()
    csr.sort_indices()
    rows = np.repeat(np.arange(csr.shape[0], dtype=np.int64), np.diff(csr.indptr))
    cols = csr.indices.astype(np.int64)
    keep = rows != cols
    return rows[keep], cols[keep]


@dataclass
class InprocRun:
    scenario: Scenario
    recording: Recording
    field: ObstacleField
    arrived: bool


def _arrived(brains: Brains, out: TickOutput, pos_m: np.ndarray, tol_m: float, r_m: float) -> bool:
    st = brains.structure
    if not st.formed.all() or (st.route_s_m < brains.route.length_m - 1e-6).any():
        return False
    centre = st.centre_m.mean(axis=0)
    near = np.linalg.norm(centre - brains.route.end_m) <= r_m
    return bool(near and np.linalg.norm(out.ideal_m - pos_m, axis=-1).max() <= tol_m)


def run_inproc(scenario: Scenario, progress: Progress | None = None) -> InprocRun:
    """Fly `scenario` with every agent in this process; returns the recording."""
    s = scenario
    dt = s.dt_s
    rng = np.random.default_rng(s.seed)
    pos, vel = spawn(s.agents, rng)
    wind = Wind.from_config(s.wind, np.random.default_rng([s.seed, 1]))
    field = ObstacleField.from_configs(s.obstacles)
    sensed_field = field.convex_parts()
    limits = VehicleLimits.from_config(s.vehicle)
    n = s.agents.count
    brains = Brains(np.arange(n), s.algorithm, s.formation, s.route, s.comms, dt, len(sensed_field))
    frames = int(round(s.run.max_duration_s / dt))
    meta = {
        "scenario": s.name,
        "seed": s.seed,
        "backend": "inproc",
        "route_end_m": list(s.route.end_m),
    }
    rec = Recorder(dt, meta)
    outbox: TickOutput | None = None
    alive = np.ones(n, dtype=np.bool_)
    w = wind.velocity_m_s(0.0, pos)
    arrived = False
    encountered = False
    tol = s.algorithm.formation_tolerance_m
    for k in range(frames + 1):
        now = k * dt
        points, mask = sense(sensed_field, pos, s.sensor.range_m)
        if outbox is None:
            rows = cols = np.zeros(0, dtype=np.int64)
            inbox = PeerState.none()
            in_pts, in_mask = points[:0], mask[:0]
        else:
            rows, cols = radius_pairs(outbox.broadcast.pos_m, pos, s.comms.broadcast_radius_m)
            inbox = outbox.broadcast
            in_pts, in_mask = outbox.obstacle_points_m[cols], outbox.obstacle_mask[cols]
        ground = ground_velocity(vel, w)
        out = brains.tick(
            TickInput(now, pos, ground, points, mask, rows, inbox, in_pts, in_mask, cols)
        )
        rec.append(
            positions_m=pos,
            velocities_m_s=ground,
            commands_m_s=out.command_m_s,
            modes=out.mode,
            ideal_m=out.ideal_m,
            centre_m=brains.structure.centre_m,
            heading_rad=brains.structure.heading_rad,
            wind_m_s=w,
            alive=alive,
        )
        if progress is not None:
            progress(k, frames)
        if s.run.stop_on_arrival and _arrived(brains, out, pos, tol, s.route.arrive_radius_m):
            arrived = True
            break
        complete = bool(np.linalg.norm(out.ideal_m - pos, axis=-1).max() <= tol)
        if s.run.stop_on_formation and complete:
            break
        if s.run.stop_after_recovery and len(field):
            near = bool(field.min_clearance(pos).min() <= s.algorithm.obstacle_radius_m)
            if encountered and not near and complete:
                break
            encountered |= near
        if k == frames:
            break
        w = wind.velocity_m_s(now, pos)
        pos, vel = step_vehicles(pos, vel, out.command_m_s, w, limits, dt)
        outbox = out
    return InprocRun(s, rec.finish(), field, arrived)
