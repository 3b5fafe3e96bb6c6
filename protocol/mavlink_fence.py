"""The autopilots' fence parameters: names, types, meanings and actions, for both flavours.

Part of the contract between a companion and its autopilot, as the mode numbers are
(`protocol.mavlink`): the simulated autopilots (`world.mavlink_fence`) enforce what these
parameters say, the agent (`agent.mavlink_fence`) reads them and keeps inside. The meanings are
the flavours' own:

- ArduPilot (libraries/AC_Fence/AC_Fence.cpp, the parameter table; ArduCopter/fence.cpp):
  FENCE_ENABLE (0 disabled, 1 enabled), FENCE_TYPE (bitmask: 1 max altitude, 2 circle centred on
  home, 4 inclusion/exclusion polygons and circles, 8 min altitude; default 7), FENCE_ACTION
  (Copter: 0 report only, 1 RTL or land, 2 always land, 3 SmartRTL or RTL or land, 4 brake or
  land, 5 SmartRTL or land; default 1), FENCE_ALT_MAX (m above home, default 100), FENCE_ALT_MIN
  (m above home, default -10; armed only once the vehicle has reached it), FENCE_RADIUS (m from
  home, default 300), FENCE_MARGIN (m the vehicle should keep from the fence, default 2).
  Integer parameters travel as their value cast to a float (MAV_PROTOCOL_CAPABILITY_PARAM_
  ENCODE_C_CAST).
- PX4 (src/modules/navigator/geofence_params.c; the GeofenceResult message): GF_ACTION
  (0 none, 1 warning, 2 hold (AUTO.LOITER), 3 return (AUTO.RTL), 4 terminate, 5 land
  (AUTO.LAND); default 2; terminate is behind a circuit breaker, CBRK_FLIGHTTERM, engaged by
  default, so it acts as a warning), GF_MAX_HOR_DIST and GF_MAX_VER_DIST (m from home,
  horizontally and above it; 0 disables). PX4 has no floor parameter. Its INT32 parameters
  travel byte-wise: the float's four bytes are the integer's
  (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE).

`fence_limits(flavour, values)` reads a flavour's parameter values as `FenceLimits`: heights
above home and a horizontal distance from home (both metres), the margin, the action and whether
the fence items count, one description for both flavours. `fence_params(flavour, limits)` is
its inverse (what a scenario's fence sets on a simulated autopilot).

Fence items travel in the mission protocol (mission_type MAV_MISSION_TYPE_FENCE), one
MISSION_ITEM_INT each, latitude and longitude in 1e-7 degrees: a polygon is `param1` consecutive
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION (or _EXCLUSION) items, a circle one
MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION (or _EXCLUSION) item of radius `param1` metres. They count on
ArduPilot with FENCE_TYPE's polygon bit (4), on PX4 always. `FenceZone` is one of them in a
local horizontal frame (metres); `zones_of` and `items_of` convert, `FenceZone.contains` says
whether a point is inside it (the zones are vertical columns: no altitude).
"""

from __future__ import annotations

import enum
import math
import struct
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Final

from protocol.mavlink import ARDUPILOT, PX4, M

__all__ = [
    "AC_FENCE_ALT_MAX",
    "AC_FENCE_ALT_MIN",
    "AC_FENCE_CIRCLE",
    "AC_FENCE_POLYGON",
    "ARDUPILOT_ACTIONS",
    "FENCE_PARAMS",
    "PX4_ACTIONS",
    "FENCE_ITEM_COMMANDS",
    "FenceAction",
    "FenceItem",
    "FenceLimits",
    "FenceZone",
    "ParamSpec",
    "decode_param",
    "encode_param",
    "fence_limits",
    "fence_params",
    "items_of",
    "offset_polygon",
    "param_id",
    "zones_of",
]

# FENCE_TYPE's bits (AC_Fence.h).
AC_FENCE_ALT_MAX: Final = 1
AC_FENCE_CIRCLE: Final = 2
AC_FENCE_POLYGON: Final = 4
AC_FENCE_ALT_MIN: Final = 8


class FenceAction(enum.Enum):
    """What an autopilot does on a breach, whatever its flavour calls it."""

    REPORT = "report"  # tell the ground station, keep flying
    HOLD = "hold"  # hold position (PX4 AUTO.LOITER)
    BRAKE = "brake"  # stop and hold (ArduCopter BRAKE)
    RTL = "rtl"  # return to home and land (ArduCopter RTL, PX4 AUTO.RTL)
    LAND = "land"  # land where it is


# FENCE_ACTION (Copter) and GF_ACTION values. SmartRTL needs a recorded path that a simulated
# autopilot does not keep: it falls back as the real one does (RTL, or land).
ARDUPILOT_ACTIONS: Final = {
    0: FenceAction.REPORT,
    1: FenceAction.RTL,
    2: FenceAction.LAND,
    3: FenceAction.RTL,
    4: FenceAction.BRAKE,
    5: FenceAction.LAND,
}
PX4_ACTIONS: Final = {
    0: FenceAction.REPORT,
    1: FenceAction.REPORT,
    2: FenceAction.HOLD,
    3: FenceAction.RTL,
    4: FenceAction.REPORT,  # terminate: the circuit breaker is engaged by default
    5: FenceAction.LAND,
}
_ACTIONS: Final = {ARDUPILOT: ARDUPILOT_ACTIONS, PX4: PX4_ACTIONS}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: its id (at most 16 characters), MAV_PARAM_TYPE and default value."""

    name: str
    type: int
    default: float

    @property
    def integer(self) -> bool:
        return self.type != M.MAV_PARAM_TYPE_REAL32


_INT8: Final = M.MAV_PARAM_TYPE_INT8
_INT32: Final = M.MAV_PARAM_TYPE_INT32
_REAL32: Final = M.MAV_PARAM_TYPE_REAL32
FENCE_PARAMS: Final = {
    ARDUPILOT: (
        ParamSpec("FENCE_ENABLE", _INT8, 0),
        ParamSpec("FENCE_TYPE", _INT8, AC_FENCE_ALT_MAX | AC_FENCE_CIRCLE | AC_FENCE_POLYGON),
        ParamSpec("FENCE_ACTION", _INT8, 1),
        ParamSpec("FENCE_ALT_MAX", _REAL32, 100.0),
        ParamSpec("FENCE_ALT_MIN", _REAL32, -10.0),
        ParamSpec("FENCE_RADIUS", _REAL32, 300.0),
        ParamSpec("FENCE_MARGIN", _REAL32, 2.0),
    ),
    PX4: (
        ParamSpec("GF_ACTION", _INT32, 2),
        ParamSpec("GF_MAX_HOR_DIST", _REAL32, 0.0),
        ParamSpec("GF_MAX_VER_DIST", _REAL32, 0.0),
    ),
}
# How integer values travel in PARAM_VALUE's float: byte-wise on PX4, cast on ArduPilot.
_BYTEWISE: Final = {ARDUPILOT: False, PX4: True}


def param_id(raw: str | bytes) -> str:
    """A PARAM_VALUE's or PARAM_REQUEST_READ's id as text (NUL-padded to 16 on the wire)."""
    text = raw.decode("ascii", "replace") if isinstance(raw, bytes) else raw
    return text.split("\x00", 1)[0]


def encode_param(flavour: str, spec: ParamSpec, value: float) -> float:
    """`value` as PARAM_VALUE's `param_value` float, as the flavour sends it."""
    if not spec.integer:
        return float(value)
    if _BYTEWISE[flavour]:
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
    return float(int(value))


def decode_param(flavour: str, param_type: int, raw: float) -> float:
    """PARAM_VALUE's `param_value` as the parameter's value (`encode_param`'s inverse)."""
    if param_type == M.MAV_PARAM_TYPE_REAL32 or not _BYTEWISE[flavour]:
        return float(raw)
    return float(struct.unpack("<i", struct.pack("<f", raw))[0])


@dataclass(frozen=True)
class FenceLimits:
    """An autopilot's fence relative to its home: a ceiling and a floor (m above home), a
    horizontal radius (m from home), None where that limit is off; the margin the autopilot
    asks to be kept from it (m) and what it does on a breach."""

    ceiling_m: float | None
    floor_m: float | None
    radius_m: float | None
    margin_m: float
    action: FenceAction
    items: bool = False  # the fence items (polygons, circles) count

    @property
    def any(self) -> bool:
        return not (self.ceiling_m is None and self.floor_m is None and self.radius_m is None)

    def breached(self, rel_m: tuple[float, float, float], floor_armed: bool = True) -> set[str]:
        """The limits (ceiling, floor, radius) a position relative to home (ENU, m) is past."""
        x, y, z = rel_m
        out = set()
        if self.ceiling_m is not None and z > self.ceiling_m:
            out.add("ceiling")
        if self.floor_m is not None and floor_armed and z < self.floor_m:
            out.add("floor")
        if self.radius_m is not None and math.hypot(x, y) > self.radius_m:
            out.add("radius")
        return out

    def distance_past(self, rel_m: tuple[float, float, float]) -> float:
        """How far past its farthest breached limit a position is (m; <= 0 inside)."""
        x, y, z = rel_m
        d = -math.inf
        if self.ceiling_m is not None:
            d = max(d, z - self.ceiling_m)
        if self.floor_m is not None:
            d = max(d, self.floor_m - z)
        if self.radius_m is not None:
            d = max(d, math.hypot(x, y) - self.radius_m)
        return d


def _action(flavour: str, value: float) -> FenceAction:
    # An action number the flavour does not define acts as report only (its GCS says so).
    return _ACTIONS[flavour].get(int(value), FenceAction.REPORT)


def fence_limits(flavour: str, values: Mapping[str, float]) -> FenceLimits:
    """The fence that a flavour's parameter `values` (name -> value) describe; a parameter
    missing from `values` is a KeyError naming it."""
    if flavour == ARDUPILOT:
        enabled = int(values["FENCE_ENABLE"]) != 0
        kinds = int(values["FENCE_TYPE"]) if enabled else 0
        return FenceLimits(
            ceiling_m=values["FENCE_ALT_MAX"] if kinds & AC_FENCE_ALT_MAX else None,
            floor_m=values["FENCE_ALT_MIN"] if kinds & AC_FENCE_ALT_MIN else None,
            radius_m=values["FENCE_RADIUS"] if kinds & AC_FENCE_CIRCLE else None,
            margin_m=max(0.0, float(values["FENCE_MARGIN"])),
            action=_action(flavour, values["FENCE_ACTION"]),
            items=bool(kinds & AC_FENCE_POLYGON),
        )
    hor, ver = float(values["GF_MAX_HOR_DIST"]), float(values["GF_MAX_VER_DIST"])
    return FenceLimits(
        ceiling_m=ver if ver > 0 else None,
        floor_m=None,
        radius_m=hor if hor > 0 else None,
        margin_m=0.0,
        action=_action(flavour, values["GF_ACTION"]),
        items=True,
    )


def _action_value(flavour: str, action: FenceAction) -> int:
    return min(k for k, v in _ACTIONS[flavour].items() if v is action)


def fence_params(flavour: str, limits: FenceLimits) -> dict[str, float]:
    """The parameter values that make a flavour's autopilot enforce `limits` (the flavour's
    defaults for the rest). A limit the flavour cannot express (PX4's floor, an action it has
    not) is a ValueError."""
    values = {p.name: float(p.default) for p in FENCE_PARAMS[flavour]}
    if limits.action not in _ACTIONS[flavour].values():
        raise ValueError(f"{flavour} has no fence action {limits.action.value}")
    if flavour == ARDUPILOT:
        kinds = 0
        for bit, value, name in (
            (AC_FENCE_ALT_MAX, limits.ceiling_m, "FENCE_ALT_MAX"),
            (AC_FENCE_ALT_MIN, limits.floor_m, "FENCE_ALT_MIN"),
            (AC_FENCE_CIRCLE, limits.radius_m, "FENCE_RADIUS"),
        ):
            if value is not None:
                kinds |= bit
                values[name] = float(value)
        if limits.items:
            kinds |= AC_FENCE_POLYGON
        values["FENCE_ENABLE"] = 1.0 if kinds else 0.0
        values["FENCE_TYPE"] = float(kinds)
        values["FENCE_MARGIN"] = float(limits.margin_m)
        values["FENCE_ACTION"] = float(_action_value(flavour, limits.action))
        return values
    if limits.floor_m is not None:
        raise ValueError("px4 has no fence floor parameter")
    values["GF_MAX_VER_DIST"] = 0.0 if limits.ceiling_m is None else float(limits.ceiling_m)
    values["GF_MAX_HOR_DIST"] = 0.0 if limits.radius_m is None else float(limits.radius_m)
    values["GF_ACTION"] = float(_action_value(flavour, limits.action))
    return values


# --- fence items ------------------------------------------------------------------------------

_POLY_IN: Final = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
_POLY_OUT: Final = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
_CIRCLE_IN: Final = M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
_CIRCLE_OUT: Final = M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
FENCE_ITEM_COMMANDS: Final = frozenset({_POLY_IN, _POLY_OUT, _CIRCLE_IN, _CIRCLE_OUT})


@dataclass(frozen=True)
class FenceItem:
    """One fence item as MISSION_ITEM_INT carries it."""

    command: int
    param1: float  # a polygon's vertex count, or a circle's radius (m)
    lat_e7: int
    lon_e7: int


@dataclass(frozen=True)
class FenceZone:
    """An inclusion or exclusion zone in a local horizontal frame (x east, y north, metres): a
    polygon (`vertices_m`) or a circle (`centre_m`, `radius_m`)."""

    inclusion: bool
    vertices_m: tuple[tuple[float, float], ...] = ()
    centre_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 0.0

    @property
    def circle(self) -> bool:
        return not self.vertices_m

    def contains(self, x: float, y: float) -> bool:
        """Whether (x, y) is inside the polygon (even-odd rule) or the circle."""
        if self.circle:
            return math.hypot(x - self.centre_m[0], y - self.centre_m[1]) <= self.radius_m
        inside = False
        v = self.vertices_m
        for (ax, ay), (bx, by) in zip(v, v[1:] + v[:1], strict=True):
            if (ay > y) != (by > y) and x < ax + (y - ay) * (bx - ax) / (by - ay):
                inside = not inside
        return inside


def zones_of(
    items: Sequence[FenceItem], to_xy: Callable[[float, float], tuple[float, float]]
) -> list[FenceZone]:
    """The zones that fence items describe; `to_xy(lat, lon)` places a point. A polygon whose
    items disagree on their count, or run short, is a ValueError naming the item."""
    zones, k = [], 0
    while k < len(items):
        item = items[k]
        inclusion = item.command in (_POLY_IN, _CIRCLE_IN)
        if item.command in (_CIRCLE_IN, _CIRCLE_OUT):
            if not (math.isfinite(item.param1) and item.param1 > 0):
                raise ValueError(f"fence item {k}: circle radius {item.param1}")
            centre = to_xy(item.lat_e7 * 1e-7, item.lon_e7 * 1e-7)
            zones.append(FenceZone(inclusion, centre_m=centre, radius_m=float(item.param1)))
            k += 1
            continue
        if item.command not in (_POLY_IN, _POLY_OUT):
            raise ValueError(f"fence item {k}: command {item.command} is not a fence item")
        count = int(item.param1) if math.isfinite(item.param1) else 0
        group = items[k : k + count]
        if (
            count < 3
            or len(group) < count
            or any((g.command, g.param1) != (item.command, item.param1) for g in group)
        ):
            raise ValueError(f"fence item {k}: a polygon of {item.param1} vertices is malformed")
        vertices = tuple(to_xy(g.lat_e7 * 1e-7, g.lon_e7 * 1e-7) for g in group)
        zones.append(FenceZone(inclusion, vertices_m=vertices))
        k += count
    return zones


def items_of(
    zones: Sequence[FenceZone], to_latlon: Callable[[float, float], tuple[float, float]]
) -> list[FenceItem]:
    """The fence items of `zones` (`zones_of`' inverse); `to_latlon(x, y)` places a point."""

    def e7(deg: float) -> int:
        return int(round(deg * 1e7))

    out = []
    for z in zones:
        if z.circle:
            lat, lon = to_latlon(*z.centre_m)
            command = _CIRCLE_IN if z.inclusion else _CIRCLE_OUT
            out.append(FenceItem(command, float(z.radius_m), e7(lat), e7(lon)))
            continue
        command = _POLY_IN if z.inclusion else _POLY_OUT
        for x, y in z.vertices_m:
            lat, lon = to_latlon(x, y)
            out.append(FenceItem(command, float(len(z.vertices_m)), e7(lat), e7(lon)))
    return out


def offset_polygon(
    vertices: Sequence[tuple[float, float]], by_m: float
) -> tuple[tuple[float, float], ...]:
    """A polygon's vertices moved `by_m` out (negative: in) along their corner bisectors, so
    each edge moves `by_m` (either winding; sharp corners are capped at five times `by_m`)."""
    v = [tuple(map(float, p)) for p in vertices]
    n = len(v)
    area2 = sum(v[i][0] * v[(i + 1) % n][1] - v[(i + 1) % n][0] * v[i][1] for i in range(n))
    sign = 1.0 if area2 > 0 else -1.0  # counter-clockwise: the right-hand normal points out

    def normal(i: int) -> tuple[float, float]:
        (ax, ay), (bx, by) = v[i], v[(i + 1) % n]
        length = math.hypot(bx - ax, by - ay) or 1.0
        return sign * (by - ay) / length, -sign * (bx - ax) / length

    out = []
    for i in range(n):
        (px, py), (qx, qy) = normal(i - 1), normal(i)
        bx, by = px + qx, py + qy
        length = math.hypot(bx, by) or 1.0
        bx, by = bx / length, by / length
        scale = by_m / max(bx * qx + by * qy, 0.2)
        out.append((v[i][0] + bx * scale, v[i][1] + by * scale))
    return tuple(out)
