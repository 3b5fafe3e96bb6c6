"""The MAVLink vehicle's sequences: telemetry set-up, flight mode, arming, takeoff; landing.

- telemetry, asked for with MAV_CMD_SET_MESSAGE_INTERVAL: LOCAL_POSITION_NED and
  OBSTACLE_DISTANCE_3D at the control rate (a real autopilot may refuse the latter),
  GLOBAL_POSITION_INT at 1 Hz, HOME_POSITION once (MAV_CMD_REQUEST_MESSAGE; older autopilots
  refuse it, and GLOBAL_POSITION_INT places home instead);
- the flight mode, arming and the takeoff as the flavour's profile (`agent.mavlink_profiles`)
  says: ArduPilot: GUIDED, arm, NAV_TAKEOFF (param 7: metres above home), then wait for the
  climb, with no setpoint stream before (a velocity setpoint would cancel the takeoff); PX4: a
  hold setpoint stream for 1.2 s, then OFFBOARD, then arm, then climb with velocity setpoints
  (the vehicle's own stream, while TAKING_OFF).
- the landing: NAV_LAND and a wait until it is down (or the link is lost: the autopilot lands
  alone); on the ground and armed, a disarm.

Each step waits on the vehicle's clock, bounded: a refusal or a timeout is a `VehicleError`.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Final

import numpy as np

from agent.autopilot_channel import VehicleCommandError
from agent.mavlink_phase import Phase
from agent.mavlink_profiles import Takeoff
from agent.vehicle import VehicleError
from protocol.mavlink import M

if TYPE_CHECKING:
    from agent.mavlink_vehicle import MavlinkVehicle

__all__ = ["enter_flight_mode", "land_and_disarm", "set_up_telemetry", "take_off"]

log = logging.getLogger(__name__)

STREAM_TIMEOUT_S: Final = 10.0
LANDING_TIMEOUT_S: Final = 60.0
CLIMB_M_S: Final = 2.5
MIN_CLIMB_M_S: Final = 0.3
ALTITUDE_TOLERANCE_M: Final = 0.3
MIN_TAKEOFF_HEIGHT_M: Final = 1.0


def _interval(
    v: MavlinkVehicle, msg_id: int, interval_s: float, service: Callable[[], None]
) -> None:
    v.command_ack(M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_s * 1e6, service=service)


def set_up_telemetry(v: MavlinkVehicle, service: Callable[[], None]) -> None:
    """Ask for the telemetry the vehicle reads, at its rates."""
    _interval(v, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, v.dt_s, service)
    try:  # skyflock's simulated autopilots send it; real ones may refuse (DENIED)
        _interval(v, M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D, v.dt_s, service)
    except VehicleCommandError as exc:
        log.warning("agent %d: %s; no obstacle readings from the autopilot", v.id, exc)
    _interval(v, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 1.0, service)
    try:
        v.command_ack(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION, service=service)
    except VehicleCommandError as exc:  # older autopilots: GLOBAL_POSITION_INT will do
        log.warning("agent %d: %s; placing home from GLOBAL_POSITION_INT", v.id, exc)


def _at_altitude(v: MavlinkVehicle) -> bool:
    pos = v.position_enu_m()
    return pos is not None and float(pos[2]) >= v.takeoff_z_m - ALTITUDE_TOLERANCE_M


def take_off(v: MavlinkVehicle, home_z: float, service: Callable[[], None]) -> None:
    """The flight mode, arm, then NAV_TAKEOFF or a climb on setpoints (the profile's)."""
    if v.takeoff_z_m <= home_z + MIN_TAKEOFF_HEIGHT_M:
        raise VehicleError(
            f"system {v.target}: takeoff altitude {v.takeoff_z_m:.1f} m is not above "
            f"home ({home_z:.1f} m)"
        )
    enter_flight_mode(v, service)
    v.command_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, service=service)
    if v.ap.flown().takeoff is Takeoff.NAV_TAKEOFF:
        height = v.takeoff_z_m - home_z
        v.command_ack(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, height, service=service)
        v.wait("no climb to takeoff altitude", lambda: _at_altitude(v), v.climb_timeout_s, service)
        return

    def climbed() -> bool:
        pos = v.position_enu_m()
        if pos is not None:
            up = min(CLIMB_M_S, max(MIN_CLIMB_M_S, v.takeoff_z_m - float(pos[2])))
            v.climb_vel = np.array([0.0, 0.0, up])
        return _at_altitude(v)

    v.wait("no climb to takeoff altitude", climbed, v.climb_timeout_s, service)


def enter_flight_mode(v: MavlinkVehicle, service: Callable[[], None]) -> None:
    """Stream hold setpoints first if the profile wants it (PX4: 1.2 s), then ask for the flight
    mode (GUIDED, OFFBOARD)."""
    profile = v.ap.flown()
    if profile.streams_before_flight_mode:
        v.climb_vel = np.zeros(3)
        t0 = v.now()
        v.wait(
            "(streaming setpoints)",
            lambda: v.now() - t0 >= profile.stream_before_flight_mode_s,
            STREAM_TIMEOUT_S,
            service,
        )
    params = profile.mode_params(profile.flight_mode)
    v.command_ack(M.MAV_CMD_DO_SET_MODE, *params, service=service)


def land_and_disarm(v: MavlinkVehicle) -> None:
    """Land (if airborne) and disarm; wait until it is down, up to `LANDING_TIMEOUT_S`. A
    failure is logged: the landing is the last thing the vehicle does."""
    armed = v.ap.armed()
    try:
        if v.ap.landed_state == M.MAV_LANDED_STATE_ON_GROUND or not armed:
            if armed:
                v.command_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            return
        v.command_ack(M.MAV_CMD_NAV_LAND)
        v.wait(
            "no landing",
            lambda: v.ap.landed() or v.phase is Phase.LOST,
            LANDING_TIMEOUT_S,
            lambda: None,
        )
        if v.phase is Phase.LOST:
            log.warning("agent %d: link lost while landing; the autopilot lands alone", v.id)
        else:
            log.info("agent %d: landed", v.id)
    except VehicleError as exc:
        log.error("agent %d: land: %s", v.id, exc)
