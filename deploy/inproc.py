"""The in-process runner: the whole swarm in one process, each agent fed only what it would
receive in the distributed runtime.

Per frame: every vehicle's sensor is read; every agent receives the broadcasts its peers sent in
the previous frame from within the broadcast radius R (a KD-tree over the senders' broadcast
positions; the same rule the transport applies); the agents' logic runs once for all N rows
(`agent.brain.Brains`, the same code an agent process runs with one row); the world integrates
the commands, the obstacles and the wind (`world.world.World`, the same world the world node
drives, with the same stop rules). Deterministic for a given scenario and seed.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from agent.brain import Brains, TickInput, TickOutput
from agent.fence import Fence
from agent.tables import PeerState
from protocol.errors import ConfigError
from protocol.impairment import impairing_fields
from protocol.scenario import Scenario
from world.world import Progress, RunResult, World

__all__ = ["radius_pairs", "refuse_impairment", "run_inproc"]


def refuse_impairment(scenario: Scenario) -> None:
    """Raise a ConfigError naming the first `[comms]` field that impairs delivery: this runner
    delivers every in-radius broadcast one tick later, so an impaired run would fly clean."""
    for name in impairing_fields(scenario.comms):
        raise ConfigError(
            f"scenario.comms.{name}",
            "no impairment with --backend inproc (it does not apply link impairment; "
            "use --backend processes)",
            getattr(scenario.comms, name),
        )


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


def _tick(
    brains: Brains,
    now_s: float,
    world: World,
    sensed: tuple[np.ndarray, np.ndarray],
    outbox: TickOutput | None,
) -> TickOutput:
    """One tick of every agent: its own vehicle and sensor, and the broadcasts its peers sent in
    the previous tick from within the broadcast radius."""
    points, mask = sensed
    if outbox is None:
        rows = cols = np.zeros(0, dtype=np.int64)
        inbox = PeerState.none()
        in_pts, in_mask = points[:0], mask[:0]
    else:
        radius = world.s.comms.broadcast_radius_m
        rows, cols = radius_pairs(outbox.broadcast.pos_m, world.pos, radius)
        inbox = outbox.broadcast
        in_pts, in_mask = outbox.obstacle_points_m[cols], outbox.obstacle_mask[cols]
    return brains.tick(
        TickInput(
            now_s=now_s,
            pos_m=world.pos,
            vel_m_s=world.ground_velocity(),
            sensed_points_m=points,
            sensed_mask=mask,
            inbox_rows=rows,
            inbox=inbox,
            inbox_points_m=in_pts,
            inbox_mask=in_mask,
            inbox_index=cols,
        )
    )


def run_inproc(scenario: Scenario, progress: Progress | None = None) -> RunResult:
    """Fly `scenario` with every agent in this process (refused if it asks for impairment)."""
    refuse_impairment(scenario)
    s = scenario
    world = World(s, {"scenario": s.name, "seed": s.seed, "backend": "inproc"}, progress=progress)
    n = s.agents.count
    brains = Brains(
        np.arange(n),
        s.algorithm,
        s.formation,
        s.route,
        s.comms,
        s.dt_s,
        world.readings,
        fence=Fence.from_scenario(s),
    )
    alive = np.ones(n, dtype=np.bool_)
    outbox: TickOutput | None = None
    t0 = time.perf_counter()
    while True:
        out = _tick(brains, (world.tick + 1) * s.dt_s, world, world.sense(), outbox)
        st = brains.structure
        ended = world.record(
            commands_m_s=out.command_m_s,
            modes=out.mode,
            ideal_m=out.ideal_m,
            centre_m=st.centre_m,
            heading_rad=st.heading_rad,
            route_done=brains.route_done(),
            alive=alive,
        )
        if ended:
            return world.result(wall_s=time.perf_counter() - t0)
        world.step(out.command_m_s)
        outbox = out
