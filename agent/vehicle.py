"""The vehicle seam: what an agent node needs of the aircraft it flies.

Two implementations: `BusVehicle` (the world node's simulated vehicle, over the bus) and
`agent.mavlink_vehicle.MavlinkVehicle` (an autopilot over MAVLink, real or posed by the world).
The node calls, in this order:
- `prepare(service, started)` once before flying: connect, arm, take off, then hold until
  `started()` says the flight is on (`service()` keeps the node's bus side alive meanwhile);
- `poll()` every loop turn: the newest vehicle state (position, velocity, obstacle readings,
  tick), or None when nothing new has arrived;
- `command(cmd)` once per tick with the velocity setpoint;
- `hold()` and `resume()` on the operator's order, `finish(land)` when the flight ends;
- `fence_for(mission)` after `prepare`: the fence the agent flies on this vehicle, given the
  mission's (the bus vehicle: the mission's; a MAVLink vehicle: the tighter of the mission's and
  its autopilot's, `agent.mavlink_fence.combine`);
- `status`: "ok", "degraded" (the vehicle refused a command; not commanded any more) or "lost"
  (no link; not commanded until it returns). The node broadcasts it to its peers.
A `VehicleError` from `prepare` makes the node call `degrade(reason)` and fly on without
commanding: it still broadcasts (degraded), so its peers keep clear of it.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Protocol

from agent.fence import Fence
from protocol.bus import Bus
from protocol.errors import PeerMessageError, SkyflockError
from protocol.keys import Keys
from protocol.messages import VehicleState, VelocityCommand, decode, encode

__all__ = ["BusVehicle", "Vehicle", "VehicleError"]

log = logging.getLogger(__name__)


class VehicleError(SkyflockError):
    """The vehicle cannot be flown (no heartbeat, unsupported autopilot, a refused command)."""


class Vehicle(Protocol):
    status: str
    # Set when a vehicle state arrives (`poll` clears it), for a loop that waits for the next
    # one; None: the vehicle must be polled (a MAVLink link is read from its socket).
    state_event: threading.Event | None

    def degrade(self, reason: str) -> None: ...

    def prepare(self, service: Callable[[], None], started: Callable[[], bool]) -> None: ...

    def start(self, stamp_s: float) -> None: ...

    def poll(self) -> VehicleState | None: ...

    def command(self, cmd: VelocityCommand) -> None: ...

    def hold(self) -> None: ...

    def resume(self) -> None: ...

    def finish(self, land: bool) -> None: ...

    def fence_for(self, mission: Fence) -> Fence: ...

    def close(self) -> None: ...


class BusVehicle:
    """The world node's simulated vehicle: its state on `vehicle_state(id)`, commands on
    `vehicle_cmd(id)`. Nothing to arm or take off; the world starts and ends the flight. With
    `wake` (lockstep) each arriving state sets `state_event`, so the loop sleeps until one comes."""

    def __init__(
        self,
        vehicle_id: int,
        bus: Bus,
        keys: Keys,
        *,
        extent_m: float,
        drop: Callable[[str, str], None],
        wake: bool = False,
    ) -> None:
        self.id = vehicle_id
        self.status = "ok"
        self._extent_m = extent_m
        self._drop = drop
        # Lockstep waits for each state (`wake`); realtime ticks on the clock and drains then.
        self.state_event: threading.Event | None = threading.Event() if wake else None
        self._sub = bus.subscribe(
            keys.vehicle_state(vehicle_id), capacity=64, wake=self.state_event
        )
        self._pub = bus.publisher(keys.vehicle_cmd(vehicle_id))

    def prepare(self, service: Callable[[], None], started: Callable[[], bool]) -> None:
        return None

    def start(self, stamp_s: float) -> None:
        return None

    def poll(self) -> VehicleState | None:
        newest = None
        if self.state_event is not None:  # before the drain: a later state sets it again
            self.state_event.clear()
        for key, data in self._sub.drain():
            try:
                msg = decode(data, VehicleState)
            except PeerMessageError as exc:
                self._drop(exc.reason, f"{key}: {exc.detail}")
                continue
            if max(map(abs, msg.pos_m)) >= self._extent_m:
                self._drop("out_of_range", f"{key}: position {msg.pos_m}")
                continue
            if msg.vehicle == self.id and (newest is None or msg.seq > newest.seq):
                newest = msg
        return newest

    def command(self, cmd: VelocityCommand) -> None:
        self._pub.put(encode(cmd))

    def hold(self) -> None:
        return None

    def resume(self) -> None:
        return None

    def finish(self, land: bool) -> None:
        return None

    def fence_for(self, mission: Fence) -> Fence:
        return mission

    def degrade(self, reason: str) -> None:
        log.error("agent %d: vehicle degraded: %s", self.id, reason)
        self.status = "degraded"

    def close(self) -> None:
        self._sub.close()
        self._pub.close()
