"""agent.kernel: every rule with hand-computed values, and the invariants of `control`."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from agent.kernel import (
    ControlInput,
    alignment,
    avoidance_velocity,
    brake,
    clamp_speed,
    cohesion,
    control,
    escape,
    formation_velocity,
    obstacle_repulsion,
    select_mode,
    separation,
    smooth,
)
from protocol.scenario import AlgorithmConfig, AvoidanceLaw, FormationLaw, ObstacleRepulsion
from protocol.types import Mode

TOL = 1e-12
ORIGIN = np.zeros((1, 3))


def row(*v: float) -> np.ndarray:
    return np.array([v], dtype=np.float64)


def pts(*points: tuple[float, float, float]) -> np.ndarray:
    """One agent's (1, K, 3) points."""
    return np.array([points], dtype=np.float64).reshape(1, len(points), 3)


def ones(k: int) -> np.ndarray:
    return np.ones((1, k), dtype=np.bool_)


# --------------------------------------------------------------------------- Eqs 14-17

FORM_CFG = AlgorithmConfig(w_vector=0.25, w_from=2.0, w_destination=0.5)
VEL = row(1.0, 2.0, 3.0)
ERR = row(0.5, -1.0, 2.0)
V_C = row(4.0, 0.0, 0.0)
DEST = row(10.0, 0.0, -2.0)


def test_formation_velocity_structure_law_exact() -> None:
    # (1 - 0.25) ((4, 0, 0) + 2 (0.5, -1, 2)) + 0.25 (1, 2, 3)
    v = formation_velocity(FormationLaw.STRUCTURE, VEL, ERR, V_C, DEST, FORM_CFG)
    np.testing.assert_allclose(v, row(4.0, -1.0, 3.75), atol=TOL)


def test_formation_velocity_structure_law_ignores_destination() -> None:
    a = formation_velocity(FormationLaw.STRUCTURE, VEL, ERR, V_C, DEST, FORM_CFG)
    b = formation_velocity(FormationLaw.STRUCTURE, VEL, ERR, V_C, -7.0 * DEST, FORM_CFG)
    np.testing.assert_array_equal(a, b)


def test_formation_velocity_paper_law_exact() -> None:
    # (1 - 0.25)((1, 2, 3) + 2 (0.5, -1, 2)) + 0.25 (1, 2, 3) + 0.5 (10, 0, -2)
    v = formation_velocity(FormationLaw.PAPER, VEL, ERR, V_C, DEST, FORM_CFG)
    np.testing.assert_allclose(v, row(6.75, 0.5, 5.0), atol=TOL)


def test_formation_velocity_paper_law_collapses_as_paper_notes_4() -> None:
    # V + (1 - W_vector) W_from D_i + W_destination D_dest; V_c plays no part.
    v = formation_velocity(FormationLaw.PAPER, VEL, ERR, 100.0 * V_C, DEST, FORM_CFG)
    expected = VEL + 0.75 * 2.0 * ERR + 0.5 * DEST
    np.testing.assert_allclose(v, expected, atol=TOL)


# --------------------------------------------------------------------------- Eqs 19-21

R_M, W_OBS = 8.0, -1.2


@pytest.mark.parametrize("mode", list(ObstacleRepulsion))
def test_repulsion_one_point_inside_radius(mode: ObstacleRepulsion) -> None:
    f = obstacle_repulsion(ORIGIN, pts((3.0, 4.0, 0.0)), ones(1), R_M, W_OBS, mode)
    # W (R - d) unit(p - P) = -1.2 * 3 * (0.6, 0.8, 0): away from the point.
    np.testing.assert_allclose(f, row(-2.16, -2.88, 0.0), atol=TOL)


@pytest.mark.parametrize("mode", list(ObstacleRepulsion))
def test_repulsion_point_beyond_radius_is_zero(mode: ObstacleRepulsion) -> None:
    f = obstacle_repulsion(ORIGIN, pts((0.0, 0.0, 8.5)), ones(1), R_M, W_OBS, mode)
    np.testing.assert_array_equal(f, row(0.0, 0.0, 0.0))


@pytest.mark.parametrize("mode", list(ObstacleRepulsion))
def test_repulsion_point_exactly_at_radius_is_zero(mode: ObstacleRepulsion) -> None:
    f = obstacle_repulsion(ORIGIN, pts((8.0, 0.0, 0.0)), ones(1), R_M, W_OBS, mode)
    np.testing.assert_array_equal(f, row(0.0, 0.0, 0.0))


@pytest.mark.parametrize("mode", list(ObstacleRepulsion))
def test_repulsion_masked_point_ignored(mode: ObstacleRepulsion) -> None:
    mask = np.array([[True, False]])
    f = obstacle_repulsion(ORIGIN, pts((2.0, 0.0, 0.0), (0.0, 1.0, 0.0)), mask, R_M, W_OBS, mode)
    np.testing.assert_allclose(f, row(-7.2, 0.0, 0.0), atol=TOL)


@pytest.mark.parametrize("mode", list(ObstacleRepulsion))
def test_repulsion_no_points_is_zero(mode: ObstacleRepulsion) -> None:
    f = obstacle_repulsion(ORIGIN, np.zeros((1, 0, 3)), np.zeros((1, 0), bool), R_M, W_OBS, mode)
    np.testing.assert_array_equal(f, row(0.0, 0.0, 0.0))


@pytest.mark.parametrize("mode", list(ObstacleRepulsion))
def test_repulsion_symmetric_pair_cancels_exactly(mode: ObstacleRepulsion) -> None:
    pos = row(5.0, 5.0, 20.0)
    pair = pts((7.0, 5.0, 20.0), (3.0, 5.0, 20.0))
    np.testing.assert_array_equal(
        obstacle_repulsion(pos, pair, ones(2), R_M, W_OBS, mode), row(0.0, 0.0, 0.0)
    )


def test_repulsion_sum_adds_each_point() -> None:
    two = pts((2.0, 0.0, 0.0), (0.0, 2.0, 0.0))
    f = obstacle_repulsion(ORIGIN, two, ones(2), R_M, W_OBS, ObstacleRepulsion.SUM)
    np.testing.assert_allclose(f, row(-7.2, -7.2, 0.0), atol=TOL)


def test_repulsion_mean_uses_the_mean_point() -> None:
    two = pts((2.0, 0.0, 0.0), (0.0, 2.0, 0.0))
    f = obstacle_repulsion(ORIGIN, two, ones(2), R_M, W_OBS, ObstacleRepulsion.MEAN)
    # Mean point (1, 1, 0) at sqrt 2: -1.2 (8 - sqrt 2) (1, 1, 0) / sqrt 2.
    g = -1.2 * (8.0 - np.sqrt(2.0)) / np.sqrt(2.0)
    np.testing.assert_allclose(f, row(g, g, 0.0), atol=TOL)


def test_repulsion_is_per_row() -> None:
    pos = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    points = np.array([[[2.0, 0.0, 0.0]], [[100.0, 0.0, 5.0]]])
    f = obstacle_repulsion(pos, points, np.ones((2, 1), bool), R_M, W_OBS, ObstacleRepulsion.SUM)
    np.testing.assert_allclose(f, [[-7.2, 0.0, 0.0], [0.0, 0.0, -3.6]], atol=TOL)


# --------------------------------------------------------------------------- Boids rules


def test_separation_exact_and_beyond_radius_zero() -> None:
    peers = pts((0.0, 1.0, 0.0), (0.0, 0.0, -2.0), (5.0, 0.0, 0.0))
    f = separation(ORIGIN, peers, ones(3), 3.0, -1.0)
    # -(3 - 1)(0, 1, 0) - (3 - 2)(0, 0, -1); the third is beyond r.
    np.testing.assert_allclose(f, row(0.0, -2.0, 1.0), atol=TOL)


def test_separation_respects_mask() -> None:
    peers = pts((0.0, 1.0, 0.0), (1.0, 0.0, 0.0))
    f = separation(ORIGIN, peers, np.array([[False, True]]), 3.0, -1.0)
    np.testing.assert_allclose(f, row(-2.0, 0.0, 0.0), atol=TOL)


def test_separation_coincident_agent_finite_and_nonzero() -> None:
    f = separation(row(1.0, 2.0, 3.0), pts((1.0, 2.0, 3.0)), ones(1), 3.0, -1.0)
    assert np.isfinite(f).all()
    # Full strength W r along the first fallback direction (+x), pushed away.
    np.testing.assert_allclose(f, row(-3.0, 0.0, 0.0), atol=TOL)


def test_separation_two_coincident_peers_use_distinct_directions() -> None:
    f = separation(ORIGIN, pts((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)), ones(2), 3.0, -1.0)
    a = 2.399963229728653
    np.testing.assert_allclose(f, row(-3.0 - 3.0 * np.cos(a), -3.0 * np.sin(a), 0.0), atol=TOL)


def test_separation_parts_a_coincident_pair() -> None:
    pos = np.array([[4.0, 4.0, 20.0], [4.0, 4.0, 20.0]])
    peers = pos[::-1, None, :].copy()  # agent 0 sees agent 1 and vice versa
    ids = np.array([3, 8])
    f = separation(pos, peers, np.ones((2, 1), bool), 3.0, -1.0, ids, ids[::-1, None])
    np.testing.assert_allclose(f[0], -f[1], atol=TOL)
    assert np.linalg.norm(f[0] - f[1]) > 1.0


def test_cohesion_exact_mean_of_masked_neighbours() -> None:
    peers = pts((2.0, 0.0, 0.0), (0.0, 4.0, 0.0), (100.0, 100.0, 100.0))
    f = cohesion(ORIGIN, peers, np.array([[True, True, False]]), 0.15)
    np.testing.assert_allclose(f, row(0.15, 0.3, 0.0), atol=TOL)


def test_cohesion_zero_without_neighbours() -> None:
    f = cohesion(row(1.0, 1.0, 1.0), pts((9.0, 9.0, 9.0)), np.zeros((1, 1), bool), 0.15)
    np.testing.assert_array_equal(f, row(0.0, 0.0, 0.0))


def test_alignment_exact_mean_velocity_difference() -> None:
    peer_vel = pts((2.0, 0.0, 0.0), (4.0, 2.0, 0.0), (-50.0, 0.0, 0.0))
    f = alignment(row(1.0, 1.0, 1.0), peer_vel, np.array([[True, True, False]]), 0.01)
    np.testing.assert_allclose(f, row(0.02, 0.0, -0.01), atol=TOL)


def test_alignment_zero_without_neighbours() -> None:
    f = alignment(row(1.0, 2.0, 3.0), np.zeros((1, 0, 3)), np.zeros((1, 0), bool), 0.01)
    np.testing.assert_array_equal(f, row(0.0, 0.0, 0.0))


# --------------------------------------------------------------------------- escape

AWAY_MINUS_X = row(-1.0, 0.0, 0.0)  # repulsion of an obstacle ahead on +x
UP = row(0.0, 0.0, 1.0)


def test_escape_zero_without_repulsion() -> None:
    np.testing.assert_array_equal(escape(row(5.0, 0.0, 0.0), ORIGIN, UP, 1.0), ORIGIN)


def test_escape_head_on_takes_preferred_direction_at_goal_speed() -> None:
    np.testing.assert_allclose(
        escape(row(5.0, 0.0, 0.0), AWAY_MINUS_X, UP, 1.0), row(0.0, 0.0, 5.0), atol=TOL
    )


def test_escape_head_on_projects_preference_on_tangent_plane() -> None:
    pref = row(1.0, 1.0, 0.0) / np.sqrt(2.0)
    np.testing.assert_allclose(
        escape(row(5.0, 0.0, 0.0), AWAY_MINUS_X, pref, 1.0), row(0.0, 5.0, 0.0), atol=TOL
    )


def test_escape_keeps_purely_tangential_goal() -> None:
    goal = row(0.0, 5.0, -2.0)
    np.testing.assert_allclose(escape(goal, 3.0 * AWAY_MINUS_X, UP, 1.0), goal, atol=TOL)


def test_escape_keeps_receding_goal() -> None:
    goal = row(-4.0, 1.0, 0.0)
    np.testing.assert_allclose(escape(goal, AWAY_MINUS_X, UP, 1.0), goal, atol=TOL)


def test_escape_oblique_goal_exact() -> None:
    # Into the face: -3; tangential (0, 4, 0); blocked 1 - 4/5 = 0.2; plus 0.2 * 5 * up; weight 0.5.
    out = escape(row(3.0, 4.0, 0.0), AWAY_MINUS_X, UP, 0.5)
    np.testing.assert_allclose(out, row(0.0, 2.0, 0.5), atol=TOL)


# --------------------------------------------------------------------------- Eqs 22-23

FORCES = [row(1.0, 0.0, 0.0), row(0.0, 1.0, 0.0), row(0.0, 0.0, 1.0), row(1.0, 1.0, 1.0)]
F_ESC = row(-1.0, 0.0, 0.0)  # forces sum to (1, 2, 2)


def test_avoidance_velocity_damped_exact() -> None:
    v = avoidance_velocity(AvoidanceLaw.DAMPED, row(2.0, 0.0, 0.0), *FORCES, F_ESC, 0.5)
    np.testing.assert_allclose(v, row(1.5, 1.0, 1.0), atol=TOL)


def test_avoidance_velocity_momentum_exact() -> None:
    v = avoidance_velocity(AvoidanceLaw.MOMENTUM, row(2.0, 0.0, 0.0), *FORCES, F_ESC, 0.5)
    np.testing.assert_allclose(v, row(2.5, 1.0, 1.0), atol=TOL)


# --------------------------------------------------------------------------- Algorithm 1


def test_select_mode_algorithm_1() -> None:
    risk_agents = np.array([[True, False], [False, False], [False, False], [True, True]])
    risk_obstacles = np.array([[False], [True], [False], [True]])
    mode = select_mode(risk_agents, risk_obstacles)
    assert mode.dtype == np.int8
    np.testing.assert_array_equal(
        mode, [Mode.AVOIDANCE, Mode.AVOIDANCE, Mode.FORMATION, Mode.AVOIDANCE]
    )


def test_select_mode_without_any_entries_is_formation() -> None:
    mode = select_mode(np.zeros((2, 0), bool), np.zeros((2, 0), bool))
    np.testing.assert_array_equal(mode, [Mode.FORMATION, Mode.FORMATION])


def test_smooth_exact() -> None:
    np.testing.assert_allclose(
        smooth(row(4.0, 0.0, -4.0), row(0.0, 8.0, 4.0), 0.25), row(3.0, 2.0, -2.0), atol=TOL
    )


def test_clamp_speed_limits_keep_direction() -> None:
    v = np.array([[3.0, 4.0, 0.0], [0.3, 0.4, 0.0], [1.2, 0.0, 1.6], [0.0, 0.0, 0.0]])
    out = clamp_speed(v, 1.0, 2.0)
    expected = np.array([[1.2, 1.6, 0.0], [0.6, 0.8, 0.0], [1.2, 0.0, 1.6], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(out, expected, atol=TOL)


def test_clamp_speed_non_finite_rows_become_zero() -> None:
    v = np.array([[np.nan, 1.0, 0.0], [np.inf, 0.0, 0.0], [0.0, -np.inf, 0.0], [0.0, 30.0, 0.0]])
    out = clamp_speed(v, 0.0, 10.0)
    np.testing.assert_array_equal(out, [[0, 0, 0], [0, 0, 0], [0, 0, 0], [0.0, 10.0, 0.0]])


# --------------------------------------------------------------------------- braking

A_M_S2, MARGIN_M = 4.0, 1.5
ALLOWED_AT_10 = np.sqrt(2.0 * A_M_S2 * (10.0 - MARGIN_M))  # sqrt 68


def test_brake_reduces_closing_speed_exactly_to_limit() -> None:
    out = brake(row(10.0, 3.0, 0.0), ORIGIN, pts((10.0, 0.0, 0.0)), ones(1), None, 4.0, 1.5)
    np.testing.assert_allclose(out, row(ALLOWED_AT_10, 3.0, 0.0), atol=TOL)


def test_brake_leaves_slow_approach_untouched() -> None:
    v = row(8.0, 3.0, 0.0)
    out = brake(v, ORIGIN, pts((10.0, 0.0, 0.0)), ones(1), None, 4.0, 1.5)
    np.testing.assert_array_equal(out, v)


def test_brake_leaves_receding_velocity_untouched() -> None:
    v = row(-10.0, 3.0, 0.0)
    np.testing.assert_array_equal(
        brake(v, ORIGIN, pts((10.0, 0.0, 0.0)), ones(1), None, 4.0, 1.5), v
    )


def test_brake_ignores_masked_point() -> None:
    v = row(10.0, 0.0, 0.0)
    out = brake(v, ORIGIN, pts((2.0, 0.0, 0.0)), np.zeros((1, 1), bool), None, 4.0, 1.5)
    np.testing.assert_array_equal(out, v)


def test_brake_inside_margin_removes_all_closing_speed() -> None:
    out = brake(row(0.0, 0.0, -5.0), ORIGIN, pts((0.0, 0.0, -1.0)), ones(1), None, 4.0, 1.5)
    np.testing.assert_allclose(out, ORIGIN, atol=TOL)


def test_brake_relative_velocity_toward_approaching_point() -> None:
    # Closing speed 10 - (-5) = 15 against sqrt 68: the own velocity loses 15 - sqrt 68 along x.
    out = brake(
        row(10.0, 0.0, 0.0), ORIGIN, pts((10.0, 0.0, 0.0)), ones(1), pts((-5.0, 0.0, 0.0)), 4.0, 1.5
    )
    np.testing.assert_allclose(out, row(ALLOWED_AT_10 - 5.0, 0.0, 0.0), atol=TOL)


def test_brake_relative_velocity_with_receding_point_untouched() -> None:
    v = row(10.0, 0.0, 0.0)
    out = brake(v, ORIGIN, pts((10.0, 0.0, 0.0)), ones(1), pts((5.0, 0.0, 0.0)), 4.0, 1.5)
    np.testing.assert_array_equal(out, v)


def test_brake_limits_closing_speed_toward_every_point() -> None:
    points = pts((4.0, 3.0, 0.0), (-4.0, 3.0, 0.0))  # both 5 m away, gap straight ahead
    out = brake(row(0.0, 10.0, 0.0), ORIGIN, points, ones(2), None, 4.0, 1.5)
    n_hat = points[0] / 5.0
    allowed = np.sqrt(2.0 * 4.0 * (5.0 - 1.5))
    assert (n_hat @ out[0] <= allowed + 1e-9).all()


# --------------------------------------------------------------------------- control


def make_input(
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    peer_pos_m: np.ndarray,
    peer_vel_m_s: np.ndarray,
    neighbours: np.ndarray,
    risk_agents: np.ndarray,
    points_m: np.ndarray,
    risk_obstacles: np.ndarray,
    sensed: np.ndarray,
    error_m: np.ndarray | None = None,
    structure_vel_m_s: np.ndarray | None = None,
) -> ControlInput:
    b = pos_m.shape[0]
    return ControlInput(
        pos_m=pos_m,
        vel_m_s=vel_m_s,
        error_m=np.zeros((b, 3)) if error_m is None else error_m,
        structure_vel_m_s=np.zeros((b, 3)) if structure_vel_m_s is None else structure_vel_m_s,
        dest_error_m=np.zeros((b, 3)),
        peer_pos_m=peer_pos_m,
        peer_vel_m_s=peer_vel_m_s,
        neighbours=neighbours,
        risk_agents=risk_agents,
        obstacle_points_m=points_m,
        risk_obstacles=risk_obstacles,
        sensed_obstacles=sensed,
        escape_preference=np.tile([0.0, 0.0, 1.0], (b, 1)),
    )


def test_control_formation_mode_exact() -> None:
    cfg = AlgorithmConfig(w_from=2.0, w_vector=0.0, alpha=0.25, brake_accel_m_s2=0.0)
    inp = make_input(
        row(0.0, 0.0, 20.0),
        row(4.0, 0.0, 0.0),
        np.zeros((1, 0, 3)),
        np.zeros((1, 0, 3)),
        np.zeros((1, 0), bool),
        np.zeros((1, 0), bool),
        np.zeros((1, 0, 3)),
        np.zeros((1, 0), bool),
        np.zeros((1, 0), bool),
        error_m=row(0.0, 1.0, 0.0),
        structure_vel_m_s=row(2.0, 0.0, 0.0),
    )
    v, mode = control(inp, cfg)
    # v_new = (2, 0, 0) + 2 (0, 1, 0); smoothed 0.75 (4, 0, 0) + 0.25 (2, 2, 0).
    np.testing.assert_allclose(v, row(3.5, 0.5, 0.0), atol=TOL)
    np.testing.assert_array_equal(mode, [Mode.FORMATION])


def test_control_speed_never_exceeds_v_max_with_moving_peer() -> None:
    cfg = AlgorithmConfig()  # v_max 10, brake on
    inp = make_input(
        row(0.0, 0.0, 20.0),
        row(0.0, 10.0, 0.0),
        pts((2.0, 0.0, 20.0)),
        pts((-10.0, 0.0, 0.0)),
        ones(1),
        ones(1),
        np.zeros((1, 0, 3)),
        np.zeros((1, 0), bool),
        np.zeros((1, 0), bool),
        structure_vel_m_s=row(0.0, 10.0, 0.0),
    )
    v, _ = control(inp, cfg)
    assert np.linalg.norm(v[0]) <= cfg.v_max_m_s + 1e-9


# --------------------------------------------------------------------------- properties

grid = st.integers(-20, 20).map(lambda i: i * 0.5)
speeds = st.integers(-24, 24).map(lambda i: i * 0.5)
CONFIGS = [
    AlgorithmConfig(),
    AlgorithmConfig(
        formation_law=FormationLaw.PAPER,
        avoidance_law=AvoidanceLaw.MOMENTUM,
        obstacle_repulsion=ObstacleRepulsion.MEAN,
        w_vector=0.3,
    ),
    AlgorithmConfig(brake_accel_m_s2=0.0, v_min_m_s=1.0),
]


@st.composite
def control_inputs(draw: st.DrawFn, b: int | None = None) -> ControlInput:
    b = draw(st.integers(1, 3)) if b is None else b
    k, o = draw(st.integers(0, 4)), draw(st.integers(0, 3))

    def vec(shape: tuple[int, ...], el: st.SearchStrategy[float] = grid) -> np.ndarray:
        return draw(arrays(np.float64, shape, elements=el))

    def mask(shape: tuple[int, ...]) -> np.ndarray:
        return draw(arrays(np.bool_, shape))

    pref = vec((b, 3)) + np.array([0.0, 0.0, 0.25])
    pref /= np.linalg.norm(pref, axis=-1, keepdims=True)
    return ControlInput(
        pos_m=vec((b, 3)),
        vel_m_s=vec((b, 3), speeds),
        error_m=vec((b, 3)),
        structure_vel_m_s=vec((b, 3), speeds),
        dest_error_m=vec((b, 3)),
        peer_pos_m=vec((b, k, 3)),
        peer_vel_m_s=vec((b, k, 3), speeds),
        neighbours=mask((b, k)),
        risk_agents=mask((b, k)),
        obstacle_points_m=vec((b, o, 3)),
        risk_obstacles=mask((b, o)),
        sensed_obstacles=mask((b, o)),
        escape_preference=pref,
    )


def _no_coincident_peers(inp: ControlInput) -> bool:
    d = np.linalg.norm(inp.peer_pos_m - inp.pos_m[:, None, :], axis=-1)
    return bool((d > 1e-3).all())


@settings(max_examples=60, deadline=None)
@given(
    inp=control_inputs(),
    shift=arrays(np.float64, 3, elements=st.integers(-200, 200).map(lambda i: i * 0.5)),
    cfg=st.sampled_from(CONFIGS),
)
def test_control_translation_invariant(
    inp: ControlInput, shift: np.ndarray, cfg: AlgorithmConfig
) -> None:
    moved = dataclasses.replace(
        inp,
        pos_m=inp.pos_m + shift,
        peer_pos_m=inp.peer_pos_m + shift,
        obstacle_points_m=inp.obstacle_points_m + shift,
    )
    v0, m0 = control(inp, cfg)
    v1, m1 = control(moved, cfg)
    np.testing.assert_allclose(v1, v0, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(m1, m0)


@settings(max_examples=60, deadline=None)
@given(inp=control_inputs(), cfg=st.sampled_from(CONFIGS), data=st.data())
def test_control_peer_and_obstacle_permutation_invariant(
    inp: ControlInput, cfg: AlgorithmConfig, data: st.DataObject
) -> None:
    assume(_no_coincident_peers(inp))
    k, o = inp.peer_pos_m.shape[1], inp.obstacle_points_m.shape[1]
    pk = np.array(data.draw(st.permutations(range(k))), dtype=np.int64)
    po = np.array(data.draw(st.permutations(range(o))), dtype=np.int64)
    perm = dataclasses.replace(
        inp,
        peer_pos_m=inp.peer_pos_m[:, pk],
        peer_vel_m_s=inp.peer_vel_m_s[:, pk],
        neighbours=inp.neighbours[:, pk],
        risk_agents=inp.risk_agents[:, pk],
        obstacle_points_m=inp.obstacle_points_m[:, po],
        risk_obstacles=inp.risk_obstacles[:, po],
        sensed_obstacles=inp.sensed_obstacles[:, po],
    )
    v0, m0 = control(inp, cfg)
    v1, m1 = control(perm, cfg)
    np.testing.assert_allclose(v1, v0, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(m1, m0)


def _row(inp: ControlInput, i: int) -> ControlInput:
    return ControlInput(
        **{
            f.name: None if getattr(inp, f.name) is None else getattr(inp, f.name)[i : i + 1]
            for f in dataclasses.fields(ControlInput)
        }
    )


@settings(max_examples=60, deadline=None)
@given(inp=control_inputs(b=4), cfg=st.sampled_from(CONFIGS))
def test_control_batch_equals_per_agent(inp: ControlInput, cfg: AlgorithmConfig) -> None:
    v, mode = control(inp, cfg)
    for i in range(4):
        vi, mi = control(_row(inp, i), cfg)
        np.testing.assert_allclose(vi, v[i : i + 1], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(mi, mode[i : i + 1])


@settings(max_examples=40, deadline=None)
@given(inp=control_inputs(), cfg=st.sampled_from(CONFIGS))
def test_control_no_nan_with_coincident_agents_and_points(
    inp: ControlInput, cfg: AlgorithmConfig
) -> None:
    b, k, o = inp.pos_m.shape[0], inp.peer_pos_m.shape[1], inp.obstacle_points_m.shape[1]
    same = dataclasses.replace(
        inp,
        peer_pos_m=np.repeat(inp.pos_m[:, None, :], k, axis=1),
        obstacle_points_m=np.repeat(inp.pos_m[:, None, :], o, axis=1),
        neighbours=np.ones((b, k), bool),
        risk_agents=np.ones((b, k), bool),
        risk_obstacles=np.ones((b, o), bool),
        sensed_obstacles=np.ones((b, o), bool),
    )
    v, mode = control(same, cfg)
    assert np.isfinite(v).all()
    assert set(mode.tolist()) <= {Mode.FORMATION, Mode.AVOIDANCE}


@settings(max_examples=60, deadline=None)
@given(inp=control_inputs(), cfg=st.sampled_from(CONFIGS))
def test_control_speed_within_limits_without_brake(inp: ControlInput, cfg: AlgorithmConfig) -> None:
    cfg = dataclasses.replace(cfg, brake_accel_m_s2=0.0)
    speed = np.linalg.norm(control(inp, cfg)[0], axis=-1)
    assert (speed <= cfg.v_max_m_s + 1e-9).all()
    assert ((speed >= cfg.v_min_m_s - 1e-9) | (speed == 0.0)).all()


@settings(max_examples=60, deadline=None)
@given(inp=control_inputs(), cfg=st.sampled_from(CONFIGS[:2]))
def test_control_speed_at_most_v_max_braking_for_one_obstacle(
    inp: ControlInput, cfg: AlgorithmConfig
) -> None:
    one = dataclasses.replace(
        inp,
        neighbours=np.zeros_like(inp.neighbours),
        obstacle_points_m=inp.obstacle_points_m[:, :1],
        risk_obstacles=inp.risk_obstacles[:, :1],
        sensed_obstacles=inp.sensed_obstacles[:, :1],
    )
    speed = np.linalg.norm(control(one, cfg)[0], axis=-1)
    assert (speed <= cfg.v_max_m_s + 1e-9).all()
