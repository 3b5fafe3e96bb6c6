"""A MAVLink vehicle behind the agent's vehicle seam: the agent on a companion computer.

The agent talks to its own autopilot (ArduPilot or PX4, real or posed by the world) over any
link pymavlink opens (`udpin:`, `udpout:`, `tcp:`, a serial device with its baud rate):
- heartbeats both ways at 1 Hz; the autopilot's heartbeat names its flavour, mode and arming;
- telemetry asked for with MAV_CMD_SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED and
  OBSTACLE_DISTANCE_3D at the control rate, GLOBAL_POSITION_INT at 1 Hz, HOME_POSITION once;
- a receive pump keeps the latest message per (system, component, type)
  (`protocol.mavlink.Link`) and ignores every system but its own autopilot's (MAV_COMP_ID_AUTOPILOT1
  of its system), so several vehicles can share one port;
- every command carries the target system and component and waits for its COMMAND_ACK; a
  refusal or three unanswered tries raise `VehicleCommandError`, naming command and result;
- the takeoff (`agent.mavlink_preflight`, as the landing), then velocity setpoints
  (SET_POSITION_TARGET_LOCAL_NED, type mask 3527) every tick, far within ArduPilot's 3 s
  timeout and PX4's 1 s;
- positions: LOCAL_POSITION_NED is relative to the autopilot's home, and HOME_POSITION's
  latitude, longitude and altitude place that home in the swarm's shared frame
  (`protocol.frames`), so vehicles from different homes agree on one ENU frame;
- link loss: after `LINK_TIMEOUT_S` without a message from the autopilot it is "lost": no
  command is sent (the autopilot's own failsafe acts: ArduPilot stops after 3 s, PX4 falls back
  to hold after 1 s) and the agent tells its peers. When messages return it re-enters GUIDED or
  OFFBOARD (PX4: after a new setpoint stream) and is "ok" again;
- hold and land on the operator's order or at the end of the flight;
- the autopilot's fence, read from its parameters and fence items before the takeoff
  (`agent.mavlink_fence_read`, `agent.mavlink_fence`):
  `fence` is it in the world frame (None: off or unreadable), which the agent keeps inside; a
  mode change it did not ask for while past that fence is logged as the autopilot's fence action.

What differs per flavour (the flight and hold modes, the stream before the flight mode, the
takeoff) is a `VehicleProfile` (`agent.mavlink_profiles`), known from the first heartbeat: the
vehicle, its preflight and its recovery never branch on a flavour's name.

Where the vehicle stands is one `Phase` (`agent.mavlink_phase`: the states, and the one
transition function that changes them); what it knows of the autopilot, and what it sends it,
is an `AutopilotChannel` (`agent.autopilot_channel`). Time and every wait go through the `Clock`
it is given, so its timing (the link timeout, the stream before OFFBOARD, the retries) is tested
on a fake clock.

Signing: with a `key` (`--mavlink-key FILE`) the link is MAVLink 2 signed both ways
(`protocol.mavlink_signing`): every frame the agent sends is signed, and it takes only frames
signed with the key, so neither a stranger's commands reach the autopilot (which verifies them)
nor a stranger's telemetry reaches the agent. Refused frames are counted (`signing_refused`).

Lockstep pacing: the world stamps each tick's telemetry with `time_boot_ms = start + tick * dt`,
and this vehicle answers with the same `time_boot_ms` in its setpoint, so simulated flights over
MAVLink are as reproducible as over the bus. On real aircraft the pacing is `realtime`.

About 450 lines: the seam's methods and the link's service read best in one class; the
sequences, the state machine, the channel, the fence and signing live in their own modules.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import Any, Final

import numpy as np

from agent.autopilot_channel import (
    ACK_TIMEOUT_S,
    ACK_TRIES,
    POLL_S,
    AutopilotChannel,
    VehicleCommandError,
)
from agent.fence import Fence
from agent.mavlink_fence import AutopilotFence, combine, note_position, report_breach
from agent.mavlink_fence_read import load_fence
from agent.mavlink_phase import (
    COMMANDED,
    STREAMING,
    UNDER_AGENT,
    Event,
    Phase,
    status_of,
    transition,
)
from agent.mavlink_preflight import enter_flight_mode, land_and_disarm, set_up_telemetry, take_off
from agent.mavlink_profiles import VEHICLE_PROFILES
from agent.vehicle import VehicleError
from protocol.bus import Publisher
from protocol.clock import Clock, Pacing
from protocol.errors import ConfigError
from protocol.frames import GeodeticOrigin, ned_to_enu
from protocol.limits import MAX_OBSTACLE_PARTS
from protocol.mavlink import (
    Link,
    M,
    MavlinkLink,
    result_name,
    sign,
)
from protocol.mavlink_signing import MavlinkKey
from protocol.messages import VehicleState, VelocityCommand, encode
from protocol.scenario import Scenario

__all__ = ["LINK_TIMEOUT_S", "MavlinkVehicle", "Phase", "VehicleCommandError", "VehicleError"]

log = logging.getLogger(__name__)

MIN_RATE_HZ: Final = 10.0  # setpoints go out once per tick
LINK_TIMEOUT_S: Final = 2.5  # no message from the autopilot for this long: the link is lost
# A recovery that has not brought the flight mode back after the longest stream and the time
# to answer its mode change tries again.
RECOVER_RETRY_S: Final = (
    max(p.stream_before_flight_mode_s for p in VEHICLE_PROFILES.values())
    + ACK_TRIES * ACK_TIMEOUT_S
)
STREAM_PERIOD_S: Final = 0.05  # the vehicle's own setpoint stream: 20 Hz
HEARTBEAT_PERIOD_S: Final = 1.0


class MavlinkVehicle:
    """The autopilot of agent `agent_id` on `url` (a link URL, or a link already open); its
    system id is `system` (default id + 1). It climbs to world altitude `takeoff_z_m` (default:
    the scenario's start centre). With `key` the link is signed both ways. Time, and every
    wait, is `clock`'s."""

    def __init__(
        self,
        url: str | MavlinkLink,
        agent_id: int,
        scenario: Scenario,
        *,
        clock: Clock,
        report: Publisher | None = None,
        system: int | None = None,
        takeoff_z_m: float | None = None,
        heartbeat_timeout_s: float = 30.0,
        climb_timeout_s: float = 60.0,
        key: MavlinkKey | None = None,
    ) -> None:
        if scenario.run.control_rate_hz < MIN_RATE_HZ:
            raise ConfigError(
                "scenario.run.control_rate_hz",
                f">= {MIN_RATE_HZ:.0f} Hz with a MAVLink vehicle (PX4 wants setpoints at 10-20 Hz)",
                scenario.run.control_rate_hz,
            )
        self.id = agent_id
        self.target = agent_id + 1 if system is None else system
        self.link: MavlinkLink = (
            Link(url, system=self.target, component=M.MAV_COMP_ID_ONBOARD_COMPUTER)
            if isinstance(url, str)
            else url
        )
        self.clock = clock
        self.now = clock.monotonic
        if key is not None:
            sign(self.link, key, clock)
            log.info(
                "agent %d: MAVLink signing on (key %s), unsigned frames refused",
                agent_id,
                key.fingerprint(),
            )
        self.report = report
        self.dt_s = scenario.dt_s
        m = scenario.mavlink
        origin = GeodeticOrigin(m.origin_lat_deg, m.origin_lon_deg, m.origin_alt_m)
        self.ap = AutopilotChannel(self.link, self.target, origin, self.dt_s, agent_id, clock)
        default_z = float(scenario.agents.start_centre_m[2])
        self.takeoff_z_m = default_z if takeoff_z_m is None else float(takeoff_z_m)
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.climb_timeout_s = climb_timeout_s
        self.phase = Phase.GROUND
        self.status = status_of(self.phase)  # the seam's "ok", "lost" or "degraded"; set by _on
        self.state_event: threading.Event | None = None  # a socket: polled (`Vehicle`)
        self._beneath = Phase.GROUND  # the flight phase under a lost link (see mavlink_phase)
        self._recover_from_s = -math.inf  # when the current recovery began
        self.climb_vel: np.ndarray | None = None  # what TAKING_OFF streams (ENU m/s), if any
        self._heartbeat_due_s = -math.inf
        self._stream_due_s = -math.inf
        self._start_ms: int | None = None
        self._seq = 0
        self._answered_ms = -1  # time_boot_ms of the state the next command answers
        self.fence: AutopilotFence | None = None  # the autopilot's, once read (None: none)
        self.fence_past: tuple[float, list[str]] = (-math.inf, [])  # when last past it, what
        self.fence_actions: list[tuple[float, str]] = []  # (time, mode) of each fence action

    # State ---------------------------------------------------------------------------------
    @property
    def flavour(self) -> str | None:
        return self.ap.flavour

    @property
    def heartbeat(self) -> Any:
        return self.ap.heartbeat

    @property
    def other_systems(self) -> int:
        return self.ap.other_systems

    @property
    def signing_refused(self) -> dict[str, int]:
        """Frames refused by signing, by reason (empty without a key)."""
        return {} if self.link.signing is None else dict(self.link.signing.refused)

    def _flight_phase(self) -> Phase:
        return self._beneath if self.phase is Phase.LOST else self.phase

    def _on(self, event: Event, now: float) -> None:
        before = self.phase
        self.phase, self._beneath = transition(self.phase, self._beneath, event)
        self.status = status_of(self.phase)
        if self.phase is Phase.RECOVERING and before is not Phase.RECOVERING:
            self._recover_from_s = now
        if self.phase is not before:
            log.debug(
                "agent %d: %s -> %s (%s)", self.id, before.value, self.phase.value, event.value
            )

    def _stream_velocity(self) -> np.ndarray | None:
        """The setpoint the vehicle streams on its own now (ENU m/s), or None."""
        phase = self._flight_phase()
        if phase not in STREAMING:
            return None
        return self.climb_vel if phase is Phase.TAKING_OFF else np.zeros(3)

    # The pump ------------------------------------------------------------------------------
    def _pump(self) -> None:
        now = self.now()
        for msg in self.link.drain():
            if self.ap.take(msg, now) == "HEARTBEAT":
                self._on_heartbeat(now)
        self._service_link(now)

    def _service_link(self, now: float) -> None:
        if now >= self._heartbeat_due_s:
            self._heartbeat_due_s = now + HEARTBEAT_PERIOD_S
            self.ap.send_heartbeat()
        stream = self._stream_velocity()
        if stream is not None and now >= self._stream_due_s:
            self._stream_due_s = now + STREAM_PERIOD_S
            self.ap.send_velocity(stream, self._boot_ms())
        last = self.ap.last_rx_s
        lost = math.isfinite(last) and now - last > LINK_TIMEOUT_S
        if lost and self.phase is not Phase.LOST and self.phase is not Phase.DEGRADED:
            log.warning("agent %d: MAVLink link to system %d lost", self.id, self.target)
            self._on(Event.LINK_LOST, now)
        elif not lost and self.phase is Phase.LOST:
            log.info("agent %d: MAVLink link to system %d back", self.id, self.target)
            self.ap.forget_heartbeat()  # decide on a heartbeat sent after the link came back
            self._on(Event.LINK_BACK, now)
        if self.phase in (Phase.RECOVERING, Phase.ASKED):
            self._recover(now)

    def _on_heartbeat(self, now: float) -> None:
        if self.phase in COMMANDED and not self.ap.in_flight_mode():
            report_breach(self)
            log.warning(
                "agent %d: the autopilot is in %s, not under the agent; taking it back",
                self.id,
                self.ap.mode_name(),
            )
            self._on(Event.TAKEN_AWAY, now)

    def _boot_ms(self) -> int:
        local = self.ap.local
        return int(local.time_boot_ms) if local is not None else 0

    def _recover(self, now: float) -> None:
        """Back under the agent (after a link loss, a hold, or a mode change it did not ask
        for): stream hold setpoints, ask for the flight mode (after the profile's stream: PX4's
        1.2 s), done when a heartbeat shows it. A refused mode change degrades the vehicle."""
        if self.ap.heartbeat is None:
            return  # wait for a fresh one
        if self.ap.in_flight_mode():
            self._on(Event.RECOVERED, now)
            log.info("agent %d: back in %s", self.id, self.ap.mode_name())
            return
        waited = now - self._recover_from_s
        result = self.ap.acks.get(M.MAV_CMD_DO_SET_MODE)
        asked = self.phase is Phase.ASKED
        if asked and result not in (None, M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_IN_PROGRESS):
            self.degrade(
                str(VehicleCommandError(M.MAV_CMD_DO_SET_MODE, self.target, result_name(result)))
            )
            return
        profile = self.ap.flown()
        if not asked and waited >= profile.stream_before_flight_mode_s:
            self.ap.acks.pop(M.MAV_CMD_DO_SET_MODE, None)
            self.ap.send_command(M.MAV_CMD_DO_SET_MODE, profile.mode_params(profile.flight_mode), 0)
            self._on(Event.MODE_SENT, now)
        elif asked and waited > RECOVER_RETRY_S:
            self._on(Event.RETRY, now)  # no answer, or no mode change: try again

    # Commands ------------------------------------------------------------------------------
    def command_ack(
        self, command: int, *params: float, service: Callable[[], None] = lambda: None
    ) -> None:
        """Send `command` and wait for its ACCEPTED; anything else is a VehicleCommandError."""
        self.ap.command_ack(command, params, self._tick(service))

    def wait(
        self, what: str, ok: Callable[[], bool], timeout_s: float, service: Callable[[], None]
    ) -> None:
        self.ap.wait(what, ok, timeout_s, self._tick(service))

    def _tick(self, service: Callable[[], None]) -> Callable[[], None]:
        """What a wait does between two looks: the receive pump, then the node's service."""

        def tick() -> None:
            self._pump()
            service()

        return tick

    def position_enu_m(self) -> np.ndarray | None:
        return self.ap.position_enu_m()

    # The seam ------------------------------------------------------------------------------
    def prepare(self, service: Callable[[], None], started: Callable[[], bool]) -> None:
        """Connect, set up telemetry, arm and take off; hold until `started()`."""
        try:
            self.wait(
                "no heartbeat from the autopilot",
                lambda: self.ap.heartbeat is not None,
                self.heartbeat_timeout_s,
                service,
            )
        except VehicleError as exc:
            refused = self.signing_refused
            if not refused:
                raise
            raise VehicleError(
                f"{exc}; MAVLink frames refused by signing: {refused} (does the autopilot "
                "sign with this key?)"
            ) from exc
        self.ap.flown()  # ArduPilot or PX4, else a VehicleError
        log.info(
            "agent %d: %s autopilot, system %d, in %s",
            self.id,
            self.flavour,
            self.target,
            self.ap.mode_name(),
        )
        set_up_telemetry(self, service)
        self.wait(
            "no HOME_POSITION (or GLOBAL_POSITION_INT) and LOCAL_POSITION_NED",
            lambda: self.position_enu_m() is not None,
            5.0,
            service,
        )
        load_fence(self, service)
        origin = self.ap.local_origin_m
        assert origin is not None and self.ap.heartbeat is not None
        home_z = self.ap.home_z_m if self.ap.home_z_m is not None else float(origin[2])
        pos = self.position_enu_m()
        self._on(Event.TAKEOFF, self.now())
        if self.ap.armed() and pos is not None and float(pos[2]) > home_z + 1.0:
            log.info("agent %d: the vehicle is airborne already; taking it over", self.id)
            enter_flight_mode(self, service)
        else:
            take_off(self, home_z, service)
        self._on(Event.AIRBORNE, self.now())
        log.info(
            "agent %d: airborne at %.1f m in %s; waiting for the start",
            self.id,
            self.takeoff_z_m,
            self.ap.mode_name(),
        )
        while not started():
            self._pump()
            service()
            self.clock.sleep(POLL_S)
        self._on(Event.START, self.now())

    def start(self, stamp_s: float) -> None:
        """The flight's tick 0 is at vehicle time `stamp_s` (lockstep counts ticks from it)."""
        self._start_ms = int(round(stamp_s * 1000))

    def poll(self) -> VehicleState | None:
        self._pump()
        lockstep = self.clock.pacing is Pacing.LOCKSTEP
        if not self.ap.new_local:
            return None
        pos = self.position_enu_m()
        local = self.ap.local
        if pos is None or (lockstep and self._start_ms is None):
            return None
        self.ap.new_local = False
        boot_ms = int(local.time_boot_ms)
        if lockstep:
            assert self._start_ms is not None
            if boot_ms < self._start_ms:
                return None
            tick = int(round((boot_ms - self._start_ms) / (self.dt_s * 1000.0)))
        else:
            tick = self._seq
        note_position(self, pos)
        obstacles = self.ap.obstacles_at(boot_ms)
        self._seq += 1
        self._answered_ms = boot_ms
        vel = ned_to_enu(np.array([local.vx, local.vy, local.vz]))
        if not (np.isfinite(pos).all() and np.isfinite(vel).all()):
            return None
        return VehicleState(
            vehicle=self.id,
            seq=self._seq,
            tick=tick,
            stamp_s=boot_ms / 1000.0,
            pos_m=tuple(map(float, pos)),  # type: ignore[arg-type]
            vel_m_s=tuple(map(float, vel)),  # type: ignore[arg-type]
            obstacles=obstacles[:MAX_OBSTACLE_PARTS],
        )

    def command(self, cmd: VelocityCommand) -> None:
        """Fly `cmd` (when the link is up, the vehicle is ours and not holding); report it."""
        if self.phase in COMMANDED:
            self.ap.send_velocity(np.asarray(cmd.vel_m_s, dtype=np.float64), self._answered_ms)
        if self.report is not None:
            self.report.put(encode(cmd))

    def hold(self) -> None:
        """Stop commanding; the autopilot holds position in its own hold mode."""
        if self._flight_phase() not in UNDER_AGENT:
            return
        self._on(Event.HOLD, self.now())
        try:
            profile = self.ap.flown()
            self.command_ack(M.MAV_CMD_DO_SET_MODE, *profile.mode_params(profile.hold_mode))
        except VehicleError as exc:
            log.error("agent %d: hold: %s", self.id, exc)

    def resume(self) -> None:
        """Back under the agent's command after a hold."""
        if self._flight_phase() is Phase.HOLDING:
            self._on(Event.RESUME, self.now())

    def finish(self, land: bool) -> None:
        """Land (if airborne) and disarm, and wait until it is down, up to a minute. Also for a
        degraded vehicle: whatever went wrong, it does not stay in the air."""
        self._on(Event.FINISH, self.now())
        if not land or self.phase is Phase.LOST or self.ap.heartbeat is None:
            return
        land_and_disarm(self)

    def fence_for(self, mission: Fence) -> Fence:
        """The tighter of the mission's fence and the autopilot's (read in `prepare`)."""
        return combine(mission, self.fence)

    def degrade(self, reason: str) -> None:
        """The vehicle is no longer ours to command: say so to the peers, send nothing."""
        log.error("agent %d: vehicle degraded: %s", self.id, reason)
        self._on(Event.DEGRADE, self.now())

    def close(self) -> None:
        refused = self.signing_refused
        if refused:
            log.warning("agent %d: MAVLink signing refused %s", self.id, refused)
        self.link.close()
