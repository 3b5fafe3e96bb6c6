"""The simulated autopilots' telemetry: which messages are due when, and what they say.

`Schedule` keeps one autopilot's message intervals (MAV_CMD_SET_MESSAGE_INTERVAL) and one-shot
requests (MAV_CMD_REQUEST_MESSAGE); `Schedule.due(now_us)` lists what to send at an instant,
obstacles before the position of the same instant, so a companion that ticks on the position has
them. `encode(ap, msg_id, boot_s, sample)` builds the message from the autopilot's state and the
world's sample of its vehicle: heartbeat (autopilot type, base mode, custom mode), SYS_STATUS,
EXTENDED_SYS_STATE, LOCAL_POSITION_NED (NED, relative to home), GLOBAL_POSITION_INT, ATTITUDE,
HOME_POSITION, AUTOPILOT_VERSION, OBSTACLE_DISTANCE (a 72-sector horizontal scan) and
OBSTACLE_DISTANCE_3D (one message per obstacle part in range: its closest point, LOCAL_NED).

Messages come back as pymavlink message objects; sending them is the fleet's job. No socket, no
clock: time is the `boot_s` the caller passes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from protocol.frames import enu_to_ned
from protocol.mavlink import M

if TYPE_CHECKING:
    from world.mavlink_rules import Autopilot

__all__ = ["DEFAULT_INTERVALS_US", "Sample", "Schedule", "encode"]

HEARTBEAT: Final = M.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS: Final = M.MAVLINK_MSG_ID_SYS_STATUS
ATTITUDE: Final = M.MAVLINK_MSG_ID_ATTITUDE
LOCAL: Final = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
GLOBAL: Final = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
VERSION: Final = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION
HOME: Final = M.MAVLINK_MSG_ID_HOME_POSITION
EXT_STATE: Final = M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
SCAN: Final = M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE
OBSTACLE_3D: Final = M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D

# Messages an autopilot can send, with their default intervals in microseconds (-1 = off).
DEFAULT_INTERVALS_US: Final = {
    HEARTBEAT: 1_000_000,
    SYS_STATUS: 1_000_000,
    EXT_STATE: 1_000_000,
    LOCAL: 100_000,
    GLOBAL: 200_000,
    ATTITUDE: 250_000,
    HOME: -1,
    SCAN: -1,
    OBSTACLE_3D: -1,
    VERSION: -1,
}

# SYS_STATUS: the sensors present, enabled and healthy.
_SENSORS: Final = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_OPTICAL_FLOW
)
# Builds messages without sending them (pymavlink's `*_encode` methods).
_ENC: Final[Any] = M.MAVLink(None)


@dataclass
class Schedule:
    """One autopilot's telemetry schedule: intervals (us, <= 0 off) and one-shot requests."""

    intervals_us: dict[int, int] = field(default_factory=lambda: dict(DEFAULT_INTERVALS_US))
    next_due_us: dict[int, int] = field(default_factory=dict)
    once: set[int] = field(default_factory=set)

    def set_interval(self, msg_id: int, interval_us: int) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL (0: the default); False for a message it cannot send."""
        if msg_id not in DEFAULT_INTERVALS_US:
            return False
        self.intervals_us[msg_id] = (
            DEFAULT_INTERVALS_US[msg_id] if interval_us == 0 else interval_us
        )
        self.next_due_us.pop(msg_id, None)
        return True

    def request(self, msg_id: int) -> bool:
        """MAV_CMD_REQUEST_MESSAGE: send `msg_id` once; False for a message it cannot send."""
        if msg_id not in DEFAULT_INTERVALS_US:
            return False
        self.once.add(msg_id)
        return True

    def due(self, now_us: int) -> list[int]:
        """The messages due at `now_us`, in sending order; each interval counts from the last
        due time (no drift), or from now after a gap longer than one interval."""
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
        return sorted(due, key=lambda m: (m not in (OBSTACLE_3D, SCAN), m == LOCAL))


@dataclass(frozen=True)
class Sample:
    """The world's reading of one vehicle at an instant: position and velocity (world ENU, m,
    m/s), the sensor's closest points (O, 3) with their in-range mask (O,), and its 72-sector
    horizontal scan (computed only when asked for)."""

    pos_m: np.ndarray
    vel_m_s: np.ndarray
    points_m: np.ndarray
    mask: np.ndarray
    scan: Callable[[], np.ndarray]


def _e7(deg: Any) -> int:
    return int(round(float(deg) * 1e7))


def encode(ap: Autopilot, msg_id: int, boot_s: float, sample: Sample) -> list[Any]:
    """The message(s) `msg_id` of autopilot `ap` at vehicle time `boot_s` (s since boot)."""
    now_us = int(round(boot_s * 1e6))
    boot_ms = int(round(boot_s * 1000))
    pos_m, vel_m_s = sample.pos_m, sample.vel_m_s
    if msg_id == HEARTBEAT:
        base = (
            M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            | M.MAV_MODE_FLAG_GUIDED_ENABLED
        )
        if ap.armed:
            base |= M.MAV_MODE_FLAG_SAFETY_ARMED
        status = M.MAV_STATE_ACTIVE if ap.armed else M.MAV_STATE_STANDBY
        kind = M.MAV_TYPE_QUADROTOR
        return [
            _ENC.heartbeat_encode(kind, ap.profile.autopilot_type, base, ap.custom_mode, status)
        ]
    if msg_id == SYS_STATUS:
        sensors = _SENSORS
        return [
            _ENC.sys_status_encode(sensors, sensors, sensors, 0, 12600, -1, 100, 0, 0, 0, 0, 0, 0)
        ]
    if msg_id == EXT_STATE:
        if ap.landed:
            landed = M.MAV_LANDED_STATE_ON_GROUND
        elif ap.takeoff_target_z_m is not None:
            landed = M.MAV_LANDED_STATE_TAKEOFF
        elif ap.custom_mode == ap.profile.land_mode:
            landed = M.MAV_LANDED_STATE_LANDING
        else:
            landed = M.MAV_LANDED_STATE_IN_AIR
        return [_ENC.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, landed)]
    if msg_id == LOCAL:
        local = enu_to_ned(pos_m - ap.home_enu_m)
        vned = enu_to_ned(vel_m_s)
        return [_ENC.local_position_ned_encode(boot_ms, *map(float, local), *map(float, vned))]
    if msg_id == GLOBAL:
        vned = enu_to_ned(vel_m_s)
        lat, lon, alt = ap.origin.to_geodetic(pos_m)
        rel = float(pos_m[2] - ap.home_enu_m[2])
        return [
            _ENC.global_position_int_encode(
                boot_ms,
                _e7(lat),
                _e7(lon),
                int(round(float(alt) * 1000)),
                int(round(rel * 1000)),
                *(int(round(float(c) * 100)) for c in vned),
                65535,
            )
        ]
    if msg_id == ATTITUDE:
        return [_ENC.attitude_encode(boot_ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)]
    if msg_id == HOME:
        lat, lon, alt = ap.origin.to_geodetic(ap.home_enu_m)
        q = [1.0, 0.0, 0.0, 0.0]
        alt_mm = int(round(float(alt) * 1000))
        return [
            _ENC.home_position_encode(
                _e7(lat), _e7(lon), alt_mm, 0.0, 0.0, 0.0, q, 0.0, 0.0, 0.0, now_us
            )
        ]
    if msg_id == VERSION:
        caps = (
            M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
        )
        return [
            _ENC.autopilot_version_encode(
                caps, 0, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, ap.system
            )
        ]
    if msg_id == OBSTACLE_3D:
        out = []
        for part in map(int, np.flatnonzero(sample.mask)):
            x, y, z = enu_to_ned(sample.points_m[part] - ap.home_enu_m)
            out.append(
                _ENC.obstacle_distance_3d_encode(
                    boot_ms,
                    M.MAV_DISTANCE_SENSOR_UNKNOWN,
                    M.MAV_FRAME_LOCAL_NED,
                    part,
                    float(x),
                    float(y),
                    float(z),
                    0.1,
                    float(ap.sensor_range_m),
                )
            )
        return out
    if msg_id == SCAN:
        max_cm = min(65534, int(round(ap.sensor_range_m * 100)))  # uint16 on the wire
        cm = [
            max_cm + 1 if not math.isfinite(r) else max(1, int(round(r * 100)))
            for r in sample.scan()
        ]
        return [
            _ENC.obstacle_distance_encode(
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
        ]
    return []
