"""A MAVLink vehicle behind the agent's vehicle seam: the agent on a companion computer.

The agent talks to its own autopilot (ArduPilot or PX4, real or posed by the world) over any
link pymavlink opens (`udpin:`, `udpout:`, `tcp:`, a serial device with its baud rate):
- heartbeats both ways at 1 Hz; the autopilot's heartbeat names its flavour, mode and arming;
- telemetry asked for with MAV_CMD_SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED and
  OBSTACLE_DISTANCE_3D at the control rate, GLOBAL_POSITION_INT at 1 Hz, HOME_POSITION once;
- a receive pump keeps the latest message per (system, component, type)
  (`protocol.mavlink.Link`) and ignores every system but its own autopilot's, so several vehicles
  can share one port;
- every command carries the target system and component and waits for its COMMAND_ACK; a
  refusal or three unanswered tries raise `VehicleCommandError`, naming command and result;
- ArduPilot: GUIDED, arm, NAV_TAKEOFF, then velocity setpoints (SET_POSITION_TARGET_LOCAL_NED,
  type mask 3527) every tick, far within its 3 s timeout. PX4: a setpoint stream for 1.2 s first,
  then OFFBOARD, then arm, then climb with velocity setpoints, streaming at the control rate;
- positions: LOCAL_POSITION_NED is relative to the autopilot's home, and HOME_POSITION's
  latitude, longitude and altitude place that home in the swarm's shared frame
  (`protocol.frames`), so vehicles from different homes agree on one ENU frame;
- link loss: after `LINK_TIMEOUT_S` without a message from the autopilot it is "lost": no
  command is sent (the autopilot's own failsafe acts: ArduPilot stops after 3 s, PX4 falls back
  to hold after 1 s) and the agent tells its peers. When messages return it re-enters GUIDED or
  OFFBOARD (PX4: after a new setpoint stream) and is "ok" again;
- hold and land on the operator's order or at the end of the flight.

Lockstep: the world stamps each tick's telemetry with `time_boot_ms = start + tick * dt`, and
this vehicle answers with the same `time_boot_ms` in its setpoint, so simulated flights over
MAVLink are as reproducible as over the bus. On real aircraft the clock is `realtime`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any, Final

import numpy as np

from agent.vehicle import VehicleError
from protocol.bus import Publisher
from protocol.errors import ConfigError
from protocol.frames import GeodeticOrigin, enu_to_ned, ned_to_enu
from protocol.mavlink import (
    ARDUPILOT,
    COPTER_MODES,
    PX4_OFFBOARD,
    VELOCITY_TYPE_MASK,
    Link,
    M,
    command_name,
    flavour_of,
    mode_name,
    result_name,
)
from protocol.messages import VehicleState, VelocityCommand, encode
from protocol.scenario import Scenario

__all__ = ["LINK_TIMEOUT_S", "MavlinkVehicle", "VehicleCommandError", "VehicleError"]

log = logging.getLogger(__name__)

MIN_RATE_HZ: Final = 10.0  # setpoints go out once per tick
LINK_TIMEOUT_S: Final = 2.5  # no message from the autopilot for this long: the link is lost
ACK_TIMEOUT_S: Final = 1.0
ACK_TRIES: Final = 3
STREAM_BEFORE_OFFBOARD_S: Final = 1.2
CLIMB_M_S: Final = 2.5
ALTITUDE_TOLERANCE_M: Final = 0.3


class VehicleCommandError(VehicleError):
    """The autopilot refused a command, or never answered it."""

    def __init__(self, command: int, system: int, result: str) -> None:
        self.command = command
        self.result = result
        super().__init__(f"{command_name(command)} to system {system}: {result}")


class MavlinkVehicle:
    """The autopilot of agent `agent_id` on `url`; its system id is `system` (default id + 1).
    It climbs to world altitude `takeoff_z_m` (default: the scenario's start centre)."""

    def __init__(
        self,
        url: str,
        agent_id: int,
        scenario: Scenario,
        *,
        clock: str,
        report: Publisher | None = None,
        system: int | None = None,
        now: Callable[[], float] = time.monotonic,
        takeoff_z_m: float | None = None,
        heartbeat_timeout_s: float = 30.0,
        climb_timeout_s: float = 60.0,
    ) -> None:
        if scenario.run.control_rate_hz < MIN_RATE_HZ:
            raise ConfigError(
                "scenario.run.control_rate_hz",
                f">= {MIN_RATE_HZ:.0f} Hz with a MAVLink vehicle (PX4 wants setpoints at 10-20 Hz)",
                scenario.run.control_rate_hz,
            )
        self.id = agent_id
        self.target = agent_id + 1 if system is None else system
        self.link = Link(url, system=self.target, component=M.MAV_COMP_ID_ONBOARD_COMPUTER)
        self.clock = clock
        self.now = now
        self.report = report
        self.dt_s = scenario.dt_s
        m = scenario.mavlink
        self.origin = GeodeticOrigin(m.origin_lat_deg, m.origin_lon_deg, m.origin_alt_m)
        default_z = float(scenario.agents.start_centre_m[2])
        self.takeoff_z_m = default_z if takeoff_z_m is None else float(takeoff_z_m)
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.climb_timeout_s = climb_timeout_s
        self.status = "ok"
        self.flavour: str | None = None
        self.flying = False  # airborne under this agent's command
        self.holding = False
        # World position of the autopilot's local (EKF) origin, which LOCAL_POSITION_NED is
        # relative to; and the world altitude of its home (the ground it took off from).
        self.local_origin_m: np.ndarray | None = None
        self.home_z_m: float | None = None
        self.landed_state = M.MAV_LANDED_STATE_UNDEFINED
        self.acks: dict[int, int] = {}
        self.other_systems = 0
        self._obstacles: list[tuple[int, float, float, float]] = []
        self._obstacles_ms = -1
        self._last_rx_s = -math.inf
        self._heartbeat_due_s = -math.inf
        self._stream_vel: np.ndarray | None = None  # streamed while waiting (PX4 needs it)
        self._stream_due_s = -math.inf
        self._start_ms: int | None = None
        self._seq = 0
        self._answered_ms = -1  # time_boot_ms of the state the next command answers
        self._new_local = False
        self._recover_from_s: float | None = None
        self._recover_sent = False

    # The pump ------------------------------------------------------------------------------
    def _pump(self) -> None:
        now = self.now()
        for msg in self.link.drain():
            if msg.get_srcSystem() != self.target:
                self.other_systems += 1
                continue
            if msg.get_srcComponent() != 1 and msg.get_type() != "COMMAND_ACK":
                continue
            self._last_rx_s = now
            kind = msg.get_type()
            if kind == "HEARTBEAT":
                self._on_heartbeat(msg, now)
            elif kind == "LOCAL_POSITION_NED":
                self._new_local = True
            elif kind == "COMMAND_ACK":
                if msg.target_system in (0, self.target):
                    self.acks[msg.command] = msg.result
            elif kind == "HOME_POSITION":
                # LOCAL_POSITION_NED is relative to the EKF origin, and HOME_POSITION gives home
                # both geodetically and in that local frame: the origin is their difference.
                home = self.origin.to_enu(
                    msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
                )
                self.local_origin_m = home - ned_to_enu(np.array([msg.x, msg.y, msg.z]))
                self.home_z_m = float(home[2])
            elif kind == "GLOBAL_POSITION_INT" and self.local_origin_m is None:
                self._home_from_global(msg)
            elif kind == "EXTENDED_SYS_STATE":
                self.landed_state = msg.landed_state
            elif kind == "OBSTACLE_DISTANCE_3D" and msg.frame == M.MAV_FRAME_LOCAL_NED:
                if msg.time_boot_ms != self._obstacles_ms:
                    self._obstacles, self._obstacles_ms = [], msg.time_boot_ms
                if self.local_origin_m is not None and 0 <= msg.obstacle_id < 65535:
                    p = self.local_origin_m + ned_to_enu(np.array([msg.x, msg.y, msg.z]))
                    if np.isfinite(p).all():
                        self._obstacles.append((int(msg.obstacle_id), *map(float, p)))  # type: ignore[arg-type]
        self._service_link(now)

    def _home_from_global(self, g: Any) -> None:
        """Without HOME_POSITION: the local origin is where GLOBAL_POSITION_INT says the
        vehicle is, less its LOCAL_POSITION_NED offset of the same instant (within one tick)."""
        loc = self.local
        if loc is None or abs(int(g.time_boot_ms) - int(loc.time_boot_ms)) > 1000 * self.dt_s:
            return
        here = self.origin.to_enu(g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3)
        self.local_origin_m = here - ned_to_enu(np.array([loc.x, loc.y, loc.z]))
        if self.home_z_m is None:
            self.home_z_m = float(here[2]) - g.relative_alt * 1e-3
        log.info("agent %d: local origin from GLOBAL_POSITION_INT (no HOME_POSITION)", self.id)

    def _service_link(self, now: float) -> None:
        if now >= self._heartbeat_due_s:
            self._heartbeat_due_s = now + 1.0
            self.link.mav.heartbeat_send(
                M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
            )
        if self._stream_vel is not None and now >= self._stream_due_s:
            self._stream_due_s = now + 0.05
            self._setpoint(self._stream_vel, self._boot_ms())
        lost = math.isfinite(self._last_rx_s) and now - self._last_rx_s > LINK_TIMEOUT_S
        if lost and self.status == "ok":
            log.warning("agent %d: MAVLink link to system %d lost", self.id, self.target)
            self.status = "lost"
        elif not lost and self.status == "lost":
            log.info("agent %d: MAVLink link to system %d back", self.id, self.target)
            self.status = "ok"
            # Decide on a heartbeat sent after the link came back, not the one before it.
            self.link.latest.pop((self.target, 1, "HEARTBEAT"), None)
            if self.flying and not self.holding:
                self._start_recovery(now)
        if self._recover_from_s is not None:
            self._recover(now)

    @property
    def heartbeat(self) -> Any:
        """The autopilot's latest HEARTBEAT (None before the first, and after a link loss)."""
        return self.link.latest.get((self.target, 1, "HEARTBEAT"))

    @property
    def local(self) -> Any:
        """The autopilot's latest LOCAL_POSITION_NED."""
        return self.link.latest.get((self.target, 1, "LOCAL_POSITION_NED"))

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        if self.flavour is None:
            self.flavour = flavour_of(msg.autopilot)
        if (
            self.flying
            and not self.holding
            and self.status == "ok"
            and self._recover_from_s is None
            and not self._in_flight_mode()
        ):
            log.warning(
                "agent %d: the autopilot is in %s, not under the agent; taking it back",
                self.id,
                self._mode(),
            )
            self._start_recovery(now)

    def _boot_ms(self) -> int:
        return int(self.local.time_boot_ms) if self.local is not None else 0

    def _in_flight_mode(self) -> bool:
        hb = self.heartbeat
        if hb is None:
            return False
        want = COPTER_MODES["GUIDED"] if self.flavour == ARDUPILOT else PX4_OFFBOARD
        return bool(hb.custom_mode == want)

    def _start_recovery(self, now: float) -> None:
        self._recover_from_s, self._recover_sent = now, False

    def _stop_recovery(self) -> None:
        self._recover_from_s, self._recover_sent, self._stream_vel = None, False, None

    def _recover(self, now: float) -> None:
        """Back under the agent (after a link loss, a hold, or a mode change it did not ask
        for): stream hold setpoints, ask for GUIDED/OFFBOARD (PX4: after 1.2 s of stream),
        done when a heartbeat shows it. A refused mode change degrades the vehicle."""
        assert self._recover_from_s is not None
        self._stream_vel = np.zeros(3)
        if self.heartbeat is None:
            return  # wait for a fresh one
        if self._in_flight_mode():
            self._stop_recovery()
            log.info("agent %d: back in %s", self.id, self._mode())
            return
        waited = now - self._recover_from_s
        result = self.acks.get(M.MAV_CMD_DO_SET_MODE)
        if self._recover_sent and result not in (
            None,
            M.MAV_RESULT_ACCEPTED,
            M.MAV_RESULT_IN_PROGRESS,
        ):
            self.degrade(
                str(VehicleCommandError(M.MAV_CMD_DO_SET_MODE, self.target, result_name(result)))
            )
            return
        if not self._recover_sent and (
            self.flavour == ARDUPILOT or waited >= STREAM_BEFORE_OFFBOARD_S
        ):
            self.acks.pop(M.MAV_CMD_DO_SET_MODE, None)
            self._send_mode_command()
            self._recover_sent = True
        elif self._recover_sent and waited > STREAM_BEFORE_OFFBOARD_S + 3 * ACK_TIMEOUT_S:
            self._start_recovery(now)  # no answer, or no mode change: try again

    def _mode(self) -> str:
        hb = self.heartbeat
        return mode_name(self.flavour or "", hb.custom_mode) if hb is not None else "unknown"

    # Commands ------------------------------------------------------------------------------
    def _send_command(self, command: int, params: tuple[float, ...], confirmation: int) -> None:
        p = (*params, *([0.0] * (7 - len(params))))
        self.link.mav.command_long_send(self.target, 1, command, confirmation, *p)

    def _flight_mode_params(self) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE's parameters for GUIDED (ArduPilot) or OFFBOARD (PX4)."""
        if self.flavour == ARDUPILOT:
            return (1, COPTER_MODES["GUIDED"])
        return (1, 6, 0)  # custom mode enabled; PX4 main mode 6, OFFBOARD

    def _send_mode_command(self) -> None:
        self._send_command(M.MAV_CMD_DO_SET_MODE, self._flight_mode_params(), 0)

    def command_ack(
        self, command: int, *params: float, service: Callable[[], None] = lambda: None
    ) -> None:
        """Send `command` and wait for its ACCEPTED; anything else is a VehicleCommandError."""
        for attempt in range(ACK_TRIES):
            self.acks.pop(command, None)
            self._send_command(command, params, attempt)
            deadline = self.now() + ACK_TIMEOUT_S
            while self.now() < deadline:
                self._pump()
                service()
                result = self.acks.get(command)
                if result is None or result == M.MAV_RESULT_IN_PROGRESS:
                    time.sleep(0.002)
                    continue
                if result == M.MAV_RESULT_ACCEPTED:
                    return
                raise VehicleCommandError(command, self.target, result_name(result))
        raise VehicleCommandError(
            command, self.target, f"no COMMAND_ACK after {ACK_TRIES} tries of {ACK_TIMEOUT_S:.0f} s"
        )

    def _setpoint(self, vel_enu: np.ndarray, boot_ms: int) -> None:
        v = enu_to_ned(vel_enu)
        self.link.mav.set_position_target_local_ned_send(
            boot_ms & 0xFFFFFFFF,
            self.target,
            1,
            M.MAV_FRAME_LOCAL_NED,
            VELOCITY_TYPE_MASK,
            0.0,
            0.0,
            0.0,
            float(v[0]),
            float(v[1]),
            float(v[2]),
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
        )

    def _interval(self, msg_id: int, interval_s: float, service: Callable[[], None]) -> None:
        self.command_ack(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_s * 1e6, service=service)

    def _wait(
        self, what: str, ok: Callable[[], bool], timeout_s: float, service: Callable[[], None]
    ) -> None:
        deadline = self.now() + timeout_s
        while not ok():
            if self.now() > deadline:
                raise VehicleError(f"system {self.target}: {what} within {timeout_s:.0f} s")
            self._pump()
            service()
            time.sleep(0.002)

    def position_enu_m(self) -> np.ndarray | None:
        if self.local is None or self.local_origin_m is None:
            return None
        return self.local_origin_m + ned_to_enu(
            np.array([self.local.x, self.local.y, self.local.z])
        )

    # The seam ------------------------------------------------------------------------------
    def prepare(self, service: Callable[[], None], started: Callable[[], bool]) -> None:
        """Connect, set up telemetry, arm and take off; hold until `started()`."""
        self._wait(
            "no heartbeat from the autopilot",
            lambda: self.heartbeat is not None,
            self.heartbeat_timeout_s,
            service,
        )
        if self.flavour is None:
            raise VehicleError(
                f"system {self.target}: autopilot type {self.heartbeat.autopilot} is neither "
                "ArduPilot nor PX4"
            )
        log.info(
            "agent %d: %s autopilot, system %d, in %s",
            self.id,
            self.flavour,
            self.target,
            self._mode(),
        )
        self._interval(M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, self.dt_s, service)
        try:  # skyflock's simulated autopilots send it; real ones may refuse (DENIED)
            self._interval(M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D, self.dt_s, service)
        except VehicleCommandError as exc:
            log.warning("agent %d: %s; no obstacle readings from the autopilot", self.id, exc)
        self._interval(M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1.0, service)
        try:
            self.command_ack(
                M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION, service=service
            )
        except VehicleCommandError as exc:  # older autopilots: GLOBAL_POSITION_INT will do
            log.warning("agent %d: %s; placing home from GLOBAL_POSITION_INT", self.id, exc)
        self._wait(
            "no HOME_POSITION (or GLOBAL_POSITION_INT) and LOCAL_POSITION_NED",
            lambda: self.position_enu_m() is not None,
            5.0,
            service,
        )
        assert self.local_origin_m is not None and self.heartbeat is not None
        home_z = self.home_z_m if self.home_z_m is not None else float(self.local_origin_m[2])
        pos = self.position_enu_m()
        armed = bool(self.heartbeat.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        if armed and pos is not None and float(pos[2]) > home_z + 1.0:
            log.info("agent %d: the vehicle is airborne already; taking it over", self.id)
            self._take_over(service)
        else:
            self._take_off(home_z, service)
        self.flying = True
        log.info(
            "agent %d: airborne at %.1f m in %s; waiting for the start",
            self.id,
            self.takeoff_z_m,
            self._mode(),
        )
        while not started():
            self._pump()
            service()
            time.sleep(0.002)
        self._stream_vel = None

    def _take_off(self, home_z: float, service: Callable[[], None]) -> None:
        """ArduPilot: GUIDED, arm, NAV_TAKEOFF. PX4: stream, OFFBOARD, arm, climb."""
        if self.takeoff_z_m <= home_z + 1.0:
            raise VehicleError(
                f"system {self.target}: takeoff altitude {self.takeoff_z_m:.1f} m is not above "
                f"home ({home_z:.1f} m)"
            )
        self._enter_flight_mode(service)
        self.command_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, service=service)
        if self.flavour == ARDUPILOT:
            self.command_ack(
                M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, self.takeoff_z_m - home_z, service=service
            )
            self._wait(
                "no climb to takeoff altitude", self._at_altitude, self.climb_timeout_s, service
            )
        else:

            def climbed() -> bool:
                pos = self.position_enu_m()
                if pos is not None:
                    up = min(CLIMB_M_S, max(0.3, self.takeoff_z_m - float(pos[2])))
                    self._stream_vel = np.array([0.0, 0.0, up])
                return self._at_altitude()

            self._wait("no climb to takeoff altitude", climbed, self.climb_timeout_s, service)
        self._stream_vel = np.zeros(3)

    def _enter_flight_mode(self, service: Callable[[], None]) -> None:
        """PX4: stream hold setpoints for 1.2 s, then OFFBOARD. ArduPilot: GUIDED (no stream:
        on ArduPilot a velocity setpoint would cancel a takeoff)."""
        if self.flavour != ARDUPILOT:
            self._stream_vel = np.zeros(3)
            t0 = self.now()
            self._wait(
                "(streaming setpoints)",
                lambda: self.now() - t0 >= STREAM_BEFORE_OFFBOARD_S,
                10.0,
                service,
            )
        self.command_ack(M.MAV_CMD_DO_SET_MODE, *self._flight_mode_params(), service=service)

    def _take_over(self, service: Callable[[], None]) -> None:
        """An agent (re)started under an airborne vehicle: GUIDED or OFFBOARD, then hold."""
        self._enter_flight_mode(service)
        self._stream_vel = np.zeros(3)

    def _landed(self) -> bool:
        hb = self.heartbeat
        disarmed = hb is not None and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        return self.landed_state == M.MAV_LANDED_STATE_ON_GROUND or disarmed

    def _at_altitude(self) -> bool:
        pos = self.position_enu_m()
        return pos is not None and float(pos[2]) >= self.takeoff_z_m - ALTITUDE_TOLERANCE_M

    def start(self, stamp_s: float) -> None:
        """The flight's tick 0 is at vehicle time `stamp_s` (lockstep counts ticks from it)."""
        self._start_ms = int(round(stamp_s * 1000))

    def poll(self) -> VehicleState | None:
        self._pump()
        if not self._new_local:
            return None
        pos = self.position_enu_m()
        if pos is None or (self.clock == "lockstep" and self._start_ms is None):
            return None
        self._new_local = False
        boot_ms = int(self.local.time_boot_ms)
        if self.clock == "lockstep":
            assert self._start_ms is not None
            if boot_ms < self._start_ms:
                return None
            tick = int(round((boot_ms - self._start_ms) / (self.dt_s * 1000.0)))
        else:
            tick = self._seq
        half_tick_ms = self.dt_s * 500.0
        obstacles = tuple(self._obstacles) if boot_ms - self._obstacles_ms <= half_tick_ms else ()
        self._seq += 1
        self._answered_ms = boot_ms
        vel = ned_to_enu(np.array([self.local.vx, self.local.vy, self.local.vz]))
        if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
            return None
        return VehicleState(
            vehicle=self.id,
            seq=self._seq,
            tick=tick,
            stamp_s=boot_ms / 1000.0,
            pos_m=tuple(map(float, pos)),  # type: ignore[arg-type]
            vel_m_s=tuple(map(float, vel)),  # type: ignore[arg-type]
            obstacles=obstacles[:64],
        )

    def command(self, cmd: VelocityCommand) -> None:
        """Fly `cmd` (when the link is up, the vehicle is ours and not holding); report it."""
        if (
            self.status == "ok"
            and self.flying
            and not self.holding
            and self._recover_from_s is None
        ):
            self._setpoint(np.asarray(cmd.vel_m_s, dtype=np.float64), self._answered_ms)
        if self.report is not None:
            self.report.put(encode(cmd))

    def hold(self) -> None:
        """Stop commanding; the autopilot holds position in its own hold mode."""
        if self.holding or not self.flying:
            return
        self.holding = True
        self._stop_recovery()
        try:
            if self.flavour == ARDUPILOT:
                self.command_ack(M.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["LOITER"])
            else:
                self.command_ack(M.MAV_CMD_DO_SET_MODE, 1, 4, 3)  # AUTO.LOITER
        except VehicleError as exc:
            log.error("agent %d: hold: %s", self.id, exc)

    def resume(self) -> None:
        """Back under the agent's command after a hold."""
        if not self.holding:
            return
        self.holding = False
        if self.flying:
            self._start_recovery(self.now())

    def finish(self, land: bool) -> None:
        """Land (if airborne) and disarm, and wait until it is down, up to a minute. Also for a
        degraded vehicle: whatever went wrong, it does not stay in the air."""
        self._stop_recovery()
        self.flying = False
        if not land or self.status == "lost" or self.heartbeat is None:
            return
        armed = bool(self.heartbeat.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        try:
            if self.landed_state == M.MAV_LANDED_STATE_ON_GROUND or not armed:
                if armed:
                    self.command_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
                return
            self.command_ack(M.MAV_CMD_NAV_LAND)
            self._wait(
                "no landing", lambda: self._landed() or self.status == "lost", 60.0, lambda: None
            )
            if self.status == "lost":
                log.warning("agent %d: link lost while landing; the autopilot lands alone", self.id)
            else:
                log.info("agent %d: landed", self.id)
        except VehicleError as exc:
            log.error("agent %d: land: %s", self.id, exc)

    def degrade(self, reason: str) -> None:
        """The vehicle is no longer ours to command: say so to the peers, send nothing."""
        log.error("agent %d: vehicle degraded: %s", self.id, reason)
        self.status = "degraded"
        self.flying = False
        self._stop_recovery()

    def close(self) -> None:
        self.link.close()
