"""The autopilots' fence over MAVLink: the parameters, the breach and its action, both flavours.

The simulated autopilot's side with exact replies (the messages packed and parsed as real
MAVLink bytes), then the agent's MAVLink vehicle against it on a fake clock over memory links
(the `Rig` of tests/test_mavlink_vehicle.py): the fence read before the takeoff, an unreadable
one, an agent that flies towards the fence, and a vehicle pushed through it.
"""

from __future__ import annotations

import logging
import struct
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from test_mavlink_rules import GCS, ORIGIN, received
from test_mavlink_vehicle import Rig, scenario

from agent.fence import Fence, limit_command
from agent.mavlink_fence import AutopilotFence as AutopilotFenceWorld
from agent.mavlink_fence import combine
from agent.mavlink_fence_read import PARAM_TRIES
from agent.mavlink_phase import Phase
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
    FenceItem,
    FenceLimits,
    FenceZone,
    decode_param,
    fence_limits,
    fence_params,
    items_of,
    zones_of,
)
from protocol.messages import VelocityCommand
from protocol.scenario import FenceVolume, FenceVolumeKind, VehicleConfig
from world.autopilot import PROFILES, Autopilot, Fleet, FleetFlight, fleet_on
from world.kinematics import VehicleLimits
from world.mavlink_fence import AutopilotFence
from world.mavlink_fleet import set_zones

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
    assert px4 == FenceLimits(12.5, None, 40.0, 0.0, FenceAction.RTL, items=True)  # always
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


# The agent's MAVLink vehicle against it, on the fake clock -----------------------------------


def fenced_rig(flavour: str, fence: dict[str, float]) -> Rig:
    rig = Rig(flavour)
    rig.ap.fence = AutopilotFence.of(flavour, fence)
    return rig


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_the_vehicle_reads_its_autopilots_fence_before_the_takeoff(flavour: str) -> None:
    rig = fenced_rig(flavour, FENCES[flavour])
    rig.prepare()
    f = rig.v.fence
    assert f is not None and f.limits == fence_limits(flavour, FENCES[flavour])
    margin = f.limits.margin_m
    assert f.home_enu_m == (0.0, 0.0, 0.0)
    assert f.ceiling_z_m == pytest.approx(12.5 - margin)
    assert f.radius_m == pytest.approx(40.0 - margin)
    assert f.floor_z_m == (pytest.approx(3.0 + margin) if flavour == ARDUPILOT else None)
    reads = [k for _, k in rig.sent if k == "PARAM_REQUEST_READ"]
    assert len(reads) == len(FENCE_PARAMS[flavour])  # each once: every one was answered
    assert rig.v.phase is Phase.FLYING


def test_an_autopilot_with_its_fence_off_gives_no_fence() -> None:
    rig = Rig(ARDUPILOT)  # FENCE_ENABLE 0, the default
    rig.prepare()
    assert rig.v.fence is None and rig.v.phase is Phase.FLYING


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_an_unreadable_fence_is_logged_and_the_mission_flies_on(
    flavour: str, caplog: pytest.LogCaptureFixture
) -> None:
    rig = fenced_rig(flavour, FENCES[flavour])
    rig.ap.fence.handle = lambda msg: []  # type: ignore[union-attr, method-assign]
    with caplog.at_level(logging.WARNING, logger="agent.mavlink_fence"):
        start = rig.t()
        rig.prepare()
    name = FENCE_PARAMS[flavour][0].name
    assert f"the autopilot's fence is unreadable (no PARAM_VALUE for {name}" in caplog.text
    assert "flying with the mission's fence only" in caplog.text
    assert rig.v.fence is None and rig.v.phase is Phase.FLYING  # it flies anyway
    reads = [t for t, k in rig.sent if k == "PARAM_REQUEST_READ" and t >= start]
    assert len(reads) == PARAM_TRIES * len(FENCE_PARAMS[flavour])
    mission = Fence.from_scenario(scenario())
    assert combine(mission, rig.v.fence) is mission


def fly_limited(rig: Rig, fence: Fence, seconds: float, want: tuple[float, float, float]) -> None:
    """The agent's loop with its own constraint: each tick, `want` limited by `fence`."""
    end = rig.t() + seconds
    pos = rig.flight.pos[0].copy()
    while rig.t() < end:
        state = rig.v.poll()
        if state is not None:
            pos = np.asarray(state.pos_m)
        cmd, _ = limit_command(fence, pos[None], np.array([want]))
        vel = tuple(map(float, cmd[0]))
        rig.v.command(VelocityCommand(0, 1, 0, 0.0, vel, 0, (0.0,) * 3, (0.0,) * 3, 0.0))  # type: ignore[arg-type]
        rig.clock.sleep(rig.v.dt_s)


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
@pytest.mark.parametrize("want", [(0.0, 0.0, 5.0), (6.0, 6.0, 2.0)])
def test_the_agents_own_constraint_stops_it_before_the_autopilots_fence_acts(
    flavour: str, want: tuple[float, float, float]
) -> None:
    rig = fenced_rig(flavour, FENCES[flavour])
    rig.prepare()
    fence = combine(Fence.from_scenario(scenario()), rig.v.fence)
    high, far = 0.0, 0.0
    for _ in range(10):  # 20 s towards the ceiling (and the circle), pressing on
        fly_limited(rig, fence, 2.0, want)
        high = max(high, float(rig.flight.pos[0, 2]))
        far = max(far, float(np.hypot(*rig.flight.pos[0, :2])))
    assert rig.ap.fence_events == [] and rig.ap.counts.get("fence_breach", 0) == 0
    assert rig.ap.in_flight_mode() and rig.v.phase is Phase.FLYING and rig.v.fence_actions == []
    margin = fence_limits(flavour, FENCES[flavour]).margin_m
    assert high <= 12.5 - margin  # below the autopilot's ceiling less its margin
    assert far <= 40.0 - margin
    assert high >= 12.5 - margin - 2.5  # and it did go up to it: stopped, not stuck low
    if want[0] > 0.0:
        assert far >= 40.0 - margin - 4.0


def test_the_tighter_of_both_fences() -> None:
    rig = fenced_rig(ARDUPILOT, COPTER_FENCE)
    rig.prepare()
    ap = rig.v.fence
    small = FenceVolume(FenceVolumeKind.BOX, centre_m=(0.0, 0.0, 10.0), size_m=(20.0, 20.0, 16.0))
    s = scenario()
    tight = replace(s, fence=replace(s.fence, enabled=True, keep_in=(small,)))
    both = combine(Fence.from_scenario(tight), ap).geo.keep_in
    assert both is not None and (both.floor_m, both.ceiling_m) == (4.5, 11.0)  # autopilot's
    assert np.abs(both.vertices_m).max() == pytest.approx(10.0)  # the mission's box
    wide = FenceVolume(FenceVolumeKind.BOX, centre_m=(0.0, 0.0, 5.0), size_m=(500.0, 500.0, 8.0))
    loose = replace(s, fence=replace(s.fence, enabled=True, keep_in=(wide,)))
    both = combine(Fence.from_scenario(loose), ap).geo.keep_in
    assert both is not None and (both.floor_m, both.ceiling_m) == (4.5, 9.0)  # mission's top
    radii = np.hypot(both.vertices_m[:, 0], both.vertices_m[:, 1])
    assert radii.max() <= 38.5 + 1e-9 and radii.min() >= 38.5 * np.cos(np.pi / 32) - 1e-9
    alone = combine(Fence.from_scenario(s), ap).geo
    assert alone.keep_in is not None and alone.keep_in.name == "autopilot fence"
    assert alone.outside(np.array([[0.0, 0.0, 11.5], [0.0, 0.0, 10.5]])).tolist() == [True, False]


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_a_vehicle_pushed_through_the_fence_gets_the_autopilots_action_and_the_agent_says_so(
    flavour: str, caplog: pytest.LogCaptureFixture
) -> None:
    rig = fenced_rig(flavour, FENCES[flavour])
    rig.prepare()
    fence = combine(Fence.from_scenario(scenario()), rig.v.fence)
    fly_limited(rig, fence, 1.0, (0.0, 0.0, 0.0))
    pushed = rig.t()
    rig.flight.pos[0, 2] = 13.5  # a gust the vehicle could not hold against: 1 m past
    with caplog.at_level(logging.WARNING):
        fly_limited(rig, fence, 8.0, (0.0, 0.0, 1.0))
    (event,) = rig.ap.fence_events
    assert set(event[1]) == {"ceiling"} and event[2] == (
        "RTL" if flavour == ARDUPILOT else "AUTO.RTL"
    )
    assert event[0] - pushed <= 0.05  # the autopilot acts at once ...
    assert [mode for _, mode in rig.v.fence_actions] == [event[2]]  # ... and the agent says so
    assert "fence breach (ceiling of the autopilot's fence)" in caplog.text
    after = [p for t, p in rig.phases if t > pushed]
    assert after[0] is Phase.RECOVERING and after[-1] is Phase.FLYING  # taken back
    assert rig.ap.in_flight_mode()
    assert float(rig.flight.pos[0, 2]) <= 12.5  # and flown back inside by its own constraint


def test_the_scenarios_fence_sets_the_simulated_autopilots_a_backstop_beyond_it() -> None:
    keep_in = FenceVolume(
        FenceVolumeKind.BOX, centre_m=(10.0, 0.0, 20.0), size_m=(60.0, 40.0, 40.0)
    )
    s = scenario()
    fence = replace(
        s.fence,
        enabled=True,
        min_altitude_m=3.0,
        max_altitude_m=30.0,
        margin_m=1.0,
        keep_in=(keep_in,),
    )
    s = replace(s, fence=fence, agents=replace(s.agents, count=2))  # ArduPilot, PX4
    links = [memory_pair((i + 1, 1), (i + 1, 191))[0] for i in range(2)]
    copter, px4 = fleet_on(s, links).autopilots
    corners = np.array([[-20.0, -20.0], [40.0, -20.0], [40.0, 20.0], [-20.0, 20.0]])
    for ap in (copter, px4):
        far = np.hypot(*(corners - ap.home_enu_m[:2]).T).max()
        limits = ap.fence.limits()  # type: ignore[union-attr]
        assert limits.ceiling_m == 31.0 and limits.radius_m == pytest.approx(1.01 * far + 1.0)
    assert copter.fence.limits().floor_m == 2.0 and copter.fence.limits().margin_m == 1.0  # type: ignore[union-attr]
    assert copter.fence.limits().action is FenceAction.RTL  # type: ignore[union-attr]
    assert px4.fence.limits().floor_m is None  # type: ignore[union-attr]
    assert px4.fence.limits().action is FenceAction.HOLD  # type: ignore[union-attr]
    # Read back by the agent, ArduPilot's is the mission's own ceiling and floor: the tighter is
    # the mission's (the agent keeps its margin inside, the autopilot acts a margin beyond).
    ap = AutopilotFenceWorld.at_home(copter.fence.limits(), copter.home_enu_m)  # type: ignore[union-attr]
    assert (ap.floor_z_m, ap.ceiling_z_m) == (3.0, 30.0)
    # The keep-in as a fence item too: an inclusion polygon one margin outside it, which the
    # agent takes the margin off again: the mission's keep-in, exactly.
    zone = copter.fence.zones[0]  # type: ignore[union-attr]
    world = np.array(zone.vertices_m) + copter.home_enu_m[:2]
    np.testing.assert_allclose(world, [[-21.0, -21.0], [41.0, -21.0], [41.0, 21.0], [-21.0, 21.0]])
    assert copter.fence.limits().items and px4.fence.limits().items  # type: ignore[union-attr]
    read_back = AutopilotFenceWorld.at_home(
        copter.fence.limits(),  # type: ignore[union-attr]
        copter.home_enu_m,
        [FenceZone(True, vertices_m=tuple(map(tuple, world)))],
    )
    flown = combine(Fence.from_scenario(s), read_back).geo.keep_in
    assert flown is not None
    distinct = np.unique(np.round(flown.vertices_m, 6), axis=0)
    np.testing.assert_allclose(distinct, np.unique(corners, axis=0), atol=1e-6)
    unfenced = replace(s, fence=replace(s.fence, enabled=False))
    assert not any(ap.fence.limits().any for ap in fleet_on(unfenced, links).autopilots)  # type: ignore[union-attr]


# Fence items over the mission protocol -------------------------------------------------------

SQUARE = ((-30.0, -30.0), (30.0, -30.0), (30.0, 30.0), (-30.0, 30.0))
NO_FLY = ((10.0, -5.0), (20.0, -5.0), (20.0, 5.0), (10.0, 5.0))
ZONES = [
    FenceZone(True, vertices_m=SQUARE),
    FenceZone(False, vertices_m=NO_FLY),
    FenceZone(False, centre_m=(-15.0, 15.0), radius_m=4.0),
]
ITEM_FENCE = {
    ARDUPILOT: {**COPTER_FENCE, "FENCE_TYPE": 1 | 4, "FENCE_ACTION": 4},  # ceiling, items; brake
    PX4: {**PX4_FENCE, "GF_MAX_HOR_DIST": 0.0, "GF_ACTION": 2},  # ceiling (items: always); hold
}
ITEM_ACTION = {ARDUPILOT: COPTER_MODES["BRAKE"], PX4: PX4_AUTO_LOITER}


def test_zones_and_items_convert_both_ways_and_malformed_items_are_refused() -> None:
    def to_latlon(x: float, y: float) -> tuple[float, float]:
        lat, lon, _ = ORIGIN.to_geodetic(np.array([x, y, 0.0]))
        return float(lat), float(lon)

    def to_xy(lat: float, lon: float) -> tuple[float, float]:
        p = ORIGIN.to_enu(lat, lon, 488.0)
        return float(p[0]), float(p[1])

    items = items_of(ZONES, to_latlon)
    assert [i.command for i in items] == [5001] * 4 + [5002] * 4 + [5004]
    assert [i.param1 for i in items] == [4.0] * 8 + [4.0]
    back = zones_of(items, to_xy)
    assert [(z.inclusion, z.circle) for z in back] == [(True, False), (False, False), (False, True)]
    np.testing.assert_allclose(back[0].vertices_m, SQUARE, atol=0.02)  # 1e-7 degrees: ~1 cm
    np.testing.assert_allclose(back[2].centre_m, (-15.0, 15.0), atol=0.02)
    assert back[2].radius_m == 4.0
    with pytest.raises(ValueError, match="fence item 4: a polygon of 4.0 vertices is malformed"):
        zones_of(items[:7], to_xy)
    with pytest.raises(ValueError, match="fence item 0: command 16 is not a fence item"):
        zones_of([FenceItem(16, 0.0, 0, 0)], to_xy)
    assert ZONES[0].contains(0.0, 0.0) and not ZONES[0].contains(31.0, 0.0)
    assert ZONES[2].contains(-15.0, 18.9) and not ZONES[2].contains(-15.0, 19.1)


def test_the_fence_items_download_exactly() -> None:
    link, _ = memory_pair((1, 1), (1, M.MAV_COMP_ID_ONBOARD_COMPUTER))
    fleet = Fleet(
        [PX4], [link], ORIGIN, np.array([[5.0, 5.0, 0.0]]), sensor_range_m=15.0, zones=ZONES
    )
    ap = fleet.autopilots[0]
    fence_type = M.MAV_MISSION_TYPE_FENCE
    (count,) = values(ap, received(GCS.mission_request_list_encode(1, 1, fence_type)))
    assert (count["mavpackettype"], count["count"], count["mission_type"]) == (
        "MISSION_COUNT",
        9,
        fence_type,
    )
    for seq, item in enumerate(ap.fence.items):  # type: ignore[union-attr]
        (got,) = values(ap, received(GCS.mission_request_int_encode(1, 1, seq, fence_type)))
        assert got["mavpackettype"] == "MISSION_ITEM_INT" and got["seq"] == seq
        assert (got["command"], got["param1"], got["x"], got["y"]) == (
            item.command,
            item.param1,
            item.lat_e7,
            item.lon_e7,
        )
        assert got["mission_type"] == fence_type and got["frame"] == M.MAV_FRAME_GLOBAL
    (bad,) = values(ap, received(GCS.mission_request_int_encode(1, 1, 9, fence_type)))
    assert bad["type"] == M.MAV_MISSION_INVALID_SEQUENCE
    (none,) = values(ap, received(GCS.mission_request_list_encode(1, 1, 0)))
    assert none["count"] == 0  # no waypoint mission
    (upload,) = values(ap, received(GCS.mission_count_encode(1, 1, 3, fence_type)))
    assert upload["type"] == M.MAV_MISSION_DENIED
    # Home-relative on board: the square around the world origin is off-centre around home.
    assert ap.fence.zones[0].vertices_m[0] == (-35.0, -35.0)  # type: ignore[union-attr]


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_a_zone_breach_performs_the_fence_action(flavour: str) -> None:
    ap = airborne(flavour, ITEM_FENCE[flavour])
    ap.fence.zones = list(ZONES)  # type: ignore[union-attr]
    ap.control(1.0, np.array([9.0, 0.0, 6.0]))
    assert ap.fence_events == []
    ap.control(1.1, np.array([11.0, 0.0, 6.0]))  # into the no-fly polygon
    assert [set(w) for _, w, _ in ap.fence_events] == [{"zone"}]
    assert ap.custom_mode == ITEM_ACTION[flavour]
    off = airborne(ARDUPILOT, {**ITEM_FENCE[ARDUPILOT], "FENCE_TYPE": 1})  # items do not count
    off.fence.zones = list(ZONES)  # type: ignore[union-attr]
    off.control(1.0, np.array([11.0, 0.0, 6.0]))
    assert off.fence_events == []


def zoned_rig(flavour: str) -> Rig:
    rig = fenced_rig(flavour, ITEM_FENCE[flavour])
    set_zones(rig.ap, ZONES, ORIGIN)
    return rig


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_the_vehicle_reads_the_fence_items_and_keeps_out_of_the_zones(flavour: str) -> None:
    rig = zoned_rig(flavour)
    rig.prepare()
    f = rig.v.fence
    assert f is not None and len(f.zones) == 3
    np.testing.assert_allclose(f.zones[1].vertices_m, NO_FLY, atol=0.02)
    acks = [k for _, k in rig.sent if k == "MISSION_ACK"]
    assert acks == ["MISSION_ACK"]  # the download is acknowledged once
    fence = combine(Fence.from_scenario(scenario()), f)
    assert len(fence.geo.keep_out) == 2  # the two exclusion zones
    assert fence.geo.outside(np.array([[12.0, 0.0, 6.0], [0.0, 0.0, 6.0]])).tolist() == [
        True,
        False,
    ]
    far = 0.0
    for _ in range(6):  # 12 s towards the no-fly polygon, pressing on
        fly_limited(rig, fence, 2.0, (4.0, 0.0, 0.0))
        far = max(far, float(rig.flight.pos[0, 0]))
    assert rig.ap.fence_events == [] and rig.v.phase is Phase.FLYING
    margin = fence_limits(flavour, ITEM_FENCE[flavour]).margin_m
    assert 10.0 - margin - 3.0 <= far <= 10.0 - margin  # stopped before it, not short of it


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_a_vehicle_pushed_into_a_zone_gets_the_action_and_the_agent_says_so(
    flavour: str,
) -> None:
    rig = zoned_rig(flavour)
    rig.prepare()
    fence = combine(Fence.from_scenario(scenario()), rig.v.fence)
    fly_limited(rig, fence, 1.0, (0.0, 0.0, 0.0))
    rig.flight.pos[0, :2] = (12.0, 0.0)  # pushed into the no-fly polygon
    fly_limited(rig, fence, 6.0, (0.0, 0.0, 0.0))
    (event,) = rig.ap.fence_events
    assert set(event[1]) == {"zone"}
    assert [mode for _, mode in rig.v.fence_actions] == [event[2]]
    assert rig.ap.in_flight_mode() and rig.v.phase is Phase.FLYING  # taken back
    assert not NO_FLY_ZONE.contains(*map(float, rig.flight.pos[0, :2]))  # and flown out of it


NO_FLY_ZONE = ZONES[1]


def test_unreadable_fence_items_keep_the_parameters_fence(caplog: pytest.LogCaptureFixture) -> None:
    rig = zoned_rig(ARDUPILOT)
    handle = rig.ap.fence.handle  # type: ignore[union-attr]

    def no_items(msg: Any) -> list[Any]:
        return [] if msg.get_type() == "MISSION_REQUEST_INT" else handle(msg)

    rig.ap.fence.handle = no_items  # type: ignore[union-attr, method-assign]
    with caplog.at_level(logging.WARNING, logger="agent.mavlink_fence_read"):
        rig.prepare()
    assert "the autopilot's fence items are unreadable (0 of 9 items)" in caplog.text
    f = rig.v.fence
    assert f is not None and f.zones == () and f.ceiling_z_m == pytest.approx(11.0)


@pytest.mark.parametrize("flavour", [ARDUPILOT, PX4])
def test_an_agent_node_flies_within_its_autopilots_fence(flavour: str) -> None:
    """The whole agent (its algorithm, its fence) on a MAVLink vehicle: a route that climbs
    to 30 m under an autopilot ceiling of 12.5 m levels off below it, with no fence action."""
    from agent.node import AgentNode
    from protocol.bus import MemoryHub
    from protocol.keys import Keys
    from protocol.messages import RunControl, encode

    rig = fenced_rig(flavour, FENCES[flavour])
    s = scenario()
    s = replace(
        s,
        agents=replace(s.agents, count=1),
        route=replace(s.route, destination_m=(10.0, 0.0, 30.0)),
    )
    hub = MemoryHub()
    operator = hub.client().publisher(Keys("t").operator_control())
    node = AgentNode(0, s, hub.client(), swarm="t", clock=rig.clock, vehicle=rig.v)
    high = [0.0]

    def watch(_: float) -> None:
        if rig.v.phase is Phase.READY and not node.started:
            operator.put(encode(RunControl(1, "running", 0, 0.0)))
        high[0] = max(high[0], float(rig.flight.pos[0, 2]))
        if rig.t() > 40.0:
            node.done = True

    rig.clock.on_sleep(watch)
    try:
        node.run(idle_timeout_s=5.0)
    finally:
        node.close()
    assert node.stats.ticks > 200  # it flew
    keep_in = node.brains.fence.geo.keep_in  # type: ignore[union-attr]
    margin = fence_limits(flavour, FENCES[flavour]).margin_m
    assert keep_in is not None and keep_in.ceiling_m == pytest.approx(12.5 - margin)
    assert rig.ap.fence_events == [] and rig.v.fence_actions == []
    assert 12.5 - margin - 2.5 <= high[0] <= 12.5 - margin
