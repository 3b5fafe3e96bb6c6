"""`skyflock record`: tap a flying swarm over Zenoh and write everything it says to an MCAP file.

The recorder is a Zenoh client like every skyflock process (an explicit endpoint, multicast and
gossip scouting off: protocol.zenoh_bus). It subscribes to every key of the swarm
(`Keys.swarm_all`) and watches the agents' liveliness tokens, decodes each payload with the wire
codec (protocol.messages) and writes it, as JSON with a JSON schema, on the topic of its type
(`BUS_TOPICS`): `{"recv_s": receive time (Unix s), "key": the Zenoh key, "type": the message
type, ...every field of the message}`, so each message keeps the sender's own `stamp_s` beside
its receive time; the MCAP log time is the receive time. Membership changes are
`{"recv_s", "key", "agent", "alive"}` on `/bus/membership`. A payload that does not decode is
counted by reason (`/bus/stats` at the end) and logged at a limited rate, never written.
The subscription is a ring of `RING_CAPACITY` samples drained every `poll_s`; `/bus/stats` also
says the most one drain returned (a full ring would have pushed its oldest samples out unseen).

With MAVLink vehicles the vehicle states and commands never cross the bus (each agent talks to
its own autopilot): the file then has the agents' broadcasts, statuses, missions, run control and
membership, and `skyflock replay` scores it from the broadcasts (deploy.replay_bus).

SIGINT or SIGTERM stops the recording cleanly (the file is finalised), as do `duration_s` and,
with `until_done`, the world's `done` run control (after one more second of messages).
"""

from __future__ import annotations

import logging
import signal
import time
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any, Final

import foxglove
import msgspec

from deploy.record_mcap import FORMAT, json_channel, open_writer
from protocol.bus import Bus
from protocol.errors import PeerMessageError
from protocol.keys import Keys
from protocol.messages import RunControl, decode_any
from protocol.scenario import Scenario
from protocol.scenario_file import scenario_to_dict
from protocol.security import SecureProfile

__all__ = ["BUS_TOPICS", "RING_CAPACITY", "BusRecorder", "run_record"]

log = logging.getLogger(__name__)

BUS_TOPICS: Final = {
    "AgentBroadcast": "/bus/broadcast",
    "VehicleState": "/bus/vehicle_state",
    "VelocityCommand": "/bus/command",
    "AgentStatus": "/bus/status",
    "Mission": "/bus/mission",
    "RunControl": "/bus/control",
    "membership": "/bus/membership",
    "stats": "/bus/stats",
}
RING_CAPACITY: Final = 1 << 16  # samples the subscription holds between two drains
_DONE_GRACE_S: Final = 1.0
_LOG_EVERY_S: Final = 5.0


def _schema_of(type_name: str) -> dict[str, Any]:
    from protocol.messages import MESSAGE_TYPES

    schema = msgspec.json.schema(MESSAGE_TYPES[type_name])
    defs = schema.get("$defs", {})
    body = defs.get(type_name, schema)
    props = {
        "recv_s": {"type": "number", "description": "receive time, Unix seconds"},
        "key": {"type": "string"},
        "type": {"type": "string"},
        **body.get("properties", {}),
    }
    return {
        "type": "object",
        "description": body.get("description", ""),
        "properties": props,
        "$defs": defs,  # the message's enums and nested structs (resolved by json_channel)
    }


class BusRecorder:
    """Writes what `bus` carries for swarm `keys` to `path` until `close()`."""

    def __init__(
        self,
        bus: Bus,
        keys: Keys,
        path: Path,
        *,
        scenario: Scenario | None = None,
        wall_clock: Callable[[], float] = time.time,
        info: dict[str, Any] | None = None,
    ) -> None:
        self.keys, self.path, self.clock = keys, path, wall_clock
        # Subscribed before the file exists: a file on disk means nothing from now on is missed.
        self.sub = bus.subscribe(keys.swarm_all(), capacity=RING_CAPACITY)
        self.watch = bus.watch(keys.alive_all())
        self.ctx = foxglove.Context()
        self.writer = open_writer(path, self.ctx)
        self.channels = {
            name: json_channel(self.ctx, topic, f"skyflock.{name}", _schema_of(name))
            for name, topic in BUS_TOPICS.items()
            if name not in ("membership", "stats")
        }
        self.membership = json_channel(self.ctx, BUS_TOPICS["membership"], "skyflock.Membership")
        self.counts: Counter[str] = Counter()
        self.drops: Counter[str] = Counter()
        self.done_at: float | None = None
        # The most samples one drain returned: a full ring (RING_CAPACITY) pushes the oldest
        # out unseen; below it, anything missing was lost before it reached this process.
        self.largest_drain = 0
        self._logged_s = -1e9
        now = self.clock()
        json_channel(self.ctx, "/run/meta", "skyflock.RunMeta").log(
            {
                "format": FORMAT,
                "source": "bus",
                "swarm": keys.swarm,
                "started_s": now,
                **(info or {}),
            },
            log_time=self._ns(now),
        )
        if scenario is not None:
            json_channel(self.ctx, "/run/scenario", "skyflock.Scenario").log(
                scenario_to_dict(scenario), log_time=self._ns(now)
            )
        self._closed = False

    @staticmethod
    def _ns(t_s: float) -> int:
        return max(0, round(t_s * 1e9))

    def poll(self) -> int:
        """Write what has arrived; return how many messages."""
        now = self.clock()
        t = self._ns(now)
        n = 0
        for key, alive in self.watch.drain():
            try:
                agent = self.keys.parse_alive(key)
            except PeerMessageError as exc:
                self._drop(exc.reason, now)
                continue
            self.membership.log(
                {"recv_s": now, "key": key, "agent": agent, "alive": bool(alive)}, log_time=t
            )
            self.counts["membership"] += 1
            n += 1
        batch = self.sub.drain()
        self.largest_drain = max(self.largest_drain, len(batch))
        for key, data in batch:
            try:
                msg = decode_any(data)
            except PeerMessageError as exc:
                self._drop(exc.reason, now)
                continue
            name = type(msg).__name__
            body = msgspec.to_builtins(msg)
            self.channels[name].log({"recv_s": now, "key": key, "type": name, **body}, log_time=t)
            self.counts[name] += 1
            n += 1
            if isinstance(msg, RunControl) and msg.state == "done" and self.done_at is None:
                self.done_at = now
        return n

    def _drop(self, reason: str, now: float) -> None:
        self.drops[reason] += 1
        if now - self._logged_s >= _LOG_EVERY_S:
            self._logged_s = now
            log.warning(
                "record: dropped a payload (%s); %d so far", reason, sum(self.drops.values())
            )

    def close(self) -> None:
        """Write the counts and finalise the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.sub.close()
            self.watch.close()
            now = self.clock()
            json_channel(self.ctx, BUS_TOPICS["stats"], "skyflock.RecordStats").log(
                {
                    "stopped_s": now,
                    "messages": dict(self.counts),
                    "dropped": dict(self.drops),
                    "largest_drain": self.largest_drain,
                    "ring_capacity": RING_CAPACITY,
                },
                log_time=self._ns(now),
            )
        finally:
            self.writer.close()


def run_record(
    *,
    connect: Sequence[str],
    swarm: str,
    out: Path,
    duration_s: float | None,
    until_done: bool = False,
    scenario_ref: str | None = None,
    zenoh_config: Path | None = None,
    poll_s: float = 0.01,
    secure: SecureProfile | None = None,
) -> int:
    """Record swarm `swarm` into `out` until a signal, `duration_s` or (with `until_done`) the
    world's `done`; print what was written. On a secured swarm as the read-only identity
    `secure`, if given."""
    from protocol.scenario_file import load_scenario
    from protocol.zenoh_bus import ZenohBus

    scenario = load_scenario(scenario_ref) if scenario_ref is not None else None
    keys = Keys(swarm)
    stop: list[int] = []

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.append(signum)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    bus = ZenohBus(connect, config_file=zenoh_config, secure=secure)
    try:
        rec = BusRecorder(bus, keys, out, scenario=scenario, info={"connect": list(connect)})
        start = time.monotonic()
        try:
            while not stop:
                rec.poll()
                if duration_s is not None and time.monotonic() - start >= duration_s:
                    break
                if (
                    until_done
                    and rec.done_at is not None
                    and time.time() - rec.done_at > _DONE_GRACE_S
                ):
                    break
                time.sleep(poll_s)
            rec.poll()
        finally:
            rec.close()
    finally:
        bus.close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    total = sum(rec.counts.values())
    detail = ", ".join(f"{k} {v}" for k, v in sorted(rec.counts.items()))
    dropped = sum(rec.drops.values())
    print(
        f"wrote {out}: {total} messages ({detail}); {dropped} dropped; largest drain "
        f"{rec.largest_drain} of {RING_CAPACITY}"
    )
    return 0
