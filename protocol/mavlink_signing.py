"""MAVLink 2 message signing: the key file, the timestamps, and a link that signs and verifies.

A signed MAVLink 2 frame carries 13 more bytes: a link id (1), a timestamp (6, in 10 us units
since 2015-01-01 00:00 UTC) and the first 6 bytes of SHA-256(secret key + header + payload +
CRC + link id + timestamp). Both ends share one 32-byte secret key. A receiver accepts a frame
when its signature is right and its timestamp is newer than the last one it accepted on the
same stream (link id, system, component); a stream it has not seen yet is accepted when its
timestamp is at most one minute behind the receiver's own. That is the replay protection.

The key file holds the 32 bytes as 64 hexadecimal characters (whitespace around them is
ignored): the raw key, as `skyflock mavlink-key` writes it. Mission Planner and MAVProxy derive
the key from a passphrase as SHA-256(passphrase); `skyflock mavlink-key FILE --passphrase`
writes that key, so a skyflock agent signs like a ground station set up with that passphrase.
A key file that the group or others may read is refused, as ssh refuses a private key: the
key is the whole of the protection. The key is never logged, nor shown in a repr.

`LinkSigning.attach` turns signing on for a pymavlink `MAVLink` object: every frame it sends is
signed, stamped `max(last + 1, now)` (now from the `Clock` given, so a restarted sender, whose
wall clock has moved on, starts above its old stamps); every frame it receives must be signed
with the key, except the few kinds a real autopilot takes unsigned (`UNSIGNED_ACCEPTED`). What
it refuses is dropped and counted by reason (`refused`): unsigned, bad signature, replay (not
newer than its stream's last), stale (a new stream over a minute old).

pymavlink's own check records a stream's timestamp before comparing the signature, so one
forged frame stamped far ahead would lock a stream out; the check here compares the signature
first, as the MAVLink C library does, and only a frame signed with the key moves a stream on.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import stat
import struct
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Final

from protocol.clock import Clock
from protocol.errors import ConfigError

__all__ = [
    "EPOCH_2015_S",
    "KEY_BYTES",
    "NEW_STREAM_WINDOW",
    "UNSIGNED_ACCEPTED",
    "LinkSigning",
    "MavlinkKey",
    "key_from_passphrase",
    "load_key",
    "signing_timestamp",
    "write_key",
]

KEY_BYTES: Final = 32
EPOCH_2015_S: Final = 1420070400  # 2015-01-01 00:00:00 UTC, the signing timestamps' zero
TICKS_PER_S: Final = 100_000  # timestamps count 10 us
NEW_STREAM_WINDOW: Final = 60 * TICKS_PER_S  # a new stream may be this far behind us
MAX_TIMESTAMP: Final = (1 << 48) - 1
SIGNATURE_BYTES: Final = 13  # link id (1) + timestamp (6) + signature (6)
# What ArduPilot (GCS_Signing.cpp: RADIO_STATUS and RADIO, from telemetry radios, which cannot
# sign) and PX4 (v1.18's allowlist: HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION) take
# unsigned on a link that requires signing.
HEARTBEAT: Final = 0
RADIO_STATUS: Final = 109
RADIO: Final = 166
ADSB_VEHICLE: Final = 246
COLLISION: Final = 247
UNSIGNED_ACCEPTED: Final = {
    "ardupilot": frozenset({RADIO_STATUS, RADIO}),
    "px4": frozenset({HEARTBEAT, RADIO_STATUS, ADSB_VEHICLE, COLLISION}),
}
_HEX: Final = frozenset("0123456789abcdefABCDEF")
_STAMP: Final = struct.Struct("<Q")


class MavlinkKey:
    """A 32-byte MAVLink signing key; its repr and str never show it."""

    __slots__ = ("_secret", "source")

    def __init__(self, secret: bytes, source: str = "<memory>") -> None:
        if len(secret) != KEY_BYTES:
            raise ConfigError(source, f"a {KEY_BYTES}-byte MAVLink signing key", len(secret))
        self._secret = bytes(secret)
        self.source = source

    @property
    def secret(self) -> bytes:
        return self._secret

    def fingerprint(self) -> str:
        """8 hex characters that tell keys apart in a log without giving either away."""
        return hashlib.sha256(b"skyflock key id" + self._secret).hexdigest()[:8]

    def __eq__(self, other: object) -> bool:
        return isinstance(other, MavlinkKey) and hmac.compare_digest(self._secret, other._secret)

    def __hash__(self) -> int:
        return hash(self.fingerprint())

    def __repr__(self) -> str:
        return f"MavlinkKey(source={self.source!r}, id={self.fingerprint()})"

    __str__ = __repr__


def key_from_passphrase(passphrase: str) -> MavlinkKey:
    """The key Mission Planner and MAVProxy derive from a passphrase: SHA-256 of its UTF-8."""
    if not passphrase:
        raise ConfigError("passphrase", "a non-empty passphrase", "an empty one")
    return MavlinkKey(hashlib.sha256(passphrase.encode("utf-8")).digest(), "passphrase")


def load_key(path: str | Path, field: str = "--mavlink-key") -> MavlinkKey:
    """The key in file `path`: 64 hex characters. A ConfigError naming the flag, the file and
    what is wrong with it (unreadable, open to group or others, length, not hex)."""
    p = Path(path)
    where = f"{field} {p}"
    try:
        fd = os.open(p, os.O_RDONLY)
    except OSError as exc:
        raise ConfigError(where, "a readable key file", exc.strerror or str(exc)) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(where, "a regular file", "not a regular file")
        if st.st_mode & 0o077:
            raise ConfigError(
                where,
                f"a key file only its owner may read or write (chmod 600 {p})",
                f"mode {stat.S_IMODE(st.st_mode):04o}",
            )
        raw = os.read(fd, 4096)
    finally:
        os.close(fd)
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise ConfigError(where, "64 hexadecimal characters", "binary data") from None
    if len(text) != 2 * KEY_BYTES:
        raise ConfigError(
            where, "64 hexadecimal characters (a 32-byte key)", f"{len(text)} characters"
        )
    if not _HEX.issuperset(text):
        bad = next(c for c in text if c not in _HEX)
        raise ConfigError(where, "64 hexadecimal characters", f"a non-hex character {bad!r}")
    return MavlinkKey(bytes.fromhex(text), str(p))


def write_key(
    path: str | Path, key: MavlinkKey | None = None, *, force: bool = False
) -> MavlinkKey:
    """Write `key` (default: 32 random bytes from the OS) to `path`, mode 0600, as 64 hex
    characters and a newline. An existing file is kept (a ConfigError) unless `force`."""
    p = Path(path)
    key = key if key is not None else MavlinkKey(os.urandom(KEY_BYTES), str(p))
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if force else os.O_EXCL)
    try:
        fd = os.open(p, flags, 0o600)
    except FileExistsError:
        raise ConfigError(str(p), "a new file (or --force)", "a file that exists") from None
    except OSError as exc:
        raise ConfigError(str(p), "a file that can be written", exc.strerror or str(exc)) from None
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (key.secret.hex() + "\n").encode("ascii"))
    finally:
        os.close(fd)
    return MavlinkKey(key.secret, str(p))


def signing_timestamp(unix_s: float) -> int:
    """A signing timestamp: 10 us units since 2015-01-01 00:00 UTC (0 before it)."""
    return max(0, min(MAX_TIMESTAMP, int((unix_s - EPOCH_2015_S) * TICKS_PER_S)))


class LinkSigning:
    """Signing on pymavlink `MAVLink` objects (one link: the objects that send and receive
    share one state): the key, link id `link_id`, time from `clock`'s wall reading.
    `accept_unsigned` are the message ids taken without a (good) signature."""

    def __init__(
        self,
        key: MavlinkKey,
        clock: Clock,
        *,
        link_id: int = 0,
        accept_unsigned: Iterable[int] = (),
    ) -> None:
        if not 0 <= link_id <= 255:
            raise ConfigError("MAVLink signing link id", "an int in 0..255", link_id)
        self.key = key
        self.clock = clock
        self.link_id = link_id
        self.accept_unsigned = frozenset(accept_unsigned)
        self.refused: dict[str, int] = {}
        self.accepted = 0
        self.streams: dict[tuple[int, int, int], int] = {}  # (link, system, component) -> stamp
        self._state: Any = None
        self._failed: str | None = None  # why the frame being decoded failed its check

    @classmethod
    def attach(
        cls,
        mavs: Iterable[Any],
        key: MavlinkKey,
        clock: Clock,
        *,
        link_id: int = 0,
        accept_unsigned: Iterable[int] = (),
    ) -> LinkSigning:
        """Sign what `mavs` send and verify what they receive (they share one state)."""
        signing = cls(key, clock, link_id=link_id, accept_unsigned=accept_unsigned)
        for mav in mavs:
            signing._attach(mav)
        return signing

    def _attach(self, mav: Any) -> None:
        if self._state is None:
            state = mav.signing
            state.secret_key = self.key.secret
            state.link_id = self.link_id
            state.sign_outgoing = True
            state.timestamp = self.now()
            state.allow_unsigned_callback = self._unsigned
            self._state = state
        mav.signing = self._state
        mav.check_signature = self._check
        send = mav.send

        def signed_send(msg: Any, force_mavlink1: bool = False) -> None:
            self._catch_up()
            send(msg, force_mavlink1=force_mavlink1)

        mav.send = signed_send

    @property
    def timestamp(self) -> int:
        """The next timestamp this link signs with."""
        return int(self._state.timestamp)

    def now(self) -> int:
        return signing_timestamp(self.clock.wall())

    def _catch_up(self) -> None:
        state = self._state
        state.timestamp = max(state.timestamp, self.now())

    def refused_total(self) -> int:
        return sum(self.refused.values())

    # Receiving ---------------------------------------------------------------------------
    def _check(self, msgbuf: bytearray, system: int, component: int) -> bool:
        """pymavlink's `check_signature` hook: the signature first, then the stream's time."""
        self._catch_up()
        body, tail = bytes(msgbuf[:-6]), bytes(msgbuf[-6:])
        expected = hashlib.sha256(self.key.secret + body).digest()[:6]
        if not hmac.compare_digest(expected, tail):
            self._failed = "bad_signature"
            return False
        link_id = msgbuf[-SIGNATURE_BYTES]
        stamp = _STAMP.unpack(bytes(msgbuf[-12:-6]) + b"\0\0")[0]
        stream = (int(link_id), system, component)
        last = self.streams.get(stream)
        if last is None and stamp + NEW_STREAM_WINDOW < self._state.timestamp:
            self._failed = "stale"
            return False
        if last is not None and stamp <= last:
            self._failed = "replay"
            return False
        self.streams[stream] = stamp
        self._state.timestamp = max(self._state.timestamp, stamp)
        self.accepted += 1
        return True

    def _unsigned(self, _mav: Any, msg_id: int) -> bool:
        """pymavlink's `allow_unsigned_callback`: after a failed check, or for an unsigned
        frame. Counts what it refuses."""
        reason, self._failed = self._failed or "unsigned", None
        if msg_id in self.accept_unsigned:
            return True
        self.refused[reason] = self.refused.get(reason, 0) + 1
        return False
