"""A small field of hosts built from Linux network namespaces, for the fault drills.

Every host of the field is a namespace (`ip netns`) with one interface `eth0` on the field's radio:
a veth pair whose other end is a port of the bridge `br0` in the "radio" namespace. Addresses are
10.77.0.0/24 and exist only inside the namespaces made here; the host's own interfaces and routes
are never touched. The radio can fail the way a field does:

- `cut(host)` / `restore(host)`: that host's link down, then up (`ip link set ... down`);
- `partition(hosts)` / `heal()`: the ports of `hosts` move to a second bridge `br1`, so the field
  falls in two halves that hear only themselves; healing moves them back.

The namespaces' names start with a prefix unique to the field, and `close()` deletes every one
of them (and so every veth and bridge inside): call it on failure too (`Field` is a context
manager). `netns_unavailable()` says why the drills cannot run here (not root, no `ip netns`).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from contextlib import suppress
from dataclasses import dataclass, field

from protocol.errors import SkyflockError

__all__ = ["SUBNET", "Field", "FieldError", "netns_unavailable"]

SUBNET = "10.77.0"  # /24: the radio's addresses, inside the field's namespaces only


class FieldError(SkyflockError):
    """A network namespace, veth or bridge could not be made or changed."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and p.returncode != 0:
        raise FieldError(f"ip {' '.join(args)}: {p.stderr.strip() or p.returncode}")
    return p


def netns_unavailable() -> str | None:
    """Why a field of namespaces cannot be built here, or None if it can."""
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        return "the network-namespace drills need root (ip netns add)"
    if shutil.which("ip") is None:
        return "the network-namespace drills need iproute2's `ip`"
    probe = f"sfprobe{os.getpid()}"
    try:
        made = _ip("netns", "add", probe, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"ip netns is not usable here: {exc}"
    if made.returncode != 0:
        return f"ip netns is not usable here: {made.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


@dataclass
class Field:
    """Hosts `names` on one radio (see the module docstring), and `wires` beside it.
    `address(name)` is a host's radio address; `argv(name, cmd)` runs `cmd` inside that host."""

    names: list[str]
    prefix: str = field(default_factory=lambda: f"sf{os.getpid() % 100000}x{os.urandom(1).hex()}")
    # Point-to-point links outside the radio: (host a, host b, a's address, b's address), /24 each;
    # a host named only here gets a namespace of its own, off the radio.
    wires: list[tuple[str, str, str, str]] = field(default_factory=list)
    made: list[str] = field(default_factory=list)  # namespaces made so far (what close deletes)
    apart: list[str] = field(default_factory=list)  # the hosts on br1 while partitioned

    def ns(self, name: str) -> str:
        return f"{self.prefix}-{name}"

    @property
    def radio(self) -> str:
        return f"{self.prefix}-radio"

    def port(self, name: str) -> str:
        """The radio-side end of host `name`'s veth (at most 15 characters, as Linux requires)."""
        return f"p{self.names.index(name)}"

    def address(self, name: str) -> str:
        return f"{SUBNET}.{10 + self.names.index(name)}"

    def argv(self, name: str, cmd: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(name), *cmd]

    def open(self) -> Field:
        if len(set(self.names)) != len(self.names) or not 0 < len(self.names) <= 200:
            raise FieldError(f"hosts: expected 1..200 distinct names, got {self.names}")
        try:
            self._build()
        except BaseException:
            self.close()
            raise
        return self

    def _netns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self.made.append(ns)
        _ip("-n", ns, "link", "set", "lo", "up")

    def _build(self) -> None:
        radio = self.radio
        self._netns(radio)
        for br in ("br0", "br1"):
            _ip("-n", radio, "link", "add", br, "type", "bridge")
            _ip("-n", radio, "link", "set", br, "up")
        for name in self.names:
            ns, port = self.ns(name), self.port(name)
            self._netns(ns)
            # Made inside the radio namespace, so that no name is ever seen on the host.
            _ip("-n", radio, "link", "add", port, "type", "veth", "peer", "name", "eth0")
            _ip("-n", radio, "link", "set", "eth0", "netns", ns)
            _ip("-n", radio, "link", "set", port, "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.address(name)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
        for k, (a, b, addr_a, addr_b) in enumerate(self.wires):
            for host in (a, b):
                if self.ns(host) not in self.made:
                    self._netns(self.ns(host))
            _ip("-n", radio, "link", "add", f"w{k}a", "type", "veth", "peer", "name", f"w{k}b")
            for end, host, addr in (("a", a, addr_a), ("b", b, addr_b)):
                _ip("-n", radio, "link", "set", f"w{k}{end}", "netns", self.ns(host))
                _ip("-n", self.ns(host), "addr", "add", f"{addr}/24", "dev", f"w{k}{end}")
                _ip("-n", self.ns(host), "link", "set", f"w{k}{end}", "up")

    def cut(self, name: str) -> None:
        """Host `name`'s radio link down (its interface in its own namespace)."""
        _ip("-n", self.ns(name), "link", "set", "eth0", "down")

    def restore(self, name: str) -> None:
        _ip("-n", self.ns(name), "link", "set", "eth0", "up")

    def partition(self, names: list[str]) -> None:
        """The hosts `names` on their own bridge: two halves that do not hear each other."""
        for name in names:
            _ip("-n", self.radio, "link", "set", self.port(name), "master", "br1")
            self.apart.append(name)

    def heal(self) -> None:
        for name in list(self.apart):
            _ip("-n", self.radio, "link", "set", self.port(name), "master", "br0")
            self.apart.remove(name)

    def reachable(self, src: str, dst: str) -> bool:
        """Whether a TCP connection from `src` to a closed port of `dst` is refused (the host
        answered) within 1 s, rather than lost."""
        probe = (
            "import errno, socket; s = socket.socket(); s.settimeout(1.0); "
            f"print(s.connect_ex(({self.address(dst)!r}, 9)) == errno.ECONNREFUSED)"
        )
        out = subprocess.run(
            self.argv(src, [sys.executable, "-c", probe]),
            capture_output=True,
            text=True,
            timeout=20,
        )
        return out.stdout.strip() == "True"

    def close(self) -> None:
        """Delete every namespace made (their veths and bridges go with them)."""
        while self.made:
            ns = self.made.pop()
            with suppress(OSError, subprocess.TimeoutExpired):
                _ip("netns", "del", ns, check=False)

    def __enter__(self) -> Field:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()
