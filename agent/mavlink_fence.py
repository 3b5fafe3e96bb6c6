"""The autopilot's fence, read by its companion: parameters in, the agent's fence out.

Before the takeoff the MAVLink vehicle reads its autopilot's fence parameters (the profile's:
ArduPilot's FENCE_ENABLE, FENCE_TYPE, FENCE_ACTION, FENCE_ALT_MAX, FENCE_ALT_MIN, FENCE_RADIUS,
FENCE_MARGIN; PX4's GF_ACTION, GF_MAX_HOR_DIST, GF_MAX_VER_DIST) with PARAM_REQUEST_READ, each
by its id, up to `PARAM_TRIES` tries of `PARAM_TIMEOUT_S` (`read_fence`). The values describe
limits relative to home (`protocol.mavlink_fence.FenceLimits`); `AutopilotFence` places them in
the swarm's world frame around the autopilot's home and takes the margin the autopilot asks for
(FENCE_MARGIN) off every limit: a ceiling and a floor (world z), a circle around home. What is
past it is past the autopilot's fence; the agent's own constraint keeps its braking distance
inside it, so that the autopilot's fence action (a mode change the agent did not ask for) is
never what stops it.

`combine(mission, autopilot)` is the fence the agent flies: the tighter of the mission's
(`agent.fence.Fence`) and the autopilot's. The autopilot's limits are heights above its home and
a circle around it, so they join the mission's keep-in volume (a vertical prism in absolute
world z, `protocol.geofence.Prism`): its ceiling is the lower of the two, its floor the higher,
and its polygon is the mission's keep-in clipped by a polygon of `CIRCLE_SIDES` sides inscribed
in the autopilot's circle (inside the circle, so never looser; without a mission keep-in, that
polygon alone). Everything else (the ground, the mission's altitude limits above ground, its
keep-out volumes, its margin and braking) stays the mission's.

An autopilot that does not answer every parameter has an unreadable fence: the vehicle says so in
its log and flies with the mission's fence alone.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Final

import numpy as np

from agent.fence import Fence
from protocol.geofence import Prism
from protocol.mavlink_fence import FenceAction, FenceLimits

if TYPE_CHECKING:
    from agent.mavlink_vehicle import MavlinkVehicle

__all__ = [
    "PARAM_TIMEOUT_S",
    "PARAM_TRIES",
    "CIRCLE_SIDES",
    "AutopilotFence",
    "combine",
    "load_fence",
    "note_position",
    "read_fence",
    "report_breach",
]

log = logging.getLogger(__name__)

PARAM_TIMEOUT_S: Final = 1.0
PARAM_TRIES: Final = 3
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

    @classmethod
    def at_home(cls, limits: FenceLimits, home_enu_m: np.ndarray) -> AutopilotFence:
        hx, hy, hz = map(float, home_enu_m)
        m = limits.margin_m
        return cls(
            limits=limits,
            home_enu_m=(hx, hy, hz),
            floor_z_m=None if limits.floor_m is None else hz + limits.floor_m + m,
            ceiling_z_m=None if limits.ceiling_m is None else hz + limits.ceiling_m - m,
            radius_m=None if limits.radius_m is None else max(0.0, limits.radius_m - m),
        )

    @property
    def action(self) -> FenceAction:
        return self.limits.action

    def past(self, pos_m: np.ndarray) -> list[str]:
        """The autopilot's own limits (without the margin) that `pos_m` (world ENU) is past."""
        rel = tuple(map(float, np.asarray(pos_m, dtype=np.float64) - np.array(self.home_enu_m)))
        return sorted(self.limits.breached(rel))  # type: ignore[arg-type]

    def describe(self) -> str:
        parts = []
        if self.ceiling_z_m is not None:
            parts.append(f"ceiling z {self.ceiling_z_m:.1f} m")
        if self.floor_z_m is not None:
            parts.append(f"floor z {self.floor_z_m:.1f} m")
        if self.radius_m is not None:
            hx, hy, _ = self.home_enu_m
            parts.append(f"within {self.radius_m:.1f} m of ({hx:.1f}, {hy:.1f})")
        what = ", ".join(parts) if parts else "off"
        margin = self.limits.margin_m
        return f"{what} (margin {margin:.1f} m taken off; on breach: {self.action.value})"


def read_fence(v: MavlinkVehicle, service: Callable[[], None]) -> FenceLimits | None:
    """The autopilot's fence from its parameters, or None (logged) if it is unreadable."""
    profile = v.ap.flown()
    names = [p.name for p in profile.fence_params]
    for name in names:
        v.ap.params.pop(name, None)
    for _ in range(PARAM_TRIES):
        for name in names:
            if name not in v.ap.params:
                v.ap.send_param_read(name)
        deadline = v.now() + PARAM_TIMEOUT_S
        while v.now() < deadline and not all(n in v.ap.params for n in names):
            v._pump()
            service()
            v.clock.sleep(v.dt_s / 4.0)
        if all(n in v.ap.params for n in names):
            break
    missing = [n for n in names if n not in v.ap.params]
    if missing:
        log.warning(
            "agent %d: the autopilot's fence is unreadable (no PARAM_VALUE for %s after %d "
            "tries of %.0f s); flying with the mission's fence only",
            v.id,
            ", ".join(missing),
            PARAM_TRIES,
            PARAM_TIMEOUT_S,
        )
        return None
    limits = profile.fence_of({n: v.ap.params[n] for n in names})
    if not all(
        x is None or math.isfinite(x) for x in (limits.ceiling_m, limits.floor_m, limits.radius_m)
    ):
        log.warning("agent %d: the autopilot's fence has a non-finite limit; ignored", v.id)
        return None
    return limits


def load_fence(v: MavlinkVehicle, service: Callable[[], None]) -> None:
    """Read the autopilot's fence into `v.fence` (once home is known), and log it."""
    limits = read_fence(v, service)
    home = v.ap.home_enu_m
    if limits is None or home is None:
        return
    if not limits.any:
        log.info("agent %d: the autopilot's fence is off", v.id)
        return
    v.fence = AutopilotFence.at_home(limits, home)
    log.info("agent %d: the autopilot's fence: %s", v.id, v.fence.describe())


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


def combine(mission: Fence, autopilot: AutopilotFence | None) -> Fence:
    """The tighter of the mission's fence and the autopilot's (module docstring)."""
    if autopilot is None or not autopilot.limits.any:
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
    if autopilot.radius_m is not None:
        circle = _circle(autopilot.home_enu_m[:2], autopilot.radius_m)
        vertices = circle if own is None else clip_polygon(own.vertices_m, circle)
        if vertices.shape[0] < 3:  # no room in both: the autopilot's own fence is the hard one
            log.error("the mission's keep-in and the autopilot's fence do not overlap")
            vertices = circle
    elif own is not None:
        vertices = own.vertices_m
    else:
        hx, hy, _ = autopilot.home_enu_m
        square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
        vertices = np.array([hx, hy]) + NO_LIMIT_M * square
    name = "keep-in and autopilot fence" if own is not None else "autopilot fence"
    keep_in = Prism(vertices, float(floor), float(ceiling), name)
    return replace(mission, geo=replace(geo, keep_in=keep_in))
