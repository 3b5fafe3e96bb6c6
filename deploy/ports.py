"""Loopback ports for the processes a launcher starts: test-bound, and outside the ephemeral range.

A port is only known to be free when something binds it, and a port found free is taken only
when the process it is meant for binds it, later. The kernel hands out ports of its ephemeral
range (`ip_local_port_range`) to every socket bound to port 0 and to every outgoing connection,
so a port chosen there can be taken in between by any process of the run: a world's outgoing
MAVLink socket once took the port an agent was about to listen on. The ports chosen here are
below that range (or above it when there is no room below), and every port of a block is
test-bound before the block is returned.
"""

from __future__ import annotations

import random
import socket
from pathlib import Path

from protocol.errors import SkyflockError

__all__ = ["PortError", "ephemeral_ports", "free_port", "free_ports", "free_udp_ports"]

LINUX_EPHEMERAL = (32768, 60999)
LOWEST = 10000  # below this: well-known services and Zenoh's 7447


class PortError(SkyflockError):
    """No block of free ports was found."""


def ephemeral_ports() -> tuple[int, int]:
    """The kernel's range for the ports it assigns by itself (inclusive)."""
    try:
        text = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text()
        lo, hi = (int(v) for v in text.split())
    except (OSError, ValueError):
        lo, hi = LINUX_EPHEMERAL
    return lo, hi


def default_span(count: int) -> tuple[int, int]:
    """Where `count` consecutive ports are looked for: below the ephemeral range, else above it."""
    lo, hi = ephemeral_ports()
    if lo - LOWEST >= count:
        return LOWEST, lo - 1
    if 65535 - hi >= count:
        return hi + 1, 65535
    return 1024, 65535


def bindable(kind: socket.SocketKind, port: int) -> bool:
    """Whether a `kind` (SOCK_DGRAM or SOCK_STREAM) socket binds 127.0.0.1:`port` right now."""
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def free_ports(
    count: int,
    kind: socket.SocketKind = socket.SOCK_DGRAM,
    *,
    span: tuple[int, int] | None = None,
    rng: random.Random | None = None,
) -> int:
    """A base port B such that ports B .. B + count - 1 of `kind` bind on 127.0.0.1 now, each
    tried in turn. Bases are scanned from a random start in `span` (inclusive; default:
    `default_span`), skipping past any port that does not bind, so concurrent launchers rarely
    pick the same block."""
    lo, hi = span if span is not None else default_span(count)
    n_bases = hi - lo - count + 2
    if count < 1 or n_bases < 1:
        raise PortError(f"no room for {count} ports in {lo}..{hi}")
    offset = (rng or random.Random()).randrange(n_bases)
    scanned = 0
    while scanned < n_bases:
        base = lo + (offset + scanned) % n_bases
        taken = next((p for p in range(base, base + count) if not bindable(kind, p)), None)
        if taken is None:
            return base
        scanned += taken - base + 1
    raise PortError(f"no {count} consecutive free ports on 127.0.0.1 in {lo}..{hi}")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that binds right now."""
    return free_ports(1, socket.SOCK_STREAM)


def free_udp_ports(count: int) -> int:
    """A base port B such that UDP ports B .. B + count - 1 on 127.0.0.1 bind right now."""
    return free_ports(count, socket.SOCK_DGRAM)
