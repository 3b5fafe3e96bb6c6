"""The simulated autopilots on their links: N autopilots, each on its own UDP socket.

No ArduPilot or PX4 SITL can be installed here, so the world poses as the autopilots: vehicle i
talks MAVLink 2 over UDP with system id i + 1, sending to a companion that listens on
127.0.0.1:BASE_PORT + i (PX4 multi-vehicle SITL's convention). The agent then flies the same
MAVLink code path it would fly on a real aircraft.

`Fleet` moves messages between the links and the rules (`world.mavlink_rules`): `pump` hands
what arrived to each autopilot and sends its replies, `telemetry` sends what is due
(`world.mavlink_telemetry`), `control` and `integrate` turn the autopilots' state into the
kinematics' step. The physics stays with the caller (the world node, or `serve`, which flies the
fleet alone in real time for any MAVLink client). Time is the caller's: every method takes the
vehicle's time since boot; `serve` reads and sleeps through a `Clock`.

Signing: a fleet given a `key` requires MAVLink 2 signing, as ArduPilot and PX4 do once a key
is set: every frame it sends (heartbeats, telemetry, acknowledgements) is signed, and a frame
that is unsigned, signed with another key, or replayed (a timestamp not newer than its
stream's last, or a new stream over a minute old) is dropped before any autopilot sees it, so
an unsigned COMMAND_LONG, SET_MODE, SET_POSITION_TARGET_LOCAL_NED, PARAM_SET or mission upload
changes nothing and gets no answer. Each refusal is counted in the autopilot's `counts`
(`refused_unsigned`, `refused_bad_signature`, `refused_replay`, `refused_stale`) and logged at
1, 10, 100, ... of each. What each flavour takes unsigned (radio status; PX4 heartbeats too)
is `protocol.mavlink_signing.UNSIGNED_ACCEPTED`. The signing timestamps follow `clock`'s wall time.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from protocol.clock import Clock, SystemClock
from protocol.frames import GeodeticOrigin
from protocol.mavlink import Link, M, MavlinkLink, sign
from protocol.mavlink_fence import FenceZone, items_of
from protocol.mavlink_signing import UNSIGNED_ACCEPTED, MavlinkKey
from protocol.scenario import Scenario
from world.kinematics import VehicleLimits, step_vehicles
from world.mavlink_fence import AutopilotFence, scenario_fence, scenario_zones, shifted
from world.mavlink_profiles import PROFILES
from world.mavlink_rules import Autopilot
from world.mavlink_telemetry import Sample, encode
from world.obstacles import ObstacleField
from world.sensor import horizontal_scan, sense
from world.spawn import spawn

__all__ = [
    "Fleet",
    "FleetFlight",
    "fleet_for",
    "fleet_on",
    "serve",
    "set_zones",
    "takeoff_altitudes",
    "udp_links",
]

log = logging.getLogger(__name__)

_BAD_MESSAGE = (ValueError, TypeError, OverflowError, AttributeError)


def udp_links(ports: Sequence[int], host: str = "127.0.0.1") -> list[MavlinkLink]:
    """Autopilot i's link (system i + 1): UDP to a companion at `host:ports[i]`."""
    return [
        Link(
            f"udpout:{host}:{port}",
            system=i + 1,
            component=M.MAV_COMP_ID_AUTOPILOT1,
            field="--mavlink",
        )
        for i, port in enumerate(ports)
    ]


def set_zones(ap: Autopilot, zones: Sequence[FenceZone], origin: GeodeticOrigin) -> None:
    """Give autopilot `ap` the fence items `zones` (world x, y), home-relative and on the wire."""
    assert ap.fence is not None
    hx, hy, hz = map(float, ap.home_enu_m)
    ap.fence.zones = [shifted(z, -hx, -hy) for z in zones]

    def to_latlon(x: float, y: float) -> tuple[float, float]:
        lat, lon, _ = origin.to_geodetic(np.array([x, y, hz]))
        return float(lat), float(lon)

    ap.fence.items = items_of(zones, to_latlon)


class Fleet:
    """N autopilots on N links: autopilot i (system i + 1) on `links[i]`; `fence` the fence
    parameters of some (by index), `zones` the fence items of all (world x, y). With `key`
    every link requires signing (timestamps from `clock`'s wall time)."""

    def __init__(
        self,
        flavours: Sequence[str],
        links: Sequence[MavlinkLink],
        origin: GeodeticOrigin,
        homes_enu_m: np.ndarray,
        *,
        sensor_range_m: float,
        reject: dict[int, frozenset[int]] | None = None,
        fence: Mapping[int, Mapping[str, float]] | None = None,
        zones: Sequence[FenceZone] = (),
        key: MavlinkKey | None = None,
        clock: Clock | None = None,
    ) -> None:
        self.links = list(links)
        self.autopilots = [
            Autopilot(
                i,
                PROFILES[flavour],
                origin,
                homes_enu_m[i],
                sensor_range_m=sensor_range_m,
                reject=(reject or {}).get(i, frozenset()),
                fence=AutopilotFence.of(flavour, (fence or {}).get(i)),
            )
            for i, flavour in enumerate(flavours)
        ]
        for ap in self.autopilots:
            set_zones(ap, zones, origin)
        if len(self.links) != len(self.autopilots):
            raise ValueError(f"{len(self.autopilots)} autopilots on {len(self.links)} links")
        self.key = key
        if key is not None:
            wall = clock if clock is not None else SystemClock()
            for ap, link in zip(self.autopilots, self.links, strict=True):
                sign(link, key, wall, accept_unsigned=UNSIGNED_ACCEPTED[ap.flavour])

    @classmethod
    def udp(
        cls,
        flavours: Sequence[str],
        ports: Sequence[int],
        origin: GeodeticOrigin,
        homes_enu_m: np.ndarray,
        *,
        sensor_range_m: float,
        host: str = "127.0.0.1",
        reject: dict[int, frozenset[int]] | None = None,
        fence: Mapping[int, Mapping[str, float]] | None = None,
        zones: Sequence[FenceZone] = (),
        key: MavlinkKey | None = None,
        clock: Clock | None = None,
    ) -> Fleet:
        """Autopilot i sends to a companion at `host:ports[i]`."""
        return cls(
            flavours,
            udp_links(ports, host),
            origin,
            homes_enu_m,
            sensor_range_m=sensor_range_m,
            reject=reject,
            fence=fence,
            zones=zones,
            key=key,
            clock=clock,
        )

    def __len__(self) -> int:
        return len(self.autopilots)

    def pump(self, now_s: float, pos_m: np.ndarray) -> None:
        """Hand every received message to its autopilot and send its replies. A message that
        breaks a handler is dropped, counted (`bad_message`) and logged: a client's bytes never
        stop the world."""
        for i, (ap, link) in enumerate(zip(self.autopilots, self.links, strict=True)):
            for msg in link.drain():
                try:
                    replies = ap.handle(msg, now_s, pos_m[i])
                except _BAD_MESSAGE as exc:
                    ap.count("bad_message")
                    log.warning("vehicle %d: dropped a bad %s: %s", i, msg.get_type(), exc)
                    continue
                for reply in replies:
                    link.mav.send(reply)
            if link.signing is not None:
                _note_refusals(i, ap, link.signing.refused)

    def control(self, now_s: float, pos_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(velocity setpoints (N, 3) ENU m/s, on the ground (N,) bool)."""
        out = []
        for i, ap in enumerate(self.autopilots):
            losses = ap.counts.get("offboard_loss", 0)
            breaches = len(ap.fence_events)
            out.append(ap.control(now_s, pos_m[i]))
            if ap.counts.get("offboard_loss", 0) > losses:
                log.warning("vehicle %d: setpoints lost; falling back to %s", i, ap.mode)
            for _, limits, mode in ap.fence_events[breaches:]:
                log.warning("vehicle %d: fence breach (%s); %s", i, ", ".join(sorted(limits)), mode)
        return np.array([v for v, _ in out]).reshape(-1, 3), np.array(
            [g for _, g in out], dtype=np.bool_
        )

    def telemetry(
        self,
        now_s: float,
        pos_m: np.ndarray,
        vel_m_s: np.ndarray,
        points_m: np.ndarray,
        mask: np.ndarray,
        scan: Callable[[int], np.ndarray],
    ) -> None:
        """Send whatever is due at `now_s`: periodic messages at their intervals, one-shots.
        `points_m` (N, O, 3) and `mask` (N, O) are the sensor's reading, `scan(i)` vehicle i's
        72-sector scan."""
        now_us = int(round(now_s * 1e6))
        for i, (ap, link) in enumerate(zip(self.autopilots, self.links, strict=True)):
            sample = Sample(pos_m[i], vel_m_s[i], points_m[i], mask[i], lambda i=i: scan(i))  # type: ignore[misc]
            for msg_id in ap.schedule.due(now_us):
                for msg in encode(ap, msg_id, now_s, sample):
                    link.mav.send(msg)

    def ground_z(self) -> np.ndarray:
        return np.array([ap.home_enu_m[2] for ap in self.autopilots])

    def discard(self) -> int:
        """Read and drop everything that arrived (a link that is down); returns the count."""
        return sum(1 for link in self.links for _ in link.drain())

    def integrate(
        self,
        pos_m: np.ndarray,
        vel_m_s: np.ndarray,
        cmd_m_s: np.ndarray,
        grounded: np.ndarray,
        wind_m_s: np.ndarray,
        limits: VehicleLimits,
        dt_s: float,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One kinematics step; vehicles on the ground stay put and none goes below it."""
        pos, vel = step_vehicles(pos_m, vel_m_s, cmd_m_s, wind_m_s, limits, dt_s)
        ground_z = self.ground_z()
        pos[grounded] = pos_m[grounded]
        vel[grounded] = 0.0
        below = pos[:, 2] < ground_z
        pos[below, 2] = ground_z[below]
        vel[below, 2] = np.maximum(vel[below, 2], 0.0)
        return pos, vel

    def close(self) -> None:
        for link in self.links:
            link.close()


def _note_refusals(i: int, ap: Autopilot, refused: Mapping[str, int]) -> None:
    """Copy the link's signing refusals into the autopilot's counts; log at 1, 10, 100, ..."""
    for reason, n in refused.items():
        what = f"refused_{reason}"
        before = ap.counts.get(what, 0)
        if n == before:
            continue
        ap.counts[what] = n
        if len(str(n)) > len(str(before)) or before == 0:
            log.warning(
                "vehicle %d: %d MAVLink frame(s) refused by signing (%s)",
                i,
                n,
                reason.replace("_", " "),
            )


def takeoff_altitudes(scenario: Scenario) -> np.ndarray:
    """(N,) world z, m, each MAVLink vehicle climbs to: its bus-flight start altitude
    (staggered altitudes, as swarm takeoffs use). The launcher gives them to the agents."""
    start, _ = spawn(scenario.agents, np.random.default_rng(scenario.seed))
    return start[:, 2].copy()


def fleet_for(
    scenario: Scenario,
    ports: Sequence[int],
    *,
    host: str = "127.0.0.1",
    reject: dict[int, frozenset[int]] | None = None,
    key: MavlinkKey | None = None,
    clock: Clock | None = None,
) -> Fleet:
    """The scenario's vehicles as autopilots (`fleet_on`), autopilot i sending to a companion at
    `host:ports[i]`; with `key` they require signing."""
    return fleet_on(scenario, udp_links(ports, host), reject=reject, key=key, clock=clock)


def fleet_on(
    scenario: Scenario,
    links: Sequence[MavlinkLink],
    *,
    reject: dict[int, frozenset[int]] | None = None,
    key: MavlinkKey | None = None,
    clock: Clock | None = None,
) -> Fleet:
    """The scenario's vehicles as autopilots on `links` (open already: UDP, or memory links in
    tests), each on the ground below its bus-flight start position (home), flavour i from
    `scenario.mavlink.autopilots`, its fence parameters from `scenario.fence`
    (`world.mavlink_fence.scenario_fence`). With the agents climbing to `takeoff_altitudes`, a
    MAVLink flight starts where the bus flight starts, hovering."""
    m = scenario.mavlink
    start, _ = spawn(scenario.agents, np.random.default_rng(scenario.seed))
    homes = start * np.array([1.0, 1.0, 0.0])
    n = scenario.agents.count
    flavours = [m.autopilots[i % len(m.autopilots)].value for i in range(n)]
    fences = {i: scenario_fence(f, scenario.fence, homes[i]) for i, f in enumerate(flavours)}
    return Fleet(
        flavours,
        links,
        GeodeticOrigin(m.origin_lat_deg, m.origin_lon_deg, m.origin_alt_m),
        homes,
        sensor_range_m=scenario.sensor.range_m,
        reject=reject,
        fence={i: f for i, f in fences.items() if f is not None},
        zones=scenario_zones(scenario.fence),
        key=key,
        clock=clock,
    )


class FleetFlight:
    """The fleet flown alone, one `dt_s` step at a time, with no world around it: still air,
    the obstacles of `field` sensed within `sensor_range_m`. Step j is at vehicle time j * dt_s."""

    def __init__(
        self,
        fleet: Fleet,
        limits: VehicleLimits,
        dt_s: float,
        *,
        field: ObstacleField | None = None,
        sensor_range_m: float = 15.0,
    ) -> None:
        self.fleet = fleet
        self.limits = limits
        self.dt_s = dt_s
        self.sensor_range_m = sensor_range_m
        self.parts = (field or ObstacleField()).convex_parts()
        self.pos = np.array([ap.home_enu_m for ap in fleet.autopilots], dtype=np.float64)
        self.vel = np.zeros_like(self.pos)
        self.steps = 0

    @property
    def boot_s(self) -> float:
        """The vehicle time of the next step."""
        return self.steps * self.dt_s

    def step(self, link_down: bool = False) -> None:
        """One step: receive, control, integrate, send telemetry. With `link_down` nothing is
        received (what arrived is dropped) or sent; the autopilots' failsafes run on."""
        fleet, boot = self.fleet, self.boot_s
        if link_down:
            fleet.discard()
        else:
            fleet.pump(boot, self.pos)
        cmd, grounded = fleet.control(boot, self.pos)
        self.pos, self.vel = fleet.integrate(
            self.pos, self.vel, cmd, grounded, np.zeros_like(self.pos), self.limits, self.dt_s
        )
        if not link_down:
            parts, r, pos = self.parts, self.sensor_range_m, self.pos
            points, mask = sense(parts, pos, r)
            fleet.telemetry(
                boot,
                pos,
                self.vel,
                points,
                mask,
                lambda i: horizontal_scan(parts, pos[i], r),
            )
        self.steps += 1


def serve(
    fleet: Fleet,
    limits: VehicleLimits,
    dt_s: float,
    stop: threading.Event,
    *,
    clock: Clock,
    field: ObstacleField | None = None,
    sensor_range_m: float = 15.0,
    link_down: threading.Event | None = None,
    on_step: Callable[[float, np.ndarray], None] | None = None,
) -> None:
    """Fly the fleet in real time on `clock`, with no world around it, until `stop` is set:
    MAVLink autopilots for any MAVLink client (`skyflock autopilots`, and the tests). While
    `link_down` is set nothing is received or sent (a lost radio link)."""
    flight = FleetFlight(fleet, limits, dt_s, field=field, sensor_range_m=sensor_range_m)
    t0 = clock.monotonic()
    while not stop.is_set():
        boot = flight.boot_s
        flight.step(link_down is not None and link_down.is_set())
        if on_step is not None:
            on_step(boot, flight.pos)
        pause = t0 + flight.steps * dt_s - clock.monotonic()
        if pause > 0:
            clock.sleep(pause)
