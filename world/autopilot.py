"""Simulated vehicles as MAVLink autopilots: each answers like an ArduCopter or a PX4.

No ArduPilot or PX4 SITL can be installed here, so the world poses as the autopilots: vehicle i
talks MAVLink 2 over UDP with system id i + 1, sending to a companion that listens on
127.0.0.1:BASE_PORT + i (PX4 multi-vehicle SITL's convention). The agent then flies the same
MAVLink code path it would fly on a real aircraft.

What each autopilot does (the rules are the flavours' documented defaults):
- heartbeat at 1 Hz with its autopilot type, base mode (armed flag, custom mode enabled) and
  custom mode; SYS_STATUS and EXTENDED_SYS_STATE (landed state) at 1 Hz;
- telemetry at the rates asked for with MAV_CMD_SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED (NED,
  relative to its home), GLOBAL_POSITION_INT, ATTITUDE, HOME_POSITION, OBSTACLE_DISTANCE (a 72
  sector horizontal scan of the simulated sensor) and OBSTACLE_DISTANCE_3D (one message per
  obstacle part in sensor range: its closest point, LOCAL_NED); MAV_CMD_REQUEST_MESSAGE for one;
- a COMMAND_ACK for every COMMAND_LONG and COMMAND_INT addressed to it (MAV_RESULT_UNSUPPORTED
  for commands it does not know) and for SET_MODE;
- ArduCopter: arm in GUIDED, LOITER, ALT_HOLD, STABILIZE or BRAKE; NAV_TAKEOFF (param 7: metres
  above home) only when GUIDED, armed and landed; velocity setpoints fly only in GUIDED once
  airborne; without a new setpoint for 3 s it stops and holds position;
- PX4: OFFBOARD is refused (MAV_RESULT_TEMPORARILY_REJECTED) unless setpoints have streamed for at
  least 1 s with no gap over 0.5 s (faster than 2 Hz); in OFFBOARD without a setpoint for 1 s
  (COM_OF_LOSS_T) it falls back to AUTO.LOITER and holds; NAV_TAKEOFF (param 7: altitude AMSL,
  NaN for the default 2.5 m) climbs in AUTO.TAKEOFF and then holds in AUTO.LOITER; armed in
  OFFBOARD on the ground, an upward velocity setpoint lifts off;
- LAND (ArduCopter mode 9, PX4 AUTO.LAND or MAV_CMD_NAV_LAND) descends, touches down and disarms.

Time is the world's: `now_s` is the vehicle's time since boot, simulated in lockstep and the wall
clock in real time, so the 3 s and 1 s rules hold in both. The physics stays in the world node:
`control` turns each autopilot's state into the velocity the kinematics track.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

from protocol.frames import GeodeticOrigin, enu_to_ned, ned_to_enu
from protocol.mavlink import (
    ARDUPILOT,
    AUTOPILOT_TYPES,
    COPTER_MODES,
    PX4,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_TAKEOFF,
    PX4_OFFBOARD,
    PX4_POSCTL,
    Link,
    M,
    mode_name,
    px4_mode,
)
from protocol.scenario import Scenario
from world.kinematics import VehicleLimits, step_vehicles
from world.obstacles import ObstacleField
from world.sensor import horizontal_scan, sense
from world.spawn import spawn

__all__ = [
    "ARDUPILOT_SETPOINT_TIMEOUT_S",
    "PX4_OFFBOARD_LOSS_S",
    "Autopilot",
    "Fleet",
    "fleet_for",
    "serve",
    "takeoff_altitudes",
]

log = logging.getLogger(__name__)

ARDUPILOT_SETPOINT_TIMEOUT_S: Final = 3.0
PX4_OFFBOARD_LOSS_S: Final = 1.0  # COM_OF_LOSS_T
PX4_STREAM_MIN_S: Final = 1.0  # setpoints must have streamed this long before OFFBOARD ...
PX4_STREAM_GAP_S: Final = 0.5  # ... with no gap longer than this (faster than 2 Hz)
PX4_TAKEOFF_DEFAULT_M: Final = 2.5  # MIS_TAKEOFF_ALT
CLIMB_M_S: Final = 2.5
LAND_M_S: Final = 1.5
HOLD_GAIN_1_S: Final = 1.0
HOLD_MAX_M_S: Final = 3.0
GROUND_TOLERANCE_M: Final = 0.05

_ACCEPTED: Final = M.MAV_RESULT_ACCEPTED
_DENIED: Final = M.MAV_RESULT_DENIED
_FAILED: Final = M.MAV_RESULT_FAILED
_UNSUPPORTED: Final = M.MAV_RESULT_UNSUPPORTED
_TEMP_REJECTED: Final = M.MAV_RESULT_TEMPORARILY_REJECTED

_HEARTBEAT, _SYS_STATUS, _ATTITUDE = 0, 1, 30
_LOCAL, _GLOBAL, _VERSION = 32, 33, 148
_HOME, _EXT_STATE = 242, 245
_SCAN, _OBSTACLE_3D = 330, 11037
# Messages this autopilot can send, with their default intervals in microseconds (-1 = off).
DEFAULT_INTERVALS_US: Final = {
    _HEARTBEAT: 1_000_000,
    _SYS_STATUS: 1_000_000,
    _EXT_STATE: 1_000_000,
    _LOCAL: 100_000,
    _GLOBAL: 200_000,
    _ATTITUDE: 250_000,
    _HOME: -1,
    _SCAN: -1,
    _OBSTACLE_3D: -1,
    _VERSION: -1,
}
# Parameters a command reads as integers (NaN there is a malformed command: DENIED).
_INT_PARAMS: Final = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: (0,),
    M.MAV_CMD_DO_SET_MODE: (0, 1, 2),
    M.MAV_CMD_SET_MESSAGE_INTERVAL: (0, 1),
    M.MAV_CMD_REQUEST_MESSAGE: (0,),
}
_ARMABLE_COPTER: Final = frozenset(
    COPTER_MODES[m] for m in ("GUIDED", "LOITER", "ALT_HOLD", "STABILIZE", "BRAKE")
)
_COPTER_HOLD: Final = frozenset(
    COPTER_MODES[m] for m in ("LOITER", "ALT_HOLD", "BRAKE", "STABILIZE")
)
_PX4_KNOWN: Final = frozenset(
    {PX4_POSCTL, PX4_OFFBOARD, PX4_AUTO_TAKEOFF, PX4_AUTO_LOITER, PX4_AUTO_LAND}
)


@dataclass
class Autopilot:
    """One simulated autopilot's MAVLink state machine (no socket, no physics).

    `handle` takes one received message; `control` says what the vehicle should do now; `due`
    lists the telemetry to send now. `send` is pymavlink's MAVLink object (its `*_send` methods).
    """

    index: int
    flavour: str
    send: Any
    origin: GeodeticOrigin
    home_enu_m: np.ndarray
    sensor_range_m: float = 15.0
    reject: frozenset[int] = frozenset()  # commands refused as a failed pre-flight check would
    armed: bool = False
    landed: bool = True
    custom_mode: int = 0
    takeoff_target_z_m: float | None = None
    hold_enu_m: np.ndarray | None = None
    setpoint_enu: np.ndarray | None = None  # velocity (kind "vel") or position (kind "pos")
    setpoint_kind: str = "vel"
    setpoint_s: float = -math.inf
    setpoint_boot_ms: int = -1  # time_boot_ms of the newest setpoint (lockstep answers)
    stream_start_s: float = -math.inf
    gcs_heartbeat_s: float = -math.inf
    intervals_us: dict[int, int] = field(default_factory=lambda: dict(DEFAULT_INTERVALS_US))
    next_due_us: dict[int, int] = field(default_factory=dict)
    once: set[int] = field(default_factory=set)
    acks: list[tuple[int, int]] = field(default_factory=list)  # (command, result), for tests
    counts: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.system = self.index + 1
        self.home_enu_m = np.asarray(self.home_enu_m, dtype=np.float64)
        self.custom_mode = (
            COPTER_MODES["STABILIZE"] if self.flavour == ARDUPILOT else PX4_AUTO_LOITER
        )

    # State -------------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return mode_name(self.flavour, self.custom_mode)

    def _flight_mode(self) -> bool:
        if self.flavour == ARDUPILOT:
            return self.custom_mode == COPTER_MODES["GUIDED"]
        return self.custom_mode == PX4_OFFBOARD

    def _land_mode(self) -> int:
        return COPTER_MODES["LAND"] if self.flavour == ARDUPILOT else PX4_AUTO_LAND

    def ready(self, now_s: float) -> bool:
        """Airborne, armed, in GUIDED or OFFBOARD, done with any takeoff, and getting setpoints
        that say hold (a companion that climbs on velocity setpoints is not done yet)."""
        sp = self.setpoint_enu
        return (
            self.armed
            and not self.landed
            and self.takeoff_target_z_m is None
            and self._flight_mode()
            and now_s - self.setpoint_s <= 0.5
            and sp is not None
            and self.setpoint_kind == "vel"
            and float(np.linalg.norm(sp)) < 0.05
        )

    def describe(self) -> str:
        state = "armed" if self.armed else "disarmed"
        where = "landed" if self.landed else "airborne"
        who = f"vehicle {self.index} ({self.flavour}, system {self.system})"
        return f"{who}: {self.mode}, {state}, {where}"

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _stream_ok(self, now_s: float) -> bool:
        return (
            now_s - self.setpoint_s <= PX4_STREAM_GAP_S
            and now_s - self.stream_start_s >= PX4_STREAM_MIN_S
        )

    # Receiving ---------------------------------------------------------------------------
    def handle(self, msg: Any, now_s: float, pos_m: np.ndarray) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.get_srcSystem() != self.system or msg.get_srcComponent() != 1:
                self.gcs_heartbeat_s = now_s
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_me(msg):
                params = (
                    (
                        msg.param1,
                        msg.param2,
                        msg.param3,
                        msg.param4,
                        msg.param5,
                        msg.param6,
                        msg.param7,
                    )
                    if kind == "COMMAND_LONG"
                    else (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
                )
                result = self._command(msg.command, params, now_s, pos_m)
                self._ack(msg, msg.command, result)
        elif kind == "SET_MODE":
            if msg.target_system == self.system:
                result = self._set_mode(msg.custom_mode, now_s, pos_m)
                self._ack(msg, M.MAVLINK_MSG_ID_SET_MODE, result)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg):
                self._setpoint(msg, now_s)
        elif kind == "TIMESYNC" and msg.tc1 == 0:
            self.send.timesync_send(int(now_s * 1e9), msg.ts1)

    def _for_me(self, msg: Any) -> bool:
        return msg.target_system in (0, self.system) and msg.target_component in (0, 1)

    def _ack(self, msg: Any, command: int, result: int) -> None:
        self.acks.append((command, result))
        self.send.command_ack_send(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )

    def _setpoint(self, msg: Any, now_s: float) -> None:
        # Only the fields the type mask uses are read (and must be finite), as autopilots do.
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            vec: tuple[float, ...] = ()
        elif msg.type_mask & 0b111000 == 0:
            self.setpoint_kind, vec = "vel", (msg.vx, msg.vy, msg.vz)
        elif msg.type_mask & 0b111 == 0:
            self.setpoint_kind, vec = "pos", (msg.x, msg.y, msg.z)
        else:
            vec = ()
        if not vec or not all(map(math.isfinite, vec)):
            self._count("setpoint_refused")
            return
        self.setpoint_enu = ned_to_enu(np.array(vec, dtype=np.float64))
        if self.setpoint_kind == "pos":
            self.setpoint_enu = self.setpoint_enu + self.home_enu_m
        if now_s - self.setpoint_s > PX4_STREAM_GAP_S:
            self.stream_start_s = now_s
        self.setpoint_s = now_s
        self.setpoint_boot_ms = int(msg.time_boot_ms)
        self._count("setpoints")

    def _command(self, command: int, p: Sequence[float], now_s: float, pos_m: np.ndarray) -> int:
        if command in self.reject:
            return _FAILED if self.flavour == ARDUPILOT else _DENIED
        if command in _INT_PARAMS and not all(math.isfinite(p[k]) for k in _INT_PARAMS[command]):
            return _DENIED
        if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(p[0] >= 0.5, p[1] == 21196, now_s)
        if command == M.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6], pos_m)
        if command == M.MAV_CMD_NAV_LAND:
            return self._set_mode(self._land_mode(), now_s, pos_m)
        if command == M.MAV_CMD_DO_SET_MODE:
            if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return _UNSUPPORTED
            custom = int(p[1]) if self.flavour == ARDUPILOT else px4_mode(int(p[1]), int(p[2]))
            return self._set_mode(custom, now_s, pos_m)
        if command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval = int(p[0]), int(p[1])
            if msg_id not in DEFAULT_INTERVALS_US:
                return _DENIED
            self.intervals_us[msg_id] = DEFAULT_INTERVALS_US[msg_id] if interval == 0 else interval
            self.next_due_us.pop(msg_id, None)
            return _ACCEPTED
        if command == M.MAV_CMD_REQUEST_MESSAGE:
            if int(p[0]) not in DEFAULT_INTERVALS_US:
                return _DENIED
            self.once.add(int(p[0]))
            return _ACCEPTED
        if command == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self.once.add(_VERSION)
            return _ACCEPTED
        return _UNSUPPORTED

    def _arm(self, arm: bool, force: bool, now_s: float) -> int:
        refuse = _FAILED if self.flavour == ARDUPILOT else _DENIED
        if not arm:
            if not self.landed and not force:
                return refuse
            self.armed = False
            return _ACCEPTED
        if self.armed:
            return _ACCEPTED
        if self.flavour == ARDUPILOT and self.custom_mode not in _ARMABLE_COPTER:
            return refuse
        if self.flavour == PX4:
            if self.custom_mode == PX4_AUTO_LAND:
                return refuse
            if self.custom_mode == PX4_OFFBOARD and not self._stream_ok(now_s):
                return refuse
        self.armed = True
        return _ACCEPTED

    def _takeoff(self, altitude: float, pos_m: np.ndarray) -> int:
        refuse = _FAILED if self.flavour == ARDUPILOT else _DENIED
        if not self.armed or not self.landed:
            return refuse
        ground = float(self.home_enu_m[2])
        if self.flavour == ARDUPILOT:
            if self.custom_mode != COPTER_MODES["GUIDED"] or not (
                math.isfinite(altitude) and altitude > 0
            ):
                return refuse
            self.takeoff_target_z_m = ground + float(altitude)
        else:
            if math.isfinite(altitude):
                lat, lon, _ = self.origin.to_geodetic(pos_m)
                target = float(self.origin.to_enu(lat, lon, altitude)[2])
            else:
                target = ground + PX4_TAKEOFF_DEFAULT_M
            if target <= ground:
                return refuse
            self.takeoff_target_z_m = target
            self.custom_mode = PX4_AUTO_TAKEOFF
        self.landed = False
        return _ACCEPTED

    def _set_mode(self, custom: int, now_s: float, pos_m: np.ndarray) -> int:
        if self.flavour == ARDUPILOT:
            if custom not in (*_COPTER_HOLD, COPTER_MODES["GUIDED"], COPTER_MODES["LAND"]):
                return _UNSUPPORTED
        else:
            if custom not in _PX4_KNOWN:
                return _UNSUPPORTED
            if custom == PX4_OFFBOARD and not self._stream_ok(now_s):
                return _TEMP_REJECTED
            if custom == PX4_AUTO_TAKEOFF:
                if not self.landed:
                    return _TEMP_REJECTED
                return self._takeoff(math.nan, pos_m)
        if custom != self.custom_mode:
            self.hold_enu_m = np.array(pos_m, dtype=np.float64)
            if custom != PX4_AUTO_TAKEOFF:
                self.takeoff_target_z_m = None
        self.custom_mode = custom
        return _ACCEPTED

    # Acting ------------------------------------------------------------------------------
    @staticmethod
    def _toward(target_m: np.ndarray, pos_m: np.ndarray) -> np.ndarray:
        """A position controller's velocity toward `target_m`, speed-limited."""
        v = HOLD_GAIN_1_S * (target_m - pos_m)
        n = float(np.linalg.norm(v))
        return v if n <= HOLD_MAX_M_S else v * (HOLD_MAX_M_S / n)

    def _hold(self, pos_m: np.ndarray) -> np.ndarray:
        if self.hold_enu_m is None:
            self.hold_enu_m = np.array(pos_m, dtype=np.float64)
        return self._toward(self.hold_enu_m, pos_m)

    def control(self, now_s: float, pos_m: np.ndarray) -> tuple[np.ndarray, bool]:
        """(velocity setpoint ENU m/s, on the ground) for the kinematics, now."""
        zero = np.zeros(3)
        ground = float(self.home_enu_m[2])
        if self.landed:
            sp = self.setpoint_enu
            lift = (
                self.flavour == PX4
                and self.armed
                and self.custom_mode == PX4_OFFBOARD
                and sp is not None
                and self.setpoint_kind == "vel"
                and now_s - self.setpoint_s <= PX4_OFFBOARD_LOSS_S
                and sp[2] > 0.2
            )
            if not lift:
                return zero, True
            self.landed = False
        if self.custom_mode == self._land_mode():
            if pos_m[2] <= ground + GROUND_TOLERANCE_M:
                self.landed, self.armed = True, False
                return zero, True
            v = self._hold(pos_m)
            return np.array([v[0], v[1], -LAND_M_S]), False
        if self.takeoff_target_z_m is not None:
            if pos_m[2] >= self.takeoff_target_z_m - 0.1:
                self.takeoff_target_z_m = None
                self.hold_enu_m = np.array(pos_m, dtype=np.float64)
                if self.flavour == PX4 and self.custom_mode == PX4_AUTO_TAKEOFF:
                    self.custom_mode = PX4_AUTO_LOITER
            else:
                climb = min(CLIMB_M_S, max(0.3, self.takeoff_target_z_m - float(pos_m[2])))
                if self.hold_enu_m is None:
                    self.hold_enu_m = np.array(pos_m, dtype=np.float64)
                # Hold the spot horizontally only: the climb is the vertical command.
                level = np.array([pos_m[0], pos_m[1], self.hold_enu_m[2]])
                v = self._toward(self.hold_enu_m, level)
                return np.array([v[0], v[1], climb]), False
        if self._flight_mode() and self.setpoint_enu is not None:
            age = now_s - self.setpoint_s
            limit = (
                ARDUPILOT_SETPOINT_TIMEOUT_S if self.flavour == ARDUPILOT else PX4_OFFBOARD_LOSS_S
            )
            if age <= limit:
                self.hold_enu_m = None
                if self.setpoint_kind == "pos":
                    return self._toward(self.setpoint_enu, pos_m), False
                return self.setpoint_enu.copy(), False
            if self.flavour == PX4:
                log.warning(
                    "vehicle %d: offboard setpoints lost; falling back to AUTO.LOITER", self.index
                )
                self.custom_mode = PX4_AUTO_LOITER
                self._count("offboard_loss")
        return self._hold(pos_m), False

    # Telemetry ---------------------------------------------------------------------------
    def telemetry(
        self,
        now_s: float,
        pos_m: np.ndarray,
        vel_m_s: np.ndarray,
        points_m: np.ndarray,
        mask: np.ndarray,
        scan: Callable[[], np.ndarray],
    ) -> None:
        """Send whatever is due at `now_s`: periodic messages at their intervals, one-shots.
        `points_m` (O, 3) and `mask` (O,) are the sensor's reading, `scan` its 72-sector scan."""
        now_us = int(round(now_s * 1e6))
        boot_ms = int(round(now_s * 1000))
        due = set(self.once)
        self.once.clear()
        for msg_id, interval in self.intervals_us.items():
            if interval <= 0:
                continue
            nxt = self.next_due_us.get(msg_id)
            if nxt is None or now_us >= nxt:
                due.add(msg_id)
                self.next_due_us[msg_id] = (
                    nxt if nxt is not None and now_us - nxt < interval else now_us
                ) + interval
        # Obstacles before the position of the same instant: a companion that ticks on the
        # position has them.
        for msg_id in sorted(due, key=lambda m: (m not in (_OBSTACLE_3D, _SCAN), m == _LOCAL)):
            self._send(msg_id, boot_ms, now_us, pos_m, vel_m_s, points_m, mask, scan)

    def _send(
        self,
        msg_id: int,
        boot_ms: int,
        now_us: int,
        pos_m: np.ndarray,
        vel_m_s: np.ndarray,
        points_m: np.ndarray,
        mask: np.ndarray,
        scan: Callable[[], np.ndarray],
    ) -> None:
        s = self.send
        if msg_id == _HEARTBEAT:
            base = (
                M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | M.MAV_MODE_FLAG_STABILIZE_ENABLED
                | M.MAV_MODE_FLAG_GUIDED_ENABLED
            )
            if self.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
            s.heartbeat_send(
                M.MAV_TYPE_QUADROTOR, AUTOPILOT_TYPES[self.flavour], base, self.custom_mode, status
            )
        elif msg_id == _SYS_STATUS:
            sensors = 0b1111111  # gyro, accel, mag, baro, diff-pressure, gps, optical flow
            s.sys_status_send(sensors, sensors, sensors, 0, 12600, -1, 100, 0, 0, 0, 0, 0, 0)
        elif msg_id == _EXT_STATE:
            if self.landed:
                landed = M.MAV_LANDED_STATE_ON_GROUND
            elif self.takeoff_target_z_m is not None:
                landed = M.MAV_LANDED_STATE_TAKEOFF
            elif self.custom_mode == self._land_mode():
                landed = M.MAV_LANDED_STATE_LANDING
            else:
                landed = M.MAV_LANDED_STATE_IN_AIR
            s.extended_sys_state_send(M.MAV_VTOL_STATE_UNDEFINED, landed)
        elif msg_id == _LOCAL:
            local = enu_to_ned(pos_m - self.home_enu_m)
            vned = enu_to_ned(vel_m_s)
            s.local_position_ned_send(boot_ms, *map(float, local), *map(float, vned))
        elif msg_id == _GLOBAL:
            vned = enu_to_ned(vel_m_s)
            lat, lon, alt = self.origin.to_geodetic(pos_m)
            rel = float(pos_m[2] - self.home_enu_m[2])
            s.global_position_int_send(
                boot_ms,
                int(round(float(lat) * 1e7)),
                int(round(float(lon) * 1e7)),
                int(round(float(alt) * 1000)),
                int(round(rel * 1000)),
                *(int(round(float(c) * 100)) for c in vned),
                65535,
            )
        elif msg_id == _ATTITUDE:
            s.attitude_send(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        elif msg_id == _HOME:
            lat, lon, alt = self.origin.to_geodetic(self.home_enu_m)
            s.home_position_send(
                int(round(float(lat) * 1e7)),
                int(round(float(lon) * 1e7)),
                int(round(float(alt) * 1000)),
                0.0,
                0.0,
                0.0,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                now_us,
            )
        elif msg_id == _VERSION:
            caps = (
                M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            )
            s.autopilot_version_send(caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.system)
        elif msg_id == _OBSTACLE_3D:
            for part in map(int, np.flatnonzero(mask)):
                x, y, z = enu_to_ned(points_m[part] - self.home_enu_m)
                s.obstacle_distance_3d_send(
                    boot_ms,
                    M.MAV_DISTANCE_SENSOR_UNKNOWN,
                    M.MAV_FRAME_LOCAL_NED,
                    part,
                    float(x),
                    float(y),
                    float(z),
                    0.1,
                    float(self.sensor_range_m),
                )
        elif msg_id == _SCAN:
            max_cm = min(65534, int(round(self.sensor_range_m * 100)))  # uint16 on the wire
            ranges = scan()
            cm = [
                max_cm + 1 if not math.isfinite(r) else max(1, int(round(r * 100))) for r in ranges
            ]
            s.obstacle_distance_send(
                now_us,
                M.MAV_DISTANCE_SENSOR_LASER,
                cm,
                5,
                10,
                max_cm,
                5.0,
                0.0,
                M.MAV_FRAME_LOCAL_NED,
            )


class Fleet:
    """N autopilots, each on its own UDP socket, sending to a companion at `ports[i]` on `host`."""

    def __init__(
        self,
        flavours: Sequence[str],
        ports: Sequence[int],
        origin: GeodeticOrigin,
        homes_enu_m: np.ndarray,
        *,
        sensor_range_m: float,
        host: str = "127.0.0.1",
        reject: dict[int, frozenset[int]] | None = None,
    ) -> None:
        self.links = [
            Link(f"udpout:{host}:{port}", system=i + 1, component=1, field="--mavlink")
            for i, port in enumerate(ports)
        ]
        self.autopilots = [
            Autopilot(
                i,
                flavour,
                link.mav,
                origin,
                homes_enu_m[i],
                sensor_range_m=sensor_range_m,
                reject=(reject or {}).get(i, frozenset()),
            )
            for i, (flavour, link) in enumerate(zip(flavours, self.links, strict=True))
        ]

    def __len__(self) -> int:
        return len(self.autopilots)

    def pump(self, now_s: float, pos_m: np.ndarray) -> None:
        """Hand every received message to its autopilot. A message that breaks a handler is
        dropped, counted (`bad_message`) and logged: a client's bytes never stop the world."""
        for i, (ap, link) in enumerate(zip(self.autopilots, self.links, strict=True)):
            for msg in link.drain():
                try:
                    ap.handle(msg, now_s, pos_m[i])
                except (ValueError, TypeError, OverflowError, AttributeError) as exc:
                    ap._count("bad_message")
                    log.warning("vehicle %d: dropped a bad %s: %s", i, msg.get_type(), exc)

    def control(self, now_s: float, pos_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(velocity setpoints (N, 3) ENU m/s, on the ground (N,) bool)."""
        out = [ap.control(now_s, pos_m[i]) for i, ap in enumerate(self.autopilots)]
        return np.array([v for v, _ in out]).reshape(-1, 3), np.array(
            [g for _, g in out], dtype=np.bool_
        )

    def telemetry(
        self,
        now_s: float,
        pos_m: np.ndarray,
        vel_m_s: np.ndarray,
        points_m: np.ndarray,
        mask: np.ndarray,
        scan: Callable[[int], np.ndarray],
    ) -> None:
        for i, ap in enumerate(self.autopilots):
            ap.telemetry(
                now_s,
                pos_m[i],
                vel_m_s[i],
                points_m[i],
                mask[i],
                lambda i=i: scan(i),  # type: ignore[misc]
            )

    def ground_z(self) -> np.ndarray:
        return np.array([ap.home_enu_m[2] for ap in self.autopilots])

    def discard(self) -> int:
        """Read and drop everything that arrived (a link that is down); returns the count."""
        return sum(1 for link in self.links for _ in link.drain())

    def integrate(
        self,
        pos_m: np.ndarray,
        vel_m_s: np.ndarray,
        cmd_m_s: np.ndarray,
        grounded: np.ndarray,
        wind_m_s: np.ndarray,
        limits: VehicleLimits,
        dt_s: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One kinematics step; vehicles on the ground stay put and none goes below it."""
        pos, vel = step_vehicles(pos_m, vel_m_s, cmd_m_s, wind_m_s, limits, dt_s)
        ground_z = self.ground_z()
        pos[grounded] = pos_m[grounded]
        vel[grounded] = 0.0
        below = pos[:, 2] < ground_z
        pos[below, 2] = ground_z[below]
        vel[below, 2] = np.maximum(vel[below, 2], 0.0)
        return pos, vel

    def close(self) -> None:
        for link in self.links:
            link.close()


def takeoff_altitudes(scenario: Scenario) -> np.ndarray:
    """(N,) world z, m, each MAVLink vehicle climbs to: its bus-flight start altitude
    (staggered altitudes, as swarm takeoffs use). The launcher gives them to the agents."""
    start, _ = spawn(scenario.agents, np.random.default_rng(scenario.seed))
    return start[:, 2].copy()


def fleet_for(
    scenario: Scenario,
    ports: Sequence[int],
    *,
    host: str = "127.0.0.1",
    reject: dict[int, frozenset[int]] | None = None,
) -> Fleet:
    """The scenario's vehicles as autopilots, each on the ground below its bus-flight start
    position (home), flavour i from `scenario.mavlink.autopilots`. With the agents climbing to
    `takeoff_altitudes`, a MAVLink flight starts where the bus flight starts, hovering."""
    m = scenario.mavlink
    start, _ = spawn(scenario.agents, np.random.default_rng(scenario.seed))
    homes = start * np.array([1.0, 1.0, 0.0])
    n = scenario.agents.count
    fleet = Fleet(
        [m.autopilots[i % len(m.autopilots)].value for i in range(n)],
        ports,
        GeodeticOrigin(m.origin_lat_deg, m.origin_lon_deg, m.origin_alt_m),
        homes,
        sensor_range_m=scenario.sensor.range_m,
        host=host,
        reject=reject,
    )
    return fleet


def serve(
    fleet: Fleet,
    limits: VehicleLimits,
    dt_s: float,
    stop: threading.Event,
    *,
    field: ObstacleField | None = None,
    sensor_range_m: float = 15.0,
    link_down: threading.Event | None = None,
    on_step: Callable[[float, np.ndarray], None] | None = None,
) -> None:
    """Fly the fleet in real time, with no world around it, until `stop` is set: MAVLink
    autopilots for any MAVLink client (`skyflock autopilots`, and the tests). While `link_down`
    is set nothing is received or sent (a lost radio link); the autopilots' failsafes run on."""
    parts = (field or ObstacleField()).convex_parts()
    pos = np.array([ap.home_enu_m for ap in fleet.autopilots], dtype=np.float64)
    vel = np.zeros_like(pos)
    t0 = time.monotonic()
    j = 0
    while not stop.is_set():
        boot = j * dt_s
        down = link_down is not None and link_down.is_set()
        if down:
            fleet.discard()
        else:
            fleet.pump(boot, pos)
        cmd, grounded = fleet.control(boot, pos)
        pos, vel = fleet.integrate(pos, vel, cmd, grounded, np.zeros_like(pos), limits, dt_s)
        if not down:
            points, mask = sense(parts, pos, sensor_range_m)
            fleet.telemetry(
                boot,
                pos,
                vel,
                points,
                mask,
                lambda i, p=pos: horizontal_scan(parts, p[i], sensor_range_m),  # type: ignore[misc]
            )
        if on_step is not None:
            on_step(boot, pos)
        j += 1
        pause = t0 + j * dt_s - time.monotonic()
        if pause > 0:
            time.sleep(pause)
