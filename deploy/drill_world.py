"""The mesh drill's world: the simulated vehicles on one client session per companion's router.

Vehicle i's state goes out on session i only (the wire to companion i, whose router hands it to
its agent), each session listens for its own vehicle's commands, and the world's run control
goes out on every session. Liveliness is the union of what the sessions see: an agent is alive
while any session sees its token. Clients do not route, so these sessions join no part of the
radio to another: a partition of the radio stays a partition.

Run as `python -m deploy.drill_world SCENARIO --swarm S --clock realtime --out DIR CONF...`,
one Zenoh client config per companion, in companion order (`deploy.drill` writes them).
"""

from __future__ import annotations

import argparse
import logging
import re
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from protocol.bus import Bus, LivelinessWatch, Publisher, Subscription, Token
from protocol.keys import Keys
from protocol.zenoh_bus import ZenohBus

__all__ = ["SplitBus", "main"]


class _Many:
    """Publishers, subscriptions or tokens on several sessions, as one."""

    def __init__(self, parts: Sequence[Any]) -> None:  # of one kind: Publisher, ...
        self.parts = list(parts)

    def put(self, payload: bytes) -> None:
        for p in self.parts:
            p.put(payload)

    def drain(self) -> list[tuple[str, bytes]]:
        return [m for p in self.parts for m in p.drain()]

    def close(self) -> None:
        for p in self.parts:
            p.close()


class _Union:
    """Liveliness seen on any of several sessions: a key is alive while one session sees it."""

    def __init__(self, watches: Sequence[LivelinessWatch]) -> None:
        self.watches = list(watches)
        self.seen: dict[str, set[int]] = {}

    def drain(self) -> list[tuple[str, bool]]:
        out = []
        for k, w in enumerate(self.watches):
            for key, alive in w.drain():
                where = self.seen.setdefault(key, set())
                before = bool(where)
                (where.add if alive else where.discard)(k)
                if bool(where) != before:
                    out.append((key, bool(where)))
        return out

    def close(self) -> None:
        for w in self.watches:
            w.close()


class SplitBus:
    """A `Bus` over `buses`, bus i carrying vehicle i's keys (see the module docstring)."""

    def __init__(self, buses: Sequence[Bus], keys: Keys) -> None:
        self.buses = list(buses)
        self.keys = keys
        prefix = re.escape(keys.prefix)
        self._vehicle = re.compile(rf"{prefix}/vehicle/(\d+)/(state|cmd)")

    def _owner(self, key: str) -> Bus | None:
        m = self._vehicle.fullmatch(key)
        if m is None or int(m.group(1)) >= len(self.buses):
            return None
        return self.buses[int(m.group(1))]

    def publisher(self, key: str) -> Publisher:
        own = self._owner(key)
        return _Many([own.publisher(key)] if own else [b.publisher(key) for b in self.buses])

    def put(self, key: str, payload: bytes) -> None:
        own = self._owner(key)
        for b in [own] if own else self.buses:
            b.put(key, payload)

    def subscribe(
        self, keyexpr: str, capacity: int = 4096, wake: threading.Event | None = None
    ) -> Subscription:
        if keyexpr == self.keys.vehicle_cmd_all():
            parts = [
                b.subscribe(self.keys.vehicle_cmd(i), capacity, wake)
                for i, b in enumerate(self.buses)
            ]
            return _Many(parts)
        return _Many([b.subscribe(keyexpr, capacity, wake) for b in self.buses])

    def token(self, key: str) -> Token:
        return _Many([b.token(key) for b in self.buses])

    def watch(self, keyexpr: str) -> LivelinessWatch:
        return _Union([b.watch(keyexpr) for b in self.buses])

    def up(self) -> bool:
        return any(b.up() for b in self.buses)

    def close(self) -> None:
        for b in self.buses:
            b.close()


def main(argv: Sequence[str] | None = None) -> int:
    from deploy.nodes import run_world

    p = argparse.ArgumentParser(prog="python -m deploy.drill_world", description=__doc__)
    p.add_argument("scenario")
    p.add_argument("--swarm", required=True)
    p.add_argument("--clock", default="realtime")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("configs", nargs="+", type=Path, help="one Zenoh client config per vehicle")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    keys = Keys(args.swarm)
    bus = SplitBus([ZenohBus((), config_file=c) for c in args.configs], keys)
    return run_world(
        args.scenario,
        connect=(),
        swarm=args.swarm,
        clock=args.clock,
        out=args.out,
        quiet=True,
        bus=bus,
    )


if __name__ == "__main__":
    raise SystemExit(main())
