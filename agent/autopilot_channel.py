"""A companion computer's channel to its autopilot: what it knows of it, and what it sends it.

`AutopilotChannel.take(msg, now_s)` reads one received message: only its own autopilot's (system
`target`, component MAV_COMP_ID_AUTOPILOT1; COMMAND_ACKs from any of its components), so several
vehicles can share one port. It keeps the flavour's profile (`agent.mavlink_profiles`, from the
first heartbeat), the landed state,
the command results, the obstacle readings of the newest instant and the autopilot's local
origin in the swarm's shared frame: LOCAL_POSITION_NED is relative to the autopilot's local (EKF)
origin, and HOME_POSITION gives home both geodetically and in that local frame, so the origin is
their difference; without HOME_POSITION, GLOBAL_POSITION_INT and LOCAL_POSITION_NED of the same
instant give it (`protocol.frames` converts).

Sending: heartbeats, velocity setpoints (SET_POSITION_TARGET_LOCAL_NED, type mask 3527) and
commands, each addressed to the target system and MAV_COMP_ID_AUTOPILOT1. `command_ack` sends a
command and waits for its COMMAND_ACK (three tries of `ACK_TIMEOUT_S`), `wait` waits for a
condition with a deadline; both wait on the `Clock` they are given and call `tick()` (the
vehicle's receive pump and the node's service) between two looks.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import Any, Final

import numpy as np

from agent.mavlink_profiles import VehicleProfile, profile_of
from agent.vehicle import VehicleError
from protocol.clock import Clock
from protocol.frames import GeodeticOrigin, enu_to_ned, ned_to_enu
from protocol.mavlink import (
    VELOCITY_TYPE_MASK,
    M,
    MavlinkLink,
    command_name,
    result_name,
)
from protocol.mavlink_fence import param_id

__all__ = ["ACK_TIMEOUT_S", "ACK_TRIES", "AUTOPILOT", "AutopilotChannel", "VehicleCommandError"]

log = logging.getLogger(__name__)

AUTOPILOT: Final = M.MAV_COMP_ID_AUTOPILOT1
NO_OBSTACLE_ID: Final = 65535  # OBSTACLE_DISTANCE_3D: an id out of range
ACK_TIMEOUT_S: Final = 1.0
ACK_TRIES: Final = 3
POLL_S: Final = 0.002  # how long a wait sleeps between two looks at the link


class VehicleCommandError(VehicleError):
    """The autopilot refused a command, or never answered it."""

    def __init__(self, command: int, system: int, result: str) -> None:
        self.command = command
        self.result = result
        super().__init__(f"{command_name(command)} to system {system}: {result}")


class AutopilotChannel:
    """The autopilot of system `target` on `link`, as its messages describe it; time is
    `clock`'s."""

    def __init__(
        self,
        link: MavlinkLink,
        target: int,
        origin: GeodeticOrigin,
        dt_s: float,
        agent_id: int,
        clock: Clock,
    ) -> None:
        self.link = link
        self.clock = clock
        self.target = target
        self.origin = origin
        self.dt_s = dt_s
        self.agent_id = agent_id
        self.profile: VehicleProfile | None = None  # from the first heartbeat
        self.landed_state = M.MAV_LANDED_STATE_UNDEFINED
        self.acks: dict[int, int] = {}
        self.other_systems = 0
        # World position of the autopilot's local (EKF) origin, which LOCAL_POSITION_NED is
        # relative to; and the world altitude of its home (the ground it took off from).
        self.local_origin_m: np.ndarray | None = None
        self.home_z_m: float | None = None
        self.last_rx_s = -math.inf
        self.new_local = False
        self._obstacles: list[tuple[int, float, float, float]] = []
        self._obstacles_ms = -1
        self.home_enu_m: np.ndarray | None = None  # world position of home, once known
        self.params: dict[str, float] = {}  # PARAM_VALUEs received, decoded, by id
        self.fence_count: int | None = None  # MISSION_COUNT of the fence items
        self.fence_items: dict[int, Any] = {}  # their MISSION_ITEM_INTs, by sequence number

    @property
    def heartbeat(self) -> Any:
        """The autopilot's latest HEARTBEAT (None before the first, and after a link loss)."""
        return self.link.latest.get((self.target, AUTOPILOT, "HEARTBEAT"))

    @property
    def local(self) -> Any:
        """The autopilot's latest LOCAL_POSITION_NED."""
        return self.link.latest.get((self.target, AUTOPILOT, "LOCAL_POSITION_NED"))

    def forget_heartbeat(self) -> None:
        """Decide on a heartbeat sent from now on, not on the one kept."""
        self.link.latest.pop((self.target, AUTOPILOT, "HEARTBEAT"), None)

    def take(self, msg: Any, now_s: float) -> str | None:
        """Read one received message; its type if it is the autopilot's, else None."""
        if msg.get_srcSystem() != self.target:
            self.other_systems += 1
            return None
        kind = str(msg.get_type())
        if msg.get_srcComponent() != AUTOPILOT and kind != "COMMAND_ACK":
            return None
        self.last_rx_s = now_s
        if kind == "HEARTBEAT":
            if self.profile is None:
                self.profile = profile_of(msg.autopilot)
        elif kind == "LOCAL_POSITION_NED":
            self.new_local = True
        elif kind == "COMMAND_ACK":
            if msg.target_system in (0, self.target):
                self.acks[msg.command] = msg.result
        elif kind == "HOME_POSITION":
            home = self.origin.to_enu(
                msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3
            )
            self.local_origin_m = home - ned_to_enu(np.array([msg.x, msg.y, msg.z]))
            self.home_z_m = float(home[2])
            self.home_enu_m = np.asarray(home, dtype=np.float64)
        elif kind == "GLOBAL_POSITION_INT" and self.local_origin_m is None:
            self._home_from_global(msg)
        elif kind == "PARAM_VALUE" and self.profile is not None:
            value = self.profile.param_value(msg.param_type, msg.param_value)
            if math.isfinite(value):
                self.params[param_id(msg.param_id)] = value
        elif kind == "MISSION_COUNT" and msg.mission_type == M.MAV_MISSION_TYPE_FENCE:
            self.fence_count = int(msg.count)
        elif kind == "MISSION_ITEM_INT" and msg.mission_type == M.MAV_MISSION_TYPE_FENCE:
            self.fence_items[int(msg.seq)] = msg
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = msg.landed_state
        elif kind == "OBSTACLE_DISTANCE_3D" and msg.frame == M.MAV_FRAME_LOCAL_NED:
            self._obstacle(msg)
        return kind

    def _obstacle(self, msg: Any) -> None:
        if msg.time_boot_ms != self._obstacles_ms:
            self._obstacles, self._obstacles_ms = [], msg.time_boot_ms
        if self.local_origin_m is not None and 0 <= msg.obstacle_id < NO_OBSTACLE_ID:
            p = self.local_origin_m + ned_to_enu(np.array([msg.x, msg.y, msg.z]))
            if np.isfinite(p).all():
                self._obstacles.append((int(msg.obstacle_id), *map(float, p)))  # type: ignore[arg-type]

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
        if self.home_enu_m is None:  # home is where the local origin is, at home's altitude
            self.home_enu_m = np.array([*self.local_origin_m[:2], self.home_z_m])
        log.info(
            "agent %d: local origin from GLOBAL_POSITION_INT (no HOME_POSITION)", self.agent_id
        )

    def obstacles_at(self, boot_ms: int) -> tuple[tuple[int, float, float, float], ...]:
        """The obstacle readings of the instant `boot_ms` (within half a tick), else none."""
        if boot_ms - self._obstacles_ms <= self.dt_s * 500.0:
            return tuple(self._obstacles)
        return ()

    def position_enu_m(self) -> np.ndarray | None:
        """The latest position in the shared world frame (ENU, m), once the origin is known."""
        if self.local is None or self.local_origin_m is None:
            return None
        return self.local_origin_m + ned_to_enu(
            np.array([self.local.x, self.local.y, self.local.z])
        )

    @property
    def flavour(self) -> str | None:
        return None if self.profile is None else self.profile.flavour

    def flown(self) -> VehicleProfile:
        """The profile of an autopilot skyflock flies (a VehicleError before its heartbeat, or
        for an autopilot type that is neither ArduPilot nor PX4)."""
        if self.profile is None:
            hb = self.heartbeat
            what = "no heartbeat yet" if hb is None else f"autopilot type {hb.autopilot} is"
            raise VehicleError(f"system {self.target}: {what} neither ArduPilot nor PX4")
        return self.profile

    def in_flight_mode(self) -> bool:
        hb = self.heartbeat
        p = self.profile
        return hb is not None and p is not None and bool(hb.custom_mode == p.flight_mode)

    def mode_name(self) -> str:
        hb, p = self.heartbeat, self.profile
        return "unknown" if hb is None or p is None else p.mode_name(hb.custom_mode)

    def armed(self) -> bool:
        hb = self.heartbeat
        return hb is not None and bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    def landed(self) -> bool:
        """On the ground (EXTENDED_SYS_STATE) or disarmed (its heartbeat)."""
        hb = self.heartbeat
        disarmed = hb is not None and not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        return self.landed_state == M.MAV_LANDED_STATE_ON_GROUND or disarmed

    # Sending -----------------------------------------------------------------------------
    def send_heartbeat(self) -> None:
        self.link.mav.heartbeat_send(
            M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE
        )

    def send_velocity(self, vel_enu: np.ndarray, boot_ms: int) -> None:
        """A velocity setpoint (world ENU m/s) answering the state of `boot_ms`."""
        v = enu_to_ned(vel_enu)
        self.link.mav.set_position_target_local_ned_send(
            boot_ms & 0xFFFFFFFF,
            self.target,
            AUTOPILOT,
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

    def send_param_read(self, name: str) -> None:
        """PARAM_REQUEST_READ of parameter `name` (by id: index -1)."""
        self.link.mav.param_request_read_send(self.target, AUTOPILOT, name.encode("ascii"), -1)

    def send_fence_request(self, seq: int | None) -> None:
        """MISSION_REQUEST_LIST (None) or MISSION_REQUEST_INT `seq` of the fence items."""
        fence = M.MAV_MISSION_TYPE_FENCE
        if seq is None:
            self.link.mav.mission_request_list_send(self.target, AUTOPILOT, fence)
        else:
            self.link.mav.mission_request_int_send(self.target, AUTOPILOT, seq, fence)

    def send_fence_ack(self) -> None:
        fence = M.MAV_MISSION_TYPE_FENCE
        self.link.mav.mission_ack_send(self.target, AUTOPILOT, M.MAV_MISSION_ACCEPTED, fence)

    def send_command(self, command: int, params: tuple[float, ...], confirmation: int) -> None:
        p = (*params, *([0.0] * (7 - len(params))))
        self.link.mav.command_long_send(self.target, AUTOPILOT, command, confirmation, *p)

    def command_ack(
        self, command: int, params: tuple[float, ...], tick: Callable[[], None]
    ) -> None:
        """Send `command` and wait for its ACCEPTED; anything else is a VehicleCommandError."""
        for attempt in range(ACK_TRIES):
            self.acks.pop(command, None)
            self.send_command(command, params, attempt)
            deadline = self.clock.monotonic() + ACK_TIMEOUT_S
            while self.clock.monotonic() < deadline:
                tick()
                result = self.acks.get(command)
                if result is None or result == M.MAV_RESULT_IN_PROGRESS:
                    self.clock.sleep(POLL_S)
                    continue
                if result == M.MAV_RESULT_ACCEPTED:
                    return
                raise VehicleCommandError(command, self.target, result_name(result))
        raise VehicleCommandError(
            command, self.target, f"no COMMAND_ACK after {ACK_TRIES} tries of {ACK_TIMEOUT_S:.0f} s"
        )

    def wait(
        self, what: str, ok: Callable[[], bool], timeout_s: float, tick: Callable[[], None]
    ) -> None:
        """Until `ok()`, or a VehicleError saying `what` after `timeout_s`."""
        deadline = self.clock.monotonic() + timeout_s
        while not ok():
            if self.clock.monotonic() > deadline:
                raise VehicleError(f"system {self.target}: {what} within {timeout_s:.0f} s")
            tick()
            self.clock.sleep(POLL_S)
