"""Reading the autopilot's fence: its parameters, then its fence items, before the takeoff.

`read_fence` asks for the profile's fence parameters (ArduPilot's FENCE_ENABLE, FENCE_TYPE,
FENCE_ACTION, FENCE_ALT_MAX, FENCE_ALT_MIN, FENCE_RADIUS, FENCE_MARGIN; PX4's GF_ACTION,
GF_MAX_HOR_DIST, GF_MAX_VER_DIST) with PARAM_REQUEST_READ, each by its id, up to `PARAM_TRIES`
tries of `PARAM_TIMEOUT_S`. Where the items count (ArduPilot: FENCE_TYPE's polygon bit; PX4:
always) `read_zones` downloads them with the mission protocol (mission_type FENCE:
MISSION_REQUEST_LIST, MISSION_COUNT, one MISSION_REQUEST_INT per item answered by its
MISSION_ITEM_INT, then MISSION_ACK), each request up to `PARAM_TRIES` tries, and places them in
the world frame (`protocol.frames`, at home's altitude). `load_fence` does both and sets the
vehicle's `fence` (`agent.mavlink_fence.AutopilotFence`).

Unreadable parameters: the vehicle says so in its log and flies with the mission's fence alone.
Unreadable or malformed items: said so too, and the parameters' fence is kept.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Final

from agent.mavlink_fence import AutopilotFence
from agent.vehicle import VehicleError
from protocol.mavlink_fence import FenceItem, FenceLimits, FenceZone, zones_of

if TYPE_CHECKING:
    from agent.mavlink_vehicle import MavlinkVehicle

__all__ = ["PARAM_TIMEOUT_S", "PARAM_TRIES", "load_fence", "read_fence", "read_zones"]

log = logging.getLogger(__name__)

PARAM_TIMEOUT_S: Final = 1.0
PARAM_TRIES: Final = 3


def _until(v: MavlinkVehicle, service: Callable[[], None], done: Callable[[], bool]) -> bool:
    """Pump the link until `done()`, for `PARAM_TIMEOUT_S` at most; whether it is done."""
    try:
        v.wait("(a fence reply)", done, PARAM_TIMEOUT_S, service)
    except VehicleError:
        return False
    return True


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
        if _until(v, service, lambda: all(n in v.ap.params for n in names)):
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
    zones = read_zones(v, service) if limits.items else []
    fence = AutopilotFence.at_home(limits, home, zones or ())
    if not fence.any:
        log.info("agent %d: the autopilot's fence is off", v.id)
        return
    v.fence = fence
    log.info("agent %d: the autopilot's fence: %s", v.id, fence.describe())


def read_zones(v: MavlinkVehicle, service: Callable[[], None]) -> list[FenceZone] | None:
    """The autopilot's fence items as zones (world x, y), or None (logged) if unreadable."""
    ap = v.ap
    ap.fence_count, ap.fence_items = None, {}
    for _ in range(PARAM_TRIES):
        ap.send_fence_request(None)
        if _until(v, service, lambda: ap.fence_count is not None):
            break
    count = ap.fence_count
    for seq in range(count or 0):
        for _ in range(PARAM_TRIES):
            ap.send_fence_request(seq)
            if _until(v, service, lambda seq=seq: seq in ap.fence_items):  # type: ignore[misc]
                break
    if count is None or any(seq not in ap.fence_items for seq in range(count)):
        got = "no MISSION_COUNT" if count is None else f"{len(ap.fence_items)} of {count} items"
        log.warning(
            "agent %d: the autopilot's fence items are unreadable (%s); its parameters' fence "
            "is kept",
            v.id,
            got,
        )
        return None
    ap.send_fence_ack()
    msgs = [ap.fence_items[seq] for seq in range(count)]
    items = [FenceItem(int(m.command), float(m.param1), int(m.x), int(m.y)) for m in msgs]
    home = ap.home_enu_m
    alt = 0.0 if home is None else float(ap.origin.to_geodetic(home)[2])

    def to_xy(lat: float, lon: float) -> tuple[float, float]:
        p = ap.origin.to_enu(lat, lon, alt)
        return float(p[0]), float(p[1])

    try:
        zones = zones_of(items, to_xy)
    except ValueError as exc:
        log.warning("agent %d: the autopilot's fence items are malformed: %s", v.id, exc)
        return None
    if not all(math.isfinite(c) for z in zones for p in (*z.vertices_m, z.centre_m) for c in p):
        log.warning("agent %d: the autopilot's fence items are not finite; ignored", v.id)
        return None
    return zones
