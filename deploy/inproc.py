"""The in-process runner: the whole swarm in one process, each agent fed only what it would
receive in the distributed runtime.

Per frame: every vehicle's sensor is read and every agent's obstacle map merged in (`agent.chart`,
as an agent process does with its vehicle's readings); every agent receives the broadcasts its
peers sent in the previous frame from within the broadcast radius R (a KD-tree over the senders'
broadcast positions; the same rule the transport applies); the agents' logic runs once for all N
rows (`agent.brain.Brains`, the same code an agent process runs with one row); the world integrates
the commands, the obstacles and the wind (`world.world.World`, the same world the world node
drives, with the same stop rules). Deterministic for a given scenario and seed.

`lost` (agent id -> time, s) cuts agents off in mid-flight: from that time on an agent's
broadcasts reach nobody, its vehicle hovers and is recorded as not alive (as the world node
records an agent whose process has died), and the others are not told (no liveliness here: they
notice by the peer timeout).

Link impairment (`[comms]` latency, jitter, dropout, burst) is applied to each (sender, receiver)
delivery with the receive path's decisions (`protocol.impairment_batch`: the same function of
seed, sender, receiver and sequence number). A broadcast sent at tick t reaches the receivers
within the radius at tick t + 1 (the unimpaired delivery); its delay d there counts from that
tick, and it is used at the first tick at or after it, i.e. ceil(d / dt) ticks later: any delay
below one tick costs one tick, as in the agent process's delay heap under the lockstep clock
(`due_ticks` compares the same float sums, so a delay of exactly k ticks costs k + 1 at the ticks
where tick dt + d rounds up, there and here alike).
A message is offered to every receiver whose 27 neighbour cells (`protocol.cells`, size about R)
hold the sender's cell, as the processes' cell subscriptions deliver it, and used only if, when
it is due, its sender's broadcast position is within R of the receiver (the receive path's rule).
An unimpaired run takes the direct path, unchanged.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import fields, replace

import numpy as np
from scipy.spatial import cKDTree

from agent.brain import Brains, TickInput, TickOutput
from agent.chart import Chart
from agent.fence import Fence
from agent.tables import PeerState
from protocol.cells import cell_of, cell_size_for
from protocol.errors import ConfigError
from protocol.impairment import impairing_fields
from protocol.impairment_batch import BatchImpairment
from protocol.scenario import Scenario
from protocol.vec import norm
from world.world import Progress, RunResult, World

__all__ = ["Deliveries", "cell_pairs", "due_ticks", "radius_pairs", "run_inproc"]

_DENSE_PAIRS = 128 * 128  # senders x receivers up to which `radius_pairs` tests every pair


def radius_pairs(
    sender_pos_m: np.ndarray, receiver_pos_m: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(receiver rows, sender rows) of every pair within `radius_m`, self-pairs excluded,
    sorted by receiver, then sender."""
    if sender_pos_m.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    if sender_pos_m.shape[0] * receiver_pos_m.shape[0] <= _DENSE_PAIRS:
        # Few agents: every pair at once is cheaper than two trees. The tree's own test,
        # (dx^2 + dy^2) + dz^2 <= r^2, so both give the same pairs.
        d = receiver_pos_m[:, None, :] - sender_pos_m[None, :, :]
        d2 = d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2]
        rows, cols = np.nonzero(d2 <= radius_m * radius_m)
        keep = rows != cols
        return rows[keep], cols[keep]
    recv_tree, send_tree = cKDTree(receiver_pos_m), cKDTree(sender_pos_m)
    pairs = recv_tree.sparse_distance_matrix(send_tree, radius_m, output_type="ndarray")
    # Sorted by one key (receiver, then sender): cheaper than a sparse matrix's conversions.
    senders = sender_pos_m.shape[0]
    key = np.sort(pairs["i"].astype(np.int64) * senders + pairs["j"])
    rows, cols = np.divmod(key, senders)
    keep = rows != cols
    return rows[keep], cols[keep]


def cell_pairs(
    sender_pos_m: np.ndarray, receiver_pos_m: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(receiver rows, sender rows) of every pair whose cells are neighbours (the cells of
    `protocol.cells` for radius `radius_m`), self-pairs excluded: every pair within the radius
    and some beyond it, those the processes' cell subscriptions deliver."""
    size = cell_size_for(radius_m)
    rows, cols = radius_pairs(sender_pos_m, receiver_pos_m, 2.0 * math.sqrt(3.0) * size)
    recv_cell = np.asarray(cell_of(receiver_pos_m, size))
    send_cell = np.asarray(cell_of(sender_pos_m, size))
    near = np.abs(recv_cell[rows] - send_cell[cols]) <= 1
    keep = near.all(axis=1)
    return rows[keep], cols[keep]


class Deliveries:
    """The impaired deliveries in flight: which receiver gets which tick's broadcast of which
    sender, and at which tick (module docstring)."""

    def __init__(self, impairment: BatchImpairment, dt_s: float, radius_m: float) -> None:
        self.impairment = impairment
        self.dt_s = dt_s
        self.radius_m = radius_m
        # Per sent tick: (its outbox, due tick, receiver rows, sender rows) still in flight.
        self._flight: list[tuple[TickOutput, np.ndarray, np.ndarray, np.ndarray]] = []
        self.offered = 0
        self.dropped = 0

    def __len__(self) -> int:
        return sum(len(due) for _, due, _, _ in self._flight)

    def offer(self, outbox: TickOutput, rows: np.ndarray, cols: np.ndarray, tick: int) -> None:
        """Receivers `rows` got the broadcasts of senders `cols` of `outbox` at `tick`."""
        seq = outbox.broadcast.seq
        if cols.shape[0] == 0:
            return
        if (seq != seq[0]).any():
            raise ValueError("the in-process agents broadcast with one sequence number per tick")
        delay = self.impairment.decide(rows, cols, int(seq[0]))
        kept = ~np.isnan(delay)
        self.offered += int(cols.shape[0])
        self.dropped += int((~kept).sum())
        rows, cols, delay = rows[kept], cols[kept], delay[kept]
        if rows.shape[0] == 0:
            return
        self._flight.append((outbox, due_ticks(tick, delay, self.dt_s), rows, cols))

    def take(
        self, tick: int, pos_m: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, TickOutput | None]:
        """(receiver rows, rows of the combined outbox, combined outbox) due at `tick`, within
        the radius of each receiver at `pos_m`; sorted by receiver, sender, then sequence.
        None instead of an outbox when nothing is due."""
        parts, rest, offset = [], [], 0
        for outbox, due, rows, cols in self._flight:
            now = due <= tick
            if now.any():
                parts.append((outbox, rows[now], cols[now] + offset))
                offset += outbox.broadcast.sender.shape[0]
            if not now.all():
                rest.append((outbox, due[~now], rows[~now], cols[~now]))
        self._flight = rest
        if not parts:
            none = np.zeros(0, dtype=np.int64)
            return none, none, None
        combined = _concat_outboxes([p[0] for p in parts])
        rows = np.concatenate([p[1] for p in parts])
        idx = np.concatenate([p[2] for p in parts])
        near = norm(combined.broadcast.pos_m[idx] - pos_m[rows])
        keep = near <= self.radius_m
        rows, idx = rows[keep], idx[keep]
        b = combined.broadcast
        order = np.lexsort((b.seq[idx], b.sender[idx], rows))
        return rows[order], idx[order], combined


def due_ticks(tick: int, delay_s: np.ndarray, dt_s: float) -> np.ndarray:
    """The first tick j >= `tick` with j dt >= tick dt + delay (the delay heap's `due <= now`)."""
    due_s = tick * dt_s + delay_s
    j = tick + np.ceil(delay_s / dt_s).astype(np.int64)
    j = np.where((j - 1 >= tick) & ((j - 1) * dt_s >= due_s), j - 1, j)
    return np.where(j * dt_s < due_s, j + 1, j)


def _concat_outboxes(outs: list[TickOutput]) -> TickOutput:
    """The rows of several ticks' outputs one after the other (the broadcast and obstacles)."""
    if len(outs) == 1:
        return outs[0]
    b = [o.broadcast for o in outs]
    cat = {f.name: np.concatenate([getattr(x, f.name) for x in b]) for f in fields(PeerState)}
    return replace(
        outs[0],
        broadcast=PeerState(**cat),
        obstacle_points_m=np.concatenate([o.obstacle_points_m for o in outs]),
        obstacle_mask=np.concatenate([o.obstacle_mask for o in outs]),
    )


def _tick(
    brains: Brains,
    now_s: float,
    world: World,
    sensed: tuple[np.ndarray, np.ndarray],
    outbox: TickOutput | None,
    chart: Chart,
    heard: np.ndarray,
    deliveries: Deliveries | None = None,
) -> TickOutput:
    """One tick of every agent: its own vehicle, sensor and obstacle map, and the broadcasts its
    peers sent in the previous tick from within the broadcast radius (through `deliveries`
    when the links are impaired)."""
    points, mask = chart.merge(world.pos, *sensed)
    if outbox is not None:
        radius = world.s.comms.broadcast_radius_m
        if deliveries is None:
            rows, cols = radius_pairs(outbox.broadcast.pos_m, world.pos, radius)
        else:
            rows, cols = cell_pairs(outbox.broadcast.pos_m, world.pos, radius)
        if not heard.all():
            rows, cols = rows[heard[cols]], cols[heard[cols]]
        if deliveries is not None:
            deliveries.offer(outbox, rows, cols, world.tick + 1)
    if deliveries is not None:
        rows, cols, outbox = deliveries.take(world.tick + 1, world.pos)
    if outbox is None:
        rows = cols = np.zeros(0, dtype=np.int64)
        inbox = PeerState.none()
        in_pts, in_mask = points[:0], mask[:0]
    else:
        inbox = outbox.broadcast
        in_pts, in_mask = outbox.obstacle_points_m, outbox.obstacle_mask  # indexed by `cols`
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


def run_inproc(
    scenario: Scenario,
    progress: Progress | None = None,
    lost: Mapping[int, float] | None = None,
) -> RunResult:
    """Fly `scenario` with every agent in this process, its links impaired as its `[comms]`
    asks; the agents in `lost` are cut off from the given times on (module docstring)."""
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
        rally_m=s.agents.start_centre_m,
        fence=Fence.from_scenario(s),
    )
    alive = np.ones(n, dtype=np.bool_)
    chart = Chart.from_scenario(s)
    lost_at = np.full(n, np.inf)
    for i, t in (lost or {}).items():
        if not 0 <= int(i) < n:
            raise ConfigError("lost", f"agent ids in [0, {n})", i)
        lost_at[int(i)] = float(t)
    deliveries = None
    if impairing_fields(s.comms):
        impairment = BatchImpairment(s.comms, s.seed, np.arange(n))
        deliveries = Deliveries(impairment, s.dt_s, s.comms.broadcast_radius_m)
    outbox: TickOutput | None = None
    t0 = time.perf_counter()
    while True:
        now_s = (world.tick + 1) * s.dt_s
        alive = lost_at > now_s
        out = _tick(brains, now_s, world, world.sense(), outbox, chart, alive, deliveries)
        if not alive.all():
            out = replace(out, command_m_s=np.where(alive[:, None], out.command_m_s, 0.0))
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
