"""MAVLink on the wire: the one module that imports pymavlink.

Both sides of a MAVLink link use it: the agent's MAVLink vehicle (a companion computer talking to
its autopilot) and the world's simulated autopilots. It holds the link (`Link`: open a pymavlink
connection from a URL, drain it without blocking, keep the latest message per (system,
component, type)),
the dialect's constants (`M`, pymavlink's ardupilotmega dialect, which includes the common set),
and the two autopilot flavours' mode numbers, which are part of the contract between a companion
and its autopilot.

MAVLink 2 framing is used throughout (PX4 and ArduPilot speak it; OBSTACLE_DISTANCE_3D needs
it). Frames and units stay MAVLink's here (NED, centimetres, 1e-7 degrees); converting to the
world frame is `protocol.frames`' job. `sign` turns MAVLink 2 message signing on for a link
(`protocol.mavlink_signing`).
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from collections import deque  # noqa: E402
from collections.abc import Iterable, Iterator  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Any, Final, Protocol  # noqa: E402

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402, N812

from protocol.clock import Clock  # noqa: E402
from protocol.errors import ConfigError, SkyflockError  # noqa: E402
from protocol.mavlink_signing import LinkSigning, MavlinkKey  # noqa: E402

__all__ = [
    "ARDUPILOT",
    "AUTOPILOT_TYPES",
    "COPTER_MODES",
    "FLAVOURS",
    "Link",
    "MavlinkLink",
    "MemoryLink",
    "M",
    "MavlinkError",
    "PX4",
    "PX4_AUTO_LAND",
    "PX4_AUTO_LOITER",
    "PX4_AUTO_RTL",
    "PX4_AUTO_TAKEOFF",
    "PX4_OFFBOARD",
    "PX4_MODES",
    "PX4_POSCTL",
    "VELOCITY_TYPE_MASK",
    "command_name",
    "custom_mode_of",
    "flavour_of",
    "memory_pair",
    "mode_name",
    "parse_url",
    "px4_main_sub",
    "px4_mode",
    "result_name",
    "set_mode_params",
    "sign",
]

ARDUPILOT: Final = "ardupilot"
PX4: Final = "px4"
FLAVOURS: Final = (ARDUPILOT, PX4)
AUTOPILOT_TYPES: Final = {ARDUPILOT: M.MAV_AUTOPILOT_ARDUPILOTMEGA, PX4: M.MAV_AUTOPILOT_PX4}

# ArduCopter's custom modes (the `custom_mode` of its heartbeat), by name: pymavlink's table.
COPTER_MODES: Final = {name: number for number, name in mavutil.mode_mapping_acm.items()}


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4's custom mode word: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main << 16) | (sub << 24)


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    """The (main, sub) modes of PX4's custom mode word: `px4_mode`'s inverse."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


# PX4's modes skyflock uses, by PX4's own names, from pymavlink's table (`mavutil.px4_map`:
# name -> (base mode, main mode, sub mode)).
_PX4_FROM_PYMAVLINK: Final = {
    "POSCTL": "POSCTL",
    "OFFBOARD": "OFFBOARD",
    "AUTO.TAKEOFF": "TAKEOFF",
    "AUTO.LOITER": "LOITER",
    "AUTO.LAND": "LAND",
    "AUTO.RTL": "RTL",
}
PX4_MODES: Final = {
    ours: px4_mode(*mavutil.px4_map[theirs][1:]) for ours, theirs in _PX4_FROM_PYMAVLINK.items()
}
PX4_POSCTL: Final = PX4_MODES["POSCTL"]
PX4_OFFBOARD: Final = PX4_MODES["OFFBOARD"]
PX4_AUTO_TAKEOFF: Final = PX4_MODES["AUTO.TAKEOFF"]
PX4_AUTO_LOITER: Final = PX4_MODES["AUTO.LOITER"]
PX4_AUTO_LAND: Final = PX4_MODES["AUTO.LAND"]
PX4_AUTO_RTL: Final = PX4_MODES["AUTO.RTL"]
_PX4_NAMES: Final = {value: name for name, value in PX4_MODES.items()}

# SET_POSITION_TARGET_LOCAL_NED: use vx, vy, vz only (ignore position, acceleration, yaw, yaw
# rate): 3527, the value ArduPilot's and PX4's documentation give for velocity control.
VELOCITY_TYPE_MASK: Final = (
    M.POSITION_TARGET_TYPEMASK_X_IGNORE
    | M.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | M.POSITION_TARGET_TYPEMASK_Z_IGNORE
    | M.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | M.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)


_REFUSED_BY_SIGNING: Final = "Invalid signature"  # pymavlink's BAD_DATA reason


class MavlinkError(SkyflockError):
    """A MAVLink link cannot be opened or used."""


def flavour_of(autopilot: int) -> str | None:
    """The flavour of a heartbeat's `autopilot` field, or None for one skyflock cannot fly."""
    for name, value in AUTOPILOT_TYPES.items():
        if value == autopilot:
            return name
    return None


def mode_name(flavour: str, custom_mode: int) -> str:
    if flavour == ARDUPILOT:
        for name, value in COPTER_MODES.items():
            if value == custom_mode:
                return name
    elif custom_mode in _PX4_NAMES:
        return _PX4_NAMES[custom_mode]
    return f"custom mode {custom_mode}"


def set_mode_params(flavour: str, custom_mode: int) -> tuple[float, ...]:
    """MAV_CMD_DO_SET_MODE's parameters for `custom_mode`: the custom-mode flag, then ArduPilot's
    mode number, or PX4's main and sub modes."""
    flag = float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if flavour == ARDUPILOT:
        return (flag, float(custom_mode))
    main, sub = px4_main_sub(custom_mode)
    return (flag, float(main), float(sub))


def custom_mode_of(flavour: str, param2: float, param3: float) -> int:
    """The custom mode MAV_CMD_DO_SET_MODE's parameters 2 and 3 name: `set_mode_params`' inverse."""
    if flavour == ARDUPILOT:
        return int(param2)
    return px4_mode(int(param2), int(param3))


def command_name(command: int) -> str:
    entry = M.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD {command}"


def result_name(result: int) -> str:
    entry = M.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT {result}"


@dataclass(frozen=True)
class LinkUrl:
    """A parsed link URL: pymavlink's device string and the serial baud rate (if serial)."""

    device: str
    baud: int


_SCHEMES: Final = ("udpin:", "udpout:", "tcp:", "tcpin:")


def parse_url(url: str, field: str = "--vehicle") -> LinkUrl:
    """`udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcp:HOST:PORT`, `tcpin:HOST:PORT` or a serial
    device `/dev/ttyX[,BAUD]` (as pymavlink takes them); anything else is a ConfigError."""
    expected = (
        "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or /dev/DEVICE[,BAUD]"
    )
    if url.startswith(_SCHEMES):
        rest = url.split(":", 1)[1]
        host, _, port = rest.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(field, expected, url)
        return LinkUrl(url, 0)
    if url.startswith("/dev/"):
        device, _, baud = url.partition(",")
        if baud and not baud.isdigit():
            raise ConfigError(field, expected, url)
        return LinkUrl(device, int(baud) if baud else 57600)
    raise ConfigError(field, expected, url)


class MavlinkLink(Protocol):
    """What both sides need of a link: `mav` (pymavlink's MAVLink object: `send(msg)` and the
    `*_send` methods), `drain`, `latest` (see `Link`), `bad_data`, `signing` (None, or the
    link's `LinkSigning`: see `sign`), `mavs` and `close`."""

    url: str
    mav: Any
    latest: dict[tuple[int, int, str], Any]
    bad_data: int
    signing: LinkSigning | None

    def drain(self, limit: int = 10_000) -> Iterator[Any]: ...

    def mavs(self) -> list[Any]: ...

    def close(self) -> None: ...


def _parse_datagram(mav: Any, data: bytes) -> tuple[list[Any], int]:
    """The messages of one datagram, parsed on their own, and how many bad frames it held."""
    bad = 0
    mav.buf, mav.buf_index = bytearray(), 0
    try:
        msgs = mav.parse_buffer(data) or []
    except (ValueError, TypeError):
        msgs = []
        bad += 1
    if mav.buf_len() > 0:  # a truncated frame at the end of the datagram
        bad += 1
        mav.buf, mav.buf_index = bytearray(), 0
    return msgs, bad


def sign(
    link: MavlinkLink,
    key: MavlinkKey,
    clock: Clock,
    *,
    link_id: int = 0,
    accept_unsigned: Iterable[int] = (),
) -> LinkSigning:
    """Turn MAVLink 2 signing on for `link`: what it sends is signed, what it receives must be
    signed with `key` (but the message ids `accept_unsigned`); refusals are counted in
    `link.signing.refused` (`protocol.mavlink_signing`)."""
    link.signing = LinkSigning.attach(
        link.mavs(), key, clock, link_id=link_id, accept_unsigned=accept_unsigned
    )
    return link.signing


class _Latest:
    """Drops BAD_DATA (counted; frames refused by signing are counted there instead) and keeps
    the newest message per (system, component, type)."""

    def __init__(self) -> None:
        self.latest: dict[tuple[int, int, str], Any] = {}
        self.bad_data = 0
        self.signing: LinkSigning | None = None

    def _keep(self, msgs: Iterator[Any]) -> Iterator[Any]:
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                if msg.reason != _REFUSED_BY_SIGNING or self.signing is None:
                    self.bad_data += 1
                continue
            self.latest[(msg.get_srcSystem(), msg.get_srcComponent(), kind)] = msg
            yield msg


class Link(_Latest):
    """One MAVLink connection. `send` is `link.mav` (pymavlink's `*_send` methods); `drain`
    returns what arrived without blocking; `latest` keeps the newest message per (system,
    component, type), because a queue of old telemetry is worse than none (docs/architecture.md)."""

    def __init__(self, url: str, *, system: int, component: int, field: str = "--vehicle") -> None:
        super().__init__()
        parsed = parse_url(url, field)
        if not 1 <= system <= 255:
            raise ConfigError("system id", "an int in 1..255", system)
        self.url = url
        try:
            self.conn: Any = mavutil.mavlink_connection(
                parsed.device,
                baud=parsed.baud or 115200,
                source_system=system,
                source_component=component,
                dialect="ardupilotmega",
                autoreconnect=url.startswith("tcp:"),
            )
        except (OSError, ImportError) as exc:  # ImportError: pyserial missing, serial links
            raise MavlinkError(f"{field}: cannot open MAVLink link {url}: {exc}") from exc
        self.mav: Any = self.conn.mav
        self._udp = url.startswith(("udpin:", "udpout:"))

    def drain(self, limit: int = 10_000) -> Iterator[Any]:
        """Every message that has arrived, oldest first, without blocking. Bytes that are not
        MAVLink (a bad CRC, a truncated frame) are counted in `bad_data` and dropped. Over UDP
        each datagram is parsed on its own: a truncated frame in one never swallows the next."""
        yield from self._keep(self._datagrams(limit) if self._udp else self._stream(limit))

    def _stream(self, limit: int) -> Iterator[Any]:
        for _ in range(limit):
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError):  # a closed socket, a garbled frame
                self.bad_data += 1
                return
            if msg is None:
                return
            yield msg

    def _datagrams(self, limit: int) -> Iterator[Any]:
        mav = self.mav
        for _ in range(limit):
            try:
                data = self.conn.recv()
            except OSError:
                return
            if not data:
                return
            msgs, bad = _parse_datagram(mav, data)
            self.bad_data += bad
            for msg in msgs:
                if msg.get_type() != "BAD_DATA":
                    self.conn.post_message(msg)
                yield msg

    def mavs(self) -> list[Any]:
        return [self.mav]

    def close(self) -> None:
        self.conn.close()


class _Queue:
    """The write end of a memory link: one datagram per write, dropped while `lost` is set."""

    def __init__(self, datagrams: deque[bytes]) -> None:
        self.datagrams = datagrams
        self.lost = False

    def write(self, data: bytes) -> None:
        if not self.lost:
            self.datagrams.append(bytes(data))


class MemoryLink(_Latest):
    """`Link`'s twin without a socket (for tests): what one end of a `memory_pair` sends, the
    other drains, one datagram per message, in order, at once. `lost = True` drops what this end
    sends, as a radio link out of range does."""

    def __init__(self, system: int, component: int, inbox: deque[bytes], outbox: deque[bytes]):
        super().__init__()
        self.url = f"memory:{system}"
        self._out = _Queue(outbox)
        self._inbox = inbox
        self.mav: Any = M.MAVLink(self._out, srcSystem=system, srcComponent=component)
        self._parser: Any = M.MAVLink(None)
        self._parser.robust_parsing = True  # as pymavlink's connections: BAD_DATA, not raise

    @property
    def lost(self) -> bool:
        return self._out.lost

    @lost.setter
    def lost(self, value: bool) -> None:
        self._out.lost = value

    def drain(self, limit: int = 10_000) -> Iterator[Any]:
        def datagrams() -> Iterator[Any]:
            for _ in range(limit):
                if not self._inbox:
                    return
                msgs, bad = _parse_datagram(self._parser, self._inbox.popleft())
                self.bad_data += bad
                yield from msgs

        yield from self._keep(datagrams())

    def mavs(self) -> list[Any]:
        return [self.mav, self._parser]

    def close(self) -> None:
        self._inbox.clear()


def memory_pair(a: tuple[int, int], b: tuple[int, int]) -> tuple[MemoryLink, MemoryLink]:
    """Two connected memory links, with (system, component) ids `a` and `b`."""
    a_to_b: deque[bytes] = deque()
    b_to_a: deque[bytes] = deque()
    return MemoryLink(*a, inbox=b_to_a, outbox=a_to_b), MemoryLink(*b, inbox=a_to_b, outbox=b_to_a)
