"""Key expressions: one module builds them, parsing inverts building, bad keys are peer errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from protocol.errors import ConfigError, PeerMessageError
from protocol.keys import Keys

KEYS = Keys("test-swarm_1")


def test_layout() -> None:
    assert KEYS.prefix == "skyflock/test-swarm_1"
    assert KEYS.peer((1, -3, 0), 7) == "skyflock/test-swarm_1/peer/1/-3/0/7"
    assert KEYS.peer_cell_sub((-1, 2, -30)) == "skyflock/test-swarm_1/peer/-1/2/-30/*"
    assert KEYS.peer_all() == "skyflock/test-swarm_1/peer/**"
    assert KEYS.vehicle_state(4) == "skyflock/test-swarm_1/vehicle/4/state"
    assert KEYS.vehicle_cmd(4) == "skyflock/test-swarm_1/vehicle/4/cmd"
    assert KEYS.vehicle_cmd_all() == "skyflock/test-swarm_1/vehicle/*/cmd"
    assert KEYS.mission() == "skyflock/test-swarm_1/mission"
    assert KEYS.world_control() == "skyflock/test-swarm_1/control/world"
    assert KEYS.operator_control() == "skyflock/test-swarm_1/control/operator"
    assert KEYS.control_all() == "skyflock/test-swarm_1/control/*"
    assert KEYS.alive(12) == "skyflock/test-swarm_1/alive/12"
    assert KEYS.alive_all() == "skyflock/test-swarm_1/alive/*"
    assert KEYS.monitor() == "skyflock/test-swarm_1/monitor/*"


def test_numpy_ints_are_accepted() -> None:
    cell = np.array([2, -1, 0], dtype=np.int64)
    assert KEYS.peer(cell, np.int64(5)) == KEYS.peer((2, -1, 0), 5)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "a b", "ä", "a$b", "#", "a?"])
def test_bad_swarm_names_are_config_errors(bad: str) -> None:
    with pytest.raises(ConfigError) as info:
        Keys(bad)
    assert info.value.path == "--swarm"
    assert info.value.got == bad


def test_bad_values_are_refused_when_building() -> None:
    for call in (
        lambda: KEYS.peer((0, 0, 0), -1),
        lambda: KEYS.peer((0, 0), 1),
        lambda: KEYS.peer((0.5, 0, 0), 1),  # type: ignore[arg-type]
        lambda: KEYS.vehicle_cmd(True),
        lambda: KEYS.alive(-2),
    ):
        with pytest.raises(ValueError):
            call()


cells = st.tuples(*[st.integers(-(2**63) + 1, 2**63 - 1)] * 3)
ids = st.integers(0, 2**63 - 1)


@given(cells, ids)
def test_parse_peer_inverts_peer(cell: tuple[int, int, int], agent_id: int) -> None:
    assert KEYS.parse_peer(KEYS.peer(cell, agent_id)) == (cell, agent_id)


@given(ids)
def test_parse_vehicle_cmd_and_alive_invert_building(i: int) -> None:
    assert KEYS.parse_vehicle_cmd(KEYS.vehicle_cmd(i)) == i
    assert KEYS.parse_alive(KEYS.alive(i)) == i


@pytest.mark.parametrize(
    "key",
    [
        "skyflock/test-swarm_1/peer/1/2/3",
        "skyflock/test-swarm_1/peer/1/2/3/4/5",
        "skyflock/test-swarm_1/peer/1/2/3/-4",
        "skyflock/test-swarm_1/peer/01/2/3/4",
        "skyflock/test-swarm_1/peer/-0/2/3/4",
        "skyflock/test-swarm_1/peer/+1/2/3/4",
        "skyflock/test-swarm_1/peer/1/2/3/*",
        "skyflock/test-swarm_1/peer/1/2/3/x",
        "skyflock/test-swarm_1/peer/1/2/3/9223372036854775808",  # beyond int64
        "skyflock/test-swarm_1/peer/1/2/3/" + "9" * 5000,
        "skyflock/other/peer/1/2/3/4",
        "/skyflock/test-swarm_1/peer/1/2/3/4",
        "skyflock/test-swarm_1/peer/1/2/3/4/",
        "",
    ],
)
def test_bad_peer_keys(key: str) -> None:
    with pytest.raises(PeerMessageError) as info:
        KEYS.parse_peer(key)
    assert info.value.reason == "bad_key"


@pytest.mark.parametrize(
    "key",
    [
        "skyflock/test-swarm_1/vehicle/3/state",
        "skyflock/test-swarm_1/vehicle/-3/cmd",
        "skyflock/test-swarm_1/vehicle/*/cmd",
        "skyflock/test-swarm_1/alive/3",
        "skyflock/other/vehicle/3/cmd",
    ],
)
def test_bad_vehicle_cmd_keys(key: str) -> None:
    with pytest.raises(PeerMessageError) as info:
        KEYS.parse_vehicle_cmd(key)
    assert info.value.reason == "bad_key"


@pytest.mark.parametrize(
    "key", ["skyflock/test-swarm_1/alive/x", "skyflock/test-swarm_1/alive/1/2", "x", 3]
)
def test_bad_alive_keys(key: object) -> None:
    with pytest.raises(PeerMessageError) as info:
        KEYS.parse_alive(key)  # type: ignore[arg-type]
    assert info.value.reason == "bad_key"


@given(st.text(max_size=80))
def test_parsing_any_text_raises_only_bad_key(key: str) -> None:
    for parse in (KEYS.parse_peer, KEYS.parse_vehicle_cmd, KEYS.parse_alive):
        try:
            parse(key)
        except PeerMessageError as err:
            assert err.reason == "bad_key"


def test_swarms_do_not_share_keys() -> None:
    a, b = Keys("a"), Keys("b")
    assert a.peer((0, 0, 0), 1) != b.peer((0, 0, 0), 1)
    assert Keys("a") == a and hash(Keys("a")) == hash(a)
