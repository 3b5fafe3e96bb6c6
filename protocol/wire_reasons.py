"""Why a peer's payload was rejected: the slow path of `protocol.messages`' decoder.

The fast path is msgspec's typed decoder, which says only that a payload is bad. This module says
why, as a `PeerMessageError` whose `reason` is one of `REASONS` (the receivers' drop counters):
it unpacks the payload with msgpack's bounded unpacker (`oversized`, `malformed`,
`schema_version`), then checks the fields of the expected type one by one, in declaration order,
with `msgspec.convert` on the same annotations (`missing_field`, `wrong_type`, `non_finite`,
`out_of_range`, `oversized`), so the first bad field is named whatever the key order. It runs only
for bad payloads. It imports msgpack, msgspec, the standard library and `protocol.errors` and
`protocol.limits` only.
"""

from __future__ import annotations

import functools
import re
from typing import Any, Final

import msgpack
import msgspec

from protocol.errors import PeerMessageError
from protocol.limits import MAX_ARRAY_LEN, MAX_MAP_LEN, MAX_MESSAGE_BYTES

__all__ = ["OPTIONAL_ON_WIRE", "REASONS", "reason_for", "unpack"]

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

# Message types whose fields with a default may be left out on the wire (every other field of
# every type is required).
OPTIONAL_ON_WIRE: Final = frozenset({"Mission"})


def _fail(reason: str, path: str, value: object) -> PeerMessageError:
    return PeerMessageError(reason, f"{path}: {repr(value)[:80]}")


def unpack(data: object, version: int) -> dict[Any, Any]:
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
    got = obj.get("v")
    if type(got) is not int or got != version:
        raise PeerMessageError("schema_version", f"v: {got!r}, expected {version}")
    if "t" not in obj:
        raise PeerMessageError("missing_field", "t")
    return obj


_AT = re.compile(r"^(?P<what>.*?)(?: - at `\$(?P<path>.*)`)?$", re.DOTALL)
_STEP = re.compile(r"\.([^.\[\]]+)|\[(\d+)\]")


def _raw_at(obj: object, path: str) -> object:
    for name, index in _STEP.findall(path):
        if name and isinstance(obj, dict):
            obj = obj.get(name)
        elif index and isinstance(obj, list) and int(index) < len(obj):
            obj = obj[int(index)]
        else:
            return None
    return obj


@functools.cache
def _fields(cls: type) -> tuple[msgspec.structs.FieldInfo, ...]:
    return msgspec.structs.fields(cls)  # resolves the annotations: once per type


def reason_for(
    data: bytes, expected: type, version: int, err: Exception | None
) -> PeerMessageError:
    """The `PeerMessageError` for a payload that did not decode as message type `expected` (a
    msgspec Struct) of schema `version`: what the unpacker refuses, else the first field, in
    declaration order, that is missing or breaks its type's rules. `err` is msgspec's error."""
    obj = unpack(data, version)
    name = expected.__name__
    if obj["t"] != name:
        return _fail("wrong_type", f"t (expected {name!r})", obj["t"])
    for field in _fields(expected):
        path = f"{name}.{field.name}"
        if field.name not in obj:
            if not field.required and expected.__name__ in OPTIONAL_ON_WIRE:
                continue
            return PeerMessageError("missing_field", path)
        try:
            msgspec.convert(obj[field.name], field.type, strict=True)
        except msgspec.ValidationError as bad:
            return _field_reason(str(bad), obj[field.name], path)
    # msgpack read it and every field is valid, msgspec did not (a non-string key, say)
    return PeerMessageError("malformed", f"{type(err).__name__}: {str(err)[:80]}")


def _field_reason(error: str, raw: object, path: str) -> PeerMessageError:
    match = _AT.match(error)
    what, at = (match["what"], match["path"] or "") if match else (error, "")
    value = _raw_at(raw, at)
    if "of length <=" in what:
        return PeerMessageError("oversized", f"{path}: {what}")
    if ", got" in what:  # "Expected `float`, got `str`", "Expected `array` of length 3, got 2"
        return _fail("wrong_type", path + at, value)
    if isinstance(value, float) and value - value != 0.0:  # a float field's finite bounds
        return _fail("non_finite", path + at, value)
    if what.startswith("Invalid enum value") or what.startswith("Expected `"):
        return _fail("out_of_range", path + at, value)
    return _fail("wrong_type", path + at, value)
