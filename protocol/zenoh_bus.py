"""The Zenoh implementation of the bus seam: the only module that imports zenoh.

Every configuration built here disables multicast and gossip scouting and uses explicit
endpoints (loopback by default), so nothing is sent on the machine's real network interface
unless the user asks for it with `--connect`/`--listen`. Zenoh's exceptions are mapped to
`BusError` here. Samples are queued in a ring channel per subscription and drained by the
owner once per tick; no user code runs on Zenoh's threads.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Generic, TypeVar

import zenoh

from protocol.bus import LivelinessWatch, Publisher, Subscription, Token
from protocol.errors import SkyflockError

__all__ = ["DEFAULT_ENDPOINT", "BusError", "ZenohBus", "open_router", "zenoh_config"]

log = logging.getLogger(__name__)

T = TypeVar("T")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class BusError(SkyflockError):
    """The transport failed (cannot open a session, connect, or declare)."""


def zenoh_config(
    mode: str,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: Path | None = None,
) -> zenoh.Config:
    """A Zenoh config: `mode` client, peer or router; scouting off; explicit endpoints."""
    try:
        conf = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
        conf.insert_json5("mode", json.dumps(mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        if connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        elif mode != "client":
            # Zenoh's default would listen on every interface: loopback unless asked otherwise.
            conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        if mode == "client" and config_file is None:
            # Keep trying the router instead of failing when it starts a moment later.
            conf.insert_json5("connect/timeout_ms", "10000")
    except Exception as exc:  # zenoh raises its own ZError for any bad value
        raise BusError(f"bad Zenoh configuration: {exc}") from exc
    return conf


def open_router(listen: Sequence[str] = (DEFAULT_ENDPOINT,)) -> zenoh.Session:
    """A Zenoh session in router mode listening on `listen` (the embedded router)."""
    try:
        return zenoh.open(zenoh_config("router", listen=listen))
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
    ) -> None:
        try:
            self.session = zenoh.open(zenoh_config(mode, connect=connect, config_file=config_file))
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

    def subscribe(self, keyexpr: str, capacity: int = 4096) -> Subscription:
        try:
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

    def close(self) -> None:
        try:
            self.session.close()
        except Exception as exc:  # closing twice or after the router went away
            log.debug("closing the Zenoh session: %s", exc)
