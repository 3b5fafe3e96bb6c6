"""The world node's MAVLink preflight and landing on one fake clock, with MAVLink vehicles.

The world node flies its simulated autopilots over in-memory MAVLink links
(`world.autopilot.fleet_on`), the agents' `MavlinkVehicle`s sit on the other ends, the run
control goes over a `MemoryHub` bus, and all of them read one `FakeClock`. Each vehicle runs in
its own thread, but the threads take turns (`Turns`): exactly one runs at a time, and every
sleep hands the turn on in a fixed order, so a whole preflight, flight and landing interleave
the same way every time, in a few seconds of wall time, without a wall-time sleep.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from agent.mavlink_phase import Phase
from agent.mavlink_vehicle import MavlinkVehicle, VehicleError
from protocol.bus import MemoryHub
from protocol.clock import FakeClock, Pacing
from protocol.keys import Keys
from protocol.mavlink import M, memory_pair
from protocol.messages import RunControl, VelocityCommand, decode
from protocol.scenario import AgentsConfig, RunConfig, Scenario
from world.autopilot import fleet_on, takeoff_altitudes
from world.node import WorldNode
from world.world import RunResult

SWARM = "mav"
TURN_TIMEOUT_S = 20.0  # a thread that never gets its turn back: the test is stuck, not slow
VEHICLE_POLL_S = 0.002  # a stand-in agent's sleep between two looks (the agent node's order)


class Stopped(BaseException):
    """The test is over: a thread still waiting for its turn unwinds (no `except` catches it)."""


class Turns:
    """Threads taking turns on one `FakeClock`: one runs at a time, and each sleep hands the turn
    to the next live thread in the order they joined (the test's own thread first)."""

    def __init__(self, clock: FakeClock) -> None:
        self.cond = threading.Condition()
        self.order = [threading.get_ident()]
        self.done: set[int] = set()
        self.turn = self.order[0]
        self.stopped = False
        self.errors: list[BaseException] = []
        self.threads: list[threading.Thread] = []
        clock.on_sleep(self._pass)

    def start(self, name: str, program: Callable[[], None]) -> None:
        joined = threading.Event()

        def body() -> None:
            me = threading.get_ident()
            with self.cond:
                self.order.append(me)
            joined.set()
            try:
                with self.cond:
                    self._wait(me)
                program()
            except Stopped:
                pass
            except BaseException as exc:  # reported by the test, not lost in the thread
                self.errors.append(exc)
            finally:
                with self.cond:
                    self.done.add(me)
                    self._hand_on(me)

        th = threading.Thread(target=body, name=name, daemon=True)
        th.start()
        assert joined.wait(TURN_TIMEOUT_S)
        self.threads.append(th)

    def _hand_on(self, me: int) -> None:
        i = self.order.index(me)
        for k in range(1, len(self.order) + 1):
            nxt = self.order[(i + k) % len(self.order)]
            if nxt not in self.done:
                self.turn = nxt
                break
        self.cond.notify_all()

    def _wait(self, me: int) -> None:
        while self.turn != me and not self.stopped:
            if not self.cond.wait(TURN_TIMEOUT_S):
                raise RuntimeError(f"no turn for {TURN_TIMEOUT_S:.0f} s")
        if self.stopped:
            raise Stopped

    def _pass(self, _now_s: float) -> None:
        me = threading.get_ident()
        with self.cond:
            if me not in self.order:
                return
            self._hand_on(me)
            self._wait(me)

    def stop(self) -> list[str]:
        """End every thread still running; the names of those that had not finished."""
        with self.cond:
            self.stopped = True
            self.cond.notify_all()
        for th in self.threads:
            th.join(TURN_TIMEOUT_S)
        return [th.name for th in self.threads if th.is_alive()]


def scenario(preflight_timeout_s: float = 60.0) -> Scenario:
    s = Scenario()
    return replace(
        s,
        name="mavlink-preflight",
        agents=AgentsConfig(count=3, start_centre_m=(0.0, 0.0, 6.0), start_extent_m=(16, 16, 2)),
        run=RunConfig(max_duration_s=1.0, stop_on_arrival=False),
        mavlink=replace(s.mavlink, preflight_timeout_s=preflight_timeout_s),
    )


@dataclass
class Agent:
    """A stand-in for an agent node with a MAVLink vehicle: alive on the bus, prepares the
    vehicle, holds it (zero velocity) from the start until "done", then lands it."""

    i: int
    vehicle: MavlinkVehicle
    hub: MemoryHub
    clock: FakeClock
    running: bool = False
    done: bool = False
    prepare_error: str | None = None
    finished: bool = False  # landed (or never up), and gone from the bus
    phases: list[Phase] = field(default_factory=list)  # the vehicle's phase after each step

    def service(self) -> None:
        for _, data in self._control.drain():
            msg = decode(data, RunControl)
            self.running |= msg.state == "running"
            self.done |= msg.state == "done"
        if not self.phases or self.phases[-1] is not self.vehicle.phase:
            self.phases.append(self.vehicle.phase)

    def run(self) -> None:
        keys = Keys(SWARM)
        bus = self.hub.client()
        token = bus.token(keys.alive(self.i))
        self._control = bus.subscribe(keys.control_all())
        v = self.vehicle
        try:
            v.prepare(self.service, lambda: self.running or self.done)
        except VehicleError as exc:
            self.prepare_error = str(exc)
            v.degrade(str(exc))
        hold = VelocityCommand(self.i, 1, 0, 0.0, (0.0, 0.0, 0.0), 0, (0.0,) * 3, (0.0,) * 3, 0.0)
        while not self.done:
            if v.poll() is not None:
                v.command(hold)
            self.service()
            self.clock.sleep(VEHICLE_POLL_S)
        v.finish(land=True)
        self.service()
        token.close()
        self.finished = True


@dataclass
class Flight:
    node: WorldNode
    agents: list[Agent]
    result: RunResult
    # Per preflight or landing tick: (loop, vehicle time, per vehicle: ready, or down and
    # disarmed).
    ticks: list[tuple[str, float, tuple[bool, ...]]]

    def loop(self, name: str) -> list[tuple[float, tuple[bool, ...]]]:
        return [(boot, ok) for loop, boot, ok in self.ticks if loop == name]


@contextmanager
def flight(
    s: Scenario, reject: dict[int, frozenset[int]] | None = None
) -> Iterator[Callable[[], Flight]]:
    """A world node and its MAVLink agents on one fake clock; call the result to fly."""
    clock = FakeClock(Pacing.REALTIME)
    hub = MemoryHub()
    turns = Turns(clock)
    n = s.agents.count
    pairs = [
        memory_pair((i + 1, M.MAV_COMP_ID_AUTOPILOT1), (i + 1, M.MAV_COMP_ID_ONBOARD_COMPUTER))
        for i in range(n)
    ]
    node = WorldNode(
        s,
        hub.client(),
        clock=clock,
        swarm=SWARM,
        fleet=fleet_on(s, [a for a, _ in pairs], reject=reject),
    )
    fleet = node.fleet
    assert fleet is not None
    altitudes = takeoff_altitudes(s)
    agents = [
        Agent(
            i, MavlinkVehicle(pairs[i][1], i, s, clock=clock, takeoff_z_m=altitudes[i]), hub, clock
        )
        for i in range(n)
    ]
    ticks: list[tuple[str, float, tuple[bool, ...]]] = []
    unscored = node._unscored_tick
    in_landing = False

    def noted(boot_s: float) -> None:  # what each preflight and landing tick found
        unscored(boot_s)
        if in_landing:
            down = tuple(ap.landed and not ap.armed for ap in fleet.autopilots)
            ticks.append(("landing", boot_s, down))
        else:
            settled = np.abs(node.world.vel[:, 2]) < 0.3
            ready = settled & np.array([ap.ready(boot_s) for ap in fleet.autopilots])
            ticks.append(("preflight", boot_s, tuple(map(bool, ready))))

    landing = node._landing

    def noted_landing() -> int:
        nonlocal in_landing
        in_landing = True
        return landing()

    node._unscored_tick = noted  # type: ignore[method-assign]
    node._landing = noted_landing  # type: ignore[method-assign]

    def fly() -> Flight:
        for a in agents:
            turns.start(f"agent {a.i}", a.run)
        result = node.run()
        # The landing's last seconds let every agent see its vehicle down, and leave.
        assert [a.finished for a in agents] == [True] * n
        return Flight(node, agents, result, ticks)

    try:
        yield fly
    finally:
        stuck = turns.stop()
        node.close()
        fleet.close()  # the node leaves a fleet it was given to its owner
        for a in agents:
            a.vehicle.close()
        assert turns.errors == [] and stuck == []


def test_preflight_ends_when_every_vehicle_hovers_under_its_agent_then_all_land() -> None:
    s = scenario()
    with flight(s) as fly:
        f = fly()
    dt, node = s.dt_s, f.node
    # The preflight's last tick is the first at which every vehicle was ready and settled.
    preflight = f.loop("preflight")
    first_ready = next(boot for boot, ok in preflight if all(ok))
    assert preflight[-1][0] == pytest.approx(first_ready)
    assert node.boot0_s == pytest.approx(first_ready + dt)
    assert first_ready < 15.0  # climbs of about 6 m, far inside the 60 s timeout
    assert node.flying.all()
    for a in f.agents:
        assert a.prepare_error is None
        assert a.phases == [Phase.GROUND, Phase.TAKING_OFF, Phase.READY, Phase.FLYING, Phase.GROUND]
    # The flight itself: every vehicle recorded alive, hovering at its takeoff altitude.
    rec = f.result.recording
    assert rec.frames == s.frames
    assert rec.alive.all()
    np.testing.assert_allclose(rec.positions_m[0, :, 2], takeoff_altitudes(s), atol=0.35)
    # The landing ends 2 s (its settling) after every vehicle is down and disarmed.
    landing = f.loop("landing")
    down = next(boot for boot, ok in landing if all(ok))
    assert landing[-1][0] - down == pytest.approx(2.0 - dt, abs=1e-6)
    assert not all(landing[0][1])  # they were flying when it began
    assert all(all(ok) for boot, ok in landing if boot >= down)
    assert [a.vehicle.phase for a in f.agents] == [Phase.GROUND] * 3


def test_a_vehicle_that_never_arms_is_reported_and_left_out_after_the_timeout(
    caplog: pytest.LogCaptureFixture,
) -> None:
    timeout = 12.0
    s = scenario(preflight_timeout_s=timeout)
    never = 2  # an ArduPilot (the flavours alternate) that refuses to arm
    caplog.set_level(logging.INFO, logger="world.node")
    with flight(s, reject={never: frozenset({M.MAV_CMD_COMPONENT_ARM_DISARM})}) as fly:
        f = fly()
    dt, node = s.dt_s, f.node
    assert f.agents[never].prepare_error == (
        "MAV_CMD_COMPONENT_ARM_DISARM to system 3: MAV_RESULT_FAILED"
    )
    # The others were ready long before; the preflight waited for the timeout, no longer.
    preflight = f.loop("preflight")
    others_ready = next(boot for boot, ok in preflight if ok[0] and ok[1])
    assert others_ready < timeout / 2
    assert not any(ok[never] for _, ok in preflight)
    assert timeout <= node.boot0_s <= timeout + 2 * dt
    assert preflight[-1][0] == pytest.approx(node.boot0_s - dt)
    assert node.flying.tolist() == [True, True, False]
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings == [
        "world: not ready after 12 s: vehicle 2 (ardupilot, system 3): GUIDED, disarmed, landed"
    ]
    assert "2 of 3 vehicles flying" in caplog.text
    rec = f.result.recording
    assert rec.alive[:, :2].all() and not rec.alive[:, never].any()  # left out of the flight
    assert all(f.loop("landing")[-1][1])
    assert "world: 3 of 3 vehicles landed and disarmed" in caplog.text


def test_the_same_flight_every_time() -> None:
    s = scenario()
    flown = []
    for _ in range(2):
        with flight(s) as fly:
            flown.append(fly())
    a, b = flown
    assert a.ticks == b.ticks
    np.testing.assert_array_equal(a.result.recording.positions_m, b.result.recording.positions_m)
