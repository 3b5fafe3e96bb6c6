"""agent.node on the in-memory bus and a fake clock: the realtime loop's rate, a late tick, the idle
timeout, wall-clock ages, missions through `Brains.apply_mission`, and a close that leaves nothing
open. No test here sleeps in wall time."""

from __future__ import annotations

import logging
from dataclasses import replace

import msgspec
import numpy as np
import pytest

from agent.node import AgentNode
from agent.peers import FIRST_TICKS
from protocol.bus import MemoryBus, MemoryHub
from protocol.cells import cell_of, cell_size_for
from protocol.clock import FakeClock, Pacing
from protocol.keys import Keys
from protocol.messages import (
    AgentBroadcast,
    Mission,
    RunControl,
    VehicleState,
    VelocityCommand,
    decode,
    encode,
)
from protocol.scenario import AgentsConfig, Scenario, Shape
from protocol.scenario_file import scenario_from_dict

SWARM = "t"
KEYS = Keys(SWARM)
POS = (10.0, 5.0, 20.0)
WATCHDOG_S = 600.0  # fake seconds: a loop that runs longer than this has not stopped


def scenario(count: int = 3) -> Scenario:
    return replace(Scenario(), agents=AgentsConfig(count=count))


def vehicle_state(seq: int, pos: tuple[float, float, float] = POS) -> VehicleState:
    return VehicleState(
        vehicle=0, seq=seq, tick=seq, stamp_s=0.0, pos_m=pos, vel_m_s=(0.0, 0.0, 0.0)
    )


class FakeWorld:
    """Sends agent 0 a new vehicle state after every sleep of the node (until `stop_s`), ends
    the flight at `end_s` and can stall the node's host once, at `stall_at_s`, by `stall_s`."""

    def __init__(
        self,
        clock: FakeClock,
        node: AgentNode,
        bus: MemoryBus,
        *,
        end_s: float,
        stop_s: float = float("inf"),
        stall_at_s: float = float("inf"),
        stall_s: float = 0.0,
    ) -> None:
        self.clock, self.node, self.bus = clock, node, bus
        self.t0 = clock.monotonic()
        self.end_s, self.stop_s = end_s, stop_s
        self.stall_at_s, self.stall_s = stall_at_s, stall_s
        self.seq = 0
        self.commands = bus.subscribe(KEYS.vehicle_cmd(0))
        self.send()
        clock.on_sleep(self.on_sleep)

    def send(self) -> None:
        self.seq += 1
        self.bus.put(KEYS.vehicle_state(0), encode(vehicle_state(self.seq)))

    def on_sleep(self, now_s: float) -> None:
        t = now_s - self.t0
        assert t < WATCHDOG_S, "the agent's loop did not stop"
        if t >= self.stall_at_s:
            self.stall_at_s = float("inf")
            self.clock.advance(self.stall_s)
        if t < self.stop_s:
            self.send()
        if t >= self.end_s:
            self.node.done = True

    def tick_stamps_s(self) -> np.ndarray:
        """The wall-clock stamps of the commands the node sent, in order."""
        cmds = [decode(d, VelocityCommand) for _, d in self.commands.drain()]
        return np.array([c.stamp_s for c in cmds])


def realtime_node(count: int = 3) -> tuple[AgentNode, FakeClock, MemoryBus]:
    clock = FakeClock(Pacing.REALTIME)
    bus = MemoryHub().client()
    return AgentNode(0, scenario(count), bus, swarm=SWARM, clock=clock), clock, bus


def test_realtime_ticks_at_the_control_rate_exactly() -> None:
    node, clock, bus = realtime_node()
    seconds = 3.0
    world = FakeWorld(clock, node, bus, end_s=seconds - 0.5 * node.dt_s)
    node.run()
    assert node.dt_s == pytest.approx(0.02)
    assert node.stats.ticks == round(seconds / node.dt_s) == 150
    stamps = world.tick_stamps_s()
    assert len(stamps) == 150
    np.testing.assert_allclose(np.diff(stamps), node.dt_s, rtol=0, atol=2e-4)
    node.close()


def test_a_late_tick_is_skipped_not_made_up_in_a_burst() -> None:
    node, clock, bus = realtime_node()
    dt = node.dt_s
    world = FakeWorld(clock, node, bus, end_s=3.0 - 0.5 * dt, stall_at_s=1.0, stall_s=0.25)
    node.run()
    gaps = np.diff(world.tick_stamps_s())
    late = np.flatnonzero(gaps > dt + 1e-3)
    assert late.size == 1  # one long gap: the stall
    # The tick after the stall is the next one on the grid: 1.02 s + 0.25 s, rounded up to dt.
    assert gaps[late[0]] == pytest.approx(14 * dt, abs=2e-4)
    assert gaps.min() >= dt - 2e-4  # and no two ticks closer than a tick after it
    # 50 ticks before the stall, then one every dt from 1.28 s to 3 s.
    assert node.stats.ticks == 50 + 87


@pytest.mark.parametrize("phase", [0.0, 0.3, 0.9])
def test_realtime_ticks_fall_on_the_wall_clocks_grid(phase: float) -> None:
    """Every agent ticks at the same instants of the wall clock (multiples of dt), whatever
    the phase at which it starts, also after a skipped tick."""
    dt = 0.02
    clock = FakeClock(Pacing.REALTIME, wall_offset_s=1.7e9 + phase * dt)
    bus = MemoryHub().client()
    node = AgentNode(0, scenario(3), bus, swarm=SWARM, clock=clock)
    world = FakeWorld(clock, node, bus, end_s=1.0, stall_at_s=0.5, stall_s=0.123)
    node.run()
    stamps = world.tick_stamps_s()
    assert len(stamps) > 30
    off_grid = np.abs((stamps + dt / 2) % dt - dt / 2)  # distance to the nearest multiple of dt
    assert off_grid.max() < 2e-4
    # The first tick is the first grid instant after the first vehicle state, not later.
    assert stamps[0] - clock.wall() + clock.monotonic() - world.t0 < dt + 2e-4
    node.close()


@pytest.mark.parametrize("step_s", [0.0073, -0.0131, 2.5])
def test_ticks_go_back_onto_the_grid_after_the_wall_clock_is_stepped(step_s: float) -> None:
    """A time daemon steps the wall clock in mid-flight: the ticks after it fall on the new
    wall clock's grid again (within a tick or two), not on the old schedule."""
    dt = 0.02
    clock = FakeClock(Pacing.REALTIME)
    bus = MemoryHub().client()
    node = AgentNode(0, scenario(3), bus, swarm=SWARM, clock=clock)
    world = FakeWorld(clock, node, bus, end_s=1.0)
    stepped = []

    def step(now_s: float) -> None:
        if not stepped and now_s - world.t0 >= 0.5:
            stepped.append(now_s)
            clock.step_wall(step_s)

    clock.on_sleep(step)
    node.run()
    stamps = world.tick_stamps_s()
    after = stamps[stamps > stamps.max() - 0.3]  # the last 0.3 s, well after the step
    off_grid = np.abs((after + dt / 2) % dt - dt / 2)
    assert stepped and len(after) > 10
    assert off_grid.max() < 2e-4
    node.close()


@pytest.mark.parametrize("pacing", [Pacing.REALTIME, Pacing.LOCKSTEP])
def test_the_start_timeout_ends_the_loop_when_no_state_comes(pacing: Pacing) -> None:
    clock = FakeClock(pacing)
    node = AgentNode(0, scenario(), MemoryHub().client(), swarm=SWARM, clock=clock)
    clock.on_sleep(lambda t: None if t < 1000.0 + WATCHDOG_S else pytest.fail("no stop"))
    t0 = clock.monotonic()
    node.run(idle_timeout_s=2.0, start_timeout_s=5.0)
    assert 5.0 < clock.monotonic() - t0 <= 5.0 + 0.06
    assert node.stats.ticks == 0
    node.close()


def test_the_idle_timeout_ends_the_loop_when_the_states_stop() -> None:
    node, clock, bus = realtime_node()
    FakeWorld(clock, node, bus, end_s=WATCHDOG_S - 1.0, stop_s=1.0)
    t0 = clock.monotonic()
    node.run(idle_timeout_s=2.0, start_timeout_s=5.0)
    assert 3.0 < clock.monotonic() - t0 <= 3.0 + 0.06
    # Until then it flew on its last state, at the control rate.
    assert node.stats.ticks == pytest.approx(3.0 / node.dt_s, abs=3)
    node.close()


def peer_broadcast(stamp_s: float, pos: tuple[float, float, float]) -> AgentBroadcast:
    return AgentBroadcast(
        sender=1,
        seq=1,
        tick=0,
        stamp_s=stamp_s,
        pos_m=pos,
        vel_m_s=(0.0, 0.0, 0.0),
        error_m=(0.0, 0.0, 0.0),
        centre_m=pos,
        heading_rad=0.0,
        mode=0,
        structure_ok=False,
        formed=False,
        status="ok",
    )


def test_realtime_ages_and_stamps_are_on_the_wall_clock() -> None:
    node, clock, bus = realtime_node()
    peer = bus.hub.client()
    token = peer.token(KEYS.alive(1))
    first = node.step(vehicle_state(1))  # joins its cells
    assert first.stamp_s == clock.wall()  # far from the monotonic reading: another origin
    assert abs(clock.wall() - clock.monotonic()) > 1e6
    pos = (POS[0] + 3.0, POS[1], POS[2])
    cell = cell_of(pos, cell_size_for(node.scenario.comms.broadcast_radius_m))
    clock.advance(node.dt_s)
    peer.put(KEYS.peer(cell, 1), encode(peer_broadcast(clock.wall() - 0.25, pos)))
    node.step(vehicle_state(2))
    assert node.stats.in_radius_received == 1
    assert node.stats.ages_s == [pytest.approx(0.25, abs=1e-6)]
    assert int(node.brains.peers.valid[0].sum()) == 1
    token.close()
    node.close()


def test_a_mission_goes_to_brains_apply_mission() -> None:
    node, clock, bus = realtime_node()
    node.step(vehicle_state(1))
    bus.put(
        KEYS.mission(),
        encode(Mission(seq=1, formation="line", spacing_m=7.5, destination_m=(0.0, 90.0, 30.0))),
    )
    node.step(vehicle_state(2))
    b = node.brains
    assert (b.formation.shape, b.formation.spacing_m) == (Shape.LINE, 7.5)
    assert b.route.end_m == pytest.approx((0.0, 90.0, 30.0))
    np.testing.assert_array_equal(b.structure.route_s_m, [0.0])
    node.close()


def test_a_mission_behind_a_keep_out_is_fitted_to_the_fence_and_says_so(
    caplog: pytest.LogCaptureFixture,
) -> None:
    keep_out = {"kind": "box", "centre_m": [POS[0], POS[1] + 45.0, 20.0], "size_m": [20, 20, 60]}
    s = scenario_from_dict(
        {"agents": {"count": 3}, "fence": {"enabled": True, "keep_out": [keep_out]}}
    )
    node = AgentNode(0, s, MemoryHub().client(), swarm=SWARM, clock=FakeClock(Pacing.LOCKSTEP))
    node.brains.structure = replace(
        node.brains.structure, centre_m=np.array([POS]), initialised=np.array([True])
    )
    goal = (POS[0], POS[1] + 90.0, 20.0)
    with caplog.at_level(logging.INFO):
        node.apply_mission(Mission(seq=1, formation=None, spacing_m=None, destination_m=goal))
    assert node.brains.route.end_m == pytest.approx(goal)
    # Led round the keep-out (10 m either side of the straight line), not through it.
    assert np.abs(node.brains.route.points_m[:, 0] - POS[0]).max() > 10.0
    assert "fence: shifted route led around keep-out volumes" in caplog.text


def test_run_control_of_the_previous_schema_version_is_dropped_and_counted() -> None:
    node, clock, bus = realtime_node()
    node.step(vehicle_state(1))
    for key in (KEYS.world_control(), KEYS.operator_control()):
        old = {**msgspec.msgpack.decode(encode(RunControl(9, "land", 0, 0.0))), "v": 1}
        bus.put(key, msgspec.msgpack.encode(old))
    node.step(vehicle_state(2))
    assert not node.done
    assert node.stats.drops["schema_version"] == 2
    bus.put(KEYS.operator_control(), encode(RunControl(9, "land", 0, 0.0)))
    node.step(vehicle_state(3))
    assert node.done
    node.close()


def test_close_leaves_nothing_open_on_the_bus() -> None:
    hub = MemoryHub()
    bus = hub.client()
    node = AgentNode(0, scenario(), bus, swarm=SWARM, clock=FakeClock(Pacing.LOCKSTEP))
    node.step(vehicle_state(1))
    far = (POS[0] + 500.0, POS[1], POS[2])  # another cell: new subscriptions and publisher
    node.step(vehicle_state(2, far))
    opened = bus.open_handles()
    kinds = {kind for kind, _ in opened}
    assert kinds == {"publisher", "subscription", "token", "watch"}
    # cells; mission, control, vehicle state; every broadcast, for the first ticks only
    assert sum(kind == "subscription" for kind, _ in opened) == 27 + 3 + 1
    for k in range(3, 3 + FIRST_TICKS):
        node.step(vehicle_state(k, far))
    assert sum(kind == "subscription" for kind, _ in bus.open_handles()) == 27 + 3
    assert KEYS.alive(0) in hub.alive
    node.close()
    assert bus.open_handles() == []
    assert KEYS.alive(0) not in hub.alive
    assert hub.subs == [] and hub.watches == []
    node.close()  # again: nothing happens
    assert bus.open_handles() == []


class KeptVehicle:
    """A vehicle the node is given: it uses it, but its owner closes it."""

    status = "ok"

    def __init__(self) -> None:
        self.closed = False

    def close(self) -> None:
        self.closed = True


def test_close_leaves_a_vehicle_it_was_given_to_its_owner() -> None:
    bus = MemoryHub().client()
    vehicle = KeptVehicle()
    node = AgentNode(0, scenario(), bus, swarm=SWARM, vehicle=vehicle)  # type: ignore[arg-type]
    node.close()
    assert not vehicle.closed
    assert bus.open_handles() == []


def test_lockstep_answers_each_announced_tick_once_on_simulated_time() -> None:
    clock = FakeClock(Pacing.LOCKSTEP)
    bus = MemoryHub().client()
    node = AgentNode(0, scenario(), bus, swarm=SWARM, clock=clock)
    commands = bus.subscribe(KEYS.vehicle_cmd(0))
    sent = [0]

    def world(_now_s: float) -> None:  # one state per sleep; tick 2 announced twice
        ticks = [0, 1, 2, 2, 3]
        if sent[0] < len(ticks):
            t = ticks[sent[0]]
            sent[0] += 1
            state = msgspec.structs.replace(vehicle_state(sent[0]), tick=t)
            bus.put(KEYS.vehicle_state(0), encode(state))
        else:  # every state answered: the world says done
            node.done = True

    clock.on_sleep(world)
    node.run()
    cmds = [decode(d, VelocityCommand) for _, d in commands.drain()]
    assert [c.tick for c in cmds] == [0, 1, 2, 3]
    assert [c.stamp_s for c in cmds] == [t * node.dt_s for t in range(4)]
    assert node.stats.drops["out_of_range"] == 1
    node.close()


def test_under_lockstep_the_vehicle_state_wakes_the_loop_and_in_realtime_it_does_not() -> None:
    """Lockstep waits on the state's event (no polling); realtime ticks on the clock."""
    for pacing, wakes in ((Pacing.LOCKSTEP, True), (Pacing.REALTIME, False)):
        bus = MemoryHub().client()
        node = AgentNode(0, scenario(3), bus, swarm=SWARM, clock=FakeClock(pacing))
        try:
            event = node.vehicle.state_event
            assert (event is not None) is wakes
            if event is not None:
                assert not event.is_set()
                bus.put(Keys(SWARM).vehicle_state(0), b"anything")
                assert event.is_set()
                node.vehicle.poll()  # the bad message is dropped; the event is cleared
                assert not event.is_set()
        finally:
            node.close()
