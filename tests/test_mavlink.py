"""MAVLink at the byte level, over UDP on 127.0.0.1: the world's simulated autopilots
(world.autopilot) against a plain pymavlink client, and the agent's MAVLink vehicle
(agent.mavlink_vehicle) against the simulated autopilots.

The autopilots fly in real time in a thread (`world.autopilot.serve`), so these tests check the
bytes on the wire, real pymavlink parsing and the sequences end to end: one smoke test per
flavour, and what only real sockets show (several systems on one port). Every timing rule
(ArduPilot's 3 s setpoint timeout, PX4's 1 s offboard loss and its 1 s stream before OFFBOARD,
the telemetry rates, link loss and recovery, refusals, timeouts) is checked exactly on a fake
clock in test_mavlink_rules.py and test_mavlink_vehicle.py, not here. Every wait is bounded.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402  (the test's own, independent client)

from agent.mavlink_vehicle import MavlinkVehicle, Phase  # noqa: E402
from deploy.launcher import free_udp_ports  # noqa: E402
from protocol.clock import Pacing, SystemClock  # noqa: E402
from protocol.frames import GeodeticOrigin  # noqa: E402
from protocol.mavlink import (  # noqa: E402
    COPTER_MODES,
    PX4,
    PX4_AUTO_LOITER,
    PX4_OFFBOARD,
    VELOCITY_TYPE_MASK,
    M,
    set_mode_params,
)
from protocol.messages import VehicleState  # noqa: E402
from protocol.scenario import ObstacleConfig, ObstacleKind, Scenario, VehicleConfig  # noqa: E402
from world.autopilot import Fleet, serve  # noqa: E402
from world.kinematics import VehicleLimits  # noqa: E402
from world.obstacles import ObstacleField  # noqa: E402

ORIGIN = GeodeticOrigin(47.397742, 8.545594, 488.0)
GUIDED, LAND, LOITER = COPTER_MODES["GUIDED"], COPTER_MODES["LAND"], COPTER_MODES["LOITER"]
REALTIME = SystemClock(Pacing.REALTIME)


@dataclass
class Sim:
    fleet: Fleet
    ports: list[int]
    link_down: threading.Event
    pos: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    # Per autopilot, every mode it was in, in order, with the setpoints it had had by then.
    modes: list[list[tuple[int, int]]] = field(default_factory=list)

    def ap(self, i: int = 0) -> Any:
        return self.fleet.autopilots[i]


@contextmanager
def autopilots(
    flavours: list[str],
    homes: list[list[float]] | None = None,
    *,
    one_port: bool = False,
    reject: dict[int, frozenset[int]] | None = None,
    obstacles: ObstacleField | None = None,
) -> Iterator[Sim]:
    n = len(flavours)
    base = free_udp_ports(n)
    ports = [base] * n if one_port else [base + i for i in range(n)]
    h = np.array(homes if homes is not None else [[10.0 * i, 0.0, 0.0] for i in range(n)])
    fleet = Fleet.udp(flavours, ports, ORIGIN, h, sensor_range_m=15.0, reject=reject)
    stop, down = threading.Event(), threading.Event()
    sim = Sim(fleet, ports, down, h.copy(), [[] for _ in range(n)])

    def on_step(_: float, pos: np.ndarray) -> None:
        sim.pos = pos.copy()
        for ap, seen in zip(fleet.autopilots, sim.modes, strict=True):
            if not seen or seen[-1][0] != ap.custom_mode:
                seen.append((ap.custom_mode, ap.counts.get("setpoints", 0)))

    limits = VehicleLimits.from_config(VehicleConfig())
    th = threading.Thread(
        target=serve,
        args=(fleet, limits, 0.02, stop),
        kwargs={
            "clock": SystemClock(Pacing.REALTIME),
            "link_down": down,
            "on_step": on_step,
            "field": obstacles,
        },
        daemon=True,
    )
    th.start()
    try:
        yield sim
    finally:
        stop.set()
        th.join(5.0)
        fleet.close()


class Client:
    """A bare pymavlink ground station on a UDP port, for checking the autopilot byte by byte."""

    def __init__(self, port: int, target: int = 1) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=250, source_component=190
        )
        self.target = target
        self.seen: dict[str, Any] = {}
        self.counts: dict[str, int] = {}

    def pump(self) -> None:
        while (m := self.conn.recv_msg()) is not None:
            if m.get_type() == "BAD_DATA" or m.get_srcSystem() != self.target:
                continue
            self.seen[m.get_type()] = m
            self.counts[m.get_type()] = self.counts.get(m.get_type(), 0) + 1

    def wait(
        self, kind: str, ok: Callable[[Any], bool] = lambda m: True, timeout: float = 5.0
    ) -> Any:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.pump()
            m = self.seen.get(kind)
            if m is not None and ok(m):
                return m
            time.sleep(0.005)
        raise AssertionError(
            f"no {kind} matching the condition within {timeout} s; last {self.seen.get(kind)}"
        )

    def command(self, command: int, *params: float) -> int:
        """COMMAND_LONG; returns the COMMAND_ACK's result."""
        self.seen.pop("COMMAND_ACK", None)
        p = (*params, *([0.0] * (7 - len(params))))
        self.conn.mav.command_long_send(self.target, M.MAV_COMP_ID_AUTOPILOT1, command, 0, *p)
        return int(self.wait("COMMAND_ACK", lambda m: m.command == command).result)

    def velocity(self, vn: float, ve: float, vd: float) -> None:
        self.conn.mav.set_position_target_local_ned_send(
            0,
            self.target,
            M.MAV_COMP_ID_AUTOPILOT1,
            M.MAV_FRAME_LOCAL_NED,
            VELOCITY_TYPE_MASK,
            *(0, 0, 0, vn, ve, vd, 0, 0, 0, 0, 0),
        )

    def stream(self, seconds: float, v: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.velocity(*v)
            self.pump()
            time.sleep(0.05)

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def client_for() -> Iterator[Callable[..., Client]]:
    made: list[Client] = []

    def make(port: int, target: int = 1) -> Client:
        c = Client(port, target)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


# The simulated autopilots, byte by byte ---------------------------------------------------


def test_heartbeat_names_the_flavour_and_state(client_for: Callable[..., Client]) -> None:
    with autopilots(["ardupilot", "px4"]) as sim:
        a, p = client_for(sim.ports[0], 1), client_for(sim.ports[1], 2)
        hb = a.wait("HEARTBEAT")
        assert hb.autopilot == M.MAV_AUTOPILOT_ARDUPILOTMEGA and hb.type == M.MAV_TYPE_QUADROTOR
        assert hb.custom_mode == COPTER_MODES["STABILIZE"]
        assert not hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        hb = p.wait("HEARTBEAT")
        assert hb.autopilot == M.MAV_AUTOPILOT_PX4 and hb.custom_mode == PX4_AUTO_LOITER
        assert a.wait("EXTENDED_SYS_STATE").landed_state == M.MAV_LANDED_STATE_ON_GROUND


def test_ardupilot_guided_arm_takeoff_and_velocity(
    client_for: Callable[..., Client],
) -> None:
    with autopilots(["ardupilot"]) as sim:
        c = client_for(sim.ports[0])
        c.wait("HEARTBEAT")
        # Takeoff before arming, and arming in LAND, are refused.
        assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 10) == M.MAV_RESULT_FAILED
        assert c.command(M.MAV_CMD_DO_SET_MODE, 1, LAND) == M.MAV_RESULT_ACCEPTED
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
        assert c.command(M.MAV_CMD_DO_SET_MODE, 1, GUIDED) == M.MAV_RESULT_ACCEPTED
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        hb = c.wait("HEARTBEAT", lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb.custom_mode == GUIDED
        # A velocity setpoint on the ground does nothing in GUIDED; NAV_TAKEOFF climbs.
        c.stream(0.3, (2.0, 0.0, 0.0))
        assert abs(sim.pos[0, 0]) < 1e-9
        assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8.0) == M.MAV_RESULT_ACCEPTED
        c.wait("LOCAL_POSITION_NED", lambda m: m.z < -7.9, timeout=10.0)
        c.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == M.MAV_LANDED_STATE_IN_AIR)
        c.stream(1.0, (2.0, 0.0, 0.0))  # 2 m/s north
        moving = c.wait("LOCAL_POSITION_NED")
        assert moving.vx == pytest.approx(2.0, abs=0.2) and moving.x > 1.0
        # What it does when the setpoints stop, 3 s later: test_mavlink_rules.py, exactly.


OFFBOARD = set_mode_params(PX4, PX4_OFFBOARD)  # MAV_CMD_DO_SET_MODE's parameters


def test_px4_refuses_offboard_without_a_stream_then_flies_it(
    client_for: Callable[..., Client],
) -> None:
    with autopilots(["px4"]) as sim:
        c = client_for(sim.ports[0])
        c.wait("HEARTBEAT")
        refused = c.command(M.MAV_CMD_DO_SET_MODE, *OFFBOARD)
        assert refused == M.MAV_RESULT_TEMPORARILY_REJECTED  # no stream at all
        # A stream well over PX4's 1 s (the exact rule: test_mavlink_rules.py), then OFFBOARD.
        c.stream(2.0)
        assert c.command(M.MAV_CMD_DO_SET_MODE, *OFFBOARD) == M.MAV_RESULT_ACCEPTED
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        hb = c.wait("HEARTBEAT", lambda m: m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        assert hb.custom_mode == PX4_OFFBOARD
        c.stream(2.0, (0.0, 0.0, -2.0))  # climb at 2 m/s in OFFBOARD
        assert c.wait("LOCAL_POSITION_NED").z < -2.5
        g = c.wait("GLOBAL_POSITION_INT")
        assert g.alt - 488_000 == pytest.approx(g.relative_alt, abs=1)  # mm AMSL over home


def test_every_command_is_acknowledged_and_intervals_are_kept(
    client_for: Callable[..., Client],
) -> None:
    with autopilots(["ardupilot"]) as sim:
        c = client_for(sim.ports[0])
        c.wait("HEARTBEAT")
        assert c.command(M.MAV_CMD_DO_FLIGHTTERMINATION, 1) == M.MAV_RESULT_UNSUPPORTED
        unknown = 999  # no message has this id
        assert unknown not in M.mavlink_map
        assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, unknown, 1e5) == M.MAV_RESULT_DENIED
        # The rate kept is checked exactly on a fake clock (test_mavlink_rules.py).
        local = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED
        assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, local, 50_000) == M.MAV_RESULT_ACCEPTED
        home_id = M.MAVLINK_MSG_ID_HOME_POSITION
        assert c.command(M.MAV_CMD_REQUEST_MESSAGE, home_id) == M.MAV_RESULT_ACCEPTED
        home = c.wait("HOME_POSITION")
        assert home.latitude == pytest.approx(473977420, abs=2)
        # SET_MODE (the message, not the command) is acknowledged too.
        c.seen.pop("COMMAND_ACK", None)
        c.conn.mav.set_mode_send(1, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, GUIDED)
        ack = c.wait("COMMAND_ACK", lambda m: m.command == M.MAVLINK_MSG_ID_SET_MODE)
        assert ack.result == M.MAV_RESULT_ACCEPTED and sim.ap().custom_mode == GUIDED


def test_obstacle_messages_from_the_simulated_sensor(client_for: Callable[..., Client]) -> None:
    box = ObstacleConfig(kind=ObstacleKind.BOX, centre_m=(0.0, 8.0, 0.0), size_m=(4.0, 2.0, 10.0))
    field_ = ObstacleField.from_configs([box])
    with autopilots(["ardupilot"], [[0.0, 0.0, 0.0]], obstacles=field_) as _:
        c = client_for(_.ports[0])
        c.wait("HEARTBEAT")
        for message in (M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D, M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE):
            ok = c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, message, 100_000)
            assert ok == M.MAV_RESULT_ACCEPTED
        o3 = c.wait("OBSTACLE_DISTANCE_3D")
        # The closest point of the box is 7 m north: NED (7, 0, 0) from home.
        assert (o3.frame, o3.obstacle_id) == (M.MAV_FRAME_LOCAL_NED, 0)
        assert (o3.x, o3.y, o3.z) == pytest.approx((7.0, 0.0, 0.0), abs=1e-4)
        scan = c.wait("OBSTACLE_DISTANCE")
        assert scan.increment == 5 and scan.max_distance == 1500
        assert scan.distances[0] == pytest.approx(700, abs=2)  # sector 0: north
        assert scan.distances[18] == 1501  # east: nothing in range


# The agent's MAVLink vehicle against them -------------------------------------------------


def scenario(**kw: Any) -> Scenario:
    from dataclasses import replace

    s = Scenario()
    return replace(s, agents=replace(s.agents, start_centre_m=(0.0, 0.0, 6.0)), **kw)


def prepare(v: MavlinkVehicle, started: threading.Event | None = None) -> None:
    v.prepare(lambda: None, (started or _set()).is_set)


def _set() -> threading.Event:
    e = threading.Event()
    e.set()
    return e


def first_state(v: MavlinkVehicle, timeout_s: float = 5.0) -> VehicleState:
    """The vehicle's first state, waited for `timeout_s` at most."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = v.poll()
        if state is not None:
            return state
        time.sleep(0.002)
    raise AssertionError(f"no vehicle state within {timeout_s} s")


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_vehicle_sequences_put_both_flavours_in_the_shared_frame(flavour: str) -> None:
    homes = [[-30.0, 12.0, 0.0], [45.0, -20.0, 0.0]]
    with autopilots([flavour, flavour], homes) as sim:
        vs = [
            MavlinkVehicle(f"udpin:127.0.0.1:{sim.ports[i]}", i, scenario(), clock=REALTIME)
            for i in range(2)
        ]
        try:
            threads = [threading.Thread(target=prepare, args=(v,)) for v in vs]
            for t in threads:
                t.start()
            for t in threads:
                t.join(30.0)
            initial, flight = (
                (COPTER_MODES["STABILIZE"], GUIDED)
                if flavour == "ardupilot"
                else (PX4_AUTO_LOITER, PX4_OFFBOARD)
            )
            for i, v in enumerate(vs):
                assert v.phase is Phase.FLYING and v.flavour == flavour and v.status == "ok"
                ap = sim.ap(i)
                assert ap.armed and not ap.landed
                # The preflight put the autopilot in its flight mode. Once FLYING the vehicle
                # streams no more (here nobody commands it), so PX4 may have left OFFBOARD since,
                # 1 s after the stream: then only after the last setpoint it ever got.
                modes, setpoints = list(sim.modes[i]), ap.counts.get("setpoints", 0)
                assert [m for m, _ in modes[:2]] == [initial, flight]
                if flavour == "px4" and len(modes) == 3:
                    assert modes[2] == (PX4_AUTO_LOITER, setpoints)
                    assert ap.counts["offboard_loss"] == 1
                else:
                    assert len(modes) == 2
                state = first_state(v, timeout_s=2.0)
                # World frame, from different homes: centimetres (the home's 1e-7 degrees).
                assert np.allclose(state.pos_m, sim.pos[i], atol=0.03)
                assert state.pos_m[2] == pytest.approx(6.0, abs=0.35)
        finally:
            for v in vs:
                v.close()


def test_several_vehicles_on_one_port_are_told_apart_by_system_id() -> None:
    with autopilots(["ardupilot", "px4", "ardupilot"], one_port=True) as sim:
        v = MavlinkVehicle(f"udpin:127.0.0.1:{sim.ports[0]}", 1, scenario(), clock=REALTIME)
        try:
            assert v.target == 2
            prepare(v)
            assert v.flavour == "px4"  # system 2's, not its neighbours'
            assert v.other_systems > 0  # it heard systems 1 and 3, and ignored them
            assert [ap.armed for ap in sim.fleet.autopilots] == [False, True, False]
            state = first_state(v)
            assert np.allclose(state.pos_m, sim.pos[1], atol=0.03)
        finally:
            v.close()


def test_a_bad_url_is_a_config_error_naming_the_flag() -> None:
    from protocol.errors import ConfigError

    for url in ("udp:1.2.3.4", "udpin:127.0.0.1:notaport", "http://x", "/dev/ttyUSB0,fast"):
        with pytest.raises(ConfigError, match="--vehicle"):
            MavlinkVehicle(url, 0, scenario(), clock=REALTIME)


def test_a_missing_serial_device_is_a_clear_error() -> None:
    from protocol.mavlink import MavlinkError

    with pytest.raises(MavlinkError, match=r"--vehicle: cannot open MAVLink link /dev/ttyNONE0"):
        MavlinkVehicle("/dev/ttyNONE0,57600", 0, scenario(), clock=REALTIME)


def test_a_control_rate_too_slow_for_px4_is_a_config_error() -> None:
    from dataclasses import replace

    from protocol.errors import ConfigError

    s = scenario()
    slow = replace(s, run=replace(s.run, control_rate_hz=5.0))
    with pytest.raises(ConfigError, match="scenario.run.control_rate_hz"):
        MavlinkVehicle("udpin:127.0.0.1:1", 0, slow, clock=REALTIME)


def test_free_udp_base_is_free() -> None:
    base = free_udp_ports(3)
    for p in range(base, base + 3):
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", p))


def test_garbage_and_malformed_commands_never_stop_an_autopilot(
    client_for: Callable[..., Client],
) -> None:
    with autopilots(["px4"]) as sim:
        c = client_for(sim.ports[0])
        c.wait("HEARTBEAT")
        c.conn.port.sendto(b"\xfd\x09garbage-not-mavlink" * 3, c.conn.clients.copy().pop())
        nan = float("nan")
        c.conn.mav.command_long_send(1, 1, M.MAV_CMD_COMPONENT_ARM_DISARM, 0, nan, *[0.0] * 6)
        ack = c.wait("COMMAND_ACK", lambda m: m.command == M.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack.result == M.MAV_RESULT_DENIED and not sim.ap().armed
        c.conn.mav.set_position_target_local_ned_send(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, VELOCITY_TYPE_MASK, *(0, 0, 0, nan, 0, 0, 0, 0, 0, 0, 0)
        )
        assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
        assert sim.fleet.links[0].bad_data > 0
        assert sim.ap().counts.get("setpoint_refused") == 1
