"""The world node: every simulated vehicle, in one process, on the bus.

Per tick it publishes each vehicle's own state and sensor reading to that vehicle's agent only,
applies each vehicle's latest velocity command (a vehicle whose command is older than
`vehicle.command_timeout_s` holds: its setpoint becomes zero velocity, a hover), integrates the
kinematics, obstacles and wind, and records the frame.

The vehicles, their sensing, the frame record and the stop rules are `world.world.World`, the
same the in-process runner drives; this node only carries them over the bus.

Pacing (`clock.pacing`): `lockstep` publishes tick k and advances when every live agent has
answered tick k, or after `lockstep_timeout_s`; it runs faster than real time and reproducibly.
`realtime` advances at the control rate on `clock`, whatever has arrived. Every reading of time
and every wait goes through the `Clock`. Membership is the agents' liveliness tokens: a vehicle
whose agent has left keeps hovering and is recorded as not alive.

A lost router is not the end of a run: a token that vanished counts as a departure only after
`membership_grace_s` of bus-up time without it coming back (`protocol.bus.Departures`), so the
agents stay alive while the world's session reconnects; their vehicles meanwhile hover on
their old commands' timeout (realtime) or wait for their answers (lockstep).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence

import numpy as np

from protocol.bus import Bus, Departures
from protocol.clock import Clock, Pacing
from protocol.errors import PeerMessageError, SkyflockError
from protocol.keys import Keys
from protocol.mavlink_signing import MavlinkKey
from protocol.messages import RunControl, VehicleState, VelocityCommand, decode, encode
from protocol.scenario import Scenario
from world.autopilot import Fleet, fleet_for
from world.kinematics import VehicleLimits, step_vehicles
from world.sensor import horizontal_scan
from world.world import RunResult, World

__all__ = ["WorldError", "WorldNode"]

log = logging.getLogger(__name__)


MAX_MISSES = 3
ANSWER_WAIT_S = 0.01  # the longest sleep while waiting for answers: membership is read as often
MEMBERSHIP_GRACE_S = 1.0  # as the agents' (agent.peers): a departure counts after this long


class WorldError(SkyflockError):
    """The world cannot fly (no agent came up)."""


class WorldNode:
    def __init__(
        self,
        scenario: Scenario,
        bus: Bus,
        *,
        clock: Clock,
        swarm: str = "default",
        lockstep_timeout_s: float = 2.0,
        start_timeout_s: float = 60.0,
        progress: Callable[[int, int], None] | None = None,
        mavlink_ports: Sequence[int] | None = None,
        mavlink_reject: dict[int, frozenset[int]] | None = None,
        mavlink_key: MavlinkKey | None = None,
        fleet: Fleet | None = None,
        membership_grace_s: float = MEMBERSHIP_GRACE_S,
    ) -> None:
        s = scenario
        self.s = s
        self.bus = bus
        self.keys = Keys(swarm)
        self.clock = clock
        self.lockstep_timeout_s = lockstep_timeout_s
        self.start_timeout_s = start_timeout_s
        self.n = s.agents.count
        self.fleet = fleet  # the autopilots on links open already (`fleet_on`), or on ports:
        self._owns_fleet = False  # a fleet it was given is its owner's to close
        self._closed = False
        home: np.ndarray | None = None
        if fleet is None and mavlink_ports is not None:
            if len(mavlink_ports) != self.n:
                raise WorldError(f"{self.n} vehicles need {self.n} MAVLink ports")
            self.fleet = fleet_for(
                s, mavlink_ports, reject=mavlink_reject, key=mavlink_key, clock=clock
            )
            self._owns_fleet = True
        if self.fleet is not None:
            if len(self.fleet) != self.n:
                raise WorldError(f"{self.n} vehicles need {self.n} autopilots")
            home = np.array([ap.home_enu_m for ap in self.fleet.autopilots])
        meta = {
            "scenario": s.name,
            "seed": s.seed,
            "backend": "processes",
            "clock": clock.pacing.value,
        }
        self.world = World(s, meta, start_pos_m=home, progress=progress)
        self.flying = np.ones(self.n, dtype=np.bool_)  # vehicles in the flight (MAVLink: ready)
        self.boot0_s = 0.0  # vehicle time at frame 0 (MAVLink: the preflight's length)
        self.grounded = np.zeros(self.n, dtype=np.bool_)  # MAVLink: vehicles on the ground
        self.cmd = np.zeros((self.n, 3))
        self.cmd_tick = np.full(self.n, -(10**9))
        self.cmd_time = np.full(self.n, -np.inf)
        self.mode = np.zeros(self.n, dtype=np.int8)
        self.ideal = self.world.pos.copy()
        self.centre = self.world.pos.copy()
        self.heading = np.zeros(self.n)
        self.route_done = np.zeros(self.n, dtype=np.bool_)
        self.alive = np.zeros(self.n, dtype=np.bool_)
        self.misses = np.zeros(self.n, dtype=np.int64)  # lockstep ticks an agent did not answer
        self.seen = np.zeros(self.n, dtype=np.bool_)
        self.departures = Departures(membership_grace_s)
        self.drops: dict[str, int] = {}
        # Lockstep waits for every answer: a command on the bus wakes the wait (no polling
        # loop). MAVLink autopilots answer on their sockets: polled.
        wakes = self.clock.pacing is Pacing.LOCKSTEP and self.fleet is None
        self._cmd_event = threading.Event() if wakes else None
        self._cmd_sub = bus.subscribe(
            self.keys.vehicle_cmd_all(), capacity=65536, wake=self._cmd_event
        )
        self._watch = bus.watch(self.keys.alive_all())
        self._state_pubs = [bus.publisher(self.keys.vehicle_state(i)) for i in range(self.n)]
        self._control = bus.publisher(self.keys.world_control())
        self._seq = 0
        self._tick = 0

    # Receiving ------------------------------------------------------------------------------
    def _drop(self, reason: str) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1
        if self.drops[reason] in (1, 10, 100, 1000, 10000):
            log.warning("world: dropped %d messages (%s) so far", self.drops[reason], reason)

    def _membership(self) -> None:
        for key, alive in self._watch.drain():
            try:
                i = self.keys.parse_alive(key)
            except PeerMessageError as exc:
                self._drop(exc.reason)
                continue
            if not 0 <= i < self.n:
                continue
            if alive:
                self.departures.returned(i)
                self.alive[i] = self.seen[i] = True
            elif self.alive[i]:
                self.departures.vanished(i, self.clock.monotonic())
        for i in self.departures.due(self.clock.monotonic(), self.bus.up()):
            self.alive[i] = False
            log.info("world: agent %d left", i)

    def _commands(self) -> None:
        for key, data in self._cmd_sub.drain():
            try:
                i = self.keys.parse_vehicle_cmd(key)
                msg = decode(data, VelocityCommand)
            except PeerMessageError as exc:
                self._drop(exc.reason)
                continue
            if msg.vehicle != i or not 0 <= i < self.n:
                self._drop("spoofed")
                continue
            if msg.tick > self._tick:
                self._drop("out_of_range")  # an answer to a tick not yet announced
                continue
            if msg.tick < self.cmd_tick[i]:
                continue
            self.cmd_tick[i], self.cmd_time[i] = msg.tick, self.clock.monotonic()
            self.misses[i] = 0
            self.cmd[i] = msg.vel_m_s
            self.mode[i] = msg.mode
            self.ideal[i], self.centre[i] = msg.ideal_m, msg.centre_m
            self.heading[i] = msg.heading_rad
            self.route_done[i] = msg.route_done

    # Ticking --------------------------------------------------------------------------------
    def _publish_states(self, tick: int, stamp_s: float) -> None:
        if self.fleet is not None:
            self._telemetry(self.boot0_s + stamp_s)
            return
        pos = self.world.pos
        points, mask = self.world.sense()
        ground = self.world.ground_velocity()
        self._seq += 1
        for i in range(self.n):
            obs = tuple((int(p), *map(float, points[i, p])) for p in np.flatnonzero(mask[i]))
            msg = VehicleState(
                vehicle=i,
                seq=self._seq,
                tick=tick,
                stamp_s=stamp_s,
                pos_m=tuple(map(float, pos[i])),  # type: ignore[arg-type]
                vel_m_s=tuple(map(float, ground[i])),  # type: ignore[arg-type]
                obstacles=obs,  # type: ignore[arg-type]
            )
            self._state_pubs[i].put(encode(msg))

    # MAVLink ------------------------------------------------------------------------------
    def _telemetry(self, boot_s: float) -> None:
        """Each autopilot's telemetry due at vehicle time `boot_s`, with the sensor's reading."""
        assert self.fleet is not None
        w, rng = self.world, self.s.sensor.range_m
        points, mask = w.sense()
        self.fleet.telemetry(
            boot_s,
            w.pos,
            w.ground_velocity(),
            points,
            mask,
            lambda i: horizontal_scan(w.sensed_field, w.pos[i], rng),
        )

    def _unscored_tick(self, boot_s: float) -> None:
        """One tick outside the scored flight (preflight, landing): the autopilots fly what they
        were told, the world integrates and answers with telemetry."""
        assert self.fleet is not None
        self.fleet.pump(boot_s, self.world.pos)
        cmd, self.grounded = self.fleet.control(boot_s, self.world.pos)
        self._step(cmd, wind_time_s=boot_s - self.boot0_s)
        self._telemetry(boot_s)
        self._membership()

    def _step(self, cmd: np.ndarray, wind_time_s: float | None = None) -> None:
        if self.fleet is None:
            self.world.step(cmd, wind_time_s=wind_time_s, integrate=step_vehicles)
            return
        fleet, grounded = self.fleet, self.grounded

        def integrate(
            pos: np.ndarray,
            vel: np.ndarray,
            c: np.ndarray,
            w: np.ndarray,
            limits: VehicleLimits,
            dt: float,
        ) -> tuple[np.ndarray, np.ndarray]:
            return fleet.integrate(pos, vel, c, grounded, w, limits, dt)

        self.world.step(cmd, wind_time_s=wind_time_s, integrate=integrate)

    def _preflight(self) -> None:
        """Real time, from the moment the world starts (the autopilots answer while agents come
        up), until every vehicle hovers under its agent, or the timeout: then those that do."""
        assert self.fleet is not None
        dt = self.s.dt_s
        t0 = self.clock.monotonic()
        timeout = self.s.mavlink.preflight_timeout_s
        j = 0
        while True:
            boot = j * dt
            self._unscored_tick(boot)
            self._commands()
            # Airborne under its agent, told to hold (done climbing) and no longer climbing.
            settled = np.abs(self.world.vel[:, 2]) < 0.3
            ready = settled & np.array([ap.ready(boot) for ap in self.fleet.autopilots])
            if (ready | (self.seen & ~self.alive)).all():  # a crashed agent is not waited for
                break
            if self.clock.monotonic() - t0 > timeout:
                for ap in self.fleet.autopilots:
                    if not ap.ready(boot):
                        log.warning("world: not ready after %.0f s: %s", timeout, ap.describe())
                break
            j += 1
            self.clock.sleep(t0 + j * dt - self.clock.monotonic())
        self.flying = ready & self.alive
        self.boot0_s = (j + 1) * dt
        log.info(
            "world: preflight took %.1f s; %d of %d vehicles flying",
            self.clock.monotonic() - t0,
            self.flying.sum(),
            self.n,
        )
        if not self.flying.any():
            raise WorldError(
                "no MAVLink vehicle got airborne: "
                + "; ".join(ap.describe() for ap in self.fleet.autopilots)
            )

    def _announce_start(self) -> None:
        msg = RunControl(seq=1, state="running", tick=0, stamp_s=self.boot0_s)
        self._control.put(encode(msg))

    def _landing(self) -> int:
        """After the flight: keep simulating (faster than real time) while agents land."""
        assert self.fleet is not None
        dt = self.s.dt_s
        boot = self.boot0_s + self._tick * dt
        settle = int(2.0 / dt)
        for _ in range(int(90.0 / dt)):
            boot += dt
            self._unscored_tick(boot)
            if all(ap.landed for ap in self.fleet.autopilots) or not self.alive.any():
                settle -= 1  # a few seconds more, so that the agents hear they are down
                if settle == 0:
                    break
            self.clock.sleep(0.001)
        return sum(ap.landed and not ap.armed for ap in self.fleet.autopilots)

    def _wait_for_agents(self) -> None:
        deadline = self.clock.monotonic() + self.start_timeout_s
        while self.clock.monotonic() < deadline:
            self._membership()
            if self.alive.all():
                return
            self.clock.sleep(0.01)
        log.warning("world: only %d of %d agents came up; flying those", self.alive.sum(), self.n)

    def _wait_for_answers(self, tick: int) -> None:
        deadline = self.clock.monotonic() + self.lockstep_timeout_s
        boot_s = self.boot0_s + tick * self.s.dt_s
        boot_ms = int(round(boot_s * 1000))
        while True:
            if self._cmd_event is not None:
                self._cmd_event.clear()  # before the drain: a later command sets it again
            self._commands()
            self._membership()
            answered = self.cmd_tick >= tick
            if self.fleet is not None:
                self.fleet.pump(boot_s, self.world.pos)
                sp = np.array([ap.setpoint_boot_ms for ap in self.fleet.autopilots])
                answered = answered & (sp >= boot_ms)
            # An agent that missed several ticks in a row is not waited for until it answers.
            waiting = self.alive & self.flying & ~answered & (self.misses < MAX_MISSES)
            if not waiting.any():
                return
            if self.clock.monotonic() > deadline:
                self.misses[waiting] += 1
                log.warning(
                    "world: tick %d: no answer from agents %s",
                    tick,
                    np.flatnonzero(waiting).tolist(),
                )
                return
            if self._cmd_event is not None:
                left = deadline - self.clock.monotonic()
                self.clock.wait(self._cmd_event, min(ANSWER_WAIT_S, max(left, 0.0)))
            else:
                self.clock.sleep(0.0002)

    def _tick_commands(self, k: int, t0: float) -> np.ndarray:
        """Tick k's commands, once they are in: lockstep waits for the answers to tick k;
        realtime waits until the tick's time on the clock and takes what has arrived."""
        lockstep = self.clock.pacing is Pacing.LOCKSTEP
        if lockstep:
            self._wait_for_answers(k)
        else:
            # Commands wait in their queue until the tick.
            self.clock.sleep(t0 + (k + 1) * self.s.dt_s - self.clock.monotonic())
            self._commands()
            self._membership()
        if self.fleet is not None:
            boot = self.boot0_s + k * self.s.dt_s
            self.fleet.pump(boot, self.world.pos)
            cmd, self.grounded = self.fleet.control(boot, self.world.pos)
            return cmd
        if lockstep:
            fresh = self.cmd_tick >= k
        else:  # an old command holds: the vehicle hovers
            age = self.clock.monotonic() - self.cmd_time
            fresh = age <= self.s.vehicle.command_timeout_s
        return np.where((fresh & self.alive)[:, None], self.cmd, 0.0)

    def run(self) -> RunResult:
        if self.fleet is None:
            self._wait_for_agents()
            if not self.alive.any():
                raise WorldError(f"no agent came up within {self.start_timeout_s:.0f} s")
        else:
            self._preflight()
            self._announce_start()
        t0 = self.clock.monotonic()
        announce_s = t0 + 1.0
        world = self.world
        while True:
            k = self._tick = world.tick + 1
            self._publish_states(k, k * self.s.dt_s)
            cmd = self._tick_commands(k, t0)
            if self.fleet is not None and self.clock.monotonic() > announce_s:
                announce_s = self.clock.monotonic() + 1.0  # for an agent that missed the first
                self._announce_start()
            ended = world.record(
                commands_m_s=cmd,
                modes=self.mode,
                ideal_m=self.ideal,
                centre_m=self.centre,
                heading_rad=self.heading,
                route_done=self.route_done,
                alive=self.alive & self.flying,
            )
            if ended:
                break
            self._step(cmd)
        wall_s = self.clock.monotonic() - t0
        self._control.put(encode(RunControl(seq=2, state="done", tick=k, stamp_s=k * self.s.dt_s)))
        if self.fleet is not None:
            landed = self._landing()
            log.info("world: %d of %d vehicles landed and disarmed", landed, self.n)
        return world.result(drops=self.drops, wall_s=wall_s)

    def close(self) -> None:
        """Close everything the node opened on the bus (and the fleet, if it made it)."""
        if self._closed:
            return
        self._closed = True
        self._cmd_sub.close()
        self._watch.close()
        for pub in self._state_pubs:
            pub.close()
        self._control.close()
        if self._owns_fleet and self.fleet is not None:
            self.fleet.close()
