"""The simulated autopilots' rules (world.mavlink_rules), with exact times and exact replies.

No socket and no clock: each test hands messages to an `Autopilot` at chosen vehicle times and
checks the replies field by field, and the velocity `control` asks for. The fleet's telemetry
and `serve` run over in-memory links on a `FakeClock`.
"""

from __future__ import annotations

import ast
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from protocol.clock import FakeClock
from protocol.frames import GeodeticOrigin
from protocol.mavlink import (
    COPTER_MODES,
    PX4,
    PX4_AUTO_LOITER,
    PX4_OFFBOARD,
    VELOCITY_TYPE_MASK,
    M,
    memory_pair,
    set_mode_params,
)
from protocol.scenario import VehicleConfig
from world.autopilot import ARDUPILOT_PROFILE, PX4_PROFILE, Autopilot, Fleet, FleetFlight, serve
from world.kinematics import VehicleLimits

ORIGIN = GeodeticOrigin(47.397742, 8.545594, 488.0)
GCS = M.MAVLink(None, srcSystem=250, srcComponent=M.MAV_COMP_ID_MISSIONPLANNER)
GUIDED, LOITER = COPTER_MODES["GUIDED"], COPTER_MODES["LOITER"]
ROOT = Path(__file__).resolve().parent.parent


def received(msg: Any) -> Any:
    """`msg` as the autopilot receives it: packed by the ground station, parsed back."""
    out = M.MAVLink(None).parse_buffer(msg.pack(GCS))
    assert out is not None and len(out) == 1
    return out[0]


def command(command: int, *params: float) -> Any:
    p = (*params, *([0.0] * (7 - len(params))))
    return received(GCS.command_long_encode(1, M.MAV_COMP_ID_AUTOPILOT1, command, 0, *p))


def velocity(vn: float, ve: float, vd: float, boot_ms: int = 0) -> Any:
    return received(
        GCS.set_position_target_local_ned_encode(
            boot_ms,
            1,
            1,
            M.MAV_FRAME_LOCAL_NED,
            VELOCITY_TYPE_MASK,
            *(0, 0, 0, vn, ve, vd),
            *(0, 0, 0, 0, 0),
        )
    )


def ack(command: int, result: int) -> dict[str, Any]:
    return {
        "mavpackettype": "COMMAND_ACK",
        "command": command,
        "result": result,
        "progress": 0,
        "result_param2": 0,
        "target_system": 250,
        "target_component": M.MAV_COMP_ID_MISSIONPLANNER,
    }


def replies(ap: Autopilot, msg: Any, now_s: float, pos: np.ndarray | None = None) -> list[dict]:
    return [r.to_dict() for r in ap.handle(msg, now_s, np.zeros(3) if pos is None else pos)]


def airborne_ardupilot() -> tuple[Autopilot, np.ndarray]:
    ap = Autopilot(0, ARDUPILOT_PROFILE, ORIGIN, np.zeros(3))
    set_guided = command(M.MAV_CMD_DO_SET_MODE, 1, GUIDED)
    assert replies(ap, set_guided, 0.0) == [ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED)]
    arm = command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert replies(ap, arm, 0.1) == [ack(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED)]
    takeoff = command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8.0)
    assert replies(ap, takeoff, 0.2) == [ack(M.MAV_CMD_NAV_TAKEOFF, M.MAV_RESULT_ACCEPTED)]
    top = np.array([0.0, 0.0, 8.0])
    ap.control(5.0, top)  # at the takeoff altitude: the takeoff is done, it holds there
    assert ap.takeoff_target_z_m is None and not ap.landed
    return ap, top


def test_ardupilot_flies_a_setpoint_for_3_s_then_stops_in_guided() -> None:
    ap, top = airborne_ardupilot()
    assert replies(ap, velocity(2.0, 0.0, 0.0), 10.0, top) == []  # setpoints are not answered
    assert ap.control(10.0, top)[0].tolist() == [0.0, 2.0, 0.0]  # 2 m/s north: ENU y
    assert ap.control(13.0, top)[0].tolist() == [0.0, 2.0, 0.0]  # 3 s old: still flown
    moved = top + np.array([0.0, 6.0, 0.0])
    v, grounded = ap.control(13.001, moved)
    assert v.tolist() == [0.0, 0.0, 0.0] and not grounded  # stopped: holds where it is
    assert ap.custom_mode == GUIDED and ap.hold_enu_m.tolist() == moved.tolist()
    # A new setpoint flies again, at once.
    ap.handle(velocity(0.0, 1.0, 0.0), 14.0, moved)
    assert ap.control(14.0, moved)[0].tolist() == [1.0, 0.0, 0.0]


def test_ardupilot_refusals_answer_failed() -> None:
    ap = Autopilot(0, ARDUPILOT_PROFILE, ORIGIN, np.zeros(3))
    takeoff = command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8.0)
    assert replies(ap, takeoff, 0.0) == [ack(M.MAV_CMD_NAV_TAKEOFF, M.MAV_RESULT_FAILED)]
    replies(ap, command(M.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["LAND"]), 0.1)
    arm = command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert replies(ap, arm, 0.2) == [ack(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_FAILED)]
    auto = command(M.MAV_CMD_DO_SET_MODE, 1, COPTER_MODES["AUTO"])
    assert replies(ap, auto, 0.3) == [ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_UNSUPPORTED)]
    unknown = command(M.MAV_CMD_DO_FLIGHTTERMINATION, 1)
    assert replies(ap, unknown, 0.4) == [
        ack(M.MAV_CMD_DO_FLIGHTTERMINATION, M.MAV_RESULT_UNSUPPORTED)
    ]


def offboard(ap: Autopilot, now_s: float) -> dict[str, Any]:
    [reply] = replies(
        ap, command(M.MAV_CMD_DO_SET_MODE, *set_mode_params(PX4, PX4_OFFBOARD)), now_s
    )
    return reply


def test_px4_wants_a_stream_faster_than_2_hz_for_1_s_before_offboard() -> None:
    ap = Autopilot(0, PX4_PROFILE, ORIGIN, np.zeros(3))
    rejected = ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_TEMPORARILY_REJECTED)
    assert offboard(ap, 0.0) == rejected  # no stream at all
    for k in range(20):  # 20 Hz from t = 0 to t = 0.95
        ap.handle(velocity(0.0, 0.0, 0.0), k * 0.05, np.zeros(3))
    assert offboard(ap, 0.95) == rejected  # 0.95 s of stream: not yet
    ap.handle(velocity(0.0, 0.0, 0.0), 1.0, np.zeros(3))
    assert offboard(ap, 1.0) == ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED)
    assert ap.custom_mode == PX4_OFFBOARD


def test_px4_a_gap_over_half_a_second_restarts_the_stream() -> None:
    ap = Autopilot(0, PX4_PROFILE, ORIGIN, np.zeros(3))
    rejected = ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_TEMPORARILY_REJECTED)
    for k in range(6):  # 1.67 Hz for 3 s: every gap is 0.6 s
        ap.handle(velocity(0.0, 0.0, 0.0), k * 0.6, np.zeros(3))
        assert offboard(ap, k * 0.6) == rejected
    for k in range(3):  # 2 Hz (gaps of 0.5 s) for 1 s: enough
        ap.handle(velocity(0.0, 0.0, 0.0), 10.0 + k * 0.5, np.zeros(3))
    assert offboard(ap, 11.0) == ack(M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED)
    # Arming in OFFBOARD after the stream stopped is refused (DENIED, PX4's refusal).
    arm = command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert replies(ap, arm, 11.6) == [ack(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_DENIED)]


def test_px4_lifts_off_in_offboard_and_falls_back_to_loiter_after_1_s() -> None:
    ap = Autopilot(0, PX4_PROFILE, ORIGIN, np.zeros(3))
    for k in range(21):
        ap.handle(velocity(0.0, 0.0, 0.0), k * 0.05, np.zeros(3))
    offboard(ap, 1.0)
    arm = command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert replies(ap, arm, 1.0) == [ack(M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_RESULT_ACCEPTED)]
    ground = np.zeros(3)
    assert ap.control(1.0, ground) == (pytest.approx(np.zeros(3)), True)  # hold setpoint: stays
    ap.handle(velocity(0.0, 0.0, -2.0), 1.05, ground)  # climb: lifts off
    v, grounded = ap.control(1.05, ground)
    assert v.tolist() == [0.0, 0.0, 2.0] and not grounded and not ap.landed
    up = np.array([0.0, 0.0, 3.0])
    assert ap.control(2.05, up)[0].tolist() == [0.0, 0.0, 2.0]  # 1 s old: still flown
    assert ap.counts.get("offboard_loss") is None
    v, _ = ap.control(2.06, up)
    assert ap.custom_mode == PX4_AUTO_LOITER and ap.counts["offboard_loss"] == 1
    assert v.tolist() == [0.0, 0.0, 0.0] and ap.armed


def test_px4_takeoff_reads_amsl_and_loiters_at_the_top() -> None:
    ap = Autopilot(0, PX4_PROFILE, ORIGIN, np.zeros(3))
    replies(ap, command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1), 0.0)
    takeoff = command(M.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 6, 488.0 + 5.0)
    assert replies(ap, takeoff, 0.1) == [ack(M.MAV_CMD_NAV_TAKEOFF, M.MAV_RESULT_ACCEPTED)]
    assert ap.mode == "AUTO.TAKEOFF" and ap.takeoff_target_z_m == pytest.approx(5.0, abs=1e-6)
    assert ap.control(0.2, np.zeros(3))[0].tolist() == [0.0, 0.0, 2.5]  # climbs at 2.5 m/s
    ap.control(3.0, np.array([0.0, 0.0, 4.95]))
    assert ap.mode == "AUTO.LOITER" and ap.takeoff_target_z_m is None


def test_timesync_and_set_mode_are_answered() -> None:
    ap = Autopilot(0, ARDUPILOT_PROFILE, ORIGIN, np.zeros(3))
    ts = received(GCS.timesync_encode(0, 123456))
    assert replies(ap, ts, 2.5) == [
        {"mavpackettype": "TIMESYNC", "tc1": 2_500_000_000, "ts1": 123456}
    ]
    set_mode = received(GCS.set_mode_encode(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, LOITER))
    assert replies(ap, set_mode, 3.0) == [ack(M.MAVLINK_MSG_ID_SET_MODE, M.MAV_RESULT_ACCEPTED)]
    assert ap.mode == "LOITER"
    other = received(GCS.command_long_encode(7, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, *[0] * 6))
    assert replies(ap, other, 3.1) == []  # for system 7: not answered


FLAVOUR_NAMES = {"flavour", "ARDUPILOT", "PX4"}
# What differs per flavour is profile data: only the profiles read a flavour's name.
NO_FLAVOUR_BRANCH = [
    "world/mavlink_rules.py",
    "world/mavlink_fence.py",
    "world/mavlink_telemetry.py",
    "world/mavlink_fleet.py",
    *sorted(
        str(p.relative_to(ROOT))
        for p in (ROOT / "agent").glob("*.py")
        if p.name != "mavlink_profiles.py"
    ),
]


def flavour_reads(source: str, imports: bool) -> list[str]:
    """Every comparison that names a flavour in `source` (with `imports`: every import of a
    flavour's name too)."""
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Compare):
            names = {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
            names |= {n.attr for n in ast.walk(node) if isinstance(n, ast.Attribute)}
            if names & FLAVOUR_NAMES:
                found.append(ast.unparse(node))
        imported = {a.name for a in node.names} if isinstance(node, ast.ImportFrom) else set()
        if imports and imported & FLAVOUR_NAMES:
            found.append(ast.unparse(node))
    return found


@pytest.mark.parametrize("path", NO_FLAVOUR_BRANCH)
def test_no_branch_on_the_flavour_outside_the_profiles(path: str) -> None:
    """The world's rules and the agent's vehicle read a profile, never compare a flavour name
    (and the agent's modules do not even import one)."""
    source = (ROOT / path).read_text(encoding="utf-8")
    assert flavour_reads(source, imports=path.startswith("agent/")) == []


def test_the_flavour_check_finds_a_branch() -> None:
    source = "from protocol.mavlink import ARDUPILOT\nif v.flavour != ARDUPILOT:\n    pass\n"
    assert sorted(flavour_reads(source, imports=True)) == [
        "from protocol.mavlink import ARDUPILOT",
        "v.flavour != ARDUPILOT",
    ]


@pytest.mark.parametrize(
    "path",
    [
        "world/mavlink_rules.py",
        "world/mavlink_profiles.py",
        "world/mavlink_telemetry.py",
        "world/mavlink_fence.py",
        "protocol/mavlink_fence.py",
        "agent/mavlink_phase.py",
    ],
)
def test_the_rules_have_no_io_clock_logging_or_randomness(path: str) -> None:
    tree = ast.parse((ROOT / path).read_text(encoding="utf-8"))
    names = {
        a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
    }
    names |= {
        n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module
    }
    assert names & {"logging", "time", "socket", "random", "threading"} == set()


# The fleet over memory links, on a fake clock ----------------------------------------------


def memory_fleet(flavours: list[str]) -> tuple[Fleet, list[Any]]:
    pairs = [
        memory_pair((i + 1, M.MAV_COMP_ID_AUTOPILOT1), (i + 1, M.MAV_COMP_ID_ONBOARD_COMPUTER))
        for i in range(len(flavours))
    ]
    homes = np.array([[10.0 * i, 0.0, 0.0] for i in range(len(flavours))])
    fleet = Fleet(flavours, [a for a, _ in pairs], ORIGIN, homes, sensor_range_m=15.0)
    return fleet, [b for _, b in pairs]


def test_telemetry_keeps_the_asked_rate_exactly() -> None:
    fleet, [companion] = memory_fleet(["ardupilot"])
    flight = FleetFlight(fleet, VehicleLimits.from_config(VehicleConfig()), 0.01)
    local = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    companion.mav.command_long_send(
        1, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, local, 50_000, *[0] * 5
    )
    flight.step()
    assert [m.result for m in companion.drain() if m.get_type() == "COMMAND_ACK"] == [0]
    counts: dict[str, int] = {}
    for _ in range(100):  # one second of vehicle time
        flight.step()
        for m in companion.drain():
            counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
    assert counts["LOCAL_POSITION_NED"] == 20  # 20 Hz asked
    assert counts["HEARTBEAT"] == 1 and counts["GLOBAL_POSITION_INT"] == 5  # defaults: 1, 5 Hz
    assert counts["ATTITUDE"] == 4


def test_serve_paces_the_fleet_on_its_clock() -> None:
    fleet, [companion] = memory_fleet(["px4"])
    clock = FakeClock()
    t0 = clock.monotonic()
    stop = threading.Event()
    boots: list[float] = []

    def on_step(boot_s: float, _: np.ndarray) -> None:
        boots.append(boot_s)
        if len(boots) == 50:
            stop.set()

    limits = VehicleLimits.from_config(VehicleConfig())
    serve(fleet, limits, 0.02, stop, clock=clock, on_step=on_step)
    assert boots == [pytest.approx(k * 0.02) for k in range(50)]
    assert clock.monotonic() - t0 == pytest.approx(50 * 0.02) and clock.sleeps == 50
    hb = [m for m in companion.drain() if m.get_type() == "HEARTBEAT"]
    assert len(hb) == 1 and hb[0].autopilot == M.MAV_AUTOPILOT_PX4
