"""Simulated vehicles as MAVLink autopilots: each answers like an ArduCopter or a PX4.

The names the world node and the CLI use, from the four modules that do the work:
`world.mavlink_rules` (the state machine: pure, no socket, no clock), `world.mavlink_profiles`
(what differs per flavour), `world.mavlink_telemetry` (what is sent when, and what it says) and
`world.mavlink_fleet` (the autopilots on their UDP links, and `serve`, which flies them alone in
real time on a `Clock`).
"""

from __future__ import annotations

from world.mavlink_fleet import Fleet, FleetFlight, fleet_for, fleet_on, serve, takeoff_altitudes
from world.mavlink_profiles import (
    ARDUPILOT_PROFILE,
    ARDUPILOT_SETPOINT_TIMEOUT_S,
    PROFILES,
    PX4_OFFBOARD_LOSS_S,
    PX4_PROFILE,
    Profile,
)
from world.mavlink_rules import Autopilot
from world.mavlink_telemetry import DEFAULT_INTERVALS_US, Sample, Schedule

__all__ = [
    "ARDUPILOT_PROFILE",
    "ARDUPILOT_SETPOINT_TIMEOUT_S",
    "DEFAULT_INTERVALS_US",
    "PROFILES",
    "PX4_OFFBOARD_LOSS_S",
    "PX4_PROFILE",
    "Autopilot",
    "Fleet",
    "FleetFlight",
    "Profile",
    "Sample",
    "Schedule",
    "fleet_for",
    "fleet_on",
    "serve",
    "takeoff_altitudes",
]
