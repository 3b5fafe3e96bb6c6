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
world frame is `protocol.frames`' job.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from collections.abc import Iterator  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from typing import Any, Final  # noqa: E402

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402, N812

from protocol.errors import ConfigError, SkyflockError  # noqa: E402

__all__ = [
    "ARDUPILOT",
    "AUTOPILOT_TYPES",
    "COPTER_MODES",
    "FLAVOURS",
    "Link",
    "M",
    "MavlinkError",
    "PX4",
    "PX4_AUTO_LAND",
    "PX4_AUTO_LOITER",
    "PX4_AUTO_TAKEOFF",
    "PX4_OFFBOARD",
    "PX4_POSCTL",
    "VELOCITY_TYPE_MASK",
    "command_name",
    "flavour_of",
    "mode_name",
    "parse_url",
    "px4_mode",
    "result_name",
]

ARDUPILOT: Final = "ardupilot"
PX4: Final = "px4"
FLAVOURS: Final = (ARDUPILOT, PX4)
AUTOPILOT_TYPES: Final = {ARDUPILOT: M.MAV_AUTOPILOT_ARDUPILOTMEGA, PX4: M.MAV_AUTOPILOT_PX4}

# ArduCopter's custom modes (the `custom_mode` of its heartbeat).
COPTER_MODES: Final = {
    "STABILIZE": 0,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "LAND": 9,
    "BRAKE": 17,
}


def px4_mode(main: int, sub: int = 0) -> int:
    """PX4's custom mode word: main mode in bits 16-23, sub mode in bits 24-31."""
    return (main << 16) | (sub << 24)


PX4_POSCTL: Final = px4_mode(3)
PX4_OFFBOARD: Final = px4_mode(6)
PX4_AUTO_TAKEOFF: Final = px4_mode(4, 2)
PX4_AUTO_LOITER: Final = px4_mode(4, 3)
PX4_AUTO_LAND: Final = px4_mode(4, 6)
_PX4_NAMES: Final = {
    PX4_POSCTL: "POSCTL",
    PX4_OFFBOARD: "OFFBOARD",
    PX4_AUTO_TAKEOFF: "AUTO.TAKEOFF",
    PX4_AUTO_LOITER: "AUTO.LOITER",
    PX4_AUTO_LAND: "AUTO.LAND",
}

# SET_POSITION_TARGET_LOCAL_NED: use vx, vy, vz only (ignore position, acceleration, yaw, yaw
# rate). The value ArduPilot's and PX4's documentation give for velocity control.
VELOCITY_TYPE_MASK: Final = 3527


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


class Link:
    """One MAVLink connection. `send` is `link.mav` (pymavlink's `*_send` methods); `drain`
    returns what arrived without blocking; `latest` keeps the newest message per (system,
    component, type), because a queue of old telemetry is worse than none (docs/architecture.md)."""

    def __init__(self, url: str, *, system: int, component: int, field: str = "--vehicle") -> None:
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
        self.latest: dict[tuple[int, int, str], Any] = {}
        self.bad_data = 0

    def drain(self, limit: int = 10_000) -> Iterator[Any]:
        """Every message that has arrived, oldest first, without blocking. Bytes that are not
        MAVLink (a bad CRC, a truncated frame) are counted in `bad_data` and dropped. Over UDP
        each datagram is parsed on its own: a truncated frame in one never swallows the next."""
        for msg in self._datagrams(limit) if self._udp else self._stream(limit):
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.bad_data += 1
                continue
            self.latest[(msg.get_srcSystem(), msg.get_srcComponent(), kind)] = msg
            yield msg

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
            mav.buf, mav.buf_index = bytearray(), 0
            try:
                msgs = mav.parse_buffer(data) or []
            except (ValueError, TypeError):
                msgs = []
                self.bad_data += 1
            if mav.buf_len() > 0:  # a truncated frame at the end of the datagram
                self.bad_data += 1
                mav.buf, mav.buf_index = bytearray(), 0
            for msg in msgs:
                if msg.get_type() != "BAD_DATA":
                    self.conn.post_message(msg)
                yield msg

    def close(self) -> None:
        self.conn.close()
