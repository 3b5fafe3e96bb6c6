"""A simulated autopilot's fence: its parameters over MAVLink, and the breach it acts on.

`AutopilotFence` holds one autopilot's parameter table (the flavour's fence parameters,
`protocol.mavlink_fence.FENCE_PARAMS`, with its defaults or the values given) and answers the
parameter protocol as the flavours do:
- PARAM_REQUEST_READ (by `param_index`, or by `param_id` when the index is -1) and
  PARAM_REQUEST_LIST with PARAM_VALUE (id, value, type, count, index); an unknown id or index is
  not answered, as neither flavour answers one;
- PARAM_SET of a known id with a finite value: set, and answered with the new PARAM_VALUE;
- integer values in the flavour's encoding (ArduPilot casts them to the float, PX4 sends their
  bytes);
- its fence items (`zones`, home-relative, and their wire form `items`) downloaded with the
  mission protocol, mission_type FENCE: MISSION_REQUEST_LIST -> MISSION_COUNT, MISSION_REQUEST_INT
  (or MISSION_REQUEST) -> MISSION_ITEM_INT, a sequence number out of range -> MISSION_ACK
  MAV_MISSION_INVALID_SEQUENCE; another mission type has no items (count 0); an upload is
  refused (MAV_MISSION_DENIED): the items are the scenario's.

`check(rel_m)` says which limits are newly breached (ceiling, floor, radius, zone: outside an
inclusion zone or inside an exclusion one, when the items count) for a vehicle at
`rel_m` from home: a breach acts once, when it begins, and is cleared once the vehicle is back
inside, as ArduPilot's AC_Fence and PX4's geofence do. The floor is armed only once the vehicle
has been above it (ArduPilot: the minimum-altitude fence is enabled on reaching it), so a takeoff
from below the floor is no breach. What the autopilot then does (the action) is the rules'
(`world.mavlink_rules`). Not simulated: ArduPilot's backup fence 20 m beyond a breached one,
its avoidance that slows the vehicle inside FENCE_MARGIN, FENCE_OPTIONS (the union of inclusion
zones).

`scenario_fence(flavour, fence, home)` is what a scenario's `[fence]` sets on a simulated
autopilot: the autopilot's fence as a backstop just beyond the mission's, by the mission's
`margin_m` (and ArduPilot's FENCE_MARGIN is that margin), so an agent that keeps its own fence
never meets it, and one pushed past it by more than the margin does. The ceiling and the floor
(ArduPilot only: PX4 has none) are the mission's altitude limits above the ground at home; the
keep-in (a polygon or a box, which neither flavour's parameters can draw) becomes the circle
around home just beyond its farthest corner and, as a fence item, an inclusion polygon one margin
outside it (`scenario_zones`). The fence action is the flavour's default (ArduPilot
RTL, PX4 hold). `[fence]` off: the autopilots' fence stays off, their default.

No socket, no clock: pymavlink message objects in, message objects out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from protocol.geofence import prism_of
from protocol.mavlink import M
from protocol.mavlink_fence import (
    FENCE_PARAMS,
    FenceAction,
    FenceItem,
    FenceLimits,
    FenceZone,
    ParamSpec,
    decode_param,
    encode_param,
    fence_limits,
    fence_params,
    offset_polygon,
    param_id,
)
from protocol.scenario import FenceConfig

if TYPE_CHECKING:
    from world.mavlink_profiles import Profile

__all__ = ["AutopilotFence", "action_mode", "scenario_fence", "scenario_zones", "shifted"]

_ENC: Final[Any] = M.MAVLink(None)
# The scenario's circle passes 1 % beyond the keep-in's farthest corner, so that a companion
# that reads it as an inscribed polygon (32 sides or more: cos(pi / 32) > 1 / 1.01) still
# has all of the keep-in inside.
CIRCLE_SLACK: Final = 1.01
_FENCE: Final = M.MAV_MISSION_TYPE_FENCE


def shifted(zone: FenceZone, dx: float, dy: float) -> FenceZone:
    """`zone` moved by (dx, dy) m."""
    return FenceZone(
        zone.inclusion,
        tuple((x + dx, y + dy) for x, y in zone.vertices_m),
        (zone.centre_m[0] + dx, zone.centre_m[1] + dy),
        zone.radius_m,
    )


@dataclass
class AutopilotFence:
    """One autopilot's fence parameters (`values`, by name) and breach state."""

    flavour: str
    values: dict[str, float] = field(default_factory=dict)
    breaches: set[str] = field(default_factory=set)
    floor_armed: bool = False
    breach_count: int = 0
    zones: list[FenceZone] = field(default_factory=list)  # home-relative x, y
    items: list[FenceItem] = field(default_factory=list)  # the zones on the wire

    def __post_init__(self) -> None:
        self.specs: tuple[ParamSpec, ...] = FENCE_PARAMS[self.flavour]
        given = dict(self.values)
        unknown = set(given) - {p.name for p in self.specs}
        if unknown:
            raise ValueError(f"{self.flavour} has no fence parameter {sorted(unknown)[0]}")
        self.values = {p.name: float(given.get(p.name, p.default)) for p in self.specs}

    @classmethod
    def of(cls, flavour: str, values: Mapping[str, float] | None = None) -> AutopilotFence:
        return cls(flavour, dict(values or {}))

    def limits(self) -> FenceLimits:
        return fence_limits(self.flavour, self.values)

    # The parameter protocol --------------------------------------------------------------
    def _value(self, index: int) -> Any:
        spec = self.specs[index]
        return _ENC.param_value_encode(
            spec.name.encode("ascii"),
            encode_param(self.flavour, spec, self.values[spec.name]),
            spec.type,
            len(self.specs),
            index,
        )

    def _index(self, name: str) -> int | None:
        for i, spec in enumerate(self.specs):
            if spec.name == name:
                return i
        return None

    def handle(self, msg: Any) -> list[Any]:
        """The PARAM_VALUE replies to one parameter message (already addressed to this
        autopilot)."""
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            return [self._value(i) for i in range(len(self.specs))]
        if kind == "PARAM_REQUEST_READ":
            if msg.param_index >= 0:
                index = msg.param_index if msg.param_index < len(self.specs) else None
            else:
                index = self._index(param_id(msg.param_id))
            return [] if index is None else [self._value(index)]
        if kind.startswith("MISSION_"):
            return self._mission(msg, kind)
        if kind == "PARAM_SET":
            index = self._index(param_id(msg.param_id))
            if index is None:
                return []
            spec = self.specs[index]
            value = decode_param(self.flavour, spec.type, msg.param_value)
            if math.isfinite(value):
                self.values[spec.name] = float(int(value)) if spec.integer else value
            return [self._value(index)]
        return []

    def _mission(self, msg: Any, kind: str) -> list[Any]:
        to = (msg.get_srcSystem(), msg.get_srcComponent())
        fence = msg.mission_type == _FENCE
        if kind == "MISSION_REQUEST_LIST":
            count = len(self.items) if fence else 0
            return [_ENC.mission_count_encode(*to, count, msg.mission_type)]
        if kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            if not fence or not 0 <= msg.seq < len(self.items):
                bad = M.MAV_MISSION_INVALID_SEQUENCE
                return [_ENC.mission_ack_encode(*to, bad, msg.mission_type)]
            item = self.items[msg.seq]
            return [
                _ENC.mission_item_int_encode(
                    *to,
                    msg.seq,
                    M.MAV_FRAME_GLOBAL,
                    item.command,
                    0,
                    0,
                    item.param1,
                    0.0,
                    0.0,
                    0.0,
                    item.lat_e7,
                    item.lon_e7,
                    0.0,
                    _FENCE,
                )
            ]
        if kind == "MISSION_COUNT":
            return [_ENC.mission_ack_encode(*to, M.MAV_MISSION_DENIED, msg.mission_type)]
        return []

    def _in_zones(self, x: float, y: float) -> bool:
        """Inside every inclusion zone and outside every exclusion zone."""
        return all(z.contains(x, y) == z.inclusion for z in self.zones)

    # Breaches ----------------------------------------------------------------------------
    def check(self, rel_m: tuple[float, float, float]) -> set[str]:
        """The limits newly breached at `rel_m` (ENU m from home); clears those left."""
        limits = self.limits()
        if limits.floor_m is not None and rel_m[2] >= limits.floor_m:
            self.floor_armed = True
        now = limits.breached(rel_m, self.floor_armed)
        if limits.items and not self._in_zones(rel_m[0], rel_m[1]):
            now.add("zone")
        new = now - self.breaches
        self.breaches = now
        if new:
            self.breach_count += 1
        return new

    def landed(self) -> None:
        """On the ground: the floor waits to be reached again, no breach is kept."""
        self.floor_armed = False
        self.breaches = set()

    def return_z(self, ground_z_m: float, z_m: float) -> float:
        """The altitude a return flies at from `z_m`: inside the altitude limits, less the
        margin."""
        limits = self.limits()
        if limits.ceiling_m is not None:
            z_m = min(z_m, ground_z_m + limits.ceiling_m - limits.margin_m)
        if limits.floor_m is not None:
            z_m = max(z_m, ground_z_m + limits.floor_m + limits.margin_m)
        return z_m


def action_mode(
    profile: Profile, limits: FenceLimits, rel_m: tuple[float, float, float]
) -> int | None:
    """The mode a breach at `rel_m` (m from home) switches to (None: report only)."""
    mode = {
        FenceAction.HOLD: profile.hold_mode,
        FenceAction.BRAKE: profile.hold_mode if profile.brake_mode is None else profile.brake_mode,
        FenceAction.RTL: profile.rtl_mode,
        FenceAction.LAND: profile.land_mode,
    }.get(limits.action)
    if mode is not None and limits.distance_past(rel_m) > profile.fence_give_up_m:
        return profile.land_mode
    return mode


def scenario_fence(
    flavour: str, fence: FenceConfig, home_enu_m: np.ndarray
) -> dict[str, float] | None:
    """The fence parameters a scenario's `[fence]` sets on an autopilot at `home_enu_m`
    (module docstring); None with the fence off."""
    if not fence.enabled:
        return None
    margin = float(fence.margin_m)
    default = fence_limits(flavour, {p.name: p.default for p in FENCE_PARAMS[flavour]})
    radius = None
    if fence.keep_in:
        corners = prism_of(fence.keep_in[0]).vertices_m - np.asarray(home_enu_m)[:2]
        radius = CIRCLE_SLACK * float(np.hypot(corners[:, 0], corners[:, 1]).max()) + margin
    floor = float(fence.min_altitude_m) - margin if fence.min_altitude_m > 0.0 else None
    limits = FenceLimits(
        ceiling_m=float(fence.max_altitude_m) + margin,
        floor_m=floor,
        radius_m=radius,
        margin_m=margin,
        action=default.action,
        items=bool(fence.keep_in),
    )
    try:
        return fence_params(flavour, limits)
    except ValueError:  # a limit the flavour has no parameter for (PX4's floor): without it
        ceiling, action, items = limits.ceiling_m, limits.action, limits.items
        return fence_params(flavour, FenceLimits(ceiling, None, radius, 0.0, action, items))


def scenario_zones(fence: FenceConfig) -> list[FenceZone]:
    """The fence items a scenario's `[fence]` gives the autopilots (world x, y): its keep-in
    as an inclusion polygon one `margin_m` outside it; none with the fence off."""
    if not fence.enabled or not fence.keep_in:
        return []
    corners = prism_of(fence.keep_in[0]).vertices_m
    outside = offset_polygon([(float(x), float(y)) for x, y in corners], float(fence.margin_m))
    return [FenceZone(True, vertices_m=outside)]
