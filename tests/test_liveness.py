"""agent.liveness: the structure's bounded wait, stuck detection and the boundary-following
escape, each kernel with exact expectations; both rules off by default; one small trap that
times out without them and arrives with them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from agent.liveness import (
    EscapeState,
    WaitState,
    boundary_velocity,
    choose_side,
    escape_command,
    restore_error,
    update_escape,
    update_wait,
)
from bench.env_generator import environment, with_algorithm
from deploy.outputs import fly, scenario_metrics
from protocol.scenario import AlgorithmConfig, RunConfig
from protocol.types import Mode

CFG = AlgorithmConfig()


def test_liveness_rules_are_off_by_default() -> None:
    assert CFG.bounded_wait is False
    assert CFG.stuck_escape is False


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
    st: EscapeState, dist: float, near: bool = True, open_side: bool = False, side: int = 1
) -> EscapeState:
    return update_escape(
        st,
        np.array([dist]),
        np.array([near]),
        np.array([open_side]),
        np.array([side], np.int8),
        np.array([True]),
        0.5,
        _escape_cfg(),
    )


def test_an_agent_without_progress_near_an_obstacle_starts_an_escape_after_the_bound() -> None:
    st = _step(EscapeState.empty(1), 10.0)  # the first tick sets the best distance
    st = _step(st, 10.0)
    assert st.side[0] == 0 and st.since_s[0] == 0.5
    st = _step(st, 9.5, side=-1)  # less than stuck_progress_m (1 m): no progress; 1 s
    assert st.side[0] == -1 and st.since_s[0] == 0.0 and st.elapsed_s[0] == 0.0
    assert st.best_m[0] == 9.5


def test_progress_or_open_space_or_a_near_slot_is_never_stuck() -> None:
    st = _step(EscapeState.empty(1), 10.0)
    st = _step(st, 10.0)
    assert _step(st, 8.9).since_s[0] == 0.0  # progress
    assert _step(st, 10.0, near=False).since_s[0] == 0.0  # away from obstacles
    assert _step(st, 2.0).since_s[0] == 0.0  # within twice the tolerance of its slot


def test_escape_ends_on_the_open_side_and_a_timed_out_one_makes_the_next_turn_the_other_way() -> (
    None
):
    st = EscapeState(
        best_m=np.array([10.0]),
        since_s=np.array([0.0]),
        side=np.array([1], np.int8),
        elapsed_s=np.array([0.0]),
        next_side=np.array([0], np.int8),
    )
    done = _step(st, 12.0, open_side=True)
    assert done.side[0] == 0 and done.next_side[0] == 0
    for _ in range(5):
        st = _step(st, 12.0)
        assert st.side[0] == 1
    st = _step(st, 12.0)  # 3 s: the bound
    assert st.side[0] == 0 and st.next_side[0] == -1
    st = _step(st, 12.0)
    st = _step(st, 12.0)
    st = _step(st, 12.0, side=1)
    assert st.side[0] == -1 and st.next_side[0] == 0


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
    off = scenario_metrics(fly(s))
    assert off["outcome"] == "timed_out" and off["collisions"]["total"] == 0
    on = scenario_metrics(fly(with_algorithm(s, bounded_wait=True, stuck_escape=True)))
    assert on["arrived"] and on["collisions"]["total"] == 0
    assert on["min_obstacle_clearance_m"] >= 1.0
