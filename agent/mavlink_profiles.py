"""What differs between the autopilot flavours, seen from the companion: one `VehicleProfile`.

The MAVLink vehicle, its preflight and its recovery read a profile and never a flavour's name
(the world's simulated autopilots do the same with `world.mavlink_profiles`). A flavour is:
- the mode velocity setpoints fly in (GUIDED, OFFBOARD) and the mode that holds position
  (LOITER, AUTO.LOITER), from pymavlink's mode tables through `protocol.mavlink`;
- how long a setpoint stream must run before the flight mode is asked for: none on ArduPilot
  (a velocity setpoint there would cancel a takeoff), 1.2 s on PX4 (it wants more than 1 s of
  setpoints above 2 Hz before OFFBOARD);
- how it takes off: ArduPilot with MAV_CMD_NAV_TAKEOFF (param 7: metres above home), PX4 by
  climbing on velocity setpoints in OFFBOARD;
- its fence parameters (`protocol.mavlink_fence`: ArduPilot's FENCE_*, PX4's GF_*), which the
  vehicle reads before the takeoff (`agent.mavlink_fence`).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Final

from protocol.mavlink import (
    ARDUPILOT,
    COPTER_MODES,
    PX4,
    PX4_AUTO_LOITER,
    PX4_OFFBOARD,
    flavour_of,
    mode_name,
    set_mode_params,
)
from protocol.mavlink_fence import FENCE_PARAMS, FenceLimits, ParamSpec, decode_param, fence_limits

__all__ = [
    "ARDUPILOT_VEHICLE",
    "PX4_VEHICLE",
    "STREAM_BEFORE_OFFBOARD_S",
    "VEHICLE_PROFILES",
    "Takeoff",
    "VehicleProfile",
    "profile_of",
]

STREAM_BEFORE_OFFBOARD_S: Final = 1.2


class Takeoff(enum.Enum):
    """How the vehicle leaves the ground once armed in its flight mode."""

    NAV_TAKEOFF = "nav takeoff"  # MAV_CMD_NAV_TAKEOFF, then wait for the climb
    CLIMB_ON_SETPOINTS = "climb on setpoints"  # upward velocity setpoints until the altitude


@dataclass(frozen=True)
class VehicleProfile:
    """What one autopilot flavour wants from its companion; the vehicle reads it, never the
    flavour's name."""

    flavour: str
    flight_mode: int  # velocity setpoints fly in this custom mode
    hold_mode: int  # the custom mode that holds position
    stream_before_flight_mode_s: float  # setpoints stream this long before the flight mode
    takeoff: Takeoff
    fence_params: tuple[ParamSpec, ...]

    def fence_of(self, values: dict[str, float]) -> FenceLimits:
        """The fence that the autopilot's parameter `values` describe."""
        return fence_limits(self.flavour, values)

    def param_value(self, param_type: int, raw: float) -> float:
        """A PARAM_VALUE's float as the parameter's value (the flavour's integer encoding)."""
        return decode_param(self.flavour, param_type, raw)

    @property
    def streams_before_flight_mode(self) -> bool:
        return self.stream_before_flight_mode_s > 0.0

    def mode_params(self, custom_mode: int) -> tuple[float, ...]:
        """MAV_CMD_DO_SET_MODE's parameters for `custom_mode`."""
        return set_mode_params(self.flavour, custom_mode)

    def mode_name(self, custom_mode: int) -> str:
        return mode_name(self.flavour, custom_mode)


ARDUPILOT_VEHICLE: Final = VehicleProfile(
    flavour=ARDUPILOT,
    flight_mode=COPTER_MODES["GUIDED"],
    hold_mode=COPTER_MODES["LOITER"],
    stream_before_flight_mode_s=0.0,
    takeoff=Takeoff.NAV_TAKEOFF,
    fence_params=FENCE_PARAMS[ARDUPILOT],
)
PX4_VEHICLE: Final = VehicleProfile(
    flavour=PX4,
    flight_mode=PX4_OFFBOARD,
    hold_mode=PX4_AUTO_LOITER,
    stream_before_flight_mode_s=STREAM_BEFORE_OFFBOARD_S,
    takeoff=Takeoff.CLIMB_ON_SETPOINTS,
    fence_params=FENCE_PARAMS[PX4],
)
VEHICLE_PROFILES: Final = {p.flavour: p for p in (ARDUPILOT_VEHICLE, PX4_VEHICLE)}


def profile_of(autopilot: int) -> VehicleProfile | None:
    """The profile for a heartbeat's `autopilot` field, or None for one skyflock cannot fly."""
    flavour = flavour_of(autopilot)
    return None if flavour is None else VEHICLE_PROFILES[flavour]
