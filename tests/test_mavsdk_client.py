"""An independent MAVLink client flies the world's simulated autopilots.

MAVSDK (the `mavsdk` wheel, v4: the C++ MAVSDK library through ctypes, no pymavlink, no code of
this project) connects to each flavour over UDP on 127.0.0.1, finds the autopilot, arms, takes
off, flies an offboard velocity setpoint and lands, as it would against PX4 or ArduPilot SITL.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import numpy as np
import pytest

mavsdk = pytest.importorskip("mavsdk")

from mavsdk import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.plugins.action import Action  # noqa: E402
from mavsdk.plugins.offboard import Offboard, VelocityNedYaw  # noqa: E402
from mavsdk.plugins.telemetry import Telemetry  # noqa: E402

from deploy.launcher import free_udp_ports  # noqa: E402
from protocol.clock import Pacing, SystemClock  # noqa: E402
from protocol.frames import GeodeticOrigin  # noqa: E402
from protocol.scenario import VehicleConfig  # noqa: E402
from world.autopilot import Fleet, serve  # noqa: E402
from world.kinematics import VehicleLimits  # noqa: E402


def until(ok: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if ok():
            return True
        time.sleep(0.05)
    return ok()


@pytest.mark.parametrize("flavour", ["px4", "ardupilot"])
def test_mavsdk_finds_arms_takes_off_and_flies_offboard_velocity(flavour: str) -> None:
    port = free_udp_ports(1)
    origin = GeodeticOrigin(47.397742, 8.545594, 488.0)
    fleet = Fleet.udp([flavour], [port], origin, np.zeros((1, 3)), sensor_range_m=15.0)
    stop = threading.Event()
    limits = VehicleLimits.from_config(VehicleConfig())
    sim = threading.Thread(
        target=serve,
        args=(fleet, limits, 0.02, stop),
        kwargs={"clock": SystemClock(Pacing.REALTIME)},
        daemon=True,
    )
    sim.start()
    ap = fleet.autopilots[0]
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        assert int(sdk.add_any_connection(f"udpin://127.0.0.1:{port}")) == 0  # SUCCESS
        system = sdk.first_autopilot(10.0)
        assert system is not None and system.get_system_id() == 1
        action, telemetry, offboard = Action(system), Telemetry(system), Offboard(system)
        action.arm()
        assert ap.armed
        action.takeoff()
        assert until(lambda: telemetry.position().relative_altitude_m > 1.5, 10.0)
        assert until(telemetry.in_air, 3.0)
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        time.sleep(1.2)  # MAVSDK streams at 20 Hz; PX4 wants a stream before OFFBOARD
        offboard.start()
        assert ap.mode == ("OFFBOARD" if flavour == "px4" else "GUIDED")
        north0 = telemetry.position_velocity_ned().position.north_m
        offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
        time.sleep(3.0)
        pv = telemetry.position_velocity_ned()
        assert pv.velocity.north_m_s == pytest.approx(2.0, abs=0.2)
        assert pv.position.north_m - north0 > 4.5
        offboard.stop()
        action.land()
        assert until(lambda: ap.landed and not ap.armed, 20.0)
    finally:
        sdk.destroy()
        stop.set()
        sim.join(5.0)
        fleet.close()
