"""world.node on the in-memory bus with a fake clock: its realtime and lockstep pacing, decided
by `Clock` alone, without waiting in wall time.

The agents here are stand-ins run from the clock's sleep callback: each reads its vehicle's
state and answers with a velocity command after a chosen delay, or not at all.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pytest

from protocol.bus import MemoryHub
from protocol.clock import FakeClock, Pacing
from protocol.keys import Keys
from protocol.messages import VehicleState, VelocityCommand, decode, encode
from protocol.scenario import AgentsConfig, RouteConfig, RunConfig, Scenario
from protocol.scenario_file import load_scenario
from world.node import MAX_MISSES, WorldNode
from world.world import Outcome, RunResult

SWARM = "t"
VEL = (1.0, 0.0, 0.0)


def tiny(duration_s: float = 2.0) -> Scenario:
    s = load_scenario("formation")
    return replace(
        s,
        name="tiny",
        agents=AgentsConfig(count=3, start_extent_m=(8.0, 8.0, 2.0)),
        route=RouteConfig(destination_m=(30.0, 0.0, 20.0)),
        run=RunConfig(max_duration_s=duration_s, stop_on_arrival=False),
    )


@dataclass
class StandIns:
    """Agents that answer tick k `delay_s[i]` after they read its state, for ticks below
    `last_tick[i]`; `None` delay: never."""

    hub: MemoryHub
    clock: FakeClock
    n: int
    delay_s: list[float | None]
    last_tick: list[int]
    seen: list[list[tuple[int, float]]] = field(default_factory=list)  # per agent (tick, time)
    _pending: list[tuple[int, VehicleState, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        keys = Keys(SWARM)
        self.keys = keys
        self.bus = self.hub.client()
        self.tokens = [self.bus.token(keys.alive(i)) for i in range(self.n)]
        self.subs = [self.bus.subscribe(keys.vehicle_state(i)) for i in range(self.n)]
        self.seen = [[] for _ in range(self.n)]
        self.clock.on_sleep(self.step)

    def step(self, now_s: float) -> None:
        for i, sub in enumerate(self.subs):
            for _, data in sub.drain():
                state = decode(data, VehicleState)
                self.seen[i].append((state.tick, now_s))
                self._pending.append((i, state, now_s))
        waiting = []
        for i, state, t in self._pending:
            delay = self.delay_s[i]
            if delay is None or state.tick >= self.last_tick[i]:
                continue
            if now_s - t < delay:
                waiting.append((i, state, t))
                continue
            cmd = VelocityCommand(
                vehicle=i,
                seq=state.tick + 1,
                tick=state.tick,
                stamp_s=state.stamp_s,
                vel_m_s=VEL,
                mode=0,
                ideal_m=state.pos_m,
                centre_m=state.pos_m,
                heading_rad=0.0,
            )
            self.bus.put(self.keys.vehicle_cmd(i), encode(cmd))
        self._pending = waiting


def fly(
    s: Scenario,
    pacing: Pacing,
    delay_s: list[float | None],
    last_tick: list[int] | None = None,
    lockstep_timeout_s: float = 0.2,
) -> tuple[RunResult, StandIns, WorldNode, FakeClock]:
    hub = MemoryHub()
    clock = FakeClock(pacing)
    n = s.agents.count
    agents = StandIns(hub, clock, n, delay_s, last_tick or [10**9] * n)
    node = WorldNode(
        s, hub.client(), clock=clock, swarm=SWARM, lockstep_timeout_s=lockstep_timeout_s
    )
    try:
        return node.run(), agents, node, clock
    finally:
        node.close()


def test_realtime_ticks_advance_at_the_control_rate_whatever_arrives() -> None:
    s = tiny(duration_s=1.0)
    t_start = FakeClock().monotonic()
    result, agents, _, clock = fly(s, Pacing.REALTIME, [0.0, None, None])  # two never answer
    frames = s.frames
    assert result.recording.frames == frames
    assert result.outcome is Outcome.TIMED_OUT
    assert result.wall_s == pytest.approx((frames + 1) * s.dt_s, abs=1e-6)
    assert clock.monotonic() - t_start == pytest.approx((frames + 1) * s.dt_s, abs=1e-3)
    for seen in agents.seen:  # tick k is read once, one control period after tick k - 1
        ticks = [k for k, _ in seen]
        assert ticks == list(range(frames + 1))
        np.testing.assert_allclose(np.diff([t for _, t in seen]), s.dt_s, atol=1e-6)
    cmd = result.recording.commands_m_s
    assert (cmd[:, 0] == VEL).all()  # the one that answers is flown every tick
    assert not cmd[:, 1:].any()  # the silent ones hover


def test_realtime_a_command_older_than_the_timeout_makes_the_vehicle_hover() -> None:
    s = tiny(duration_s=2.0)
    stop = 40  # agent 0 answers ticks 0..39, then falls silent (still alive)
    result, _, _, _ = fly(s, Pacing.REALTIME, [0.0, 0.0, 0.0], last_tick=[stop, 10**9, 10**9])
    rec = result.recording
    timeout_frames = int(round(s.vehicle.command_timeout_s / s.dt_s))
    cmd = rec.commands_m_s[:, 0]
    # Tick k's commands are taken one period after tick k; agent 0's last one came with tick
    # stop - 1, so at tick k it is (k + 1 - stop) periods old: fresh up to the timeout (tick
    # stop + timeout_frames - 1 is exactly at it), then the vehicle holds.
    assert (cmd[: stop + timeout_frames - 1] == VEL).all()
    assert not cmd[stop + timeout_frames :].any()
    assert (rec.commands_m_s[:, 1] == VEL).all()  # the others keep flying
    assert np.linalg.norm(rec.velocities_m_s[-1, 0]) < 0.05  # hovering by the end
    assert np.linalg.norm(rec.velocities_m_s[-1, 1] - VEL) < 0.05
    assert rec.alive.all()


def test_lockstep_waits_for_slow_answers_and_counts_misses_after_the_timeout() -> None:
    s = tiny(duration_s=0.5)
    timeout = 0.2
    slow = 0.05  # well inside the timeout: waited for, never a miss
    result, agents, node, clock = fly(
        s, Pacing.LOCKSTEP, [slow, 0.0, None], lockstep_timeout_s=timeout
    )
    frames = s.frames
    rec = result.recording
    assert rec.frames == frames
    assert node.misses.tolist() == [0, 0, MAX_MISSES]  # then no longer waited for
    # Every tick waited for the slow agent; the first MAX_MISSES also for the silent one.
    elapsed = clock.monotonic() - FakeClock().monotonic()
    expected = MAX_MISSES * timeout + (frames + 1 - MAX_MISSES) * slow
    assert expected <= elapsed < expected + 0.1
    # Lockstep flies tick k's own answer, late or not; the silent agent's vehicle hovers.
    assert (rec.commands_m_s[:, :2] == VEL).all()
    assert not rec.commands_m_s[:, 2].any()
    assert [k for k, _ in agents.seen[0]] == list(range(frames + 1))


def test_agents_leaving_end_the_run_as_agents_lost() -> None:
    s = tiny(duration_s=2.0)
    hub = MemoryHub()
    clock = FakeClock(Pacing.REALTIME)
    agents = StandIns(hub, clock, 3, [0.0, 0.0, 0.0], [10**9] * 3)

    def leave(now_s: float) -> None:
        if now_s - 1000.0 > 0.5:
            for tok in agents.tokens:
                tok.close()

    clock.on_sleep(leave)
    grace = 0.4
    node = WorldNode(s, hub.client(), clock=clock, swarm=SWARM, membership_grace_s=grace)
    try:
        result = node.run()
    finally:
        node.close()
    assert result.outcome is Outcome.AGENTS_LOST
    # They leave after 0.5 s; the departure counts `grace` later (at 0.02 s a frame).
    assert 20 + grace / 0.02 < result.recording.frames < 30 + grace / 0.02
    assert not result.recording.alive[-1].any()


def test_a_router_loss_does_not_end_the_run() -> None:
    """Every token vanishes for 2 s (longer than the grace) and comes back: the agents stay
    alive throughout, the run goes on to its last frame; a real departure then still counts."""
    s = tiny(duration_s=3.0)
    hub = MemoryHub()
    clock = FakeClock(Pacing.REALTIME)
    StandIns(hub, clock, 3, [0.0, 0.0, 0.0], [10**9] * 3)

    def outage(now_s: float) -> None:
        hub.outage(0.5 < now_s - 1000.0 < 2.5)

    clock.on_sleep(outage)
    node = WorldNode(s, hub.client(), clock=clock, swarm=SWARM, membership_grace_s=1.0)
    try:
        result = node.run()
    finally:
        node.close()
    assert result.outcome is Outcome.TIMED_OUT
    assert result.recording.alive.all()
    assert node.departures.pending() == []


def test_close_closes_every_handle_it_opened() -> None:
    hub = MemoryHub()
    bus = hub.client()
    node = WorldNode(tiny(), bus, clock=FakeClock(Pacing.LOCKSTEP), swarm=SWARM)
    opened = bus.open_handles()
    keys = Keys(SWARM)
    assert ("subscription", keys.vehicle_cmd_all()) in opened
    assert ("watch", keys.alive_all()) in opened
    assert ("publisher", keys.world_control()) in opened
    assert sum(kind == "publisher" for kind, _ in opened) == 3 + 1  # a state per vehicle
    node.close()
    assert bus.open_handles() == []
    assert hub.subs == [] and hub.watches == []
    node.close()  # again: nothing happens
    assert bus.open_handles() == []


@dataclass
class KeptFleet:
    """A fleet the node is given: it flies it, but its owner closes it."""

    autopilots: list[Any]
    closed: bool = False

    def __len__(self) -> int:
        return len(self.autopilots)

    def close(self) -> None:
        self.closed = True


@dataclass
class Home:
    home_enu_m: tuple[float, float, float]


def test_close_leaves_a_fleet_it_was_given_to_its_owner() -> None:
    bus = MemoryHub().client()
    fleet = KeptFleet([Home((10.0 * i, 0.0, 0.0)) for i in range(3)])
    node = WorldNode(tiny(), bus, clock=FakeClock(Pacing.LOCKSTEP), swarm=SWARM, fleet=fleet)  # type: ignore[arg-type]
    assert node.world.pos[:, 0].tolist() == [0.0, 10.0, 20.0]  # at the autopilots' homes
    node.close()
    assert not fleet.closed
    assert bus.open_handles() == []


def test_under_lockstep_a_command_wakes_the_world_waiting_for_answers() -> None:
    for pacing, wakes in ((Pacing.LOCKSTEP, True), (Pacing.REALTIME, False)):
        hub = MemoryHub()
        node = WorldNode(tiny(0.1), hub.client(), clock=FakeClock(pacing), swarm=SWARM)
        try:
            event = node._cmd_event
            assert (event is not None) is wakes
            if event is not None:
                hub.client().put(Keys(SWARM).vehicle_cmd(1), b"anything")
                assert event.is_set()
        finally:
            node.close()


@pytest.mark.parametrize("timeout_s", [0.123, 0.2, 0.3, 0.37])
def test_a_lockstep_wait_for_a_silent_agent_ends_at_its_timeout_whatever_the_timeout(
    timeout_s: float,
) -> None:
    """A wait whose last slice lands exactly on the deadline still moves the fake clock on
    (0.123 s froze it at the deadline for good before)."""
    result, _, node, _ = fly(
        tiny(0.3), Pacing.LOCKSTEP, [0.05, 0.0, None], lockstep_timeout_s=timeout_s
    )
    assert result.recording.frames == tiny(0.3).frames
    assert node.misses.tolist() == [0, 0, MAX_MISSES]
