"""The wire contract: exact round trips, the layout any msgpack client sees, every error reason."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from protocol.errors import PeerMessageError
from protocol.limits import MAX_OBSTACLE_PARTS
from protocol.messages import (
    FORMATIONS,
    MAX_MESSAGE_BYTES,
    MESSAGE_TYPES,
    REASONS,
    RUN_STATES,
    SCHEMA_VERSION,
    STATUSES,
    AgentBroadcast,
    AgentStatus,
    Message,
    Mission,
    RunControl,
    VehicleState,
    VelocityCommand,
    decode,
    decode_any,
    encode,
    wire_fields,
)
from protocol.types import Mode

replace = msgspec.structs.replace


def fields(msg: Any) -> tuple[msgspec.structs.FieldInfo, ...]:
    return msgspec.structs.fields(msg)


BROADCAST = AgentBroadcast(
    sender=3,
    seq=41,
    tick=7,
    stamp_s=1.25,
    pos_m=(1.0, -2.5, 10.0),
    vel_m_s=(0.5, 0.0, -0.25),
    error_m=(0.125, 0.0, 0.0),
    centre_m=(4.0, 5.0, 10.0),
    heading_rad=0.75,
    mode=1,
    structure_ok=True,
    formed=False,
    status="ok",
    obstacles=((2, 3.0, 4.0, 5.0),),
)

EXAMPLES: list[Message] = [
    BROADCAST,
    VehicleState(3, 9, 7, 0.35, (1.0, 2.0, 3.0), (0.0, 0.0, 1.0), ((0, 1.5, 2.5, 3.5),)),
    VehicleState(0, 0, 0, 0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    VelocityCommand(3, 9, 7, 0.35, (1.0, 0.0, 0.0), 0, (2.0, 2.0, 3.0), (0.0, 1.0, 2.0), -1.5),
    Mission(seq=1, formation="circle", spacing_m=4.0, destination_m=(100.0, 0.0, 20.0)),
    Mission(seq=2),
    RunControl(seq=5, state="running", tick=12, stamp_s=0.6),
    RunControl(seq=6, state="done", tick=13, stamp_s=0.65),
    AgentStatus(4, 30, 12, 0.6, 0, 0.25, 3, 9, 120, 2, 5, 1, "degraded"),
]


def wire(msg: Any) -> dict[Any, Any]:
    """What a plain msgpack client reads."""
    out: dict[Any, Any] = msgpack.unpackb(encode(msg), raw=False)
    return out


def pack(obj: Any) -> bytes:
    data: bytes = msgpack.packb(obj, use_bin_type=True)
    return data


def reason(data: bytes, expected: type = AgentBroadcast) -> str:
    with pytest.raises(PeerMessageError) as info:
        decode(data, expected)
    assert info.value.reason in REASONS
    return info.value.reason


def tampered(**changes: Any) -> bytes:
    """The broadcast's wire map with `changes` applied (a value of ... deletes the key)."""
    obj = wire(BROADCAST)
    for key, value in changes.items():
        if value is ...:
            del obj[key]
        else:
            obj[key] = value
    return pack(obj)


# --- round trips and layout ----------------------------------------------------------------------


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_every_type_round_trips_exactly(msg: Any) -> None:
    data = encode(msg)
    assert decode(data, type(msg)) == msg
    assert decode_any(data) == msg
    assert type(decode_any(data)) is type(msg)


def test_wire_fields_are_the_struct_fields() -> None:
    for name, cls in MESSAGE_TYPES.items():
        assert name == cls.__name__
        assert wire_fields(cls) == tuple(f.name for f in fields(cls))


def test_a_third_party_msgpack_client_reads_the_broadcast_as_a_plain_map() -> None:
    obj = msgpack.unpackb(encode(BROADCAST), raw=False)
    assert obj == {
        "v": 2,
        "t": "AgentBroadcast",
        "sender": 3,
        "seq": 41,
        "tick": 7,
        "stamp_s": 1.25,
        "pos_m": [1.0, -2.5, 10.0],
        "vel_m_s": [0.5, 0.0, -0.25],
        "error_m": [0.125, 0.0, 0.0],
        "centre_m": [4.0, 5.0, 10.0],
        "heading_rad": 0.75,
        "mode": 1,
        "structure_ok": True,
        "formed": False,
        "status": "ok",
        "obstacles": [[2, 3.0, 4.0, 5.0]],
    }
    assert list(obj) == ["v", "t", *wire_fields(AgentBroadcast)]
    assert all(type(x) is float for x in obj["pos_m"])  # float64 even for whole numbers


def test_exact_bytes_of_a_run_control() -> None:
    data = encode(RunControl(seq=5, state="done", tick=12, stamp_s=0.5))
    assert data == (
        b"\x86"  # map of 6
        b"\xa1v\x02"
        b"\xa1t\xaaRunControl"
        b"\xa3seq\x05"
        b"\xa5state\xa4done"
        b"\xa4tick\x0c"
        b"\xa7stamp_s\xcb\x3f\xe0\x00\x00\x00\x00\x00\x00"
    )


def test_encode_coerces_numpy_and_enums_to_wire_types() -> None:
    msg = replace(
        BROADCAST,
        sender=np.int64(3),  # type: ignore[arg-type]
        pos_m=np.array([1.0, -2.5, 10.0]),  # type: ignore[arg-type]
        heading_rad=np.float32(0.75),  # type: ignore[arg-type]
        mode=Mode.AVOIDANCE,
        structure_ok=np.bool_(True),  # type: ignore[arg-type]
    )
    assert encode(msg) == encode(BROADCAST)
    assert decode(encode(msg), AgentBroadcast) == BROADCAST


def test_decoded_enums_are_the_project_enums() -> None:
    assert decode(encode(BROADCAST), AgentBroadcast).mode is Mode.AVOIDANCE
    mission = decode(encode(EXAMPLES[4]), Mission)
    assert mission.formation == "circle"


def test_mission_optional_fields_may_be_nil_or_absent() -> None:
    assert decode(pack({"v": 2, "t": "Mission", "seq": 4}), Mission) == Mission(seq=4)
    nil = {"v": 2, "t": "Mission", "seq": 4, "formation": None, "destination_m": None}
    assert decode(pack(nil), Mission) == Mission(seq=4)


def test_unknown_keys_are_tolerated() -> None:
    data = tampered(battery_pct=73.5, extra={"nested": [1, 2, float("nan")]})
    assert decode(data, AgentBroadcast) == BROADCAST


def test_int_is_accepted_where_a_float_is_expected() -> None:
    got = decode(tampered(stamp_s=2, pos_m=[1, 2, 3]), AgentBroadcast)
    assert got.stamp_s == 2.0 and type(got.stamp_s) is float
    assert got.pos_m == (1.0, 2.0, 3.0) and all(type(x) is float for x in got.pos_m)


# --- every error reason, from a crafted payload -------------------------------------------------


def test_truncated_msgpack_is_malformed() -> None:
    assert reason(encode(BROADCAST)[:-5]) == "malformed"


def test_not_msgpack_at_all_is_malformed() -> None:
    assert reason(b"\xc1") == "malformed"
    assert reason(b"") == "malformed"
    assert reason(encode(BROADCAST) + b"\x00") == "malformed"  # trailing bytes


def test_a_list_instead_of_a_map_is_malformed() -> None:
    assert reason(pack([1, "AgentBroadcast"])) == "malformed"


def test_schema_version_other_or_missing() -> None:
    assert reason(tampered(v=3)) == "schema_version"
    assert reason(tampered(v=1)) == "schema_version"
    assert reason(tampered(v=...)) == "schema_version"
    assert reason(tampered(v=True)) == "schema_version"


def test_wrong_type_name() -> None:
    assert reason(tampered(t="VehicleState")) == "wrong_type"
    assert reason(encode(EXAMPLES[1])) == "wrong_type"  # a VehicleState read as a broadcast
    with pytest.raises(PeerMessageError) as info:
        decode_any(tampered(t="Nope"))
    assert info.value.reason == "wrong_type"


def test_missing_type_name() -> None:
    assert reason(tampered(t=...)) == "missing_field"


def test_fields_with_a_default_are_still_required_on_the_wire() -> None:
    assert reason(tampered(obstacles=...)) == "missing_field"
    cmd = wire(EXAMPLES[3])
    del cmd["route_done"]
    assert reason(pack(cmd), VelocityCommand) == "missing_field"
    assert reason(pack({"v": 2, "t": "Mission"}), Mission) == "missing_field"  # seq has no default


def test_missing_pos_is_missing_field() -> None:
    with pytest.raises(PeerMessageError) as info:
        decode(tampered(pos_m=...), AgentBroadcast)
    assert info.value.reason == "missing_field"
    assert "pos_m" in info.value.detail


def test_mode_seven_is_out_of_range() -> None:
    assert reason(tampered(mode=7)) == "out_of_range"


def test_nan_in_velocity_is_non_finite() -> None:
    assert reason(tampered(vel_m_s=[0.0, float("nan"), 0.0])) == "non_finite"
    assert reason(tampered(stamp_s=float("inf"))) == "non_finite"
    assert reason(tampered(obstacles=[[0, 1.0, -math.inf, 0.0]])) == "non_finite"


def test_two_element_vector_is_wrong_type() -> None:
    assert reason(tampered(pos_m=[1.0, 2.0])) == "wrong_type"


def test_sixty_five_obstacles_are_oversized() -> None:
    many = [[i, 0.0, 0.0, 0.0] for i in range(MAX_OBSTACLE_PARTS + 1)]
    assert reason(tampered(obstacles=many)) == "oversized"
    assert (
        decode(tampered(obstacles=many[:MAX_OBSTACLE_PARTS]), AgentBroadcast).obstacles[-1][0] == 63
    )


def test_seventy_kilobyte_payload_is_oversized() -> None:
    data = tampered(padding="x" * 70_000)
    assert len(data) > MAX_MESSAGE_BYTES
    assert reason(data) == "oversized"


def test_hostile_array_header_is_refused_without_allocating() -> None:
    # an array claiming 2**32 - 1 elements in a 5-byte payload
    assert reason(b"\xdd\xff\xff\xff\xff") == "oversized"


def test_bool_for_seq_is_wrong_type() -> None:
    assert reason(tampered(seq=True)) == "wrong_type"
    assert reason(tampered(seq=3.0)) == "wrong_type"
    assert reason(tampered(structure_ok=1)) == "wrong_type"


def test_other_range_rules() -> None:
    assert reason(tampered(sender=-1)) == "out_of_range"
    assert reason(tampered(seq=2**64 - 1)) == "out_of_range"  # beyond int64
    assert reason(tampered(status="fine")) == "out_of_range"
    assert reason(tampered(obstacles=[[-2, 0.0, 0.0, 0.0]])) == "out_of_range"
    run = {"v": 2, "t": "RunControl", "seq": 1, "state": "paused", "tick": 0, "stamp_s": 0.0}
    assert reason(pack(run), RunControl) == "out_of_range"
    mission = {"v": 2, "t": "Mission", "seq": 1}
    assert reason(pack({**mission, "formation": "square"}), Mission) == "out_of_range"
    assert reason(pack({**mission, "spacing_m": 0.0}), Mission) == "out_of_range"
    assert reason(pack({**mission, "spacing_m": -1}), Mission) == "out_of_range"


def test_nil_for_a_required_field_is_wrong_type() -> None:
    assert reason(tampered(pos_m=None)) == "wrong_type"


def test_encode_refuses_what_a_peer_would_drop() -> None:
    with pytest.raises(ValueError, match="non_finite"):
        encode(replace(BROADCAST, pos_m=(0.0, float("nan"), 0.0)))
    with pytest.raises(ValueError, match="oversized"):
        encode(replace(BROADCAST, obstacles=((0, 0.0, 0.0, 0.0),) * (MAX_OBSTACLE_PARTS + 1)))
    with pytest.raises(ValueError, match="out_of_range"):
        encode(replace(BROADCAST, status="fine"))
    with pytest.raises(ValueError):
        encode(replace(BROADCAST, pos_m=(0.0, 1.0)))  # type: ignore[arg-type]


# --- Hypothesis ----------------------------------------------------------------------------------

finite = st.floats(allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)
count = st.integers(min_value=0, max_value=2**63 - 1)
obstacles = st.lists(st.tuples(count, finite, finite, finite), max_size=MAX_OBSTACLE_PARTS).map(
    tuple
)
mode = st.sampled_from([0, 1])

messages = st.one_of(
    st.builds(
        AgentBroadcast,
        sender=count,
        seq=count,
        tick=count,
        stamp_s=finite,
        pos_m=vec3,
        vel_m_s=vec3,
        error_m=vec3,
        centre_m=vec3,
        heading_rad=finite,
        mode=mode,
        structure_ok=st.booleans(),
        formed=st.booleans(),
        status=st.sampled_from(sorted(STATUSES)),
        obstacles=obstacles,
    ),
    st.builds(VehicleState, count, count, count, finite, vec3, vec3, obstacles),
    st.builds(VelocityCommand, count, count, count, finite, vec3, mode, vec3, vec3, finite),
    st.builds(
        Mission,
        count,
        st.none() | st.sampled_from(sorted(FORMATIONS)),
        st.none() | st.floats(min_value=0.0, exclude_min=True, allow_infinity=False),
        st.none() | vec3,
    ),
    st.builds(RunControl, count, st.sampled_from(sorted(RUN_STATES)), count, finite),
    st.builds(
        AgentStatus,
        *([count] * 3),
        finite,
        mode,
        finite,
        *([count] * 6),
        st.sampled_from(sorted(STATUSES)),
    ),
)

msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**63), max_value=2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner),
    max_leaves=30,
)


def same_bits(a: Any, b: Any) -> bool:
    """Equality that also tells 0.0 from -0.0 (an exact round trip keeps the sign)."""
    if isinstance(a, float):
        return isinstance(b, float) and math.copysign(1.0, a) == math.copysign(1.0, b) and a == b
    if isinstance(a, tuple):
        return len(a) == len(b) and all(same_bits(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)


def test_the_strategies_cover_every_message_type() -> None:
    assert {type(m) for m in EXAMPLES} == set(MESSAGE_TYPES.values())
    assert len(messages.original_strategies) == len(MESSAGE_TYPES)  # type: ignore[attr-defined]


def plain(value: Any) -> Any:
    """A field value as a msgpack client reads it (tuples as lists, enums as their values)."""
    if isinstance(value, tuple):
        return [plain(v) for v in value]
    return value.value if hasattr(value, "value") else value


@settings(max_examples=300)
@given(messages)
def test_the_wire_is_a_plain_msgpack_map(msg: Any) -> None:
    obj = msgpack.unpackb(encode(msg), raw=False)
    assert type(obj) is dict
    assert list(obj) == ["v", "t", *wire_fields(type(msg))]
    assert (obj["v"], obj["t"]) == (SCHEMA_VERSION, type(msg).__name__)
    for f in fields(msg):
        assert obj[f.name] == plain(getattr(msg, f.name)), f.name
    assert msgpack.packb(obj, use_bin_type=True) == encode(
        msg
    )  # a client re-encodes it bit-exactly


@settings(max_examples=300)
@given(messages)
def test_random_valid_messages_round_trip_exactly(msg: Any) -> None:
    got = decode(encode(msg), type(msg))
    assert got == msg
    assert all(same_bits(getattr(got, f.name), getattr(msg, f.name)) for f in fields(msg))
    assert decode_any(encode(msg)) == msg


def expect_peer_error(data: bytes) -> None:
    for expected in MESSAGE_TYPES.values():
        try:
            decode(data, expected)
        except PeerMessageError as err:
            assert err.reason in REASONS
    try:
        decode_any(data)
    except PeerMessageError as err:
        assert err.reason in REASONS


@settings(max_examples=500)
@given(st.binary(max_size=200))
def test_random_bytes_raise_only_peer_message_errors(data: bytes) -> None:
    expect_peer_error(data)


@settings(max_examples=300)
@given(msgpack_values)
def test_random_msgpack_objects_raise_only_peer_message_errors(obj: Any) -> None:
    expect_peer_error(pack(obj))


@settings(max_examples=300)
@given(st.sampled_from(EXAMPLES), st.data())
def test_valid_maps_with_one_field_replaced_raise_only_peer_message_errors(
    msg: Any, data: st.DataObject
) -> None:
    obj = wire(msg)
    key = data.draw(st.sampled_from(sorted(obj)))
    obj[key] = data.draw(msgpack_values)
    expect_peer_error(pack(obj))


@settings(max_examples=200)
@given(st.sampled_from(EXAMPLES), st.data())
def test_corrupted_valid_messages_raise_only_peer_message_errors(
    msg: Any, data: st.DataObject
) -> None:
    raw = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(st.integers(0, len(raw) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(raw)))
    expect_peer_error(bytes(raw[:cut]))


def test_deep_nesting_is_malformed_not_a_crash() -> None:
    assert reason(b"\x91" * 60_000 + b"\xc0") in {"malformed", "oversized"}


def test_schema_version_constant() -> None:
    assert SCHEMA_VERSION == 2  # 2: run control split into control/world and control/operator


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_a_message_of_the_previous_schema_version_is_rejected(msg: Any) -> None:
    old = {**msgpack.unpackb(encode(msg), raw=False), "v": 1}
    assert reason(msgpack.packb(old), type(msg)) == "schema_version"


@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_decoded_messages_equal_constructed_ones(msg: Any) -> None:
    """`decode` fills frozen instances directly: they must equal, hash and print like ones
    built by their __init__ (which is why no message type may have a __post_init__)."""
    back = decode(encode(msg), type(msg))
    assert back == msg and hash(back) == hash(msg)
    assert repr(back) == repr(decode(encode(back), type(msg)))
    assert not hasattr(type(msg), "__post_init__")
