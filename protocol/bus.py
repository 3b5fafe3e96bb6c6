"""The bus seam: publish bytes on a key, drain what arrived on a key expression, liveliness.

`Bus` is what agent and world nodes use; `protocol.zenoh_bus.ZenohBus` is the real one (the only
module that imports zenoh) and `MemoryBus` below runs everything in one process for unit tests.
Subscriptions queue samples until the owner drains them once per tick: no user code runs in a
transport callback (measured: callbacks that do work collapse past about 60 processes). A
subscription given a `wake` event is the one exception: the transport's thread queues the sample
and sets the event, nothing else, so that a node waiting for one message (lockstep's next tick)
sleeps until it comes instead of polling.

Key expressions follow Zenoh's: chunks separated by '/', `*` matches one chunk, `**` any number.
`MemoryBus.open_handles()` lists what a client opened and has not closed yet, so a test can check
that a node closes everything it opened. This module imports the standard library only.

Bus loss is a state, not an exit: `Bus.up()` says whether the client reaches the swarm (a client
session has a router). When a router goes, every liveliness token seen through it vanishes at once
and comes back when the session reconnects; `Departures` holds such a departure until the member
has been gone for a grace period of bus-up time, so that a brief loss re-slots nobody.
`MemoryHub.outage()` plays a router loss in memory.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

T = TypeVar("T")

__all__ = [
    "Bus",
    "Departures",
    "LivelinessWatch",
    "MemoryBus",
    "MemoryHub",
    "Publisher",
    "Subscription",
    "Token",
    "key_matches",
]


class Publisher(Protocol):
    def put(self, payload: bytes) -> None: ...

    def close(self) -> None: ...


class Subscription(Protocol):
    """What a subscription queued; with a `wake` event given to `Bus.subscribe`, the event is
    set whenever a sample arrives, so that its owner can sleep until there is something."""

    def drain(self) -> list[tuple[str, bytes]]:
        """Every (key, payload) received since the last drain, oldest first."""
        ...

    def close(self) -> None: ...


class Token(Protocol):
    def close(self) -> None: ...


class LivelinessWatch(Protocol):
    def drain(self) -> list[tuple[str, bool]]:
        """(token key, alive) changes since the last drain; alive tokens seen at start too."""
        ...

    def close(self) -> None: ...


class Bus(Protocol):
    def publisher(self, key: str) -> Publisher: ...

    def put(self, key: str, payload: bytes) -> None: ...

    def subscribe(
        self, keyexpr: str, capacity: int = 4096, wake: threading.Event | None = None
    ) -> Subscription: ...

    def token(self, key: str) -> Token: ...

    def watch(self, keyexpr: str) -> LivelinessWatch: ...

    def up(self) -> bool:
        """Whether the client reaches the swarm now (a client session: it has a router)."""
        ...

    def close(self) -> None: ...


class Departures:
    """Members whose liveliness vanished, held until they have been gone for `grace_s` seconds
    while the bus was up (time while the bus is down does not count: a lost router takes every
    token with it, and gives them back on reconnection)."""

    def __init__(self, grace_s: float) -> None:
        if not grace_s >= 0.0:
            raise ValueError(f"grace_s: expected >= 0, got {grace_s!r}")
        self.grace_s = float(grace_s)
        self._since: dict[int, float] = {}

    def vanished(self, member: int, now_s: float) -> None:
        self._since.setdefault(member, now_s)

    def returned(self, member: int) -> bool:
        """The member is alive again: whether it was pending (so nothing changed)."""
        return self._since.pop(member, None) is not None

    def pending(self) -> list[int]:
        return sorted(self._since)

    def due(self, now_s: float, up: bool) -> list[int]:
        """The members that have now left for good (sorted); while down, the wait restarts."""
        if not up:
            for m in self._since:
                self._since[m] = now_s
            return []
        out = sorted(m for m, t in self._since.items() if now_s - t >= self.grace_s)
        for m in out:
            del self._since[m]
        return out


def key_matches(keyexpr: str, key: str) -> bool:
    """Whether the concrete `key` is matched by `keyexpr` (`*` one chunk, `**` zero or more)."""
    pattern, chunks = keyexpr.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(pattern):
            return j == len(chunks)
        if pattern[i] == "**":
            return any(match(i + 1, k) for k in range(j, len(chunks) + 1))
        if j == len(chunks):
            return False
        return (pattern[i] == "*" or pattern[i] == chunks[j]) and match(i + 1, j + 1)

    return match(0, 0)


# In-memory implementation ---------------------------------------------------------------------
ROUTES_MAX = 4096  # keys whose matching subscriptions a hub remembers


@dataclass(eq=False)  # identity: two empty queues on one key are still two subscriptions
class _MemQueue(Generic[T]):
    """What one subscription or liveliness watch has received; `registry` is the hub's list."""

    hub: MemoryHub
    keyexpr: str
    registry: list[Any]
    capacity: int = 1 << 30
    queue: deque[T] = field(default_factory=deque)
    owner: MemoryBus | None = None  # the client that opened it
    wake: threading.Event | None = None  # set on every arrival (`Bus.subscribe`)

    def drain(self) -> list[T]:
        with self.hub.lock:
            out = list(self.queue)
            self.queue.clear()
        return out

    def close(self) -> None:
        self.hub.detach(self)
        if self.owner is not None:
            self.owner._opened.pop(id(self), None)


@dataclass(eq=False)
class _MemToken:
    hub: MemoryHub
    key: str
    owner: MemoryBus
    closed: bool = False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.owner._opened.pop(id(self), None)
            self.hub.liveliness(self.key, False)


@dataclass(eq=False)
class _MemPublisher:
    bus: MemoryBus
    key: str

    def put(self, payload: bytes) -> None:
        self.bus.put(self.key, payload)

    def close(self) -> None:
        self.bus._opened.pop(id(self), None)


class MemoryHub:
    """The shared medium of several `MemoryBus` clients (one per simulated process)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subs: list[_MemQueue[tuple[str, bytes]]] = []
        self.watches: list[_MemQueue[tuple[str, bool]]] = []
        self.alive: set[str] = set()
        self.down = False  # a router loss: nothing is delivered, every token looks gone
        self.deliveries = 0
        # key -> the subscriptions it matches, kept up to date as subscriptions come and go
        self.routes: dict[str, list[_MemQueue[Any]]] = {}

    def publish(self, key: str, payload: bytes) -> None:
        with self.lock:
            if self.down:
                return
            route = self.routes.get(key)
            if route is None:
                if len(self.routes) >= ROUTES_MAX:  # keys of moving or departed publishers
                    self.routes.clear()
                route = self.routes[key] = [s for s in self.subs if key_matches(s.keyexpr, key)]
            for sub in route:
                if len(sub.queue) >= sub.capacity:
                    sub.queue.popleft()  # a ring: the oldest sample goes
                sub.queue.append((key, bytes(payload)))
                self.deliveries += 1
                if sub.wake is not None:
                    sub.wake.set()

    def attach(self, sub: _MemQueue[tuple[str, bytes]]) -> None:
        """A new subscription: listed, and added to the routes of the keys it matches."""
        with self.lock:
            self.subs.append(sub)
            for key, route in self.routes.items():
                if key_matches(sub.keyexpr, key):
                    route.append(sub)

    def detach(self, q: _MemQueue[Any]) -> None:
        """A subscription or watch closes (again: nothing happens)."""
        with self.lock:
            if q in q.registry:
                q.registry.remove(q)
                for route in self.routes.values():
                    if q in route:
                        route.remove(q)

    def liveliness(self, key: str, alive: bool) -> None:
        with self.lock:
            (self.alive.add if alive else self.alive.discard)(key)
            if self.down:
                return  # told when the router is back (or not: it was gone already)
            for w in self.watches:
                if key_matches(w.keyexpr, key):
                    w.queue.append((key, alive))

    def outage(self, down: bool) -> None:
        """A router loss (`down`) or its return: every watch sees every token vanish, then the
        live ones come back; nothing published meanwhile is delivered."""
        with self.lock:
            if down == self.down:
                return
            self.down = down
            for w in self.watches:
                live = sorted(k for k in self.alive if key_matches(w.keyexpr, k))
                w.queue.extend((k, not down) for k in live)

    def client(self) -> MemoryBus:
        return MemoryBus(self)


class MemoryBus:
    """A `Bus` over a `MemoryHub`: the same semantics as the Zenoh bus, without a network."""

    def __init__(self, hub: MemoryHub) -> None:
        self.hub = hub
        self._tokens: list[_MemToken] = []
        # id -> (handle, kind, key) of every handle this client opened and has not closed yet
        # (holding the handle keeps its id from being reused while it is listed)
        self._opened: dict[int, tuple[object, str, str]] = {}

    def publisher(self, key: str) -> Publisher:
        pub = _MemPublisher(self, key)
        self._opened[id(pub)] = (pub, "publisher", key)
        return pub

    def put(self, key: str, payload: bytes) -> None:
        self.hub.publish(key, payload)

    def subscribe(
        self, keyexpr: str, capacity: int = 4096, wake: threading.Event | None = None
    ) -> Subscription:
        sub: _MemQueue[tuple[str, bytes]] = _MemQueue(
            self.hub, keyexpr, self.hub.subs, capacity, owner=self, wake=wake
        )
        self.hub.attach(sub)
        self._opened[id(sub)] = (sub, "subscription", keyexpr)
        return sub

    def token(self, key: str) -> Token:
        tok = _MemToken(self.hub, key, self)
        self._tokens.append(tok)
        self._opened[id(tok)] = (tok, "token", key)
        self.hub.liveliness(key, True)
        return tok

    def watch(self, keyexpr: str) -> LivelinessWatch:
        w: _MemQueue[tuple[str, bool]] = _MemQueue(self.hub, keyexpr, self.hub.watches, owner=self)
        with self.hub.lock:
            self.hub.watches.append(w)
            if not self.hub.down:
                w.queue.extend((k, True) for k in sorted(self.hub.alive) if key_matches(keyexpr, k))
        self._opened[id(w)] = (w, "watch", keyexpr)
        return w

    def up(self) -> bool:
        return not self.hub.down

    def open_handles(self) -> list[tuple[str, str]]:
        """(kind, key or key expression) of every publisher, subscription, token and watch this
        client opened and has not closed yet, sorted."""
        return sorted((kind, key) for _, kind, key in self._opened.values())

    def close(self) -> None:
        for tok in self._tokens:
            tok.close()
