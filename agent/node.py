"""One UAV as one process: the agent node.

The node owns one row of `agent.brain.Brains` (its six tables and its structure estimate) and
talks only through the bus seam and the vehicle seam. Per tick it drains what arrived since the
last tick (peer broadcasts through the impairment model, its vehicle's state, missions,
membership changes), runs the kernel with B = 1, broadcasts its own state on its spatial cell's
key and sends its velocity command to its vehicle.

Radius-limited delivery: the node subscribes to the 27 spatial cells (size R) around its own
and, on top of that, drops any broadcast whose sender was farther than R: it never uses a peer
message from beyond R. A peer's bad message is dropped, counted by reason and logged at a limited
rate; it never reaches the tables.

Clocks: in `lockstep` the node answers each tick the world announces (its vehicle state carries
the tick number) and uses simulated time, so runs are reproducible; in `realtime` it ticks at the
control rate (scheduled on the monotonic clock) with the latest vehicle state, and stamps its
broadcasts and ages its peers' with the wall clock (`time.time`): on companion computers the hosts'
wall clocks are kept in step (chrony), their monotonic clocks have no common origin.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from agent.brain import Brains, TickOutput
from agent.tables import PeerState
from agent.vehicle import BusVehicle, Vehicle, VehicleError
from protocol.bus import Bus, Publisher, Subscription
from protocol.cells import cell_of, cell_size_for, neighbour_cells
from protocol.errors import PeerMessageError
from protocol.impairment import ImpairedInbox, LinkImpairment
from protocol.keys import Keys
from protocol.messages import (
    AgentBroadcast,
    AgentStatus,
    Mission,
    RunControl,
    VehicleState,
    VelocityCommand,
    decode,
    encode,
)
from protocol.scenario import RouteConfig, RouteKind, Scenario, Shape

__all__ = ["AgentNode", "NodeStats", "peer_state", "to_broadcast"]

log = logging.getLogger(__name__)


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


def peer_state(msgs: list[AgentBroadcast]) -> PeerState:
    """The broadcasts as the (M,) arrays the tables merge."""
    m = len(msgs)

    def vec(name: str) -> np.ndarray:
        return np.array([getattr(b, name) for b in msgs], dtype=np.float64).reshape(m, 3)

    return PeerState(
        sender=np.array([b.sender for b in msgs], dtype=np.int64),
        seq=np.array([b.seq for b in msgs], dtype=np.int64),
        stamp_s=np.array([b.stamp_s for b in msgs], dtype=np.float64),
        pos_m=vec("pos_m"),
        vel_m_s=vec("vel_m_s"),
        error_m=vec("error_m"),
        centre_m=vec("centre_m"),
        heading_rad=np.array([b.heading_rad for b in msgs], dtype=np.float64),
        mode=np.array([b.mode for b in msgs], dtype=np.int8),
        structure_ok=np.array([b.structure_ok for b in msgs], dtype=np.bool_),
        formed=np.array([b.formed for b in msgs], dtype=np.bool_),
    )


def readings(
    obstacles: tuple[tuple[int, float, float, float], ...], capacity: int
) -> tuple[np.ndarray, np.ndarray]:
    """Obstacle readings (part id, x, y, z) as (capacity, 3) points and a (capacity,) mask."""
    pts, mask = np.zeros((capacity, 3)), np.zeros(capacity, dtype=np.bool_)
    for part, x, y, z in obstacles:
        if 0 <= part < capacity:
            pts[part] = (x, y, z)
            mask[part] = True
    return pts, mask


def to_broadcast(out: TickOutput, tick: int, stamp_s: float, status: str) -> AgentBroadcast:
    """Row 0 of a tick's output as the agent's broadcast."""
    b = out.broadcast
    obs = tuple(
        (int(p), *map(float, out.obstacle_points_m[0, p]))
        for p in np.flatnonzero(out.obstacle_mask[0])
    )
    return AgentBroadcast(
        sender=int(b.sender[0]),
        seq=int(b.seq[0]),
        tick=tick,
        stamp_s=stamp_s,
        pos_m=tuple(map(float, b.pos_m[0])),  # type: ignore[arg-type]
        vel_m_s=tuple(map(float, b.vel_m_s[0])),  # type: ignore[arg-type]
        error_m=tuple(map(float, b.error_m[0])),  # type: ignore[arg-type]
        centre_m=tuple(map(float, b.centre_m[0])),  # type: ignore[arg-type]
        heading_rad=float(b.heading_rad[0]),
        mode=int(b.mode[0]),
        structure_ok=bool(b.structure_ok[0]),
        formed=bool(b.formed[0]),
        status=status,
        obstacles=obs,  # type: ignore[arg-type]
    )


class AgentNode:
    """The agent `agent_id` of `scenario`, on `bus`. `run()` returns when the world says done."""

    def __init__(
        self,
        agent_id: int,
        scenario: Scenario,
        bus: Bus,
        *,
        swarm: str = "default",
        obstacle_capacity: int = 64,
        clock: str = "lockstep",
        now: Callable[[], float] = time.monotonic,
        vehicle: Vehicle | None = None,
        wall: Callable[[], float] = time.time,
    ) -> None:
        s = scenario
        self.id = agent_id
        self.scenario = s
        self.bus = bus
        self.keys = Keys(swarm)
        self.clock = clock
        self.now = now  # monotonic: scheduling, timeouts
        # Realtime stamps and ages: the wall clock, which companion computers keep in step
        # (chrony, GPS or the ground station); monotonic clocks of two hosts share no origin.
        self.wall = wall
        self.dt_s = s.dt_s
        self.capacity = obstacle_capacity
        self.radius_m = s.comms.broadcast_radius_m
        self.cell_size_m = cell_size_for(self.radius_m)
        self.brains = Brains(
            np.array([agent_id]),
            s.algorithm,
            s.formation,
            s.route,
            s.comms,
            self.dt_s,
            obstacle_capacity,
        )
        self.brains.set_members(np.array([agent_id]))
        self.inbox: ImpairedInbox[AgentBroadcast] = ImpairedInbox(
            LinkImpairment.from_config(s.comms, s.seed), agent_id
        )
        self.stats = NodeStats()
        self.members: set[int] = {agent_id}
        self.status = "ok"
        self.done = False
        self._cell: tuple[int, int, int] | None = None
        self._peer_subs: dict[tuple[int, int, int], Subscription] = {}
        self._publisher: Publisher | None = None
        self._mission_sub = bus.subscribe(self.keys.mission(), capacity=16)
        self._control_sub = bus.subscribe(self.keys.control(), capacity=16)
        self._watch = bus.watch(self.keys.alive_all())
        self._token = bus.token(self.keys.alive(agent_id))
        self._last_state: VehicleState | None = None
        self._cmd_seq = 0
        self._status_pub = bus.publisher(self.keys.monitor_agent(agent_id))
        self._last_seq: dict[int, int] = {}
        self._key_ids: dict[str, int] = {}  # peer key -> sender id (keys repeat every tick)
        self._held: list[AgentBroadcast] = []
        self._tick = -1
        self._last_answered = -1
        # Nothing in a flight is farther from the origin than this (a bound for plausibility).
        self._extent_m = 1e6
        self._status_due_s = 0.0
        self.vehicle: Vehicle = vehicle or BusVehicle(
            agent_id, bus, self.keys, extent_m=self._extent_m, drop=self._drop
        )
        self.started = False
        self.holding = False
        self._hold_seq = -1

    # Receiving --------------------------------------------------------------------------------
    def _drop(self, reason: str, detail: str) -> None:
        self.stats.drops[reason] += 1
        t = self.now()
        if t - self.stats.last_log_s > 5.0:
            self.stats.last_log_s = t
            log.warning(
                "agent %d dropped a message (%s: %s); drops so far %s",
                self.id,
                reason,
                detail,
                dict(self.stats.drops),
            )

    def _decode(self, data: bytes, kind: type, key: str) -> object | None:
        try:
            return decode(data, kind)
        except PeerMessageError as exc:
            self._drop(exc.reason, f"{key}: {exc.detail}")
            return None

    def _follow_cell(self, pos_m: np.ndarray) -> None:
        """Subscribe to the 27 cells around our own and publish on our own cell's key."""
        cell = tuple(int(c) for c in cell_of(pos_m, self.cell_size_m))
        if cell == self._cell:
            return
        wanted = set(neighbour_cells(cell))  # type: ignore[arg-type]
        for c in list(self._peer_subs):
            if c not in wanted:
                self._peer_subs.pop(c).close()
        for c in wanted:
            if c not in self._peer_subs:
                self._peer_subs[c] = self.bus.subscribe(self.keys.peer_cell_sub(c))
        if self._publisher is not None:
            self._publisher.close()
        self._publisher = self.bus.publisher(self.keys.peer(cell, self.id))
        self._cell = cell  # type: ignore[assignment]

    def _receive_peers(self, sim_now_s: float, pos_m: np.ndarray) -> list[AgentBroadcast]:
        for sub in self._peer_subs.values():
            for key, data in sub.drain():
                key_id = self._key_ids.get(key)
                if key_id is None:
                    try:
                        _, key_id = self.keys.parse_peer(key)
                    except PeerMessageError as exc:
                        self._drop(exc.reason, key)
                        continue
                    if len(self._key_ids) > 4096:  # keys of departed or moving peers
                        self._key_ids.clear()
                    self._key_ids[key] = key_id
                if key_id == self.id:
                    continue
                msg = self._decode(data, AgentBroadcast, key)
                if not isinstance(msg, AgentBroadcast):
                    continue
                if msg.sender != key_id:
                    self._drop("spoofed", f"{key} carries sender {msg.sender}")
                    continue
                if not self._plausible(msg):
                    self._drop("implausible", f"{key}: values beyond any flight")
                    continue
                self.stats.received += 1
                self.inbox.offer(msg.sender, msg.seq, msg, sim_now_s)
        out = []
        st = self.stats
        own = (float(pos_m[0]), float(pos_m[1]), float(pos_m[2]))
        ready = self._held + self.inbox.drain(sim_now_s)
        self._held = []
        for msg in ready:
            if msg.sender not in self.members:
                continue  # departed (or not yet announced): not a member of the formation
            if self.clock == "lockstep" and msg.tick >= self._tick:
                self._held.append(msg)  # sent for this tick by a faster peer: next tick's news
                continue
            if math.dist(msg.pos_m, own) > self.radius_m:
                st.beyond_radius += 1
                self._last_seq.pop(msg.sender, None)
                continue
            last = self._last_seq.get(msg.sender)
            if last is not None and msg.seq > last + 1:
                st.in_radius_gaps += msg.seq - last - 1
            if last is None or msg.seq > last:
                self._last_seq[msg.sender] = msg.seq
            st.in_radius_received += 1
            if self.clock == "realtime" and len(st.ages_s) < 50_000:
                st.ages_s.append(self.wall() - msg.stamp_s)
            out.append(msg)
        return out

    def _plausible(self, msg: AgentBroadcast) -> bool:
        """Finite is not enough: a peer's values must be ones a flight can have."""
        limit = self._extent_m
        return (
            0 <= msg.sender < self.scenario.agents.count
            and max(map(abs, msg.pos_m)) < limit
            and max(map(abs, msg.centre_m)) < limit
            and math.hypot(*msg.error_m) < limit
            and math.hypot(*msg.vel_m_s) < 10.0 * self.scenario.vehicle.max_speed_m_s
        )

    def _membership(self) -> None:
        changed = False
        for key, alive in self._watch.drain():
            try:
                i = self.keys.parse_alive(key)
            except PeerMessageError as exc:
                self._drop(exc.reason, key)
                continue
            if not 0 <= i < self.scenario.agents.count:
                self._drop("unknown_member", key)
                continue
            if alive and i not in self.members:
                self.members.add(i)
                changed = True
            elif not alive and i in self.members and i != self.id:
                self.members.discard(i)
                self.brains.drop_peers(np.array([i]))
                changed = True
        if changed:
            self.brains.set_members(np.array(sorted(self.members)))

    def _missions(self) -> None:
        for key, data in self._mission_sub.drain():
            msg = self._decode(data, Mission, key)
            if isinstance(msg, Mission):
                self.apply_mission(msg)
        for key, data in self._control_sub.drain():
            msg = self._decode(data, RunControl, key)
            if isinstance(msg, RunControl):
                self.apply_control(msg)

    def apply_control(self, msg: RunControl) -> None:
        """The run state from the world or an operator (see `RunControl`)."""
        if msg.state == "running":
            if not self.started:
                if self.clock == "lockstep" and msg.stamp_s <= 0.0:
                    return  # under lockstep the world starts the flight (with its tick 0 time)
                self.vehicle.start(msg.stamp_s)
                self.started = True
            elif self.holding and msg.seq > self._hold_seq:  # not a repeat of an old start
                self.holding = False
                self.vehicle.resume()
                log.info("agent %d: resuming", self.id)
        elif msg.state == "hold" and not self.holding:
            self.holding, self._hold_seq = True, msg.seq
            self.vehicle.hold()
            log.info("agent %d: holding", self.id)
        elif msg.state in ("land", "done"):
            self.done = True

    def apply_mission(self, m: Mission) -> None:
        """Switch shape, spacing or destination live (the operator's `skyflock mission`)."""
        b = self.brains
        form = b.formation
        if m.formation is not None:
            form = replace(form, shape=Shape(m.formation))
        if m.spacing_m is not None:
            form = replace(form, spacing_m=float(m.spacing_m))
        b.formation = form
        if m.destination_m is not None:
            from agent.route import Route

            cfg = RouteConfig(kind=RouteKind.POINT, destination_m=tuple(m.destination_m))  # type: ignore[arg-type]
            b.route = Route.from_config(cfg, b.route.lookahead_m)
            b.structure = replace(b.structure, route_s_m=np.zeros(1))
        b.set_members(b.members)
        log.info("agent %d: mission %s", self.id, m)

    # One tick -----------------------------------------------------------------------------
    def step(self, state: VehicleState) -> VelocityCommand:
        """Run one tick on the vehicle state `state`; publish broadcast and command."""
        tick = state.tick
        self._tick = tick
        sim_now = tick * self.dt_s if self.clock == "lockstep" else self.wall()
        pos = np.asarray(state.pos_m, dtype=np.float64)
        self._membership()
        self._missions()
        self._follow_cell(pos)
        peers = self._receive_peers(sim_now, pos)
        inbox = peer_state(peers)
        pts = np.zeros((len(peers), self.capacity, 3))
        pmask = np.zeros((len(peers), self.capacity), dtype=np.bool_)
        for k, p in enumerate(peers):
            if p.obstacles:  # most peers see none: their rows stay empty
                pts[k], pmask[k] = readings(p.obstacles, self.capacity)
        own_pts, own_mask = readings(state.obstacles, self.capacity)
        out = self.brains.tick(
            sim_now,
            pos[None],
            np.asarray(state.vel_m_s, dtype=np.float64)[None],
            own_pts[None],
            own_mask[None],
            np.zeros(len(peers), dtype=np.int64),
            inbox,
            pts,
            pmask,
        )
        if not (np.isfinite(out.command_m_s).all() and np.isfinite(out.broadcast.error_m).all()):
            # Never fly or say a non-finite value: hover, count it, keep going.
            self._drop("internal_non_finite", f"tick {tick}")
            out = replace(out, command_m_s=np.zeros((1, 3)))
            self.brains.vel_state_m_s = np.zeros((1, 3))
            self.status = "degraded"
        assert self._publisher is not None
        try:
            self._publisher.put(encode(to_broadcast(out, tick, sim_now, self._status())))
        except ValueError as exc:  # a value the codec refuses: do not send it, do not crash
            self._drop("unsendable", str(exc))
        self._cmd_seq += 1
        st = self.brains.structure
        route_done = bool(st.formed[0] and st.route_s_m[0] >= self.brains.route.length_m - 1e-6)
        cmd = VelocityCommand(
            vehicle=self.id,
            seq=self._cmd_seq,
            tick=tick,
            stamp_s=sim_now,
            vel_m_s=tuple(map(float, out.command_m_s[0])),  # type: ignore[arg-type]
            mode=int(out.mode[0]),
            ideal_m=tuple(map(float, out.ideal_m[0])),  # type: ignore[arg-type]
            centre_m=tuple(map(float, st.centre_m[0])),  # type: ignore[arg-type]
            heading_rad=float(st.heading_rad[0]),
            route_done=route_done,
        )
        self.vehicle.command(cmd)
        self.stats.ticks += 1
        self._report(tick, sim_now, out)
        return cmd

    def _report(self, tick: int, sim_now: float, out: TickOutput) -> None:
        """About once a second, tell monitors how this agent is doing."""
        wall = self.now()
        if wall < self._status_due_s:
            return
        self._status_due_s = wall + 1.0
        b = self.brains
        pos = out.broadcast.pos_m[0]
        d = np.linalg.norm(b.peers.entries.pos_m[0] - pos, axis=-1)
        near = int((b.peers.valid[0] & (d <= self.scenario.algorithm.neighbour_radius_m)).sum())
        status = AgentStatus(
            agent=self.id,
            seq=self.stats.ticks,
            tick=tick,
            stamp_s=sim_now,
            mode=int(out.mode[0]),
            error_m=float(np.linalg.norm(out.broadcast.error_m[0])),
            neighbours=near,
            peers=int(b.peers.valid[0].sum()),
            received=self.stats.received,
            drops=sum(self.stats.drops.values()),
            beyond_radius=self.stats.beyond_radius,
            impaired_drops=self.inbox.dropped,
            status=self._status(),
        )
        self._status_pub.put(encode(status))

    def _status(self) -> str:
        """The worse of the node's and its vehicle's state: what the peers are told."""
        order = ("ok", "degraded", "lost")
        return max(self.status, self.vehicle.status, key=order.index)

    def _latest_state(self) -> VehicleState | None:
        state = self.vehicle.poll()
        if state is not None and self.clock == "lockstep" and state.tick <= self._last_answered:
            self._drop("out_of_range", f"vehicle state for tick {state.tick}, answered already")
            return None
        return state

    def run(self, idle_timeout_s: float = 30.0, start_timeout_s: float = 120.0) -> None:
        """Prepare the vehicle, then tick until the world or an operator says done (or nothing
        arrives for `idle_timeout_s`, or for `start_timeout_s` before the first vehicle state:
        the world waits for every agent); then land the vehicle if it is a MAVLink one."""
        try:
            self.vehicle.prepare(self._service, lambda: self.started or self.done)
        except VehicleError as exc:
            self.vehicle.degrade(str(exc))
        try:
            self._loop(idle_timeout_s, start_timeout_s)
        finally:
            self.vehicle.finish(land=True)

    def _loop(self, idle_timeout_s: float, start_timeout_s: float) -> None:
        last = self.now() + start_timeout_s - idle_timeout_s
        next_tick = self.now()
        while not self.done:
            state = self._latest_state()
            self._missions()
            if self.holding:  # the autopilots hold; the algorithm (and its route) waits
                last = self.now()
                time.sleep(0.002)
                continue
            if self.clock == "lockstep":
                if state is None:
                    if self.now() - last > idle_timeout_s:
                        log.warning(
                            "agent %d: no vehicle state for %.0f s", self.id, idle_timeout_s
                        )
                        return
                    time.sleep(0.0005)
                    continue
                last = self.now()
                self.step(state)
                self._last_answered = state.tick
                continue
            if state is not None:
                self._last_state, last = state, self.now()
            if self._last_state is None or self.now() < next_tick:
                # A lost MAVLink link is waited out: the autopilot's failsafe holds meanwhile.
                if self.now() - last > idle_timeout_s and self.vehicle.status != "lost":
                    return
                # Sleep to the tick (everything that arrives meanwhile waits in its queue):
                # waking more often costs every agent CPU that a crowded host does not have.
                wait = 0.01 if self._last_state is None else next_tick - self.now()
                time.sleep(min(0.05, max(0.0, wait)))
                continue
            next_tick = max(next_tick + self.dt_s, self.now())  # late: skip, no burst of ticks
            self.step(self._last_state)

    def _service(self) -> None:
        """The bus side while the vehicle prepares: control and missions, membership."""
        self._missions()
        self._membership()

    def close(self) -> None:
        self._token.close()
        for sub in self._peer_subs.values():
            sub.close()
