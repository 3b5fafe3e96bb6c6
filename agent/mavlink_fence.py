"""The autopilot's fence as the agent sees it, and the fence the agent flies on its vehicle.

`AutopilotFence` is what the vehicle read before the takeoff (`agent.mavlink_fence_read`): the
autopilot's limits (`protocol.mavlink_fence.FenceLimits`, relative to home) placed in the
swarm's world frame around its home, less the margin the autopilot asks for (FENCE_MARGIN): a
ceiling and a floor (world z), a circle around home; and its fence items as zones (world x, y).
What is past it is past the autopilot's fence; the agent's own constraint keeps its braking
distance inside it, so that the autopilot's fence action (a mode change the agent did not ask
for) is never what stops it.

`combine(mission, autopilot)` is the fence the agent flies: the tighter of the mission's
(`agent.fence.Fence`) and the autopilot's. The autopilot's limits join the mission's keep-in
volume (a vertical prism in absolute world z, `protocol.geofence.Prism`): its ceiling is the
lower of the two, its floor the higher, and its polygon is the mission's keep-in clipped by the
polygon of `CIRCLE_SIDES` sides inscribed in the autopilot's circle and by every inclusion zone
less the margin (without a mission keep-in, those alone); each exclusion zone, grown by the
margin (a circle: the polygon around it), is one more keep-out column. Never looser than either
fence. Everything else (the ground, the mission's altitude limits above ground, its margin and
braking) stays the mission's.

`note_position` and `report_breach` tell a fence action from any other mode change the agent
did not ask for: one seen within `BREACH_RECENT_S` of being past the autopilot's fence.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Final

import numpy as np

from agent.fence import Fence
from protocol.geofence import Prism
from protocol.mavlink_fence import FenceAction, FenceLimits, FenceZone, offset_polygon

if TYPE_CHECKING:
    from agent.mavlink_vehicle import MavlinkVehicle

__all__ = [
    "CIRCLE_SIDES",
    "AutopilotFence",
    "clip_polygon",
    "combine",
    "note_position",
    "report_breach",
]

log = logging.getLogger(__name__)

CIRCLE_SIDES: Final = 32  # the autopilot's circle as the polygon inscribed in it
# Far enough to be no limit: the side of the square a keep-in without a horizontal limit gets.
NO_LIMIT_M: Final = 1e6
# A mode change seen this soon after the vehicle was past the autopilot's fence is its fence
# action (the heartbeat that shows it comes up to a period later, after the action turned it).
BREACH_RECENT_S: Final = 2.0


@dataclass(frozen=True)
class AutopilotFence:
    """The autopilot's fence in the world frame, less its margin (None: that limit is off)."""

    limits: FenceLimits
    home_enu_m: tuple[float, float, float]
    floor_z_m: float | None
    ceiling_z_m: float | None
    radius_m: float | None  # around home, horizontally
    zones: tuple[FenceZone, ...] = ()  # its fence items (world x, y; as the autopilot has them)

    @classmethod
    def at_home(
        cls, limits: FenceLimits, home_enu_m: np.ndarray, zones: Sequence[FenceZone] = ()
    ) -> AutopilotFence:
        hx, hy, hz = map(float, home_enu_m)
        m = limits.margin_m
        return cls(
            limits=limits,
            home_enu_m=(hx, hy, hz),
            floor_z_m=None if limits.floor_m is None else hz + limits.floor_m + m,
            ceiling_z_m=None if limits.ceiling_m is None else hz + limits.ceiling_m - m,
            radius_m=None if limits.radius_m is None else max(0.0, limits.radius_m - m),
            zones=tuple(zones) if limits.items else (),
        )

    @property
    def any(self) -> bool:
        return self.limits.any or bool(self.zones)

    @property
    def action(self) -> FenceAction:
        return self.limits.action

    def past(self, pos_m: np.ndarray) -> list[str]:
        """The autopilot's own limits (without the margin) that `pos_m` (world ENU) is past."""
        p = np.asarray(pos_m, dtype=np.float64)
        rel = tuple(map(float, p - np.array(self.home_enu_m)))
        past = self.limits.breached(rel)  # type: ignore[arg-type]
        x, y = float(p[0]), float(p[1])
        if any(z.contains(x, y) != z.inclusion for z in self.zones):
            past.add("zone")
        return sorted(past)

    def describe(self) -> str:
        parts = []
        if self.ceiling_z_m is not None:
            parts.append(f"ceiling z {self.ceiling_z_m:.1f} m")
        if self.floor_z_m is not None:
            parts.append(f"floor z {self.floor_z_m:.1f} m")
        if self.radius_m is not None:
            hx, hy, _ = self.home_enu_m
            parts.append(f"within {self.radius_m:.1f} m of ({hx:.1f}, {hy:.1f})")
        if self.zones:
            inside = sum(z.inclusion for z in self.zones)
            parts.append(f"{inside} inclusion, {len(self.zones) - inside} exclusion zones")
        what = ", ".join(parts) if parts else "off"
        margin = self.limits.margin_m
        return f"{what} (margin {margin:.1f} m taken off; on breach: {self.action.value})"


def note_position(v: MavlinkVehicle, pos_m: np.ndarray) -> None:
    """Remember when the vehicle was last past the autopilot's fence."""
    if v.fence is not None:
        past = v.fence.past(pos_m)
        if past:
            v.fence_past = (v.now(), past)


def report_breach(v: MavlinkVehicle) -> None:
    """Log a mode change the agent did not ask for as the autopilot's fence action, if the
    vehicle was past the autopilot's fence within `BREACH_RECENT_S`."""
    pos = v.position_enu_m()
    if v.fence is None:
        return
    if pos is not None:
        note_position(v, pos)
    when, past = v.fence_past
    if v.now() - when <= BREACH_RECENT_S:
        v.fence_actions.append((v.now(), v.ap.mode_name()))
        log.warning(
            "agent %d: fence breach (%s of the autopilot's fence): the autopilot switched to "
            "%s, its fence action (%s)",
            v.id,
            ", ".join(past),
            v.ap.mode_name(),
            v.fence.action.value,
        )


def _circle(centre: tuple[float, float], radius_m: float) -> np.ndarray:
    """(CIRCLE_SIDES, 2) counter-clockwise vertices of the polygon inscribed in the circle."""
    a = np.linspace(0.0, 2.0 * np.pi, CIRCLE_SIDES, endpoint=False)
    return np.stack([centre[0] + radius_m * np.cos(a), centre[1] + radius_m * np.sin(a)], -1)


def clip_polygon(subject: np.ndarray, convex: np.ndarray) -> np.ndarray:
    """(V, 2) the part of polygon `subject` inside the convex counter-clockwise polygon `convex`
    (Sutherland-Hodgman); empty (0, 2) if none."""
    out = [tuple(p) for p in np.asarray(subject, dtype=np.float64)]
    c = np.asarray(convex, dtype=np.float64)
    for a, b in zip(c, np.roll(c, -1, axis=0), strict=True):
        edge = b - a

        def side(p: tuple[float, float], a: np.ndarray = a, edge: np.ndarray = edge) -> float:
            return float(edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0]))  # >= 0: inside

        pts, out = out, []
        for k, cur in enumerate(pts):
            prev = pts[k - 1]
            sc, sp = side(cur), side(prev)
            if (sc >= 0.0) != (sp >= 0.0):
                t = sp / (sp - sc)
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
            if sc >= 0.0:
                out.append(cur)
        if not out:
            return np.zeros((0, 2))
    return np.array(out, dtype=np.float64)


def _convex(v: np.ndarray) -> bool:
    d = np.roll(v, -1, axis=0) - v
    e = np.roll(d, -1, axis=0)
    cross = d[:, 0] * e[:, 1] - d[:, 1] * e[:, 0]
    return bool((cross >= -1e-9).all() or (cross <= 1e-9).all())


def _ccw(v: np.ndarray) -> np.ndarray:
    area2 = float(np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1]))
    return v if area2 >= 0 else v[::-1].copy()


def _zone_polygon(zone: FenceZone, margin_m: float) -> np.ndarray:
    """(V, 2) counter-clockwise: an inclusion zone less the margin (a circle: inscribed), an
    exclusion zone grown by it (a circle: circumscribed), so neither is looser than the zone."""
    by = -margin_m if zone.inclusion else margin_m
    if zone.circle:
        r = max(0.0, zone.radius_m + by)
        if not zone.inclusion:
            r /= math.cos(math.pi / CIRCLE_SIDES)
        return _circle(zone.centre_m, r)
    return _ccw(np.array(offset_polygon(zone.vertices_m, by), dtype=np.float64))


def _clip(base: np.ndarray | None, clip: np.ndarray) -> np.ndarray:
    """The part of `base` inside `clip` (None: `clip` alone) where either is convex; else, and
    where they do not overlap, `clip` (the autopilot's, the hard one) alone, logged."""
    if base is None:
        return clip
    if _convex(clip):
        out = clip_polygon(base, clip)
    elif _convex(base):
        out = clip_polygon(clip, base)
    else:
        log.warning("two non-convex keep-in polygons: the autopilot's alone is kept")
        return clip
    if out.shape[0] < 3:
        log.error("the mission's keep-in and the autopilot's fence do not overlap")
        return clip
    return out


def combine(mission: Fence, autopilot: AutopilotFence | None) -> Fence:
    """The tighter of the mission's fence and the autopilot's (module docstring)."""
    if autopilot is None or not autopilot.any:
        return mission
    geo = mission.geo
    own = geo.keep_in
    hz = autopilot.home_enu_m[2]  # finite stand-ins for no limit: no inf in the distances
    floor = hz - NO_LIMIT_M if own is None else own.floor_m
    ceiling = hz + NO_LIMIT_M if own is None else own.ceiling_m
    if autopilot.floor_z_m is not None:
        floor = max(floor, autopilot.floor_z_m)
    if autopilot.ceiling_z_m is not None:
        ceiling = min(ceiling, autopilot.ceiling_z_m)
    vertices = None if own is None else own.vertices_m
    margin = autopilot.limits.margin_m
    if autopilot.radius_m is not None:
        vertices = _clip(vertices, _circle(autopilot.home_enu_m[:2], autopilot.radius_m))
    for zone in autopilot.zones:
        if zone.inclusion:
            vertices = _clip(vertices, _zone_polygon(zone, margin))
    if vertices is None:
        hx, hy, _ = autopilot.home_enu_m
        square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
        vertices = np.array([hx, hy]) + NO_LIMIT_M * square
    name = "keep-in and autopilot fence" if own is not None else "autopilot fence"
    keep_in = Prism(vertices, float(floor), float(ceiling), name)
    keep_out = geo.keep_out + tuple(
        Prism(_zone_polygon(z, margin), hz - NO_LIMIT_M, hz + NO_LIMIT_M, "autopilot exclusion")
        for z in autopilot.zones
        if not z.inclusion
    )
    return replace(mission, geo=replace(geo, keep_in=keep_in, keep_out=keep_out))
