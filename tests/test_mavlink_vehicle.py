"""The agent's MAVLink vehicle on a fake clock: its phases, its streams and its recovery.

The vehicle and the simulated autopilots share one `FakeClock` and talk over in-memory links
(`protocol.mavlink.memory_pair`): every time the vehicle sleeps, the autopilots fly the steps
that are due, so a whole preflight, a link loss and a recovery run in a fraction of a second of
wall time, the same way every time. `transition` is checked on its own, arrow by arrow.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pytest

from agent.mavlink_phase import Event, Phase, status_of, transition
from agent.mavlink_profiles import VEHICLE_PROFILES, Takeoff, profile_of
from agent.mavlink_vehicle import (
    ACK_TIMEOUT_S,
    ACK_TRIES,
    LINK_TIMEOUT_S,
    MavlinkVehicle,
    VehicleCommandError,
)
from protocol.clock import FakeClock, Pacing
from protocol.frames import GeodeticOrigin
from protocol.mavlink import COPTER_MODES, PX4_AUTO_LOITER, PX4_OFFBOARD, M, memory_pair
from protocol.messages import AgentBroadcast, VehicleState, VelocityCommand, decode
from protocol.scenario import Scenario, VehicleConfig
from world.autopilot import PROFILES, Fleet, FleetFlight
from world.kinematics import VehicleLimits
from world.mavlink_profiles import PX4_STREAM_MIN_S

STEP_S = 0.02  # the simulated autopilots' step


def scenario() -> Scenario:
    s = Scenario()
    m = replace(s.mavlink, origin_lat_deg=47.397742, origin_lon_deg=8.545594, origin_alt_m=488.0)
    return replace(s, agents=replace(s.agents, start_centre_m=(0.0, 0.0, 6.0)), mavlink=m)


class Rig:
    """One simulated autopilot and one MAVLink vehicle on a fake clock, over memory links."""

    def __init__(
        self,
        flavour: str,
        home_enu_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        reject: frozenset[int] = frozenset(),
    ) -> None:
        s = scenario()
        m = s.mavlink
        origin = GeodeticOrigin(m.origin_lat_deg, m.origin_lon_deg, m.origin_alt_m)
        self.ap_link, self.v_link = memory_pair(
            (1, M.MAV_COMP_ID_AUTOPILOT1), (1, M.MAV_COMP_ID_ONBOARD_COMPUTER)
        )
        home = np.array([home_enu_m])
        fleet = Fleet(
            [flavour], [self.ap_link], origin, home, sensor_range_m=15.0, reject={0: reject}
        )
        self.flight = FleetFlight(fleet, VehicleLimits.from_config(VehicleConfig()), STEP_S)
        self.ap = fleet.autopilots[0]
        self.clock = FakeClock(Pacing.REALTIME)
        self.t0 = self.clock.monotonic()
        self.v = MavlinkVehicle(self.v_link, 0, s, clock=self.clock)
        self.sent: list[tuple[float, str]] = []  # (time, type) of what the vehicle sent
        self.phases: list[tuple[float, Phase]] = [(0.0, self.v.phase)]
        self.v_link.mav.set_send_callback(self._sent)
        self.clock.on_sleep(self._step)
        on = self.v._on

        def noted(event: Event, now: float) -> None:  # every transition, with its time
            on(event, now)
            if self.v.phase is not self.phases[-1][1]:
                self.phases.append((self.t(), self.v.phase))

        self.v._on = noted  # type: ignore[method-assign]

    def t(self) -> float:
        return self.clock.monotonic() - self.t0

    def _sent(self, msg: Any) -> None:
        self.sent.append((self.t(), msg.get_type()))

    def _step(self, _: float) -> None:
        while self.flight.boot_s <= self.t():
            self.flight.step()

    def prepare(self, hold_s: float = 0.0) -> None:
        """The preflight; the flight starts `hold_s` after the vehicle is READY."""

        def started() -> bool:
            ready = [t for t, p in self.phases if p is Phase.READY]
            return bool(ready) and self.t() >= ready[0] + hold_s

        self.v.prepare(lambda: None, started)

    def fly(self, seconds: float, vel: tuple[float, float, float] = (1.0, 0.0, 0.0)) -> None:
        """The agent node's loop: a poll and a command every tick."""
        end = self.t() + seconds
        while self.t() < end:
            self.v.poll()
            self.v.command(VelocityCommand(0, 1, 0, 0.0, vel, 0, (0.0,) * 3, (0.0,) * 3, 0.0))  # type: ignore[arg-type]
            self.clock.sleep(self.v.dt_s)

    def cut(self, lost: bool) -> None:
        self.ap_link.lost = self.v_link.lost = lost

    def first_state(self, timeout_s: float = 2.0) -> VehicleState:
        """The vehicle's first state, polled once a tick for `timeout_s` of fake time at most."""
        end = self.t() + timeout_s
        while self.t() < end:
            state = self.v.poll()
            if state is not None:
                return state
            self.clock.sleep(self.v.dt_s)
        raise AssertionError(f"no vehicle state within {timeout_s} s")

    def setpoint_times(self, since: float = 0.0) -> list[float]:
        return [
            t for t, kind in self.sent if kind == "SET_POSITION_TARGET_LOCAL_NED" and t >= since
        ]


# The transition function, arrow by arrow ----------------------------------------------------


def test_the_flight_arrows() -> None:
    def after(phase: Phase, event: Event) -> Phase:
        new, beneath = transition(phase, phase, event)
        assert new is beneath
        return new

    assert after(Phase.GROUND, Event.TAKEOFF) is Phase.TAKING_OFF
    assert after(Phase.TAKING_OFF, Event.AIRBORNE) is Phase.READY
    assert after(Phase.READY, Event.START) is Phase.FLYING
    assert after(Phase.FLYING, Event.TAKEN_AWAY) is Phase.RECOVERING
    assert after(Phase.RECOVERING, Event.MODE_SENT) is Phase.ASKED
    assert after(Phase.ASKED, Event.RETRY) is Phase.RECOVERING
    assert after(Phase.ASKED, Event.RECOVERED) is Phase.FLYING
    assert after(Phase.FLYING, Event.HOLD) is Phase.HOLDING
    assert after(Phase.HOLDING, Event.RESUME) is Phase.RECOVERING
    assert after(Phase.HOLDING, Event.FINISH) is Phase.GROUND
    assert after(Phase.GROUND, Event.HOLD) is Phase.GROUND  # nothing to hold
    assert after(Phase.FLYING, Event.START) is Phase.FLYING  # no arrow: unchanged
    for phase in Phase:
        assert after(phase, Event.DEGRADE) is Phase.DEGRADED
        assert after(Phase.DEGRADED, Event.RESUME) is Phase.DEGRADED  # final


def test_a_lost_link_keeps_the_flight_beneath_it() -> None:
    assert transition(Phase.FLYING, Phase.FLYING, Event.LINK_LOST) == (Phase.LOST, Phase.FLYING)
    # The operator holds meanwhile: back, it holds; flown by the agent: back, it recovers.
    assert transition(Phase.LOST, Phase.FLYING, Event.HOLD) == (Phase.LOST, Phase.HOLDING)
    assert transition(Phase.LOST, Phase.HOLDING, Event.LINK_BACK) == (Phase.HOLDING,) * 2
    assert transition(Phase.LOST, Phase.ASKED, Event.LINK_BACK) == (Phase.RECOVERING,) * 2
    assert transition(Phase.LOST, Phase.TAKING_OFF, Event.LINK_BACK) == (Phase.TAKING_OFF,) * 2
    assert transition(Phase.LOST, Phase.FLYING, Event.FINISH) == (Phase.LOST, Phase.GROUND)
    assert transition(Phase.DEGRADED, Phase.DEGRADED, Event.LINK_LOST)[0] is Phase.DEGRADED
    statuses = {status_of(p) for p in Phase if p not in (Phase.LOST, Phase.DEGRADED)}
    assert statuses == {"ok"} and status_of(Phase.LOST) == "lost"
    assert status_of(Phase.DEGRADED) == "degraded"


# The vehicle against a simulated autopilot, on the fake clock ---------------------------------


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_preflight_takes_off_to_the_start_altitude(flavour: str) -> None:
    rig = Rig(flavour)
    rig.prepare(hold_s=0.5)
    assert [p for _, p in rig.phases] == [
        Phase.GROUND,
        Phase.TAKING_OFF,
        Phase.READY,
        Phase.FLYING,
    ]
    assert rig.ap.armed and not rig.ap.landed and rig.ap.in_flight_mode()
    assert rig.flight.pos[0, 2] == pytest.approx(6.0, abs=0.35)
    assert rig.t() < 10.0  # of fake time: climbing 6 m at up to 2.5 m/s, and the stream
    if flavour == "px4":  # 1.2 s of stream before OFFBOARD, then climbing on setpoints
        first = rig.setpoint_times()[0]
        asked = [t for t, kind in rig.sent if kind == "COMMAND_LONG" and t > first]
        assert rig.ap.acks[4] == (M.MAV_CMD_DO_SET_MODE, M.MAV_RESULT_ACCEPTED)
        assert asked[0] - first >= 1.2
    else:  # no setpoint before the takeoff is done: one would cancel it
        takeoff_done = rig.phases[2][0]
        assert rig.setpoint_times() and min(rig.setpoint_times()) >= takeoff_done


def test_the_vehicle_streams_hold_at_20_hz_and_commands_once_a_tick() -> None:
    rig = Rig("px4")
    rig.prepare(hold_s=2.0)
    ready_at, start_at = (t for t, p in rig.phases if p in (Phase.READY, Phase.FLYING))
    stream = [t for t in rig.setpoint_times(ready_at) if t < start_at]
    gaps = np.diff(stream)
    assert len(stream) > 20 and gaps.min() >= 0.05 - 1e-9 and gaps.max() <= 0.05 + 0.0021
    assert rig.ap.setpoint_enu.tolist() == [0.0, 0.0, 0.0]  # hold
    start = rig.t()
    rig.fly(1.0)
    flown = rig.setpoint_times(start)
    assert len(flown) == pytest.approx(1.0 / rig.v.dt_s, abs=1)  # one per tick, no stream
    assert rig.ap.setpoint_enu.tolist() == [1.0, 0.0, 0.0]


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_link_loss_then_recovery(flavour: str) -> None:
    rig = Rig(flavour)
    rig.prepare()
    rig.fly(1.0)
    cut = rig.t()
    rig.cut(True)
    rig.fly(4.0)
    lost_at = next(t for t, p in rig.phases if p is Phase.LOST)
    # Lost LINK_TIMEOUT_S after the last message (which came at most a step before the cut).
    assert LINK_TIMEOUT_S - STEP_S <= lost_at - cut <= LINK_TIMEOUT_S + rig.v.dt_s + STEP_S
    assert rig.v.status == "lost"
    quiet = [k for t, k in rig.sent if t > lost_at]
    assert set(quiet) == {"HEARTBEAT"}  # no setpoint, no command while lost
    # The autopilot's own failsafe acted: ArduPilot stopped in GUIDED, PX4 went to AUTO.LOITER.
    want = COPTER_MODES["GUIDED"] if flavour == "ardupilot" else PX4_AUTO_LOITER
    assert rig.ap.custom_mode == want
    assert float(np.linalg.norm(rig.flight.vel[0])) < 0.1
    back = rig.t()
    rig.cut(False)
    rig.fly(4.0)
    after = [p for t, p in rig.phases if t > back]
    if flavour == "ardupilot":  # still in GUIDED: the first fresh heartbeat ends the recovery
        assert after == [Phase.RECOVERING, Phase.FLYING]
    else:  # a 1.2 s stream, then OFFBOARD, then the heartbeat that shows it
        assert after == [Phase.RECOVERING, Phase.ASKED, Phase.FLYING]
        times = {p: t for t, p in rig.phases if t > back}
        assert times[Phase.ASKED] - times[Phase.RECOVERING] >= 1.2
        assert rig.ap.custom_mode == PX4_OFFBOARD and rig.ap.counts["offboard_loss"] == 1
    assert rig.v.status == "ok" and rig.ap.in_flight_mode()
    x0 = rig.flight.pos[0, 0]
    rig.fly(1.0)
    assert rig.flight.pos[0, 0] - x0 > 0.5  # flying the agent's commands again


def test_hold_and_resume() -> None:
    rig = Rig("px4")
    rig.prepare()
    rig.fly(0.5)
    rig.v.hold()
    assert rig.v.phase is Phase.HOLDING and rig.ap.custom_mode == PX4_AUTO_LOITER
    start = rig.t()
    rig.fly(1.0)
    assert rig.setpoint_times(start) == []  # holding: the agent's commands are not sent
    rig.v.resume()
    rig.fly(3.0)
    assert [p for t, p in rig.phases if t >= start] == [
        Phase.RECOVERING,
        Phase.ASKED,
        Phase.FLYING,
    ]
    assert rig.ap.custom_mode == PX4_OFFBOARD


def test_a_refused_recovery_degrades_the_vehicle() -> None:
    rig = Rig("ardupilot")
    rig.prepare()
    rig.fly(0.5)
    rig.ap.reject = frozenset({M.MAV_CMD_DO_SET_MODE})
    rig.ap.custom_mode = COPTER_MODES["LOITER"]  # a pilot took it: the agent takes it back
    rig.fly(2.0)
    assert [p for _, p in rig.phases][-3:] == [Phase.RECOVERING, Phase.ASKED, Phase.DEGRADED]
    assert rig.v.status == "degraded"
    start = rig.t()
    rig.fly(1.0)
    assert rig.setpoint_times(start) == []


def test_landing_at_the_finish() -> None:
    rig = Rig("ardupilot")
    rig.prepare()
    rig.v.finish(land=True)
    assert rig.v.phase is Phase.GROUND
    assert rig.ap.landed and not rig.ap.armed


def test_the_vehicle_profiles_match_the_simulated_autopilots() -> None:
    """What the companion expects of a flavour is what the world's autopilot of it does."""
    for flavour, vehicle in VEHICLE_PROFILES.items():
        autopilot = PROFILES[flavour]
        assert vehicle.flight_mode == autopilot.flight_mode
        assert vehicle.hold_mode in autopilot.modes and vehicle.hold_mode != vehicle.flight_mode
        assert vehicle.streams_before_flight_mode == autopilot.stream_before_flight_mode
        if vehicle.streams_before_flight_mode:
            assert vehicle.stream_before_flight_mode_s > PX4_STREAM_MIN_S
        climbs = vehicle.takeoff is Takeoff.CLIMB_ON_SETPOINTS
        assert climbs == autopilot.lifts_off_on_setpoint
        assert profile_of(autopilot.autopilot_type) is vehicle
    assert profile_of(M.MAV_AUTOPILOT_GENERIC) is None


def test_a_refused_command_is_a_clear_error_and_the_vehicle_is_degraded() -> None:
    rig = Rig("ardupilot", reject=frozenset({M.MAV_CMD_COMPONENT_ARM_DISARM}))
    with pytest.raises(VehicleCommandError) as err:
        rig.prepare()
    assert str(err.value) == "MAV_CMD_COMPONENT_ARM_DISARM to system 1: MAV_RESULT_FAILED"
    rig.v.degrade(str(err.value))
    assert rig.v.status == "degraded" and rig.v.phase is Phase.DEGRADED
    start, before = rig.t(), rig.ap.counts.get("setpoints", 0)
    rig.fly(2.0)
    assert rig.setpoint_times(start) == []  # never flies blind ...
    assert rig.ap.counts.get("setpoints", 0) == before  # ... and the autopilot got none
    assert not rig.ap.armed


def test_an_unanswered_command_times_out_with_its_name() -> None:
    rig = Rig("px4")
    rig.v.wait("heartbeat", lambda: rig.v.heartbeat is not None, 5.0, lambda: None)
    rig.cut(True)
    start = rig.t()
    with pytest.raises(
        VehicleCommandError,
        match="MAV_CMD_COMPONENT_ARM_DISARM to system 1: no COMMAND_ACK after 3 tries",
    ):
        rig.v.command_ack(M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    tries = [t for t, kind in rig.sent if kind == "COMMAND_LONG" and t >= start]
    assert len(tries) == ACK_TRIES == 3
    assert rig.t() - start == pytest.approx(ACK_TRIES * ACK_TIMEOUT_S, abs=0.05)
    assert not rig.ap.armed


def test_home_from_global_position_when_home_position_is_refused() -> None:
    rig = Rig(
        "ardupilot", home_enu_m=(25.0, -40.0, 0.0), reject=frozenset({M.MAV_CMD_REQUEST_MESSAGE})
    )
    rig.prepare()
    assert (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_FAILED) in rig.ap.acks
    state = rig.first_state()
    # The world frame from GLOBAL_POSITION_INT: centimetres (its 1e-7 degrees).
    np.testing.assert_allclose(state.pos_m, rig.flight.pos[0], atol=0.05)
    assert state.pos_m[0] == pytest.approx(25.0, abs=0.05)


def test_a_degraded_agent_tells_its_peers_and_commands_nothing() -> None:
    from agent.node import AgentNode
    from protocol.bus import MemoryHub
    from protocol.keys import Keys

    rig = Rig("px4", reject=frozenset({M.MAV_CMD_COMPONENT_ARM_DISARM}))
    hub = MemoryHub()
    watcher = hub.client().subscribe(Keys("t").peer_all())
    node = AgentNode(0, scenario(), hub.client(), swarm="t", clock=rig.clock, vehicle=rig.v)
    seen: list[tuple[float, AgentBroadcast]] = []

    def listen(_: float) -> None:  # a peer, on the same clock; it ends the run after 2 s
        seen.extend((rig.t(), decode(d, AgentBroadcast)) for _, d in watcher.drain())
        if seen and rig.t() - seen[0][0] >= 2.0:
            node.done = True

    rig.clock.on_sleep(listen)
    try:
        node.run(idle_timeout_s=5.0)
    finally:
        node.close()
    degraded_at = seen[0][0]
    assert len(seen) >= 10 and {b.status for _, b in seen} == {"degraded"}
    # PX4's stream before OFFBOARD went out during the preflight, and nothing since it failed.
    assert rig.setpoint_times() and max(rig.setpoint_times()) < degraded_at
    assert not rig.ap.armed
