"""The Zenoh implementation of the bus seam: the only module that imports zenoh.

Every configuration built here disables multicast and gossip scouting and uses explicit
endpoints (loopback by default), so nothing is sent on the machine's real network interface
unless the user asks for it with `--connect`/`--listen`. Zenoh's exceptions are mapped to
`BusError` here. Samples are queued in a ring channel per subscription and drained by the
owner once per tick; no user code runs on Zenoh's threads.

A lost router is ridden through, not fatal: a client keeps retrying its endpoints every
`RETRY_MAX_MS` at most (Zenoh's `connect/retry`), never exits on a failed connection once it is
up, and `ZenohBus.up()` tells whether it has a router now. On reconnection Zenoh declares the
session's subscriptions and liveliness tokens again, so the owner keeps its handles. A router
can join other routers (`open_router(connect=...)`: a router-to-router mesh), and a client
given several endpoints connects to the first it reaches.

A secured swarm (`protocol.security`): the same configs with TLS on `tls/` endpoints only,
certificates both ways (mTLS, checked against the swarm's authority only) and, on a router, the
access control built from the credentials directory.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Generic, TypeVar

import zenoh

from protocol.bus import LivelinessWatch, Publisher, Subscription, Token
from protocol.errors import ConfigError, SkyflockError
from protocol.security import SecureProfile

__all__ = ["DEFAULT_ENDPOINT", "BusError", "ZenohBus", "open_router", "zenoh_config"]

log = logging.getLogger(__name__)

T = TypeVar("T")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
# Reconnection: first retry after RETRY_INIT_MS, then doubling up to RETRY_MAX_MS (Zenoh's default
# is 1 s to 4 s: measured here, a router restarted after 3 s was found again 4 s later).
RETRY_INIT_MS = 250
RETRY_MAX_MS = 1000


class BusError(SkyflockError):
    """The transport failed (cannot open a session, connect, or declare)."""


def zenoh_config(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: Path | None = None,
    secure: SecureProfile | None = None,
) -> zenoh.Config:
    """A Zenoh config: `mode` client, peer or router; scouting off; explicit endpoints. With
    `secure`, TLS with certificates both ways (mTLS) and, on a router, access control; every
    endpoint must then be a `tls/` one, so that nothing bypasses the certificates."""
    if secure is not None:
        for flag, endpoints in (("--connect", connect), ("--listen", listen)):
            plain = [e for e in endpoints if not e.startswith("tls/")]
            if plain:
                raise ConfigError(flag, "tls/HOST:PORT endpoints with --secure", plain[0])
    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if secure is not None:
            conf.insert_json5("transport/link/tls", json.dumps(secure.tls))
            if secure.acl is not None:
                conf.insert_json5("access_control", json.dumps(secure.acl))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        elif mode != "client" and config_file is None:
            # Zenoh's default would listen on every interface: loopback unless asked otherwise
            # (a config file says where itself).
            here = "tls/127.0.0.1:0" if secure is not None else "tcp/127.0.0.1:0"
            conf.insert_json5("listen/endpoints", json.dumps([here]))
        if config_file is None and (mode == "client" or connect):
            # Keep trying the router instead of failing when it starts a moment later, and
            # come back to it (or another endpoint) soon after it is lost.
            if mode == "client":
                conf.insert_json5("connect/timeout_ms", "10000")
            conf.insert_json5("connect/exit_on_failure", "false")
            retry = {"period_init_ms": RETRY_INIT_MS, "period_max_ms": RETRY_MAX_MS}
            conf.insert_json5("connect/retry", json.dumps({**retry, "period_increase_factor": 2}))
    except Exception as exc:  # zenoh raises its own ZError for any bad value
        raise BusError(f"bad Zenoh configuration: {exc}") from exc
    if secure is not None and config_file is not None:
        endpoints = json.loads(conf.get_json("connect/endpoints"))  # a list, or a map per mode
        for e in endpoints if isinstance(endpoints, list) else []:
            if not str(e).startswith("tls/"):
                raise ConfigError(str(config_file), "connect: tls/ endpoints with --secure", e)
    return conf


def open_router(
    listen: Sequence[str] = (DEFAULT_ENDPOINT,),
    connect: Sequence[str] = (),
    config_file: Path | None = None,
    secure: SecureProfile | None = None,
) -> zenoh.Session:
    """A Zenoh session in router mode listening on `listen` (the embedded router), joined to the
    routers at `connect` (a mesh; they may start later or restart: the router retries); the
    rest of its settings (e.g. the transport's lease) from `config_file`, if given; with
    `secure`, TLS with client certificates and the swarm's access control."""
    conf = zenoh_config(
        "router", connect=connect, listen=listen, config_file=config_file, secure=secure
    )
    try:
        return zenoh.open(conf)
    except Exception as exc:
        raise BusError(f"cannot start a Zenoh router on {list(listen)}: {exc}") from exc


class _Drain(Generic[T]):
    """A subscriber's queued samples, each turned into what the bus seam promises."""

    def __init__(self, sub: zenoh.Subscriber, convert: Callable[[zenoh.Sample], T]) -> None:
        self._sub = sub
        self._convert = convert

    def drain(self) -> list[T]:
        out: list[T] = []
        while True:
            s = self._sub.try_recv()
            if s is None:
                return out
            out.append(self._convert(s))

    def close(self) -> None:
        self._sub.undeclare()


class _WakeDrain:
    """A subscriber whose samples the transport's thread queues (a ring of `capacity`, like
    `RingChannel`), setting `wake` on each: the only work done in Zenoh's callback."""

    def __init__(
        self, session: zenoh.Session, keyexpr: str, capacity: int, wake: threading.Event
    ) -> None:
        self._queue: deque[zenoh.Sample] = deque(maxlen=capacity)
        self._wake = wake
        self._sub = session.declare_subscriber(keyexpr, self)

    def __call__(self, sample: zenoh.Sample) -> None:
        self._queue.append(sample)
        self._wake.set()

    def drain(self) -> list[tuple[str, bytes]]:
        out: list[tuple[str, bytes]] = []
        queue = self._queue
        while queue:
            out.append(_data(queue.popleft()))
        return out

    def close(self) -> None:
        self._sub.undeclare()


def _data(s: zenoh.Sample) -> tuple[str, bytes]:
    return str(s.key_expr), s.payload.to_bytes()


def _alive(s: zenoh.Sample) -> tuple[str, bool]:
    return str(s.key_expr), s.kind == zenoh.SampleKind.PUT


class _Pub:
    def __init__(self, pub: zenoh.Publisher) -> None:
        self._pub = pub

    def put(self, payload: bytes) -> None:
        self._pub.put(payload)

    def close(self) -> None:
        self._pub.undeclare()


class _Tok:
    def __init__(self, tok: zenoh.LivelinessToken) -> None:
        self._tok = tok

    def close(self) -> None:
        self._tok.undeclare()


class ZenohBus:
    """A `Bus` on one Zenoh session (client of a router by default)."""

    def __init__(
        self,
        connect: Sequence[str] = (DEFAULT_ENDPOINT,),
        mode: str = "client",
        config_file: Path | None = None,
        secure: SecureProfile | None = None,
    ) -> None:
        self.mode = mode
        conf = zenoh_config(mode, connect=connect, config_file=config_file, secure=secure)
        try:
            self.session = zenoh.open(conf)
        except BusError:
            raise
        except Exception as exc:
            raise BusError(f"cannot open a Zenoh session to {list(connect)}: {exc}") from exc

    def publisher(self, key: str) -> Publisher:
        try:
            return _Pub(self.session.declare_publisher(key))
        except Exception as exc:
            raise BusError(f"cannot declare a publisher on {key!r}: {exc}") from exc

    def put(self, key: str, payload: bytes) -> None:
        try:
            self.session.put(key, payload)
        except Exception as exc:
            raise BusError(f"cannot put on {key!r}: {exc}") from exc

    def subscribe(
        self, keyexpr: str, capacity: int = 4096, wake: threading.Event | None = None
    ) -> Subscription:
        try:
            if wake is not None:
                return _WakeDrain(self.session, keyexpr, capacity, wake)
            handler: zenoh.handlers.RingChannel[zenoh.Sample] = zenoh.handlers.RingChannel(capacity)
            return _Drain(self.session.declare_subscriber(keyexpr, handler), _data)
        except Exception as exc:
            raise BusError(f"cannot subscribe to {keyexpr!r}: {exc}") from exc

    def token(self, key: str) -> Token:
        try:
            return _Tok(self.session.liveliness().declare_token(key))
        except Exception as exc:
            raise BusError(f"cannot declare the liveliness token {key!r}: {exc}") from exc

    def watch(self, keyexpr: str) -> LivelinessWatch:
        try:
            handler: zenoh.handlers.FifoChannel[zenoh.Sample] = zenoh.handlers.FifoChannel(4096)
            live = self.session.liveliness()
            return _Drain(live.declare_subscriber(keyexpr, history=True, handler=handler), _alive)
        except Exception as exc:
            raise BusError(f"cannot watch liveliness on {keyexpr!r}: {exc}") from exc

    def up(self) -> bool:
        """Whether the session has a router (a peer-mode session: a router or a peer)."""
        try:
            info = self.session.info
            if any(True for _ in info.routers_zid()):
                return True
            return self.mode != "client" and any(True for _ in info.peers_zid())
        except Exception as exc:  # a closed session
            log.debug("asking the Zenoh session for its routers: %s", exc)
            return False

    def close(self) -> None:
        try:
            self.session.close()
        except Exception as exc:  # closing twice or after the router went away
            log.debug("closing the Zenoh session: %s", exc)
