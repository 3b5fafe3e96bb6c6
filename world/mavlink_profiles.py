"""What differs between the simulated autopilot flavours: one `Profile` per flavour.

The rules (`world.mavlink_rules`) read a profile and never a flavour's name, so a flavour is
this data: its modes (pymavlink's ArduCopter and PX4 mode tables, through `protocol.mavlink`),
which of them arm and fly setpoints, what a refusal answers, its setpoint timeout and failsafe
mode, whether OFFBOARD needs a setpoint stream first, how NAV_TAKEOFF reads its altitude, and
the modes its fence actions switch to (`world.mavlink_fence`). The timing constants are the
flavours' documented defaults.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Final

from protocol.mavlink import (
    ARDUPILOT,
    AUTOPILOT_TYPES,
    COPTER_MODES,
    PX4,
    PX4_AUTO_LAND,
    PX4_AUTO_LOITER,
    PX4_AUTO_RTL,
    PX4_AUTO_TAKEOFF,
    PX4_MODES,
    PX4_OFFBOARD,
    M,
)

__all__ = [
    "ARDUPILOT_PROFILE",
    "ARDUPILOT_SETPOINT_TIMEOUT_S",
    "GIVE_UP_DISTANCE_M",
    "PROFILES",
    "PX4_OFFBOARD_LOSS_S",
    "PX4_PROFILE",
    "PX4_STREAM_GAP_S",
    "PX4_STREAM_MIN_S",
    "PX4_TAKEOFF_DEFAULT_M",
    "Profile",
    "TakeoffAltitude",
]

ARDUPILOT_SETPOINT_TIMEOUT_S: Final = 3.0
PX4_OFFBOARD_LOSS_S: Final = 1.0  # COM_OF_LOSS_T
PX4_STREAM_MIN_S: Final = 1.0  # setpoints must have streamed this long before OFFBOARD ...
PX4_STREAM_GAP_S: Final = 0.5  # ... with no gap longer than this (faster than 2 Hz)
PX4_TAKEOFF_DEFAULT_M: Final = 2.5  # MIS_TAKEOFF_ALT
# ArduCopter lands instead of returning when a breach is farther than this past the fence
# (AC_FENCE_GIVE_UP_DISTANCE).
GIVE_UP_DISTANCE_M: Final = 100.0


class TakeoffAltitude(enum.Enum):
    """How NAV_TAKEOFF's param 7 reads: metres above home (ArduCopter) or AMSL (PX4)."""

    ABOVE_HOME = "above home"
    AMSL = "amsl"


@dataclass(frozen=True)
class Profile:
    """What one autopilot flavour does differently; the rules read it, never the name."""

    flavour: str
    autopilot_type: int  # the heartbeat's MAV_AUTOPILOT
    initial_mode: int
    flight_mode: int  # velocity setpoints fly in this mode (GUIDED, OFFBOARD)
    land_mode: int
    modes: frozenset[int]  # modes SET_MODE accepts
    armable_modes: frozenset[int]
    refuse: int  # MAV_RESULT of a refused arm, takeoff or pre-flight check
    setpoint_timeout_s: float  # no setpoint for this long in the flight mode: stop
    loss_mode: int | None  # ... and switch to this mode (None: hold in the flight mode)
    stream_before_flight_mode: bool  # the flight mode needs a setpoint stream first
    takeoff_altitude: TakeoffAltitude
    takeoff_default_m: float | None  # param 7 NaN: this far above home (None: refused)
    takeoff_mode: int | None  # NAV_TAKEOFF switches to it (None: takes off in the flight mode)
    after_takeoff_mode: int | None  # ... and this one at the top
    lifts_off_on_setpoint: bool  # armed on the ground in the flight mode, climbing setpoints fly
    hold_mode: int  # a fence's hold action (and a brake where the flavour has none)
    rtl_mode: int  # a fence's return action: back above home, then land
    brake_mode: int | None  # a fence's brake action (None: the hold mode)
    fence_give_up_m: float  # a breach farther than this past the fence lands instead


_COPTER_HOLD: Final = frozenset(
    COPTER_MODES[m] for m in ("LOITER", "ALT_HOLD", "BRAKE", "STABILIZE")
)
ARDUPILOT_PROFILE: Final = Profile(
    flavour=ARDUPILOT,
    autopilot_type=AUTOPILOT_TYPES[ARDUPILOT],
    initial_mode=COPTER_MODES["STABILIZE"],
    flight_mode=COPTER_MODES["GUIDED"],
    land_mode=COPTER_MODES["LAND"],
    modes=_COPTER_HOLD | {COPTER_MODES[m] for m in ("GUIDED", "LAND", "RTL")},
    armable_modes=_COPTER_HOLD | {COPTER_MODES["GUIDED"]},
    refuse=M.MAV_RESULT_FAILED,
    setpoint_timeout_s=ARDUPILOT_SETPOINT_TIMEOUT_S,
    loss_mode=None,
    stream_before_flight_mode=False,
    takeoff_altitude=TakeoffAltitude.ABOVE_HOME,
    takeoff_default_m=None,
    takeoff_mode=None,
    after_takeoff_mode=None,
    lifts_off_on_setpoint=False,
    hold_mode=COPTER_MODES["LOITER"],
    rtl_mode=COPTER_MODES["RTL"],
    brake_mode=COPTER_MODES["BRAKE"],
    fence_give_up_m=GIVE_UP_DISTANCE_M,
)
PX4_PROFILE: Final = Profile(
    flavour=PX4,
    autopilot_type=AUTOPILOT_TYPES[PX4],
    initial_mode=PX4_AUTO_LOITER,
    flight_mode=PX4_OFFBOARD,
    land_mode=PX4_AUTO_LAND,
    modes=frozenset(PX4_MODES.values()),
    armable_modes=frozenset(PX4_MODES.values()) - {PX4_AUTO_LAND, PX4_AUTO_RTL},
    refuse=M.MAV_RESULT_DENIED,
    setpoint_timeout_s=PX4_OFFBOARD_LOSS_S,
    loss_mode=PX4_AUTO_LOITER,
    stream_before_flight_mode=True,
    takeoff_altitude=TakeoffAltitude.AMSL,
    takeoff_default_m=PX4_TAKEOFF_DEFAULT_M,
    takeoff_mode=PX4_AUTO_TAKEOFF,
    after_takeoff_mode=PX4_AUTO_LOITER,
    lifts_off_on_setpoint=True,
    hold_mode=PX4_AUTO_LOITER,
    rtl_mode=PX4_AUTO_RTL,
    brake_mode=None,
    fence_give_up_m=math.inf,
)
PROFILES: Final = {p.flavour: p for p in (ARDUPILOT_PROFILE, PX4_PROFILE)}
