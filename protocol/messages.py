"""The wire contract: every message that crosses a process boundary, and its MessagePack codec.

This module owns the message types, their field rules and the byte layout; it knows nothing of
keys (`protocol.keys`), transports or clocks. It imports msgpack, the standard library and
protocol's pure type modules only: never zenoh, agent, world or deploy. It does no I/O.

Wire format (schema version `SCHEMA_VERSION`), readable by any msgpack client:
- one msgpack map per message, string keys: `"v"` (schema version, int), `"t"` (the type name,
  e.g. `"AgentBroadcast"`), then one key per dataclass field, named as the field;
- int fields are msgpack ints; float fields are float64; a 3-vector is an array of 3 float64
  (ENU, metres or m/s as its name says); a bool is a msgpack bool; enums travel as their values
  (`mode` as the int of `protocol.types.Mode`, `formation`, `status`, `state` as strings);
- `obstacles` is an array of at most `MAX_OBSTACLES` arrays `[part_id, x_m, y_m, z_m]`;
- an optional field (`Mission`) is nil or may be left out; every other field is required.

Decoding rules: one generic validator walks a declarative table (`_SPECS`) of field kinds. A
float field accepts an int; an int field rejects bools and floats; NaN and infinities are
rejected in every known field; ints are bounded to int64 so that receivers can store them in
numpy arrays. Unknown keys are tolerated and not inspected (forward compatibility). Every failure
is a `PeerMessageError` whose `reason` is one of `REASONS` and whose detail names the field; no
input bytes make `decode` raise anything else. `encode` runs the same validator on what it is
about to send and raises `ValueError` for a message its peers would drop.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Final, TypeVar

import msgpack

from protocol.errors import PeerMessageError
from protocol.scenario import Shape
from protocol.types import Mode

__all__ = [
    "AgentStatus",
    "FORMATIONS",
    "MAX_ARRAY_LEN",
    "MAX_MAP_LEN",
    "MAX_MESSAGE_BYTES",
    "MAX_OBSTACLES",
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

SCHEMA_VERSION: Final = 1
MAX_MESSAGE_BYTES: Final = 65536
MAX_OBSTACLES: Final = 64
# Unpacker limits for the whole payload (unknown keys included); a hostile header cannot make
# the unpacker allocate more than these, and the payload itself is at most MAX_MESSAGE_BYTES.
MAX_ARRAY_LEN: Final = 4096
MAX_MAP_LEN: Final = 256

STATUSES: Final = frozenset({"ok", "degraded", "lost"})
RUN_STATES: Final = frozenset({"running", "done", "hold", "land"})
FORMATIONS: Final = frozenset(s.value for s in Shape)
REASONS: Final = frozenset(
    {
        "oversized",
        "malformed",
        "schema_version",
        "wrong_type",
        "missing_field",
        "non_finite",
        "out_of_range",
    }
)

_INT64_MAX: Final = 2**63 - 1

Vec3 = tuple[float, float, float]
ObstacleReading = tuple[int, float, float, float]  # (part_id, x_m, y_m, z_m), ENU


@dataclass(frozen=True)
class AgentBroadcast:
    """What an agent says of itself to its peers, once per tick. ENU, metres, m/s, radians.

    `tick` is the lockstep tick this broadcast answers (0 under the realtime clock). `error_m`,
    `centre_m` and `heading_rad` are meaningless while `structure_ok` is False. `obstacles` are
    the closest known surface points per obstacle part (at most `MAX_OBSTACLES`).
    """

    sender: int
    seq: int
    tick: int
    stamp_s: float
    pos_m: Vec3
    vel_m_s: Vec3
    error_m: Vec3
    centre_m: Vec3
    heading_rad: float
    mode: int
    structure_ok: bool
    formed: bool
    status: str
    obstacles: tuple[ObstacleReading, ...] = ()


@dataclass(frozen=True)
class VehicleState:
    """What the world tells one agent of its own vehicle and sensor, once per tick."""

    vehicle: int
    seq: int
    tick: int
    stamp_s: float
    pos_m: Vec3
    vel_m_s: Vec3
    obstacles: tuple[ObstacleReading, ...] = ()


@dataclass(frozen=True)
class VelocityCommand:
    """An agent's velocity setpoint for its vehicle, with the targets it was computed from."""

    vehicle: int
    seq: int
    tick: int
    stamp_s: float
    vel_m_s: Vec3
    mode: int
    ideal_m: Vec3
    centre_m: Vec3
    heading_rad: float
    route_done: bool = False


@dataclass(frozen=True)
class Mission:
    """An operator's order to the whole swarm; a None field leaves that part unchanged."""

    seq: int
    formation: str | None = None
    spacing_m: float | None = None
    destination_m: Vec3 | None = None


@dataclass(frozen=True)
class RunControl:
    """The run state, from the world or an operator: `"running"` (fly; tick `tick` starts at
    vehicle time `stamp_s`, which MAVLink vehicles in lockstep count their ticks from), `"hold"`
    (stop the algorithm, the autopilots hold position), `"land"` (land and leave) or `"done"`
    (the flight is over: bus vehicles leave, MAVLink vehicles land first)."""

    seq: int
    state: str
    tick: int
    stamp_s: float


@dataclass(frozen=True)
class AgentStatus:
    """What an agent tells a monitor about itself, about once a second."""

    agent: int
    seq: int
    tick: int
    stamp_s: float
    mode: int
    error_m: float
    neighbours: int
    peers: int
    received: int
    drops: int
    beyond_radius: int
    impaired_drops: int
    status: str


Message = AgentBroadcast | VehicleState | VelocityCommand | Mission | RunControl | AgentStatus
T = TypeVar("T", AgentBroadcast, VehicleState, VelocityCommand, Mission, RunControl, AgentStatus)


# --- field kinds: how one field is checked on decode and shaped on encode --------------------


def _fail(reason: str, path: str, value: object) -> PeerMessageError:
    return PeerMessageError(reason, f"{path}: {repr(value)[:80]}")


def _is_int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _check_float(value: object, path: str) -> float:
    if type(value) is float and value - value == 0.0:  # the common case: a finite float
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail("wrong_type", path, value)
    out = float(value)
    if not math.isfinite(out):
        raise _fail("non_finite", path, value)
    return out


def _check_count(value: object, path: str) -> int:
    """A non-negative int64: ids, sequence numbers, ticks."""
    if type(value) is int and 0 <= value <= _INT64_MAX:
        return value
    if not _is_int(value):
        raise _fail("wrong_type", path, value)
    assert isinstance(value, int)
    if not 0 <= value <= _INT64_MAX:
        raise _fail("out_of_range", path, value)
    return value


def _check_vec3(value: object, path: str) -> Vec3:
    if type(value) is list and len(value) == 3:  # the common case: three finite floats
        x, y, z = value
        if (
            type(x) is float
            and type(y) is float
            and type(z) is float
            and x - x == 0.0
            and y - y == 0.0
            and z - z == 0.0
        ):
            return (x, y, z)
    if not isinstance(value, list | tuple) or len(value) != 3:
        raise _fail("wrong_type", path, value)
    return (
        _check_float(value[0], f"{path}[0]"),
        _check_float(value[1], f"{path}[1]"),
        _check_float(value[2], f"{path}[2]"),
    )


def _check_bool(value: object, path: str) -> bool:
    if not isinstance(value, bool):
        raise _fail("wrong_type", path, value)
    return value


_MODES: Final = {int(m): m for m in (Mode.FORMATION, Mode.AVOIDANCE)}


def _check_mode(value: object, path: str) -> Mode:
    if type(value) is int and value in _MODES:
        return _MODES[value]
    if not _is_int(value):
        raise _fail("wrong_type", path, value)
    if value not in (Mode.FORMATION, Mode.AVOIDANCE):
        raise _fail("out_of_range", path, value)
    assert isinstance(value, int)
    return Mode(value)


def _check_positive(value: object, path: str) -> float:
    out = _check_float(value, path)
    if out <= 0.0:
        raise _fail("out_of_range", path, value)
    return out


def _choice(allowed: frozenset[str]) -> Callable[[object, str], str]:
    def check(value: object, path: str) -> str:
        if not isinstance(value, str):
            raise _fail("wrong_type", path, value)
        if value not in allowed:
            raise _fail("out_of_range", path, value)
        return value

    return check


def _check_formation(value: object, path: str) -> Shape:
    return Shape(_choice(FORMATIONS)(value, path))


def _check_obstacles(value: object, path: str) -> tuple[ObstacleReading, ...]:
    if not isinstance(value, list | tuple):
        raise _fail("wrong_type", path, value)
    if len(value) > MAX_OBSTACLES:
        raise PeerMessageError("oversized", f"{path}: {len(value)} > {MAX_OBSTACLES} readings")
    out = []
    for i, reading in enumerate(value):
        if type(reading) is list and len(reading) == 4:  # the common case, checked quickly
            part, x, y, z = reading
            if (
                type(part) is int
                and 0 <= part <= _INT64_MAX
                and type(x) is float
                and type(y) is float
                and type(z) is float
                and x - x == 0.0
                and y - y == 0.0
                and z - z == 0.0
            ):
                out.append((part, x, y, z))
                continue
        at = f"{path}[{i}]"
        if not isinstance(reading, list | tuple) or len(reading) != 4:
            raise _fail("wrong_type", at, reading)
        out.append(
            (
                _check_count(reading[0], f"{at}[0]"),
                _check_float(reading[1], f"{at}[1]"),
                _check_float(reading[2], f"{at}[2]"),
                _check_float(reading[3], f"{at}[3]"),
            )
        )
    return tuple(out)


def _as_int(value: Any) -> int:
    return int(value)


def _as_float(value: Any) -> float:
    return float(value)


def _as_vec3(value: Any) -> list[float]:
    return [float(x) for x in value]


def _as_bool(value: Any) -> bool:
    return bool(value)


def _as_str(value: Any) -> str:
    return str(value)


def _as_obstacles(value: Any) -> list[list[int | float]]:
    return [[int(r[0]), float(r[1]), float(r[2]), float(r[3])] for r in value]


@dataclass(frozen=True)
class _Kind:
    """One field kind: `check(wire_value, path) -> value` and `wire(value) -> wire_value`."""

    check: Callable[[object, str], Any]
    wire: Callable[[Any], Any]
    optional: bool = False  # may be nil or absent on the wire; decodes to None


_COUNT = _Kind(_check_count, _as_int)
_FLOAT = _Kind(_check_float, _as_float)
_VEC3 = _Kind(_check_vec3, _as_vec3)
_BOOL = _Kind(_check_bool, _as_bool)
_MODE = _Kind(_check_mode, _as_int)
_STATUS = _Kind(_choice(STATUSES), _as_str)
_RUN_STATE = _Kind(_choice(RUN_STATES), _as_str)
_OBSTACLES = _Kind(_check_obstacles, _as_obstacles)
_OPT_FORMATION = _Kind(_check_formation, _as_str, optional=True)
_OPT_POSITIVE = _Kind(_check_positive, _as_float, optional=True)
_OPT_VEC3 = _Kind(_check_vec3, _as_vec3, optional=True)

# The schema: per message type, its fields in wire order. A field added to a dataclass must be
# added here (a test checks that both agree).
_SPECS: Final[dict[type, tuple[tuple[str, _Kind], ...]]] = {
    AgentBroadcast: (
        ("sender", _COUNT),
        ("seq", _COUNT),
        ("tick", _COUNT),
        ("stamp_s", _FLOAT),
        ("pos_m", _VEC3),
        ("vel_m_s", _VEC3),
        ("error_m", _VEC3),
        ("centre_m", _VEC3),
        ("heading_rad", _FLOAT),
        ("mode", _MODE),
        ("structure_ok", _BOOL),
        ("formed", _BOOL),
        ("status", _STATUS),
        ("obstacles", _OBSTACLES),
    ),
    VehicleState: (
        ("vehicle", _COUNT),
        ("seq", _COUNT),
        ("tick", _COUNT),
        ("stamp_s", _FLOAT),
        ("pos_m", _VEC3),
        ("vel_m_s", _VEC3),
        ("obstacles", _OBSTACLES),
    ),
    VelocityCommand: (
        ("vehicle", _COUNT),
        ("seq", _COUNT),
        ("tick", _COUNT),
        ("stamp_s", _FLOAT),
        ("vel_m_s", _VEC3),
        ("mode", _MODE),
        ("ideal_m", _VEC3),
        ("centre_m", _VEC3),
        ("heading_rad", _FLOAT),
        ("route_done", _BOOL),
    ),
    Mission: (
        ("seq", _COUNT),
        ("formation", _OPT_FORMATION),
        ("spacing_m", _OPT_POSITIVE),
        ("destination_m", _OPT_VEC3),
    ),
    RunControl: (
        ("seq", _COUNT),
        ("state", _RUN_STATE),
        ("tick", _COUNT),
        ("stamp_s", _FLOAT),
    ),
    AgentStatus: (
        ("agent", _COUNT),
        ("seq", _COUNT),
        ("tick", _COUNT),
        ("stamp_s", _FLOAT),
        ("mode", _MODE),
        ("error_m", _FLOAT),
        ("neighbours", _COUNT),
        ("peers", _COUNT),
        ("received", _COUNT),
        ("drops", _COUNT),
        ("beyond_radius", _COUNT),
        ("impaired_drops", _COUNT),
        ("status", _STATUS),
    ),
}

MESSAGE_TYPES: Final[Mapping[str, type]] = {cls.__name__: cls for cls in _SPECS}
# Each field with the path its errors name ("AgentBroadcast.pos_m"), built once.
_PATHS: Final = {
    cls: tuple((name, kind, f"{cls.__name__}.{name}") for name, kind in spec)
    for cls, spec in _SPECS.items()
}


def wire_fields(cls: type) -> tuple[str, ...]:
    """The keys a message of type `cls` carries after `"v"` and `"t"`, in wire order."""
    return tuple(name for name, _ in _SPECS[cls])


# --- the codec ---------------------------------------------------------------------------------


def _unpack(data: object) -> dict[Any, Any]:
    """Bytes to a msgpack map, or `PeerMessageError` (oversized, malformed, schema_version)."""
    if not isinstance(data, bytes | bytearray | memoryview):
        raise PeerMessageError("malformed", f"expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise PeerMessageError("oversized", f"{len(data)} bytes > {MAX_MESSAGE_BYTES}")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=False,
            max_str_len=MAX_MESSAGE_BYTES,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_ext_len=MAX_MESSAGE_BYTES,
            max_array_len=MAX_ARRAY_LEN,
            max_map_len=MAX_MAP_LEN,
        )
    # The boundary with msgpack: it raises ValueError subclasses (truncated, extra data, bad
    # UTF-8, nesting), TypeError (unhashable map keys), and its pure-Python fallback may raise
    # RecursionError. Whatever a peer's bytes make the library raise is that peer's fault.
    except Exception as err:
        # msgpack's limit errors read "<n> exceeds max_<kind>_len(<limit>)" in both backends.
        reason = "oversized" if "exceeds max_" in str(err) else "malformed"
        raise PeerMessageError(reason, f"{type(err).__name__}: {str(err)[:80]}") from None
    if not isinstance(obj, dict):
        raise PeerMessageError("malformed", f"expected a map, got {type(obj).__name__}")
    version = obj.get("v")
    if not _is_int(version) or version != SCHEMA_VERSION:
        raise PeerMessageError("schema_version", f"v: {version!r}, expected {SCHEMA_VERSION}")
    if "t" not in obj:
        raise PeerMessageError("missing_field", "t")
    return obj


def _build(cls: type, obj: Mapping[Any, Any]) -> Any:
    """The generic validator: one pass over the type's field table."""
    values: dict[str, Any] = {}
    for field_name, kind, path in _PATHS[cls]:
        raw = obj.get(field_name)
        if raw is None:
            if kind.optional:
                values[field_name] = None
                continue
            if field_name not in obj:
                raise PeerMessageError("missing_field", path)
            raise _fail("wrong_type", path, raw)
        values[field_name] = kind.check(raw, path)
    # Every field was just checked: fill the frozen instance directly (what its generated
    # __init__ would do, without one object.__setattr__ per field; a peer's message is decoded
    # thousands of times a second). No message type has a __post_init__ (a test checks).
    msg: Any = object.__new__(cls)
    msg.__dict__.update(values)
    return msg


def decode(data: bytes, expected: type[T]) -> T:
    """Decode one message of type `expected`, or raise `PeerMessageError` (see `REASONS`)."""
    if expected not in _SPECS:
        raise TypeError(f"not a message type: {expected!r}")
    obj = _unpack(data)
    if obj["t"] != expected.__name__:
        raise _fail("wrong_type", f"t (expected {expected.__name__!r})", obj["t"])
    result: T = _build(expected, obj)
    return result


def decode_any(data: bytes) -> Message:
    """Decode a message of whichever type its `"t"` names, or raise `PeerMessageError`."""
    obj = _unpack(data)
    tname = obj["t"]
    cls = MESSAGE_TYPES.get(tname) if isinstance(tname, str) else None
    if cls is None:
        raise _fail("wrong_type", "t (unknown message type)", tname)
    result: Message = _build(cls, obj)
    return result


def _to_wire(msg: Message) -> dict[str, Any]:
    wire: dict[str, Any] = {"v": SCHEMA_VERSION, "t": type(msg).__name__}
    for field_name, kind in _SPECS[type(msg)]:
        value = getattr(msg, field_name)
        wire[field_name] = None if value is None and kind.optional else kind.wire(value)
    return wire


def encode(msg: Message) -> bytes:
    """The msgpack bytes of `msg`. Raises `ValueError` for a message a peer would drop.

    Values are coerced to their wire types first (numpy scalars and arrays, `Mode`, `Shape`
    are welcome), then checked by the decoder's own rules, so what is sent always decodes.
    """
    if type(msg) not in _SPECS:
        raise TypeError(f"not a message: {type(msg).__name__}")
    try:
        wire = _to_wire(msg)
    except (TypeError, ValueError, IndexError) as err:
        raise ValueError(f"cannot encode {type(msg).__name__}: {err}") from err
    try:
        _build(type(msg), wire)
    except PeerMessageError as err:
        raise ValueError(f"cannot encode {type(msg).__name__}: {err}") from err
    data: bytes = msgpack.packb(wire, use_bin_type=True)
    if len(data) > MAX_MESSAGE_BYTES:
        raise ValueError(f"cannot encode {type(msg).__name__}: {len(data)} bytes")
    return data
