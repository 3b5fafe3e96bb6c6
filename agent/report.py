"""What an agent node tells others about itself: its broadcast, its status and its counters.

- `to_broadcast`: row 0 of a tick's output as the `AgentBroadcast` its peers receive;
- `StatusReporter`: owns the monitor publisher and, about once a second (on the monotonic
  clock), publishes an `AgentStatus` for monitors;
- `NodeStats`: the counters (drops by reason, deliveries, ticks, receive ages) that the status,
  the process summary and the benches read;
- `worse_status`: the state the peers are told, the worse of the node's and its vehicle's.
It reads `Brains`' tables, never changes them.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from agent.brain import Brains, TickOutput
from protocol.bus import Bus
from protocol.clock import Clock
from protocol.messages import AgentBroadcast, AgentStatus, encode

__all__ = ["NodeStats", "StatusReporter", "to_broadcast", "worse_status"]

STATUS_PERIOD_S = 1.0
STATUS_ORDER = ("ok", "degraded", "lost")


@dataclass
class NodeStats:
    """Counters a monitor shows: drops by reason, deliveries, ticks."""

    ticks: int = 0
    received: int = 0
    beyond_radius: int = 0
    impaired_drops: int = 0
    drops: Counter[str] = field(default_factory=Counter)
    last_log_s: float = 0.0
    in_radius_received: int = 0
    in_radius_gaps: int = 0  # sequence numbers missing from senders within R
    ages_s: list[float] = field(default_factory=list)  # receive age samples (realtime clock)


def worse_status(node_status: str, vehicle_status: str) -> str:
    """The worse of two states among "ok" < "degraded" < "lost"."""
    return max(node_status, vehicle_status, key=STATUS_ORDER.index)


def to_broadcast(out: TickOutput, tick: int, stamp_s: float, status: str) -> AgentBroadcast:
    """Row 0 of a tick's output as the agent's broadcast."""
    b = out.broadcast
    parts = np.flatnonzero(out.obstacle_mask[0])
    # `tolist()`: the same Python floats as `float()` on each element, in one call.
    points = out.obstacle_points_m[0, parts].tolist()
    obs = tuple((p, *xyz) for p, xyz in zip(parts.tolist(), points, strict=True))
    return AgentBroadcast(
        sender=int(b.sender[0]),
        seq=int(b.seq[0]),
        tick=tick,
        stamp_s=stamp_s,
        pos_m=tuple(b.pos_m[0].tolist()),
        vel_m_s=tuple(b.vel_m_s[0].tolist()),
        error_m=tuple(b.error_m[0].tolist()),
        centre_m=tuple(b.centre_m[0].tolist()),
        heading_rad=float(b.heading_rad[0]),
        mode=int(b.mode[0]),
        structure_ok=bool(b.structure_ok[0]),
        formed=bool(b.formed[0]),
        status=status,
        obstacles=obs,
    )


class StatusReporter:
    """Agent `agent_id`'s status on the monitor key `key`, about once a second."""

    def __init__(
        self, agent_id: int, bus: Bus, key: str, clock: Clock, neighbour_radius_m: float
    ) -> None:
        self.id = agent_id
        self.clock = clock
        self.neighbour_radius_m = neighbour_radius_m
        self._pub = bus.publisher(key)
        self._due_s = 0.0

    def report(
        self,
        tick: int,
        stamp_s: float,
        out: TickOutput,
        brains: Brains,
        stats: NodeStats,
        impaired_drops: int,
        status: str,
    ) -> None:
        """Publish the status of this tick if one is due."""
        now = self.clock.monotonic()
        if now < self._due_s:
            return
        self._due_s = now + STATUS_PERIOD_S
        pos = out.broadcast.pos_m[0]
        d = np.linalg.norm(brains.peers.entries.pos_m[0] - pos, axis=-1)
        near = int((brains.peers.valid[0] & (d <= self.neighbour_radius_m)).sum())
        msg = AgentStatus(
            agent=self.id,
            seq=stats.ticks,
            tick=tick,
            stamp_s=stamp_s,
            mode=int(out.mode[0]),
            error_m=float(np.linalg.norm(out.broadcast.error_m[0])),
            neighbours=near,
            peers=int(brains.peers.valid[0].sum()),
            received=stats.received,
            drops=sum(stats.drops.values()),
            beyond_radius=stats.beyond_radius,
            impaired_drops=impaired_drops,
            status=status,
        )
        self._pub.put(encode(msg))

    def close(self) -> None:
        self._pub.close()
