"""The simulated autopilots' rules: one MAVLink state machine, one profile per flavour.

Everything that decides how an autopilot answers lives here: `Autopilot.handle(msg, now_s,
pos_m)` takes one received message and returns the replies (pymavlink message objects: a
COMMAND_ACK, a TIMESYNC); `Autopilot.control(now_s, pos_m)` says what the vehicle does now (the
velocity its kinematics track). No socket, no clock: `now_s` is the vehicle's time since boot,
which the caller passes (simulated in lockstep, the wall clock in real time), so the timing
rules hold in both and are tested with exact times.

What differs between ArduCopter and PX4 is data in a `Profile` (`world.mavlink_profiles`),
never a branch on the flavour's name. The rules are the flavours' documented
defaults:
- every COMMAND_LONG, COMMAND_INT addressed to it and SET_MODE is acknowledged
  (MAV_RESULT_UNSUPPORTED for what it does not know; NaN in an integer parameter: DENIED);
- ArduCopter: arm in GUIDED, LOITER, ALT_HOLD, STABILIZE or BRAKE; NAV_TAKEOFF (param 7: metres
  above home) only when GUIDED, armed and landed; velocity setpoints fly only in GUIDED once
  airborne; without a new setpoint for 3 s it stops and holds position (staying in GUIDED);
- PX4: OFFBOARD is refused (MAV_RESULT_TEMPORARILY_REJECTED) unless setpoints have streamed for
  at least 1 s with no gap over 0.5 s (faster than 2 Hz); in OFFBOARD without a setpoint for 1 s
  (COM_OF_LOSS_T) it falls back to AUTO.LOITER and holds; NAV_TAKEOFF (param 7: altitude AMSL,
  NaN for the default 2.5 m) climbs in AUTO.TAKEOFF and then holds in AUTO.LOITER; armed in
  OFFBOARD on the ground, an upward velocity setpoint lifts off;
- LAND (ArduCopter mode LAND, PX4 AUTO.LAND or MAV_CMD_NAV_LAND) descends, touches down and
  disarms;
- the fence (`world.mavlink_fence`): PARAM_REQUEST_READ, PARAM_REQUEST_LIST and PARAM_SET of
  its parameters are answered with PARAM_VALUE, its fence items with the mission protocol;
  armed and airborne, a new breach of an enabled limit performs the fence action
  (`protocol.mavlink_fence.FenceAction`), a mode change nobody asked for: hold (PX4
  AUTO.LOITER), brake (ArduCopter BRAKE), return (RTL, AUTO.RTL) or land; report only changes
  nothing. ArduCopter lands instead when the breach is over 100 m past the fence. No action is
  taken while the autopilot is already returning or landing;
- RTL (ArduCopter RTL, PX4 AUTO.RTL), simplified: back above home at the current altitude,
  kept within the fence's altitude limits less its margin, then down as LAND.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from protocol.frames import GeodeticOrigin, ned_to_enu
from protocol.mavlink import M, custom_mode_of, mode_name
from world.mavlink_fence import AutopilotFence, action_mode
from world.mavlink_profiles import (
    PX4_STREAM_GAP_S,
    PX4_STREAM_MIN_S,
    Profile,
    TakeoffAltitude,
)
from world.mavlink_telemetry import Schedule

__all__ = ["Autopilot"]

CLIMB_M_S: Final = 2.5
LAND_M_S: Final = 1.5
HOLD_GAIN_1_S: Final = 1.0
HOLD_MAX_M_S: Final = 3.0
GROUND_TOLERANCE_M: Final = 0.05
RTL_ARRIVED_M: Final = 1.0  # RTL descends once this close to home horizontally
FORCE_DISARM: Final = 21196  # MAV_CMD_COMPONENT_ARM_DISARM param 2: disarm even in flight
READY_SETPOINT_AGE_S: Final = 0.5

_ACCEPTED: Final = M.MAV_RESULT_ACCEPTED
_DENIED: Final = M.MAV_RESULT_DENIED
_UNSUPPORTED: Final = M.MAV_RESULT_UNSUPPORTED
_TEMP_REJECTED: Final = M.MAV_RESULT_TEMPORARILY_REJECTED
_AUTOPILOT: Final = M.MAV_COMP_ID_AUTOPILOT1
# SET_POSITION_TARGET_LOCAL_NED type mask bits: 0-2 ignore x, y, z; 3-5 ignore vx, vy, vz.
_IGNORE_POSITION: Final = (
    M.POSITION_TARGET_TYPEMASK_X_IGNORE
    | M.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | M.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_IGNORE_VELOCITY: Final = (
    M.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | M.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
# Parameters a command reads as integers (NaN there is a malformed command: DENIED).
_INT_PARAMS: Final = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: (0,),
    M.MAV_CMD_DO_SET_MODE: (0, 1, 2),
    M.MAV_CMD_SET_MESSAGE_INTERVAL: (0, 1),
    M.MAV_CMD_REQUEST_MESSAGE: (0,),
}
_ENC: Final[Any] = M.MAVLink(None)
_FENCE_MESSAGES: Final = frozenset(
    {"PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET", "MISSION_REQUEST_LIST"}
    | {"MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_COUNT", "MISSION_ACK"}
)


def _toward(target_m: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
    """A position controller's velocity toward `target_m`, speed-limited."""
    v = HOLD_GAIN_1_S * (target_m - pos_m)
    n = float(np.linalg.norm(v))
    return v if n <= HOLD_MAX_M_S else v * (HOLD_MAX_M_S / n)


@dataclass
class Autopilot:
    """One simulated autopilot's MAVLink state machine (no socket, no clock, no physics).

    `system` is `index + 1`; `reject` lists commands refused as a failed pre-flight check would.
    Positions are world ENU metres; `home_enu_m` is the ground it stands on at boot.
    """

    index: int
    profile: Profile
    origin: GeodeticOrigin
    home_enu_m: np.ndarray
    sensor_range_m: float = 15.0
    reject: frozenset[int] = frozenset()
    armed: bool = False
    landed: bool = True
    custom_mode: int = field(init=False)  # the profile's initial mode at boot
    takeoff_target_z_m: float | None = None
    hold_enu_m: np.ndarray | None = None
    setpoint_enu: np.ndarray | None = None  # velocity (kind "vel") or position (kind "pos")
    setpoint_kind: str = "vel"
    setpoint_s: float = -math.inf
    setpoint_boot_ms: int = -1  # time_boot_ms of the newest setpoint (lockstep answers)
    stream_start_s: float = -math.inf
    gcs_heartbeat_s: float = -math.inf
    schedule: Schedule = field(default_factory=Schedule)
    acks: list[tuple[int, int]] = field(default_factory=list)  # (command, result), for tests
    counts: dict[str, int] = field(default_factory=dict)
    fence: AutopilotFence | None = None  # default: the flavour's fence parameters, defaults
    fence_events: list[tuple[float, frozenset[str], str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.system = self.index + 1
        self.home_enu_m = np.asarray(self.home_enu_m, dtype=np.float64)
        self.custom_mode = self.profile.initial_mode
        if self.fence is None:
            self.fence = AutopilotFence.of(self.profile.flavour)

    # State -------------------------------------------------------------------------------
    @property
    def flavour(self) -> str:
        return self.profile.flavour

    @property
    def mode(self) -> str:
        return mode_name(self.flavour, self.custom_mode)

    def in_flight_mode(self) -> bool:
        """In GUIDED (ArduCopter) or OFFBOARD (PX4): velocity setpoints fly."""
        return self.custom_mode == self.profile.flight_mode

    def ready(self, now_s: float) -> bool:
        """Airborne, armed, in GUIDED or OFFBOARD, done with any takeoff, and getting setpoints
        that say hold (a companion that climbs on velocity setpoints is not done yet)."""
        sp = self.setpoint_enu
        return (
            self.armed
            and not self.landed
            and self.takeoff_target_z_m is None
            and self.in_flight_mode()
            and now_s - self.setpoint_s <= READY_SETPOINT_AGE_S
            and sp is not None
            and self.setpoint_kind == "vel"
            and float(np.linalg.norm(sp)) < 0.05
        )

    def describe(self) -> str:
        state = "armed" if self.armed else "disarmed"
        where = "landed" if self.landed else "airborne"
        who = f"vehicle {self.index} ({self.flavour}, system {self.system})"
        return f"{who}: {self.mode}, {state}, {where}"

    def count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _stream_ok(self, now_s: float) -> bool:
        return (
            now_s - self.setpoint_s <= PX4_STREAM_GAP_S
            and now_s - self.stream_start_s >= PX4_STREAM_MIN_S
        )

    # Receiving ---------------------------------------------------------------------------
    def handle(self, msg: Any, now_s: float, pos_m: np.ndarray) -> list[Any]:
        """Take one received message at vehicle time `now_s` with the vehicle at `pos_m`;
        return the replies to send."""
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.get_srcSystem() != self.system or msg.get_srcComponent() != _AUTOPILOT:
                self.gcs_heartbeat_s = now_s
        elif kind in ("COMMAND_LONG", "COMMAND_INT") and self._for_me(msg):
            p = (msg.param1, msg.param2, msg.param3, msg.param4)
            if kind == "COMMAND_LONG":
                params = (*p, msg.param5, msg.param6, msg.param7)
            else:
                params = (*p, msg.x, msg.y, msg.z)
            return [self._ack(msg, msg.command, self._command(msg.command, params, now_s, pos_m))]
        elif kind == "SET_MODE" and msg.target_system == self.system:
            result = self._set_mode(msg.custom_mode, now_s, pos_m)
            return [self._ack(msg, M.MAVLINK_MSG_ID_SET_MODE, result)]
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and self._for_me(msg):
            self._setpoint(msg, now_s)
        elif kind in _FENCE_MESSAGES and self._for_me(msg):
            assert self.fence is not None
            return self.fence.handle(msg)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            return [_ENC.timesync_encode(int(now_s * 1e9), msg.ts1)]
        return []

    def _for_me(self, msg: Any) -> bool:
        return msg.target_system in (0, self.system) and msg.target_component in (0, _AUTOPILOT)

    def _ack(self, msg: Any, command: int, result: int) -> Any:
        self.acks.append((command, result))
        return _ENC.command_ack_encode(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _setpoint(self, msg: Any, now_s: float) -> None:
        # Only the fields the type mask uses are read (and must be finite), as autopilots do.
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            vec: tuple[float, ...] = ()
        elif msg.type_mask & _IGNORE_VELOCITY == 0:
            self.setpoint_kind, vec = "vel", (msg.vx, msg.vy, msg.vz)
        elif msg.type_mask & _IGNORE_POSITION == 0:
            self.setpoint_kind, vec = "pos", (msg.x, msg.y, msg.z)
        else:
            vec = ()
        if not vec or not all(map(math.isfinite, vec)):
            self.count("setpoint_refused")
            return
        self.setpoint_enu = ned_to_enu(np.array(vec, dtype=np.float64))
        if self.setpoint_kind == "pos":
            self.setpoint_enu = self.setpoint_enu + self.home_enu_m
        if now_s - self.setpoint_s > PX4_STREAM_GAP_S:
            self.stream_start_s = now_s
        self.setpoint_s = now_s
        self.setpoint_boot_ms = int(msg.time_boot_ms)
        self.count("setpoints")

    def _command(self, command: int, p: Sequence[float], now_s: float, pos_m: np.ndarray) -> int:
        if command in self.reject:
            return self.profile.refuse
        if command in _INT_PARAMS and not all(math.isfinite(p[k]) for k in _INT_PARAMS[command]):
            return _DENIED
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(p[0] >= 0.5, p[1] == FORCE_DISARM, now_s)
        if command == M.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], pos_m)
        if command == M.MAV_CMD_NAV_LAND:
            return self._set_mode(self.profile.land_mode, now_s, pos_m)
        if command == M.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return _UNSUPPORTED
            return self._set_mode(custom_mode_of(self.flavour, p[1], p[2]), now_s, pos_m)
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            return _ACCEPTED if self.schedule.set_interval(int(p[0]), int(p[1])) else _DENIED
        if command == M.MAV_CMD_REQUEST_MESSAGE:
            return _ACCEPTED if self.schedule.request(int(p[0])) else _DENIED
        if command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.schedule.request(M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            return _ACCEPTED
        return _UNSUPPORTED

    def _arm(self, arm: bool, force: bool, now_s: float) -> int:
        p = self.profile
        if not arm:
            if not self.landed and not force:
                return p.refuse
            self.armed = False
            return _ACCEPTED
        if self.armed:
            return _ACCEPTED
        if self.custom_mode not in p.armable_modes:
            return p.refuse
        if p.stream_before_flight_mode and self.in_flight_mode() and not self._stream_ok(now_s):
            return p.refuse
        self.armed = True
        return _ACCEPTED

    def _takeoff(self, altitude: float, pos_m: np.ndarray) -> int:
        p = self.profile
        if not self.armed or not self.landed:
            return p.refuse
        ground = float(self.home_enu_m[2])
        if p.takeoff_mode is None and not self.in_flight_mode():
            return p.refuse
        if not math.isfinite(altitude):
            if p.takeoff_default_m is None:
                return p.refuse
            target = ground + p.takeoff_default_m
        elif p.takeoff_altitude is TakeoffAltitude.AMSL:
            lat, lon, _ = self.origin.to_geodetic(pos_m)
            target = float(self.origin.to_enu(lat, lon, altitude)[2])
        else:
            target = ground + float(altitude)
        if target <= ground:
            return p.refuse
        self.takeoff_target_z_m = target
        if p.takeoff_mode is not None:
            self.custom_mode = p.takeoff_mode
        self.landed = False
        return _ACCEPTED

    def _set_mode(self, custom: int, now_s: float, pos_m: np.ndarray) -> int:
        p = self.profile
        if custom not in p.modes:
            return _UNSUPPORTED
        if custom == p.flight_mode and p.stream_before_flight_mode and not self._stream_ok(now_s):
            return _TEMP_REJECTED
        if custom == p.takeoff_mode:
            if not self.landed:
                return _TEMP_REJECTED
            return self._takeoff(math.nan, pos_m)
        if custom != self.custom_mode:
            self.hold_enu_m = np.array(pos_m, dtype=np.float64)
            self.takeoff_target_z_m = None
        self.custom_mode = custom
        return _ACCEPTED

    # Acting ------------------------------------------------------------------------------
    def _hold(self, pos_m: np.ndarray) -> np.ndarray:
        if self.hold_enu_m is None:
            self.hold_enu_m = np.array(pos_m, dtype=np.float64)
        return _toward(self.hold_enu_m, pos_m)

    def _lifts_off(self, now_s: float) -> bool:
        sp = self.setpoint_enu
        return (
            self.profile.lifts_off_on_setpoint
            and self.armed
            and self.in_flight_mode()
            and sp is not None
            and self.setpoint_kind == "vel"
            and now_s - self.setpoint_s <= self.profile.setpoint_timeout_s
            and sp[2] > 0.2
        )

    # The fence ---------------------------------------------------------------------------
    def _check_fence(self, now_s: float, pos_m: np.ndarray) -> None:
        """A new breach performs the fence action (not while returning or landing)."""
        assert self.fence is not None
        rel = tuple(map(float, pos_m - self.home_enu_m))
        new = self.fence.check(rel)  # type: ignore[arg-type]
        if not new or self.custom_mode in (self.profile.rtl_mode, self.profile.land_mode):
            return
        mode = action_mode(self.profile, self.fence.limits(), rel)  # type: ignore[arg-type]
        self.count("fence_breach")
        if mode is not None:
            self.custom_mode = mode
            self.hold_enu_m = np.array(pos_m, dtype=np.float64)
            self.takeoff_target_z_m = None
        self.fence_events.append((now_s, frozenset(new), self.mode))

    def _over_home(self, pos_m: np.ndarray) -> bool:
        return float(np.hypot(*(pos_m[:2] - self.home_enu_m[:2]))) <= RTL_ARRIVED_M

    def _return(self, pos_m: np.ndarray) -> np.ndarray:
        """RTL's way home: above home at the current altitude, inside the altitude limits."""
        assert self.fence is not None
        z = self.fence.return_z(float(self.home_enu_m[2]), float(pos_m[2]))
        self.hold_enu_m = np.array([self.home_enu_m[0], self.home_enu_m[1], z])  # the descent's
        return _toward(self.hold_enu_m, pos_m)

    def control(self, now_s: float, pos_m: np.ndarray) -> tuple[np.ndarray, bool]:
        """(velocity setpoint ENU m/s, on the ground) for the kinematics, now."""
        zero = np.zeros(3)
        p = self.profile
        if self.landed:
            if not self._lifts_off(now_s):
                return zero, True
            self.landed = False
        if self.armed:
            self._check_fence(now_s, pos_m)
        if self.custom_mode == p.rtl_mode and not self._over_home(pos_m):
            return self._return(pos_m), False
        if self.custom_mode in (p.land_mode, p.rtl_mode):
            if pos_m[2] <= float(self.home_enu_m[2]) + GROUND_TOLERANCE_M:
                self.landed, self.armed = True, False
                assert self.fence is not None
                self.fence.landed()
                return zero, True
            v = self._hold(pos_m)
            return np.array([v[0], v[1], -LAND_M_S]), False
        if self.takeoff_target_z_m is not None:
            if pos_m[2] >= self.takeoff_target_z_m - 0.1:
                self.takeoff_target_z_m = None
                self.hold_enu_m = np.array(pos_m, dtype=np.float64)
                if p.after_takeoff_mode is not None and self.custom_mode == p.takeoff_mode:
                    self.custom_mode = p.after_takeoff_mode
            else:
                climb = min(CLIMB_M_S, max(0.3, self.takeoff_target_z_m - float(pos_m[2])))
                if self.hold_enu_m is None:
                    self.hold_enu_m = np.array(pos_m, dtype=np.float64)
                # Hold the spot horizontally only: the climb is the vertical command.
                level = np.array([pos_m[0], pos_m[1], self.hold_enu_m[2]])
                v = _toward(self.hold_enu_m, level)
                return np.array([v[0], v[1], climb]), False
        if self.in_flight_mode() and self.setpoint_enu is not None:
            if now_s - self.setpoint_s <= p.setpoint_timeout_s:
                self.hold_enu_m = None
                if self.setpoint_kind == "pos":
                    return _toward(self.setpoint_enu, pos_m), False
                return self.setpoint_enu.copy(), False
            if p.loss_mode is not None:
                self.custom_mode = p.loss_mode
                self.count("offboard_loss")
        return self._hold(pos_m), False
