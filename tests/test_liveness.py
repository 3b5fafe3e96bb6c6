"""agent.liveness: the structure's bounded wait, stuck detection and the boundary-following
escape, each kernel with exact expectations; the rules on by default, off in `printed` and
`no-liveness`; one small trap that times out without them and arrives with them; the rally
point for agents that never heard a peer against the kept structure of one that lost its peers
in flight."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from agent.brain import Brains, TickInput
from agent.liveness import (
    EscapeState,
    WaitState,
    boundary_velocity,
    choose_side,
    escape_command,
    followed_part,
    never_heard,
    open_toward,
    past_hit,
    rally_input,
    restore_error,
    update_escape,
    update_wait,
)
from agent.tables import PeerState
from bench.env_generator import environment, with_algorithm
from deploy.inproc import radius_pairs
from deploy.outputs import fly, scenario_metrics
from protocol.scenario import (
    ALGORITHM_PRESETS,
    AlgorithmConfig,
    AlgorithmPreset,
    CommsConfig,
    FormationConfig,
    RouteConfig,
    RunConfig,
    VehicleConfig,
)
from protocol.types import Mode
from world.kinematics import VehicleLimits, step_vehicles

CFG = AlgorithmConfig()


def test_liveness_rules_are_on_by_default_and_off_in_printed_and_no_liveness() -> None:
    assert CFG.bounded_wait and CFG.stuck_escape and CFG.rally_point
    for preset in (AlgorithmPreset.PRINTED, AlgorithmPreset.NO_LIVENESS):
        named = ALGORITHM_PRESETS[preset]
        assert not (named["bounded_wait"] or named["stuck_escape"] or named["rally_point"])


# The bounded wait ----------------------------------------------------------------------------
def test_restore_error_counts_every_agent_until_released_then_only_those_formed() -> None:
    peer = np.array([[[10.0, 0.0, 0.0], [0.5, 0.0, 0.0]]])
    known = np.array([[True, True]])
    own = np.array([[0.0, 0.5, 0.0]])
    mean, lagging = restore_error(peer, known, own, np.array([False]), 3.0)
    np.testing.assert_allclose(mean, [[10.5 / 3, 0.5 / 3, 0.0]])
    assert lagging.tolist() == [True]
    mean, lagging = restore_error(peer, known, own, np.array([True]), 3.0)
    np.testing.assert_allclose(mean, [[0.25, 0.25, 0.0]])
    assert lagging.tolist() == [True]


def test_restore_error_of_nobody_counted_is_zero() -> None:
    peer = np.array([[[10.0, 0.0, 0.0]]])
    mean, _ = restore_error(
        peer, np.array([[True]]), np.array([[0.0, 8.0, 0.0]]), np.array([True]), 3.0
    )
    np.testing.assert_array_equal(mean, [[0.0, 0.0, 0.0]])


def test_wait_is_released_after_the_bound_and_ends_when_nobody_lags() -> None:
    dt, bound = 0.5, 2.0
    st = WaitState.empty(1)
    held, lag = np.array([True]), np.array([True])
    for _ in range(3):
        st = update_wait(st, held, lag, dt, bound)
        assert not st.released[0]
    assert st.held_s[0] == 1.5
    st = update_wait(st, held, lag, dt, bound)
    assert st.released[0] and st.held_s[0] == 0.0
    # Released, it stays so while an agent lags, even with the structure moving again.
    st = update_wait(st, np.array([False]), lag, dt, bound)
    assert st.released[0]
    st = update_wait(st, np.array([False]), np.array([False]), dt, bound)
    assert not st.released[0] and st.held_s[0] == 0.0


def test_wait_clock_restarts_when_the_structure_is_not_held() -> None:
    st = WaitState(held_s=np.array([1.5]), released=np.array([False]))
    st = update_wait(st, np.array([False]), np.array([True]), 0.5, 2.0)
    assert st.held_s[0] == 0.0 and not st.released[0]


# Stuck detection and escape --------------------------------------------------------------------
def _escape_cfg() -> AlgorithmConfig:
    return replace(CFG, stuck_escape=True, stuck_after_s=1.0, escape_max_s=3.0)


def _step(
    st: EscapeState,
    dist: float,
    near: bool = True,
    open_side: bool = False,
    side: int = 1,
    x: float = 0.0,
    blocked: bool = False,
) -> EscapeState:
    """One tick of an agent at (x, 0, 0) whose slot lies `dist` ahead along +y."""
    return update_escape(
        st,
        np.array([[x, 0.0, 0.0]]),
        np.array([[0.0, dist, 0.0]]),
        np.array([near]),
        np.array([open_side]),
        np.array([side], np.int8),
        np.array([True]),
        np.array([blocked]),
        0.5,
        _escape_cfg(),
    )


def test_an_agent_without_progress_near_an_obstacle_starts_an_escape_after_the_bound() -> None:
    st = _step(EscapeState.empty(1), 10.0)  # the first tick sets the best distance
    st = _step(st, 10.0)
    assert st.side[0] == 0 and st.since_s[0] == 0.5
    st = _step(st, 9.5, side=-1)  # less than stuck_progress_m (1 m): no progress; 1 s
    assert st.side[0] == -1 and st.since_s[0] == 0.0 and st.elapsed_s[0] == 0.0
    assert st.best_m[0] == 9.5 and st.limit_s[0] == 3.0


def test_progress_or_open_space_or_a_near_slot_or_a_blocked_slot_is_never_stuck() -> None:
    st = _step(EscapeState.empty(1), 10.0)
    st = _step(st, 10.0)
    assert _step(st, 8.9).since_s[0] == 0.0  # progress
    assert _step(st, 10.0, near=False).since_s[0] == 0.0  # away from obstacles
    assert _step(st, 2.0).since_s[0] == 0.0  # within twice the tolerance of its slot
    assert _step(st, 10.0, blocked=True).since_s[0] == 0.0  # its slot is in an obstacle
    assert _step(st, 10.0).side[0] == 1  # none of these: 1 s without progress, escaping


def test_an_agent_that_follows_a_receding_slot_makes_progress() -> None:
    # The slot recedes as fast as the agent goes (the distance stays 10 m), but the agent
    # moves towards it: 0.6 m along +y per tick, 1.2 m in two, progress; sideways it is not.
    st = _step(EscapeState.empty(1), 10.0)
    ahead = st
    for k in range(8):
        ahead = update_escape(
            ahead,
            np.array([[0.0, 0.6 * (k + 1), 0.0]]),
            np.array([[0.0, 10.0, 0.0]]),
            np.array([True]),
            np.array([False]),
            np.array([1], np.int8),
            np.array([True]),
            np.array([False]),
            0.5,
            _escape_cfg(),
        )
        assert ahead.side[0] == 0 and ahead.since_s[0] <= 0.5
    sideways = st
    for k in range(3):
        sideways = _step(sideways, 10.0, x=0.6 * (k + 1))
    assert sideways.side[0] == 1  # 1 s without progress: escaping


def test_a_timed_out_escape_turns_round_at_once_for_twice_as_long() -> None:
    st = EscapeState(
        best_m=np.array([10.0]),
        anchor_m=np.zeros((1, 3)),
        since_s=np.array([0.0]),
        side=np.array([1], np.int8),
        elapsed_s=np.array([0.0]),
        limit_s=np.array([3.0]),
        hit_m=np.zeros((1, 3)),
        hit_normal=np.zeros((1, 3)),
        part=np.array([-1]),
    )
    done = _step(st, 12.0, open_side=True)
    assert done.side[0] == 0 and done.limit_s[0] == 0.0
    for _ in range(5):
        st = _step(st, 12.0)
        assert st.side[0] == 1
    st = _step(st, 12.0)  # 3 s: the bound; the other side at once, for 6 s
    assert st.side[0] == -1 and st.elapsed_s[0] == 0.0 and st.limit_s[0] == 6.0
    for _ in range(11):
        st = _step(st, 12.0)
        assert st.side[0] == -1
    st = _step(st, 12.0)
    assert st.side[0] == 1 and st.limit_s[0] == 12.0


def test_an_escape_does_not_leave_towards_the_face_it_started_from() -> None:
    # The episode started at a face at x = 5 (outward normal -x); the slot lies beyond it.
    st = replace(
        EscapeState.empty(3),
        side=np.array([1, 1, 0], np.int8),
        hit_m=np.array([[5.0, 0.0, 10.0]] * 3),
        hit_normal=np.array([[-1.0, 0.0, 0.0]] * 3),
    )
    pos = np.array([[0.0, -8.0, 10.0], [9.0, -8.0, 10.0], [0.0, -8.0, 10.0]])
    goal = np.array([[50.0, 20.0, 0.0]] * 3)
    # Row 0: still in front of the face, the slot behind it: the face stands in the way.
    # Row 1: beyond the face's plane (it went round the end): past. Row 2: not escaping.
    assert past_hit(st, pos, goal).tolist() == [False, True, True]
    assert past_hit(st, pos, -goal).tolist() == [True, True, True]  # the slot in front of it


def test_the_open_side_must_lead_away_from_every_near_surface() -> None:
    pos = np.array([[0.0, 0.0, 10.0]] * 3)
    goal = np.array([[0.6, -0.8, 0.0]] * 3)
    # Row 0: one face north of the agent, the slot south-east: open.
    # Row 1: the same face and, 5 m east, another one (a concave corner): the way into it is
    # not open. Row 2: that second face is beyond the obstacle boundary (6 m): open.
    points = np.array(
        [
            [[0.0, 4.0, 10.0], [0.0, 4.0, 10.0]],
            [[0.0, 4.0, 10.0], [5.0, 0.0, 10.0]],
            [[0.0, 4.0, 10.0], [7.0, 0.0, 10.0]],
        ]
    )
    mask = np.array([[True, False], [True, True], [True, True]])
    assert open_toward(pos, goal, points, mask, 6.0).tolist() == [True, False, True]
    assert open_toward(pos, goal, points, np.zeros_like(mask), 6.0).tolist() == [True] * 3


def test_head_on_the_side_is_the_preferred_one_otherwise_the_one_toward_the_goal() -> None:
    pos = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 10.0]])
    point = np.array([[1.0, 0.0, 10.0], [1.0, 0.0, 10.0]])
    goal = np.array([[10.0, 0.0, 0.0], [10.0, 5.0, 0.0]])
    pref = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    # Normal (-1, 0, 0); its left tangent (0, -1, 0).
    assert choose_side(pos, point, goal, pref).tolist() == [-1, -1]
    pref = -pref
    assert choose_side(pos, point, goal, pref).tolist() == [1, -1]


def test_trapped_agent_gets_a_command_along_the_boundary() -> None:
    pos = np.array([[0.0, 0.0, 10.0]])
    point = np.array([[1.0, 0.0, 10.0]])  # pressed 1 m from a face at x = 1
    goal = np.array([[10.0, 0.0, 2.0]])  # its slot behind the face, 2 m higher
    v = boundary_velocity(pos, point, goal, np.array([-1], np.int8), 5.0, 5.0, 2.0)
    # Along the face toward +y at 5 m/s, off the face at the clamped 5 m/s, up at 2 * 2 m/s.
    np.testing.assert_allclose(v, [[-5.0, 5.0, 4.0]])
    v = boundary_velocity(
        np.array([[-5.0, 0.0, 10.0]]), point, goal, np.array([1], np.int8), 5.0, 5.0, 2.0
    )
    np.testing.assert_allclose(v, [[2.0, -5.0, 4.0]])  # 6 m off a 5 m standoff: 2 m/s back in


def test_escape_command_replaces_only_escaping_rows_and_sets_avoidance() -> None:
    cfg = replace(_escape_cfg(), brake_accel_m_s2=0.0)
    cmd = np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    mode = np.array([Mode.FORMATION, Mode.FORMATION], np.int8)
    pos = np.array([[0.0, 0.0, 10.0], [50.0, 0.0, 10.0]])
    point = np.array([[1.0, 0.0, 10.0], [60.0, 0.0, 10.0]])
    goal = np.array([[10.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    none_k = np.zeros((2, 0, 3))
    out, out_mode = escape_command(
        cmd,
        mode,
        np.array([-1, 0], np.int8),
        np.zeros((2, 3)),
        pos,
        point,
        goal,
        none_k,
        none_k,
        np.zeros((2, 0), bool),
        np.zeros((2, 0), bool),
        point[:, None, :],
        np.ones((2, 1), bool),
        cfg,
    )
    # Row 0: alpha (0.25) of the boundary velocity (-5, 5, 0); row 1 untouched.
    np.testing.assert_allclose(out, [[-1.25, 1.25, 0.0], [2.0, 0.0, 0.0]])
    assert out_mode.tolist() == [Mode.AVOIDANCE, Mode.FORMATION]


# One small trap ------------------------------------------------------------------------------
def test_liveness_turns_a_trapped_timeout_into_an_arrival() -> None:
    env = environment("trap", 3, 0)  # 3 agents in a line, a U across the route
    s = replace(env.scenario, run=replace(env.scenario.run, max_duration_s=90.0))
    assert isinstance(s.run, RunConfig) and s.agents.count == 3
    off = scenario_metrics(fly(with_algorithm(s, **ALGORITHM_PRESETS[AlgorithmPreset.NO_LIVENESS])))
    assert off["outcome"] == "timed_out" and off["collisions"]["total"] == 0
    on = scenario_metrics(fly(s))  # the defaults: the rules on
    assert on["arrived"] and on["collisions"]["total"] == 0
    assert on["min_obstacle_clearance_m"] >= 1.0


# Joining from a wide start: the rally point --------------------------------------------------
DT = 0.125  # exact in binary
RALLY = (100.0, 0.0, 20.0)


def _nobody() -> PeerState:
    return PeerState.none()


def _heard(pos: tuple[float, float, float]) -> PeerState:
    """One message from peer 1 at `pos`, with no structure yet."""
    none = PeerState.none()
    return replace(
        none,
        sender=np.array([1], np.int64),
        seq=np.array([1], np.int64),
        stamp_s=np.zeros(1),
        pos_m=np.array([pos]),
        vel_m_s=np.zeros((1, 3)),
        error_m=np.zeros((1, 3)),
        centre_m=np.zeros((1, 3)),
        heading_rad=np.zeros(1),
        mode=np.zeros(1, np.int8),
        structure_ok=np.zeros(1, bool),
        formed=np.zeros(1, bool),
    )


def _one(rally: bool = True, members: int = 3) -> Brains:
    cfg = replace(CFG, rally_point=rally)
    b = Brains(
        np.array([0]), cfg, FormationConfig(), RouteConfig(), CommsConfig(), DT, 1, rally_m=RALLY
    )
    b.set_members(np.arange(members))
    return b


def _tick(b: Brains, now_s: float, pos: np.ndarray, inbox: PeerState) -> np.ndarray:
    m = len(inbox)
    out = b.tick(
        TickInput(
            now_s=now_s,
            pos_m=pos,
            vel_m_s=np.zeros((1, 3)),
            sensed_points_m=np.zeros((1, 1, 3)),
            sensed_mask=np.zeros((1, 1), bool),
            inbox_rows=np.zeros(m, np.int64),
            inbox=inbox,
            inbox_points_m=np.zeros((m, 1, 3)),
            inbox_mask=np.zeros((m, 1), bool),
        )
    )
    return out.command_m_s[0]


def test_never_heard_is_sticky_and_needs_other_members() -> None:
    heard = np.array([False, True, False])
    members = np.array([3, 3, 1])
    assert never_heard(heard, members, True).tolist() == [True, False, False]
    assert not never_heard(heard, members, False).any()
    pos = np.zeros((2, 3))
    err, vel = rally_input(pos, np.ones((2, 3)), np.ones((2, 3)), np.array([True, False]), 5.0)
    np.testing.assert_array_equal(err, [[5.0, 5.0, 5.0], [1.0, 1.0, 1.0]])
    np.testing.assert_array_equal(vel, [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])


def test_an_agent_that_never_heard_a_peer_heads_for_the_rally_point_until_it_hears_one() -> None:
    b = _one()
    pos = np.array([[0.0, 0.0, 20.0]])
    cmds = [_tick(b, k * DT, pos, _nobody()) for k in range(12)]
    # init_wait_s (0.5 s, 4 ticks) as before: still; then toward (100, 0, 20), no structure.
    for c in cmds[:4]:
        np.testing.assert_array_equal(c, [0.0, 0.0, 0.0])
    assert cmds[-1][0] > 1.0 and abs(cmds[-1][1]) < 1e-9 and abs(cmds[-1][2]) < 1e-9
    assert not b.structure.initialised[0]
    # It hears a peer: Eq 3 starts its structure at once and the rally point is over.
    _tick(b, 12 * DT, pos, _heard((10.0, 0.0, 20.0)))
    assert b.structure.initialised[0]
    np.testing.assert_allclose(b.structure.anchor_m, [[5.0, 0.0, 20.0]])


def test_at_the_rally_point_hearing_nobody_it_starts_its_own_structure_there() -> None:
    b = _one()
    pos = np.array([RALLY])
    for k in range(5):  # 4 ticks of init_wait_s, then one at the rally point
        _tick(b, k * DT, pos, _nobody())
    assert not b.structure.initialised[0] and b.rallied[0]
    _tick(b, 5 * DT, pos, _nobody())
    assert b.structure.initialised[0] and not b.heard[0]
    np.testing.assert_allclose(b.structure.anchor_m, [RALLY])


def test_without_the_rule_a_lone_agent_starts_its_own_structure() -> None:
    b = _one(rally=False)
    for k in range(6):
        _tick(b, k * DT, np.array([[0.0, 0.0, 20.0]]), _nobody())
    assert b.structure.initialised[0]
    alone = _one(members=1)  # a formation of one: nobody to wait for
    _tick(alone, 0.0, np.array([[0.0, 0.0, 20.0]]), _nobody())
    assert alone.structure.initialised[0]


def test_an_agent_that_loses_its_peers_in_flight_keeps_its_structure_not_the_rally_point() -> None:
    on, off = _one(rally=True), _one(rally=False)
    pos = np.array([[0.0, 0.0, 20.0]])
    for k in range(40):  # heard for 1 s, then nothing for 4 s (stale after 1 s)
        inbox = _heard((10.0, 0.0, 20.0)) if k < 8 else _nobody()
        c_on, c_off = _tick(on, k * DT, pos, inbox), _tick(off, k * DT, pos, inbox)
        np.testing.assert_array_equal(c_on, c_off)  # today's behaviour, tick for tick
    assert on.peers.count()[0] == 0 and on.structure.initialised[0]
    assert on.heard[0]


def _fly_three(rally: bool, seconds: float) -> tuple[list[np.ndarray], list[np.ndarray], Brains]:
    """Two agents at the start centre (0, 0, 20), a third 95 m east, out of the 60 m broadcast
    radius; every agent in one `Brains`, messages within the radius, the world's kinematics.
    Returns per tick the positions and the centre estimates, and the brains."""
    cfg = replace(CFG, rally_point=rally)
    route = RouteConfig(destination_m=(300.0, 0.0, 20.0))
    b = Brains(
        np.arange(3), cfg, FormationConfig(), route, CommsConfig(), DT, 1, rally_m=(0, 0, 20)
    )
    pos = np.array([[-4.0, 0.0, 20.0], [4.0, 0.0, 20.0], [95.0, 0.0, 20.0]])
    vel = np.zeros((3, 3))
    limits = VehicleLimits.from_config(VehicleConfig())
    outbox = None
    track, centres = [], []
    for k in range(int(seconds / DT)):
        if outbox is None:
            rows = cols = np.zeros(0, np.int64)
            inbox = PeerState.none()
        else:
            rows, cols = radius_pairs(outbox.broadcast.pos_m, pos, 60.0)
            inbox = outbox.broadcast
        out = b.tick(
            TickInput(
                now_s=k * DT,
                pos_m=pos,
                vel_m_s=vel,
                sensed_points_m=np.zeros((3, 1, 3)),
                sensed_mask=np.zeros((3, 1), bool),
                inbox_rows=rows,
                inbox=inbox,
                inbox_points_m=np.zeros((len(inbox), 1, 3)),
                inbox_mask=np.zeros((len(inbox), 1), bool),
                inbox_index=cols,
            )
        )
        track.append(pos.copy())
        centres.append(b.structure.centre_m.copy())
        pos, vel = step_vehicles(pos, vel, out.command_m_s, np.zeros_like(pos), limits, DT)
        outbox = out
    return track, centres, b


def test_a_far_agent_rallies_joins_and_the_centre_estimates_settle() -> None:
    track, centres, b = _fly_three(rally=True, seconds=30.0)
    assert track[16][2, 0] < 94.0  # after 2 s it has left its start westward, toward the rally
    assert b.heard.all() and b.structure.initialised.all()
    spread = [float(np.ptp(c, axis=0).max()) for c in centres]
    assert spread[-1] < 0.05  # one estimate of the structure among the three
    joined = next(k for k in range(len(centres)) if b.structure.initialised.all() and k > 0)
    assert max(spread[-40:]) <= max(spread[joined : joined + 40])


def test_without_the_rally_point_the_far_agent_keeps_a_structure_of_its_own() -> None:
    track, centres, b = _fly_three(rally=False, seconds=6.0)
    # It started its own structure where it stood and flies that one, east, away from the
    # others' (they do not hear it): two estimates tens of metres apart.
    assert track[-1][2, 0] > 95.0
    assert np.linalg.norm(centres[-1][2] - centres[-1][0]) > 50.0


# The bounded wait in the agent's loop ---------------------------------------------------------
def _lagging_peer(seq: int, now_s: float) -> PeerState:
    """Peer 1, formed, 16 m behind its slot (D_j = (16, 0, 0)): with this agent on its slot the
    mean error is 8 m, and Eq 18 holds the structure: 4 m/s - 0.5 1/s x 8 m = 0."""
    return replace(
        _heard((-20.0, 0.0, 20.0)),
        seq=np.array([seq], np.int64),
        stamp_s=np.array([now_s]),
        error_m=np.array([[16.0, 0.0, 0.0]]),
        structure_ok=np.array([True]),
        formed=np.array([True]),
    )


def _structure_speeds(bounded: bool, seconds: float) -> list[float]:
    cfg = replace(CFG, bounded_wait=bounded, bounded_wait_s=2.0, stuck_escape=False)
    route = RouteConfig(destination_m=(500.0, 0.0, 20.0))
    b = Brains(np.array([0]), cfg, FormationConfig(), route, CommsConfig(), DT, 1)
    b.set_members(np.arange(2))
    pos = np.array([[0.0, 0.0, 20.0]])
    speeds = []
    for k in range(int(seconds / DT)):
        out = b.tick(
            TickInput(
                now_s=k * DT,
                pos_m=pos,
                vel_m_s=np.zeros((1, 3)),
                sensed_points_m=np.zeros((1, 1, 3)),
                sensed_mask=np.zeros((1, 1), bool),
                inbox_rows=np.zeros(1, np.int64),
                inbox=_lagging_peer(k + 1, k * DT),
                inbox_points_m=np.zeros((1, 1, 3)),
                inbox_mask=np.zeros((1, 1), bool),
            )
        )
        pos = out.ideal_m  # this agent keeps to its slot; the peer never catches up
        speeds.append(float(np.linalg.norm(b.structure.vel_m_s[0])))
    return speeds


def test_a_structure_held_by_a_lagging_agent_advances_after_the_bounded_wait() -> None:
    held = _structure_speeds(bounded=False, seconds=6.0)
    assert max(held[8:]) < 0.5  # Eq 18 alone: held still for as long as the peer lags
    bounded = _structure_speeds(bounded=True, seconds=6.0)
    assert max(bounded[8:16]) < 0.5  # held for the first 2 s ...
    assert min(bounded[-8:]) > 3.9  # ... then it advances at the structure's speed (4 m/s)


def test_an_escape_keeps_following_its_part_past_a_gap_it_can_pass() -> None:
    """Two pillars 9 m apart (surface to surface): an agent following pillar 0 at the 5 m
    standoff is 4 m from pillar 1, nearer than its own; it keeps following pillar 0 round
    (through the gap) rather than pillar 1, until pillar 1 comes within the join distance (3 m,
    the exclusion radius): closer than that the two are one obstacle."""
    pos = np.array([[0.0, 0.0, 20.0], [0.0, 0.0, 20.0], [0.0, 0.0, 20.0], [0.0, 0.0, 20.0]])
    far = np.array([-5.0, 0.0, 20.0])  # pillar 0's nearest point, 5 m away
    points = np.stack([np.stack([far, np.array([d, 0.0, 20.0])]) for d in (4.0, 2.5, 4.0, 4.0)])
    mask = np.ones((4, 2), dtype=np.bool_)
    mask[2, 0] = False  # row 2: pillar 0 no longer known
    nearest = np.array([1, 1, 1, 1])
    d_near = np.array([4.0, 2.5, 4.0, 4.0])
    part = np.array([0, 0, 0, -1])
    out = followed_part(part, pos, points, mask, nearest, d_near, 3.0)
    np.testing.assert_array_equal(out, [0, 1, 1, 1])
