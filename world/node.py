"""The world node: every simulated vehicle, in one process, on the bus.

Per tick it publishes each vehicle's own state and sensor reading to that vehicle's agent only,
applies each vehicle's latest velocity command (a vehicle whose command is older than
`vehicle.command_timeout_s` holds: its setpoint becomes zero velocity, a hover), integrates the
kinematics, obstacles and wind, and records the frame.

Clocks: `lockstep` publishes tick k and advances when every live agent has answered tick k, or
after `lockstep_timeout_s`; it runs faster than real time and reproducibly. `realtime` advances
at the control rate on the wall clock, whatever has arrived. Membership is the agents' liveliness
tokens: a vehicle whose agent has left keeps hovering and is recorded as not alive.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from protocol.bus import Bus
from protocol.errors import PeerMessageError, SkyflockError
from protocol.keys import Keys
from protocol.messages import RunControl, VehicleState, VelocityCommand, decode, encode
from protocol.scenario import Scenario
from world.autopilot import Fleet, fleet_for
from world.kinematics import VehicleLimits, ground_velocity, step_vehicles
from world.obstacles import ObstacleField
from world.recording import Recorder, Recording
from world.sensor import horizontal_scan, sense
from world.spawn import spawn
from world.wind import Wind

__all__ = ["WorldError", "WorldNode", "WorldResult"]

log = logging.getLogger(__name__)


MAX_MISSES = 3


class WorldError(SkyflockError):
    """The world cannot fly (no agent came up)."""


@dataclass
class WorldResult:
    recording: Recording
    field: ObstacleField
    arrived: bool
    drops: dict[str, int]
    wall_s: float  # wall time of the tick loop (real-time factor = frames * dt / wall_s)


class WorldNode:
    def __init__(
        self,
        scenario: Scenario,
        bus: Bus,
        *,
        swarm: str = "default",
        clock: str = "lockstep",
        lockstep_timeout_s: float = 2.0,
        start_timeout_s: float = 60.0,
        now: Callable[[], float] = time.monotonic,
        progress: Callable[[int, int], None] | None = None,
        mavlink_ports: Sequence[int] | None = None,
        mavlink_reject: dict[int, frozenset[int]] | None = None,
    ) -> None:
        s = scenario
        self.s = s
        self.bus = bus
        self.keys = Keys(swarm)
        self.clock = clock
        self.lockstep_timeout_s = lockstep_timeout_s
        self.start_timeout_s = start_timeout_s
        self.now = now
        self.progress = progress
        self.n = s.agents.count
        rng = np.random.default_rng(s.seed)
        self.fleet: Fleet | None = None
        if mavlink_ports is None:
            self.pos, self.vel = spawn(s.agents, rng)
        else:
            if len(mavlink_ports) != self.n:
                raise WorldError(f"{self.n} vehicles need {self.n} MAVLink ports")
            self.fleet = fleet_for(s, mavlink_ports, reject=mavlink_reject)
            self.pos = np.array([ap.home_enu_m for ap in self.fleet.autopilots])
            self.vel = np.zeros_like(self.pos)
        self.flying = np.ones(self.n, dtype=np.bool_)  # vehicles in the flight (MAVLink: ready)
        self.boot0_s = 0.0  # vehicle time at frame 0 (MAVLink: the preflight's length)
        self.wind = Wind.from_config(s.wind, np.random.default_rng([s.seed, 1]))
        self.field = ObstacleField.from_configs(s.obstacles)
        self.sensed_field = self.field.convex_parts()
        self.limits = VehicleLimits.from_config(s.vehicle)
        self.cmd = np.zeros((self.n, 3))
        self.cmd_tick = np.full(self.n, -(10**9))
        self.cmd_time = np.full(self.n, -np.inf)
        self.mode = np.zeros(self.n, dtype=np.int8)
        self.ideal = self.pos.copy()
        self.centre = self.pos.copy()
        self.heading = np.zeros(self.n)
        self.route_done = np.zeros(self.n, dtype=np.bool_)
        self.alive = np.zeros(self.n, dtype=np.bool_)
        self.misses = np.zeros(self.n, dtype=np.int64)  # lockstep ticks an agent did not answer
        self.seen = np.zeros(self.n, dtype=np.bool_)
        self.drops: dict[str, int] = {}
        self._cmd_sub = bus.subscribe(self.keys.vehicle_cmd_all(), capacity=65536)
        self._watch = bus.watch(self.keys.alive_all())
        self._state_pubs = [bus.publisher(self.keys.vehicle_state(i)) for i in range(self.n)]
        self._control = bus.publisher(self.keys.control())
        self._seq = 0
        self._tick = 0
        self.w = self.wind.velocity_m_s(0.0, self.pos)  # the wind of the last integration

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
            if 0 <= i < self.n:
                self.alive[i] = alive
                self.seen[i] |= alive
                if not alive:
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
            self.cmd_tick[i], self.cmd_time[i] = msg.tick, self.now()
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
        points, mask = sense(self.sensed_field, self.pos, self.s.sensor.range_m)
        ground = ground_velocity(self.vel, self.w)
        self._seq += 1
        for i in range(self.n):
            obs = tuple((int(p), *map(float, points[i, p])) for p in np.flatnonzero(mask[i]))
            msg = VehicleState(
                vehicle=i,
                seq=self._seq,
                tick=tick,
                stamp_s=stamp_s,
                pos_m=tuple(map(float, self.pos[i])),  # type: ignore[arg-type]
                vel_m_s=tuple(map(float, ground[i])),  # type: ignore[arg-type]
                obstacles=obs,  # type: ignore[arg-type]
            )
            self._state_pubs[i].put(encode(msg))

    # MAVLink ------------------------------------------------------------------------------
    def _telemetry(self, boot_s: float) -> None:
        """Each autopilot's telemetry due at vehicle time `boot_s`, with the sensor's reading."""
        assert self.fleet is not None
        rng = self.s.sensor.range_m
        points, mask = sense(self.sensed_field, self.pos, rng)
        self.fleet.telemetry(
            boot_s,
            self.pos,
            ground_velocity(self.vel, self.w),
            points,
            mask,
            lambda i: horizontal_scan(self.sensed_field, self.pos[i], rng),
        )

    def _unscored_tick(self, boot_s: float, dt: float) -> None:
        """One tick outside the scored flight (preflight, landing): the autopilots fly what they
        were told, the world integrates and answers with telemetry."""
        assert self.fleet is not None
        self.fleet.pump(boot_s, self.pos)
        cmd, grounded = self.fleet.control(boot_s, self.pos)
        self.w = self.wind.velocity_m_s(max(0.0, boot_s - self.boot0_s), self.pos)
        self._integrate(cmd, grounded, dt)
        self._telemetry(boot_s)
        self._membership()

    def _integrate(self, cmd: np.ndarray, grounded: np.ndarray, dt: float) -> None:
        if self.fleet is None:
            self.pos, self.vel = step_vehicles(self.pos, self.vel, cmd, self.w, self.limits, dt)
        else:
            self.pos, self.vel = self.fleet.integrate(
                self.pos, self.vel, cmd, grounded, self.w, self.limits, dt
            )

    def _preflight(self) -> None:
        """Real time, from the moment the world starts (the autopilots answer while agents come
        up), until every vehicle hovers under its agent, or the timeout: then those that do."""
        assert self.fleet is not None
        dt = self.s.dt_s
        t0 = self.now()
        timeout = self.s.mavlink.preflight_timeout_s
        j = 0
        while True:
            boot = j * dt
            self._unscored_tick(boot, dt)
            self._commands()
            # Airborne under its agent, told to hold (done climbing) and no longer climbing.
            settled = np.abs(self.vel[:, 2]) < 0.3
            ready = settled & np.array([ap.ready(boot) for ap in self.fleet.autopilots])
            if (ready | (self.seen & ~self.alive)).all():  # a crashed agent is not waited for
                break
            if self.now() - t0 > timeout:
                for ap in self.fleet.autopilots:
                    if not ap.ready(boot):
                        log.warning("world: not ready after %.0f s: %s", timeout, ap.describe())
                break
            j += 1
            pause = t0 + j * dt - self.now()
            if pause > 0:
                time.sleep(pause)
        self.flying = ready & self.alive
        self.boot0_s = (j + 1) * dt
        log.info(
            "world: preflight took %.1f s; %d of %d vehicles flying",
            self.now() - t0,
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
            self._unscored_tick(boot, dt)
            if all(ap.landed for ap in self.fleet.autopilots) or not self.alive.any():
                settle -= 1  # a few seconds more, so that the agents hear they are down
                if settle == 0:
                    break
            time.sleep(0.001)
        return sum(ap.landed and not ap.armed for ap in self.fleet.autopilots)

    def _wait_for_agents(self) -> None:
        deadline = self.now() + self.start_timeout_s
        while self.now() < deadline:
            self._membership()
            if self.alive.all():
                return
            time.sleep(0.01)
        log.warning("world: only %d of %d agents came up; flying those", self.alive.sum(), self.n)

    def _wait_for_answers(self, tick: int) -> None:
        deadline = self.now() + self.lockstep_timeout_s
        boot_ms = int(round((self.boot0_s + tick * self.s.dt_s) * 1000))
        while True:
            self._commands()
            self._membership()
            answered = self.cmd_tick >= tick
            if self.fleet is not None:
                self.fleet.pump(self.boot0_s + tick * self.s.dt_s, self.pos)
                sp = np.array([ap.setpoint_boot_ms for ap in self.fleet.autopilots])
                answered = answered & (sp >= boot_ms)
            # An agent that missed several ticks in a row is not waited for until it answers.
            waiting = self.alive & self.flying & ~answered & (self.misses < MAX_MISSES)
            if not waiting.any():
                return
            if self.now() > deadline:
                self.misses[waiting] += 1
                log.warning(
                    "world: tick %d: no answer from agents %s",
                    tick,
                    np.flatnonzero(waiting).tolist(),
                )
                return
            time.sleep(0.0002)

    def _arrived(self) -> bool:
        live = self.alive
        if not live.any() or not self.route_done[live].all():
            return False
        tol = self.s.algorithm.formation_tolerance_m
        err = np.linalg.norm(self.ideal[live] - self.pos[live], axis=-1)
        end = np.asarray(self.s.route.end_m)
        near = np.linalg.norm(self.centre[live].mean(axis=0) - end) <= self.s.route.arrive_radius_m
        return bool(near and err.max() <= tol)

    def run(self) -> WorldResult:
        s, dt = self.s, self.s.dt_s
        frames = int(round(s.run.max_duration_s / dt))
        rec = Recorder(
            dt,
            {
                "scenario": s.name,
                "seed": s.seed,
                "backend": "processes",
                "clock": self.clock,
                "route_end_m": list(self.s.route.end_m),
            },
        )
        arrived = False
        if self.fleet is None:
            self._wait_for_agents()
            if not self.alive.any():
                raise WorldError(f"no agent came up within {self.start_timeout_s:.0f} s")
        else:
            self._preflight()
            self._announce_start()
        t0 = self.now()
        announce_s = t0 + 1.0
        grounded = np.zeros(self.n, dtype=np.bool_)
        for k in range(frames + 1):
            stamp = k * dt
            self._tick = k
            self._publish_states(k, stamp)
            if self.clock == "lockstep":
                self._wait_for_answers(k)
            else:
                target = t0 + (k + 1) * dt
                pause = target - self.now()
                if pause > 0:
                    time.sleep(pause)  # commands wait in their queue until the tick
                self._commands()
                self._membership()
            if self.fleet is not None:
                self.fleet.pump(self.boot0_s + stamp, self.pos)
                cmd, grounded = self.fleet.control(self.boot0_s + stamp, self.pos)
                if self.now() > announce_s:  # for an agent that missed the first one
                    announce_s = self.now() + 1.0
                    self._announce_start()
            else:
                fresh = (self.now() - self.cmd_time) <= s.vehicle.command_timeout_s
                if self.clock == "lockstep":
                    fresh = self.cmd_tick >= k
                cmd = np.where((fresh & self.alive)[:, None], self.cmd, 0.0)
            rec.append(
                positions_m=self.pos,
                velocities_m_s=ground_velocity(self.vel, self.w),
                commands_m_s=cmd,
                modes=self.mode,
                ideal_m=self.ideal,
                centre_m=self.centre,
                heading_rad=self.heading,
                wind_m_s=self.w,
                alive=self.alive & self.flying,
            )
            if self.progress is not None:
                self.progress(k, frames)
            if s.run.stop_on_arrival and self._arrived():
                arrived = True
                break
            if k == frames or (self.seen.any() and not self.alive.any()):
                break
            self.w = self.wind.velocity_m_s(stamp, self.pos)
            self._integrate(cmd, grounded, dt)
        wall_s = self.now() - t0
        self._control.put(encode(RunControl(seq=2, state="done", tick=k, stamp_s=k * dt)))
        if self.fleet is not None:
            landed = self._landing()
            log.info("world: %d of %d vehicles landed and disarmed", landed, self.n)
        return WorldResult(rec.finish(), self.field, arrived, dict(self.drops), wall_s)

    def close(self) -> None:
        if self.fleet is not None:
            self.fleet.close()
