"""One UAV as one process: the agent node.

The node owns one row of `agent.brain.Brains` (its six tables, its structure estimate and its
mission) and talks only through the bus seam and the vehicle seam. Per tick it drains what
arrived since the last tick (peer broadcasts through the impairment model, its vehicle's state,
missions, membership changes), merges its obstacle map's readings into its vehicle's
(`agent.chart`), runs the kernel with B = 1, broadcasts its own state on its
spatial cell's key and sends its velocity command to its vehicle. This module owns the run state
(start, hold, resume, done), the tick and the loop; `agent.peers` owns the peer side of the bus
(cells, membership, the receive path and its radius rule), `agent.report` what the node tells
(its broadcast, its status to monitors, its counters).

Bus loss (`lost_timeout_s`): an agent that has heard peers, then hears none for `lost_timeout_s`
while its bus is down, is lost: its vehicle holds (MAVLink: the autopilot's hold mode, LOITER or
AUTO.LOITER; the bus vehicle: a zero velocity command, a braked hover), its status and broadcast
say "lost", and it keeps ticking and broadcasting, so that it resumes as soon as the bus is back.
An agent that never heard anyone is not lost (the rally point of `agent.liveness` is for it), nor
is one whose peers are only out of range while the bus is up. The idle timeout does not count
while the bus is down: a lost router is waited out, like a lost MAVLink link.

Clocks: the node reads time and sleeps through its `Clock` only. Under `Pacing.LOCKSTEP` it
answers each tick the world announces (its vehicle state carries the tick number) and uses
simulated time, so runs are reproducible; under `Pacing.REALTIME` it ticks at the control rate
(scheduled on `clock.monotonic()`; a tick late by a tick or more is skipped, never made up in a
burst) with the latest vehicle state, and stamps its broadcasts and ages its peers' on
`clock.wall()`: on companion computers the hosts' wall clocks are kept in step (chrony), their
monotonic clocks have no common origin. Realtime ticks are placed on the wall clock's grid of
`dt_s` (the first one, the first after a skip and the first after the wall clock is stepped by
more than `GRID_RESYNC_S`; the others follow every `dt_s`): a swarm
broadcasts at about one instant, so the router forwards each receiver a tick's broadcasts in a
few batches, with fewer wake-ups of its receive thread (docs/results.md, "The agent process's
transport").
"""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from agent.brain import Brains, TickInput
from agent.chart import Chart
from agent.fence import Fence, fit_change
from agent.peers import MEMBERSHIP_GRACE_S, PeerLink, peer_state, readings
from agent.report import NodeStats, StatusReporter, to_broadcast, worse_status
from agent.vehicle import BusVehicle, Vehicle, VehicleError
from protocol.bus import Bus
from protocol.clock import Clock, Pacing, system_clock
from protocol.errors import PeerMessageError
from protocol.keys import Keys
from protocol.limits import MAX_OBSTACLE_PARTS
from protocol.messages import Mission, RunControl, VehicleState, VelocityCommand, decode, encode
from protocol.scenario import Scenario, Shape

__all__ = ["AgentNode", "NodeStats", "peer_state", "to_broadcast"]

log = logging.getLogger(__name__)

DROP_LOG_PERIOD_S = 5.0  # at most one warning about dropped messages per this many seconds
HOLD_POLL_S = 0.002  # loop period while holding
LOCKSTEP_POLL_S = 0.0005  # loop period while waiting for the world's next tick (polled vehicle)
# The longest sleep while waiting for it on a vehicle that wakes the loop (`state_event`): the
# loop still serves missions, control and the idle timeout at least this often.
LOCKSTEP_WAIT_S = 0.02
REALTIME_MAX_SLEEP_S = 0.05  # longest sleep towards the next realtime tick
FIRST_STATE_POLL_S = 0.01  # loop period in realtime before the first vehicle state
GRID_RESYNC_S = 0.001  # a wall clock stepped by more than this puts the ticks back on its grid
LOST_TIMEOUT_S = 2.0  # no peer heard for this long, bus down: the vehicle holds


class AgentNode:
    """The agent `agent_id` of `scenario`, on `bus`. `run()` returns when the world says done.

    `clock` (default: the host's, lockstep) gives the pacing, the time and the sleeps; `vehicle`
    (default: the world's simulated vehicle over `bus`, which the node then owns and closes)."""

    def __init__(
        self,
        agent_id: int,
        scenario: Scenario,
        bus: Bus,
        *,
        swarm: str = "default",
        obstacle_capacity: int = MAX_OBSTACLE_PARTS,
        clock: Clock | None = None,
        vehicle: Vehicle | None = None,
        membership_grace_s: float = MEMBERSHIP_GRACE_S,
        lost_timeout_s: float = LOST_TIMEOUT_S,
    ) -> None:
        s = scenario
        self.id = agent_id
        self.scenario = s
        self._mission = s  # the formation and route flown, as the operator's changes leave them
        self.keys = Keys(swarm)
        self.clock: Clock = system_clock() if clock is None else clock
        self.dt_s = s.dt_s
        self.capacity = obstacle_capacity
        self.chart = Chart.from_scenario(s)  # the mission's obstacle map (agent.chart)
        self.brains = Brains(
            np.array([agent_id]),
            s.algorithm,
            s.formation,
            s.route,
            s.comms,
            self.dt_s,
            obstacle_capacity,
            rally_m=s.agents.start_centre_m,
            fence=Fence.from_scenario(s),
        )
        self.stats = NodeStats()
        self.status = "ok"
        self.done = False
        self.started = False
        self.holding = False
        self.lost = False  # no bus, no peer for lost_timeout_s: holding until the bus is back
        self.lost_timeout_s = lost_timeout_s
        self._heard_s: float | None = None  # agent time of the last peer broadcast
        self._hold_seq = -1
        self._closed = False
        # Nothing in a flight is farther from the origin than this (a bound for plausibility).
        self._extent_m = 1e6
        self.link = PeerLink(
            agent_id,
            s,
            bus,
            self.keys,
            self.clock,
            self.stats,
            extent_m=self._extent_m,
            drop=self._drop,
            grace_s=membership_grace_s,
        )
        self.inbox = self.link.inbox
        self._mission_sub = bus.subscribe(self.keys.mission(), capacity=16)
        self._control_sub = bus.subscribe(self.keys.control_all(), capacity=16)
        self._reporter = StatusReporter(
            agent_id,
            bus,
            self.keys.monitor_agent(agent_id),
            self.clock,
            s.algorithm.neighbour_radius_m,
        )
        self._owns_vehicle = vehicle is None
        self.vehicle: Vehicle = vehicle or BusVehicle(
            agent_id,
            bus,
            self.keys,
            extent_m=self._extent_m,
            drop=self._drop,
            wake=self.clock.pacing is Pacing.LOCKSTEP,
        )
        self._last_state: VehicleState | None = None
        self._grid_offset_s = 0.0  # wall minus monotonic clock when the tick grid was placed
        self._cmd_seq = 0
        self._tick = -1
        self._last_answered = -1
        # Last: the world starts ticking when it sees every token, so by then every
        # subscription above (peers, vehicle state, control) must be declared.
        self._token = bus.token(self.keys.alive(agent_id))

    @property
    def lockstep(self) -> bool:
        return self.clock.pacing is Pacing.LOCKSTEP

    # Receiving --------------------------------------------------------------------------------
    def _drop(self, reason: str, detail: str) -> None:
        self.stats.drops[reason] += 1
        t = self.clock.monotonic()
        if t - self.stats.last_log_s > DROP_LOG_PERIOD_S:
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

    def _membership(self) -> None:
        departed, changed = self.link.membership()
        if departed:
            self.brains.drop_peers(np.array(departed))
        if changed:
            members = sorted(self.link.members)
            self.brains.set_members(np.array(members))
            log.info("agent %d: members %s", self.id, members)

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
                if self.lockstep and msg.stamp_s <= 0.0:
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
        """Switch shape, spacing or destination live (the operator's `skyflock mission`), fitted
        to the fence like the start (agent.fence.fit_change); the log says how it fits."""
        fit = fit_change(
            self._mission,
            self.brains.structure.centre_m[0],
            shape=None if m.formation is None else Shape(m.formation),
            spacing_m=m.spacing_m,
            destination_m=m.destination_m,
        )
        self.brains.apply_mission(
            shape=fit.formation.shape,
            spacing_m=fit.formation.spacing_m,
            route=fit.route if m.destination_m is not None else None,
        )
        self._mission = fit.apply(self._mission)  # what the next change starts from
        log.info("agent %d: mission %s (fence: %s %s)", self.id, m, fit.status.value, fit.reason)

    # One tick -----------------------------------------------------------------------------
    def step(self, state: VehicleState) -> VelocityCommand:
        """Run one tick on the vehicle state `state`; publish broadcast and command."""
        tick = state.tick
        self._tick = tick
        sim_now = tick * self.dt_s if self.lockstep else self.clock.wall()
        pos = np.asarray(state.pos_m, dtype=np.float64)
        self._membership()
        self._missions()
        self.link.follow_cell(pos)
        peers = self.link.receive(sim_now, pos, tick)
        pts = np.zeros((len(peers), self.capacity, 3))
        pmask = np.zeros((len(peers), self.capacity), dtype=np.bool_)
        for k, p in enumerate(peers):
            if p.obstacles:  # most peers see none: their rows stay empty
                pts[k], pmask[k] = readings(p.obstacles, self.capacity)
        own_pts, own_mask = readings(state.obstacles, self.capacity)
        own_pts, own_mask = self.chart.merge(pos[None], own_pts[None], own_mask[None])
        inp = TickInput(
            now_s=sim_now,
            pos_m=pos[None],
            vel_m_s=np.asarray(state.vel_m_s, dtype=np.float64)[None],
            sensed_points_m=own_pts,
            sensed_mask=own_mask,
            inbox_rows=np.zeros(len(peers), dtype=np.int64),
            inbox=peer_state(peers),
            inbox_points_m=pts,
            inbox_mask=pmask,
        )
        out = self.brains.tick(inp)
        self._lost_state(sim_now, len(peers))
        if self.lost:  # brake to a hover; the autopilot holds on its own
            out = replace(out, command_m_s=np.zeros((1, 3)))
        if not (np.isfinite(out.command_m_s).all() and np.isfinite(out.broadcast.error_m).all()):
            # Never fly or say a non-finite value: hover, count it, keep going.
            self._drop("internal_non_finite", f"tick {tick}")
            out = replace(out, command_m_s=np.zeros((1, 3)))
            self.brains.hover(np.arange(1))
            self.status = "degraded"
        assert self.link.publisher is not None
        try:
            self.link.publisher.put(encode(to_broadcast(out, tick, sim_now, self._status())))
        except ValueError as exc:  # a value the codec refuses: do not send it, do not crash
            self._drop("unsendable", str(exc))
        self._cmd_seq += 1
        st = self.brains.structure
        cmd = VelocityCommand(
            vehicle=self.id,
            seq=self._cmd_seq,
            tick=tick,
            stamp_s=sim_now,
            vel_m_s=tuple(out.command_m_s[0].tolist()),
            mode=int(out.mode[0]),
            ideal_m=tuple(out.ideal_m[0].tolist()),
            centre_m=tuple(st.centre_m[0].tolist()),
            heading_rad=float(st.heading_rad[0]),
            route_done=bool(self.brains.route_done()[0]),
        )
        self.vehicle.command(cmd)
        self.stats.ticks += 1
        self._reporter.report(
            tick, sim_now, out, self.brains, self.stats, self.inbox.dropped, self._status()
        )
        return cmd

    def _lost_state(self, now_s: float, heard: int) -> None:
        """Enter or leave the lost state (see the module's docstring) at agent time `now_s`,
        having heard `heard` peer broadcasts this tick."""
        if heard:
            self._heard_s = now_s
        silent = self._heard_s is not None and now_s - self._heard_s > self.lost_timeout_s
        lost = silent and not self.link.bus_up
        if lost and not self.lost:
            self.lost = True
            log.warning(
                "agent %d: lost: no bus, no peer for %.1f s; holding", self.id, self.lost_timeout_s
            )
            self.vehicle.hold()
        elif self.lost and self.link.bus_up:
            self.lost = False
            log.info("agent %d: the bus is back; resuming", self.id)
            if not self.holding:
                self.vehicle.resume()

    def _status(self) -> str:
        """The worse of the node's and its vehicle's state: what the peers are told."""
        own = worse_status(self.status, "lost") if self.lost else self.status
        return worse_status(own, self.vehicle.status)

    # The loop -------------------------------------------------------------------------------
    def _latest_state(self) -> VehicleState | None:
        state = self.vehicle.poll()
        if state is not None and self.lockstep and state.tick <= self._last_answered:
            self._drop("out_of_range", f"vehicle state for tick {state.tick}, answered already")
            return None
        return state

    def run(self, idle_timeout_s: float = 30.0, start_timeout_s: float = 120.0) -> None:
        """Prepare the vehicle (and fly within its fence too: `Vehicle.fence_for`), then tick
        until the world or an operator says done (or nothing arrives for `idle_timeout_s`, or
        for `start_timeout_s` before the first vehicle state: the world waits for every agent);
        then land the vehicle if it is a MAVLink one."""
        try:
            self.vehicle.prepare(self._service, lambda: self.started or self.done)
        except VehicleError as exc:
            self.vehicle.degrade(str(exc))
        if self.brains.fence is not None:  # the vehicle's own fence, read while preparing
            self.brains.fence = self.vehicle.fence_for(self.brains.fence)
        try:
            self._loop(idle_timeout_s, start_timeout_s)
        finally:
            self.vehicle.finish(land=True)

    def _loop(self, idle_timeout_s: float, start_timeout_s: float) -> None:
        clock = self.clock
        last = clock.monotonic() + start_timeout_s - idle_timeout_s
        next_tick: float | None = None  # realtime: the first tick is on the grid too
        while not self.done:
            state = self._latest_state()
            self._missions()
            if self.holding:  # the autopilots hold; the algorithm (and its route) waits
                last = clock.monotonic()
                clock.sleep(HOLD_POLL_S)
                continue
            if self.lockstep:
                if state is None:
                    if not self.link.bus.up():  # the world cannot tick us: wait the bus out
                        last = clock.monotonic()
                    if clock.monotonic() - last > idle_timeout_s:
                        log.warning(
                            "agent %d: no vehicle state for %.0f s", self.id, idle_timeout_s
                        )
                        return
                    event = self.vehicle.state_event
                    if event is None:
                        clock.sleep(LOCKSTEP_POLL_S)
                    else:
                        clock.wait(event, LOCKSTEP_WAIT_S)
                    continue
                last = clock.monotonic()
                self.step(state)
                self._last_answered = state.tick
                continue
            if state is not None:
                self._last_state, last = state, clock.monotonic()
            if next_tick is None and self._last_state is not None:
                next_tick = self._grid_after(clock.monotonic())
            if next_tick is None or clock.monotonic() < next_tick:
                # A lost MAVLink link is waited out: the autopilot's failsafe holds meanwhile;
                # so is a lost bus (its state is polled in `membership`).
                if not self.link.bus_up:
                    last = clock.monotonic()
                if clock.monotonic() - last > idle_timeout_s and self.vehicle.status != "lost":
                    return
                # Sleep to the tick (everything that arrives meanwhile waits in its queue):
                # waking more often costs every agent CPU that a crowded host does not have.
                wait = FIRST_STATE_POLL_S if next_tick is None else next_tick - clock.monotonic()
                clock.sleep(min(REALTIME_MAX_SLEEP_S, max(0.0, wait)))
                continue
            assert self._last_state is not None
            next_tick += self.dt_s
            if next_tick <= clock.monotonic():  # a tick or more late: skip to the grid, no burst
                next_tick = self._grid_after(clock.monotonic())
                continue
            if abs(clock.wall() - clock.monotonic() - self._grid_offset_s) > GRID_RESYNC_S:
                # The wall clock was stepped (a time daemon): back onto its grid, skipping a tick.
                next_tick = self._grid_after(clock.monotonic())
                continue
            self.step(self._last_state)

    def _grid_after(self, t_s: float) -> float:
        """The first instant after monotonic time `t_s` that is a multiple of the tick on the
        wall clock (see the module's docstring), on the monotonic clock."""
        clock, dt = self.clock, self.dt_s
        self._grid_offset_s = clock.wall() - clock.monotonic()
        wall = t_s + self._grid_offset_s
        return t_s + dt - wall % dt

    def _service(self) -> None:
        """The bus side while the vehicle prepares: control and missions, membership."""
        self._missions()
        self._membership()

    def close(self) -> None:
        """Close everything the node opened on the bus (and its vehicle, if it made it)."""
        if self._closed:
            return
        self._closed = True
        self._token.close()
        self._mission_sub.close()
        self._control_sub.close()
        self._reporter.close()
        self.link.close()
        if self._owns_vehicle:
            self.vehicle.close()
