"""The autopilots' fence over MAVLink: the parameters, the breach and its action, both flavours.

The simulated autopilot's side with exact replies (the messages packed and parsed as real
MAVLink bytes), then the agent's MAVLink vehicle against it on a fake clock over memory links
(the `Rig` of tests/test_mavlink_vehicle.py): the fence read before the takeoff, an unreadable
one, an agent that flies towards the fence, and a vehicle pushed through it.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import pytest
from test_mavlink_rules import GCS, ORIGIN, received

from protocol.mavlink import (
    ARDUPILOT,
    COPTER_MODES,
    PX4,
    PX4_AUTO_LOITER,
    PX4_AUTO_RTL,
    M,
    memory_pair,
)
from protocol.mavlink_fence import (
    FENCE_PARAMS,
    FenceAction,
    FenceLimits,
    decode_param,
    fence_limits,
    fence_params,
)
from protocol.scenario import VehicleConfig
from world.autopilot import PROFILES, Autopilot, Fleet, FleetFlight
from world.kinematics import VehicleLimits
from world.mavlink_fence import AutopilotFence

COPTER_FENCE = {
    "FENCE_ENABLE": 1,
    "FENCE_TYPE": 1 | 2 | 8,
    "FENCE_ACTION": 1,
    "FENCE_ALT_MAX": 12.5,
    "FENCE_ALT_MIN": 3.0,
    "FENCE_RADIUS": 40.0,
    "FENCE_MARGIN": 1.5,
}
PX4_FENCE = {"GF_ACTION": 3, "GF_MAX_HOR_DIST": 40.0, "GF_MAX_VER_DIST": 12.5}
FENCES = {ARDUPILOT: COPTER_FENCE, PX4: PX4_FENCE}
RTL = {ARDUPILOT: COPTER_MODES["RTL"], PX4: PX4_AUTO_RTL}


def read(name: str, index: int = -1) -> Any:
    return received(GCS.param_request_read_encode(1, 1, name.encode("ascii"), index))


def param_set(name: str, raw: float, kind: int) -> Any:
    return received(GCS.param_set_encode(1, 1, name.encode("ascii"), raw, kind))


def values(ap: Autopilot, msg: Any) -> list[dict[str, Any]]:
    out = []
    for reply in ap.handle(msg, 1.0, np.zeros(3)):
        (parsed,) = M.MAVLink(None).parse_buffer(reply.pack(M.MAVLink(None, srcSystem=1)))
        out.append(parsed.to_dict())
    return out


def autopilot(flavour: str, fence: dict[str, float] | None = None) -> Autopilot:
    return Autopilot(
        0, PROFILES[flavour], ORIGIN, np.zeros(3), fence=AutopilotFence.of(flavour, fence)
    )


# The parameters -----------------------------------------------------------------------------


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_the_fence_parameters_read_back_exactly(flavour: str) -> None:
    ap = autopilot(flavour, FENCES[flavour])
    specs = FENCE_PARAMS[flavour]
    for index, spec in enumerate(specs):
        (got,) = values(ap, read(spec.name))
        assert got["param_id"] == spec.name and got["param_index"] == index
        assert got["param_count"] == len(specs) and got["param_type"] == spec.type
        assert decode_param(flavour, got["param_type"], got["param_value"]) == float(
            FENCES[flavour][spec.name]
        )
        assert values(ap, read("", index)) == [got]  # by index: the same answer
    listed = values(ap, received(GCS.param_request_list_encode(1, 1)))
    assert [v["param_id"] for v in listed] == [s.name for s in specs]
    assert values(ap, read("NO_SUCH_PARAM")) == []  # neither flavour answers an unknown id
    assert values(ap, read("", len(specs))) == []


def test_integer_parameters_travel_as_each_flavour_encodes_them() -> None:
    (copter,) = values(autopilot(ARDUPILOT, COPTER_FENCE), read("FENCE_ACTION"))
    assert copter["param_value"] == 1.0  # cast to the float
    (px4,) = values(autopilot(PX4, PX4_FENCE), read("GF_ACTION"))
    assert struct.pack("<f", px4["param_value"]) == struct.pack("<i", 3)  # its bytes
    assert px4["param_type"] == M.MAV_PARAM_TYPE_INT32


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_param_set_changes_the_fence_and_answers_the_new_value(flavour: str) -> None:
    ap = autopilot(flavour)
    assert not ap.fence.limits().any  # both flavours ship with the fence off  # type: ignore[union-attr]
    for name, value in FENCES[flavour].items():
        spec = next(s for s in FENCE_PARAMS[flavour] if s.name == name)
        raw = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        wire = raw if spec.integer and flavour == PX4 else float(value)
        (got,) = values(ap, param_set(name, wire, spec.type))
        assert decode_param(flavour, spec.type, got["param_value"]) == float(value)
    assert ap.fence.limits() == fence_limits(flavour, FENCES[flavour])  # type: ignore[union-attr]
    assert values(ap, param_set("NO_SUCH_PARAM", 1.0, M.MAV_PARAM_TYPE_REAL32)) == []


def test_the_parameters_mean_what_the_flavours_document() -> None:
    copter = fence_limits(ARDUPILOT, COPTER_FENCE)
    assert copter == FenceLimits(12.5, 3.0, 40.0, 1.5, FenceAction.RTL)
    assert not fence_limits(ARDUPILOT, {**COPTER_FENCE, "FENCE_ENABLE": 0}).any
    only_ceiling = fence_limits(ARDUPILOT, {**COPTER_FENCE, "FENCE_TYPE": 1})
    assert (only_ceiling.ceiling_m, only_ceiling.floor_m, only_ceiling.radius_m) == (
        12.5,
        None,
        None,
    )
    px4 = fence_limits(PX4, PX4_FENCE)
    assert px4 == FenceLimits(12.5, None, 40.0, 0.0, FenceAction.RTL)
    assert fence_limits(PX4, {**PX4_FENCE, "GF_MAX_HOR_DIST": 0.0}).radius_m is None  # 0: off
    for flavour, limits in ((ARDUPILOT, copter), (PX4, px4)):
        assert fence_limits(flavour, fence_params(flavour, limits)) == limits
    with pytest.raises(ValueError, match="px4 has no fence floor"):
        fence_params(PX4, copter)
    with pytest.raises(ValueError, match="has no fence parameter GF_ACTION"):
        AutopilotFence.of(ARDUPILOT, {"GF_ACTION": 1})


# The breach and its action -------------------------------------------------------------------


def airborne(flavour: str, fence: dict[str, float]) -> Autopilot:
    """An autopilot armed and airborne in its flight mode, holding at (0, 0, 6)."""
    ap = autopilot(flavour, fence)
    ap.armed, ap.landed = True, False
    ap.custom_mode = ap.profile.flight_mode
    ap.control(0.0, np.array([0.0, 0.0, 6.0]))
    return ap


ACTIONS = [
    (ARDUPILOT, 0, None),
    (ARDUPILOT, 1, COPTER_MODES["RTL"]),
    (ARDUPILOT, 2, COPTER_MODES["LAND"]),
    (ARDUPILOT, 3, COPTER_MODES["RTL"]),
    (ARDUPILOT, 4, COPTER_MODES["BRAKE"]),
    (ARDUPILOT, 5, COPTER_MODES["LAND"]),
    (PX4, 0, None),
    (PX4, 1, None),
    (PX4, 2, PX4_AUTO_LOITER),
    (PX4, 3, PX4_AUTO_RTL),
    (PX4, 4, None),
    (PX4, 5, PROFILES[PX4].land_mode),
]


@pytest.mark.parametrize(("flavour", "action", "mode"), ACTIONS)
def test_a_new_breach_performs_the_fence_action_once(
    flavour: str, action: int, mode: int | None
) -> None:
    key = "FENCE_ACTION" if flavour == ARDUPILOT else "GF_ACTION"
    ap = airborne(flavour, {**FENCES[flavour], key: action})
    flight = ap.custom_mode
    ap.control(1.0, np.array([0.0, 0.0, 12.4]))
    assert ap.fence_events == [] and ap.custom_mode == flight  # inside: nothing
    ap.control(1.1, np.array([0.0, 0.0, 12.6]))
    assert [(t, set(what)) for t, what, _ in ap.fence_events] == [(1.1, {"ceiling"})]
    assert ap.custom_mode == (flight if mode is None else mode)
    assert ap.counts["fence_breach"] == 1
    ap.custom_mode = flight  # the companion takes it back while still past the ceiling
    ap.control(1.2, np.array([0.0, 0.0, 12.7]))
    assert len(ap.fence_events) == 1 and ap.custom_mode == flight  # acted once
    ap.control(1.3, np.array([0.0, 0.0, 11.0]))  # back inside: the breach is cleared
    ap.control(1.4, np.array([30.0, 30.0, 11.0]))  # 42 m from home: a new breach
    assert [set(what) for _, what, _ in ap.fence_events] == [{"ceiling"}, {"radius"}]


def test_arducopter_lands_when_far_past_the_fence_and_arms_its_floor_on_reaching_it() -> None:
    ap = airborne(ARDUPILOT, {**COPTER_FENCE, "FENCE_ALT_MIN": 8.0})
    ap.control(1.0, np.array([0.0, 0.0, 7.0]))  # below the floor, never above it yet
    assert ap.fence_events == []
    ap.control(1.1, np.array([0.0, 0.0, 9.0]))
    ap.control(1.2, np.array([0.0, 0.0, 7.9]))
    assert [set(w) for _, w, _ in ap.fence_events] == [{"floor"}]
    assert ap.custom_mode == COPTER_MODES["RTL"]
    far = airborne(ARDUPILOT, COPTER_FENCE)
    far.control(1.0, np.array([141.0, 0.0, 6.0]))  # 101 m past the circle: give up, land
    assert far.custom_mode == COPTER_MODES["LAND"]


def test_no_fence_action_on_the_ground_or_while_disarmed() -> None:
    ap = autopilot(ARDUPILOT, {**COPTER_FENCE, "FENCE_ALT_MAX": -1.0})
    ap.control(0.0, np.zeros(3))
    assert ap.fence_events == []


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_the_return_flies_home_inside_the_altitude_limits_and_lands(flavour: str) -> None:
    link, _ = memory_pair((1, 1), (1, M.MAV_COMP_ID_ONBOARD_COMPUTER))
    fleet = Fleet(
        [flavour], [link], ORIGIN, np.zeros((1, 3)), sensor_range_m=15.0, fence={0: FENCES[flavour]}
    )
    flight = FleetFlight(fleet, VehicleLimits.from_config(VehicleConfig()), 0.02)
    ap = fleet.autopilots[0]
    ap.armed, ap.landed, ap.custom_mode = True, False, ap.profile.flight_mode
    flight.pos[0] = [25.0, 25.0, 13.0]  # 35 m out, 0.5 m above the ceiling
    flight.step(link_down=True)
    assert ap.custom_mode == RTL[flavour]
    low = 12.5 - fence_limits(flavour, FENCES[flavour]).margin_m  # the ceiling less the margin
    over_home_z = None
    for _ in range(5000):
        flight.step(link_down=True)
        if over_home_z is None and np.hypot(*flight.pos[0, :2]) <= 1.0:
            over_home_z = float(flight.pos[0, 2])
        if ap.landed:
            break
    assert over_home_z == pytest.approx(low, abs=0.2)  # came home at the ceiling less the margin
    assert ap.landed and not ap.armed and ap.custom_mode == RTL[flavour]
    assert np.hypot(*flight.pos[0, :2]) <= 1.0 and flight.pos[0, 2] <= 0.05  # down
