"""The wire contract: every message that crosses a process boundary, and its MessagePack codec.

This module owns the message types, their field rules and the byte layout; it knows nothing of
keys (`protocol.keys`), transports or clocks. It imports msgspec, the standard library and
protocol's pure type modules only: never zenoh, agent, world or deploy. It does no I/O.

Wire format (schema version `SCHEMA_VERSION`), readable by any msgpack client:
- one msgpack map per message, string keys: `"v"` (schema version, int), `"t"` (the type name,
  e.g. `"AgentBroadcast"`), then one key per struct field, named as the field, in field order;
- int fields are msgpack ints; float fields are float64; a 3-vector is an array of 3 float64
  (ENU, metres or m/s as its name says); a bool is a msgpack bool; enums travel as their values
  (`mode` as the int of `protocol.types.Mode`, `formation`, `status`, `state` as strings);
- `obstacles` is an array of at most `protocol.limits.MAX_OBSTACLE_PARTS` arrays
  `[part_id, x_m, y_m, z_m]`;
- an optional field (`Mission`) is nil or may be left out; every other field is required.

Decoding rules: the types below are the schema. Each message type is a frozen `msgspec.Struct`
whose annotations carry the rules (`msgspec.Meta` bounds, enums, literals), and a typed
`msgspec.msgpack.Decoder` per type checks them in C: a float field accepts an int; an int field
rejects bools and floats; NaN and infinities are rejected in every known field (floats are bounded
by +-`FLOAT_MAX`); ints are bounded to int64 so that receivers can store them in numpy arrays.
Unknown keys are tolerated and not inspected (forward compatibility). `"v"`, `"t"` and the
fields with a default are first required by a small header decoder per type (a Struct's decoder
fills a missing key from its default; on the wire, only `Mission`'s fields may be left out).
Every failure is a `PeerMessageError` whose `reason` is one of `REASONS` and whose detail names
the field; no input bytes make `decode` raise anything else. A rejected payload is classified on
the slow path (`protocol.wire_reasons`): msgpack's bounded unpacker, then the first field in
declaration order that is missing or breaks its rules. `encode` checks what it is about to send
with the decoder and raises `ValueError` for a message its peers would drop.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Annotated, Any, Final, Literal, TypeVar

import msgspec

from protocol.errors import PeerMessageError
from protocol.limits import (
    FLOAT_MAX,
    INT64_MAX,
    MAX_ARRAY_LEN,
    MAX_MAP_LEN,
    MAX_MESSAGE_BYTES,
    MAX_OBSTACLE_PARTS,
)
from protocol.scenario import Shape
from protocol.types import Mode
from protocol.wire_reasons import OPTIONAL_ON_WIRE, REASONS, reason_for, unpack

__all__ = [
    "AgentStatus",
    "FORMATIONS",
    "MAX_ARRAY_LEN",
    "MAX_MAP_LEN",
    "MAX_MESSAGE_BYTES",
    "MESSAGE_TYPES",
    "REASONS",
    "RUN_STATES",
    "SCHEMA_VERSION",
    "STATUSES",
    "AgentBroadcast",
    "Message",
    "Mission",
    "ObstacleReading",
    "RunControl",
    "Vec3",
    "VehicleState",
    "VelocityCommand",
    "decode",
    "decode_any",
    "encode",
    "wire_fields",
]

SCHEMA_VERSION: Final = 2

Status = Literal["ok", "degraded", "lost"]
RunState = Literal["running", "done", "hold", "land"]
STATUSES: Final = frozenset(Status.__args__)  # type: ignore[attr-defined]
RUN_STATES: Final = frozenset(RunState.__args__)  # type: ignore[attr-defined]
FORMATIONS: Final = frozenset(s.value for s in Shape)

Float = Annotated[float, msgspec.Meta(ge=-FLOAT_MAX, le=FLOAT_MAX)]  # finite
Positive = Annotated[float, msgspec.Meta(gt=0, le=FLOAT_MAX)]
Count = Annotated[int, msgspec.Meta(ge=0, le=INT64_MAX)]  # ids, sequence numbers, ticks
Vec3 = tuple[Float, Float, Float]
ObstacleReading = tuple[Count, Float, Float, Float]  # (part_id, x_m, y_m, z_m), ENU
Obstacles = Annotated[tuple[ObstacleReading, ...], msgspec.Meta(max_length=MAX_OBSTACLE_PARTS)]

# Callers may pass a plain int or str where the decoder narrows the value to an enum or a
# literal: the static types are the wide ones, msgspec reads the narrow ones at run time.
if TYPE_CHECKING:
    ModeField = int
    StatusField = str
    RunStateField = str
    ShapeField = str
else:
    ModeField = Mode
    StatusField = Status
    RunStateField = RunState
    ShapeField = Shape


class AgentBroadcast(msgspec.Struct, frozen=True):
    """What an agent says of itself to its peers, once per tick. ENU, metres, m/s, radians.

    `tick` is the lockstep tick this broadcast answers (0 under the realtime clock). `error_m`,
    `centre_m` and `heading_rad` are meaningless while `structure_ok` is False. `obstacles` are
    the closest known surface points per obstacle part (at most `MAX_OBSTACLE_PARTS`).
    """

    sender: Count
    seq: Count
    tick: Count
    stamp_s: Float
    pos_m: Vec3
    vel_m_s: Vec3
    error_m: Vec3
    centre_m: Vec3
    heading_rad: Float
    mode: ModeField
    structure_ok: bool
    formed: bool
    status: StatusField
    obstacles: Obstacles = ()


class VehicleState(msgspec.Struct, frozen=True):
    """What the world tells one agent of its own vehicle and sensor, once per tick."""

    vehicle: Count
    seq: Count
    tick: Count
    stamp_s: Float
    pos_m: Vec3
    vel_m_s: Vec3
    obstacles: Obstacles = ()


class VelocityCommand(msgspec.Struct, frozen=True):
    """An agent's velocity setpoint for its vehicle, with the targets it was computed from."""

    vehicle: Count
    seq: Count
    tick: Count
    stamp_s: Float
    vel_m_s: Vec3
    mode: ModeField
    ideal_m: Vec3
    centre_m: Vec3
    heading_rad: Float
    route_done: bool = False


class Mission(msgspec.Struct, frozen=True):
    """An operator's order to the whole swarm; a None field leaves that part unchanged."""

    seq: Count
    formation: ShapeField | None = None
    spacing_m: Positive | None = None
    destination_m: Vec3 | None = None


class RunControl(msgspec.Struct, frozen=True):
    """The run state, from the world or an operator: `"running"` (fly; tick `tick` starts at
    vehicle time `stamp_s`, which MAVLink vehicles in lockstep count their ticks from), `"hold"`
    (stop the algorithm, the autopilots hold position), `"land"` (land and leave) or `"done"`
    (the flight is over: bus vehicles leave, MAVLink vehicles land first)."""

    seq: Count
    state: RunStateField
    tick: Count
    stamp_s: Float


class AgentStatus(msgspec.Struct, frozen=True):
    """What an agent tells a monitor about itself, about once a second."""

    agent: Count
    seq: Count
    tick: Count
    stamp_s: Float
    mode: ModeField
    error_m: Float
    neighbours: Count
    peers: Count
    received: Count
    drops: Count
    beyond_radius: Count
    impaired_drops: Count
    status: StatusField


Message = AgentBroadcast | VehicleState | VelocityCommand | Mission | RunControl | AgentStatus
T = TypeVar("T", AgentBroadcast, VehicleState, VelocityCommand, Mission, RunControl, AgentStatus)

_TYPES: Final = (AgentBroadcast, VehicleState, VelocityCommand, Mission, RunControl, AgentStatus)
MESSAGE_TYPES: Final[Mapping[str, type]] = {cls.__name__: cls for cls in _TYPES}


def wire_fields(cls: type) -> tuple[str, ...]:
    """The keys a message of type `cls` carries after `"v"` and `"t"`, in wire order."""
    fields: tuple[str, ...] = cls.__struct_fields__  # type: ignore[attr-defined]
    return fields


class _Header(msgspec.Struct):
    v: int
    t: str


def _header_of(cls: type) -> type:
    """The keys a Struct's own decoder would not require: "v", "t", and (but in the types of
    `OPTIONAL_ON_WIRE`) every field that has a default, read as raw bytes."""
    defaulted = [
        (f.name, msgspec.Raw)
        for f in msgspec.structs.fields(cls)
        if cls.__name__ not in OPTIONAL_ON_WIRE and not f.required
    ]
    return msgspec.defstruct(f"_{cls.__name__}Header", [("v", int), ("t", str), *defaulted])


_HEADER: Final = msgspec.msgpack.Decoder(_Header)
_HEADERS: Final[dict[type, msgspec.msgpack.Decoder[Any]]] = {
    cls: msgspec.msgpack.Decoder(_header_of(cls)) for cls in _TYPES
}
_DECODERS: Final[dict[type, msgspec.msgpack.Decoder[Any]]] = {
    cls: msgspec.msgpack.Decoder(cls) for cls in _TYPES
}


def _map_header(n: int) -> bytes:
    return bytes([0x80 | n]) if n < 16 else b"\xde" + n.to_bytes(2, "big")


# A struct encodes as a map of its fields; the wire map puts "v" and "t" in front of them.
_PREFIX: Final = {
    cls: _map_header(len(wire_fields(cls)) + 2)
    + msgspec.msgpack.encode("v")
    + msgspec.msgpack.encode(SCHEMA_VERSION)
    + msgspec.msgpack.encode("t")
    + msgspec.msgpack.encode(cls.__name__)
    for cls in _TYPES
}
_BODY_AT: Final = {cls: len(_map_header(len(wire_fields(cls)))) for cls in _TYPES}


# --- decoding ----------------------------------------------------------------------------------


def decode(data: bytes, expected: type[T]) -> T:
    """Decode one message of type `expected`, or raise `PeerMessageError` (see `REASONS`)."""
    decoder = _DECODERS.get(expected)
    if decoder is None:
        raise TypeError(f"not a message type: {expected!r}")
    try:
        if len(data) <= MAX_MESSAGE_BYTES:
            head = _HEADERS[expected].decode(data)
            if head.v == SCHEMA_VERSION and head.t == expected.__name__:
                msg: T = decoder.decode(data)
                return msg
    # Whatever a peer's bytes make the library raise is that peer's fault (msgspec's errors, a
    # TypeError for an object that is not bytes, a RecursionError for deep nesting).
    except Exception as err:
        raise reason_for(data, expected, SCHEMA_VERSION, err) from None
    raise reason_for(data, expected, SCHEMA_VERSION, None)


def decode_any(data: bytes) -> Message:
    """Decode a message of whichever type its `"t"` names, or raise `PeerMessageError`."""
    try:
        cls = MESSAGE_TYPES.get(_HEADER.decode(data).t) if len(data) <= MAX_MESSAGE_BYTES else None
    except Exception:  # the slow path below says why
        cls = None
    if cls is None:
        tname = unpack(data, SCHEMA_VERSION)["t"]
        raise PeerMessageError("wrong_type", f"t (unknown message type): {repr(tname)[:80]}")
    result: Message = decode(data, cls)
    return result


# --- encoding ----------------------------------------------------------------------------------


def _wire_value(value: Any) -> Any:
    """numpy scalars and arrays, as plain Python values (msgspec's `enc_hook`)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot encode {type(value).__name__}")


_ENCODER: Final = msgspec.msgpack.Encoder(enc_hook=_wire_value)


def _frame(msg: Message) -> bytes:
    cls = type(msg)
    return _PREFIX[cls] + _ENCODER.encode(msg)[_BODY_AT[cls] :]


def encode(msg: Message) -> bytes:
    """The msgpack bytes of `msg`. Raises `ValueError` for a message a peer would drop.

    Values are coerced to their wire types first (numpy scalars and arrays, `Mode`, `Shape`
    are welcome, an int in a float field is sent as a float), then checked by the decoder's own
    rules, so what is sent always decodes.
    """
    cls = type(msg)
    if cls not in _PREFIX:
        raise TypeError(f"not a message: {cls.__name__}")
    try:
        data = _frame(msg)
    except (TypeError, ValueError, OverflowError, msgspec.EncodeError) as err:
        raise ValueError(f"cannot encode {cls.__name__}: {err}") from err
    try:
        checked = _DECODERS[cls].decode(data)
    except msgspec.ValidationError as err:
        try:
            why = reason_for(data, cls, SCHEMA_VERSION, err)
        except PeerMessageError as unpacked:
            why = unpacked
        raise ValueError(f"cannot encode {cls.__name__}: {why}") from err
    data = _frame(checked)  # the decoded values: floats where floats belong, no numpy
    if len(data) > MAX_MESSAGE_BYTES:
        raise ValueError(f"cannot encode {cls.__name__}: {len(data)} bytes")
    return data
