"""world.metrics on hand-built recordings with exact expected values."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import world.encounters as encounters
from protocol.types import Mode
from world.metrics import (
    clearance_series,
    compute_metrics,
    formation_error_series,
    obstacle_encounters,
    separation_series,
)
from world.obstacles import Box, ObstacleField, Sphere
from world.recording import Recording

EMPTY = ObstacleField()


def make_rec(
    positions_m: np.ndarray,
    *,
    ideal_m: np.ndarray | None = None,
    centre_m: np.ndarray | None = None,
    velocities_m_s: np.ndarray | None = None,
    modes: np.ndarray | None = None,
    alive: np.ndarray | None = None,
    route_done: np.ndarray | None = None,
    dt_s: float = 0.1,
) -> Recording:
    pos = np.asarray(positions_m, dtype=float)
    F, N, _ = pos.shape
    return Recording(
        dt_s=dt_s,
        positions_m=pos,
        velocities_m_s=np.zeros_like(pos) if velocities_m_s is None else velocities_m_s,
        commands_m_s=np.zeros_like(pos),
        modes=np.zeros((F, N), np.int8) if modes is None else modes.astype(np.int8),
        ideal_m=pos.copy() if ideal_m is None else ideal_m,
        centre_m=np.zeros_like(pos) if centre_m is None else centre_m,
        heading_rad=np.zeros((F, N)),
        wind_m_s=np.zeros_like(pos),
        alive=np.ones((F, N), bool) if alive is None else alive,
        route_done=np.ones((F, N), bool) if route_done is None else route_done,
    )


def run(rec: Recording, field: ObstacleField = EMPTY, **overrides: object) -> dict:
    kwargs: dict = {
        "formation_tolerance_m": 1.0,
        "obstacle_radius_m": 2.0,
        "collision_distance_m": 1.0,
        "destination_m": None,
        "arrive_radius_m": 2.0,
    }
    kwargs.update(overrides)
    return compute_metrics(rec, field, **kwargs)


def slots(F: int, N: int, spacing_m: float = 10.0) -> np.ndarray:
    """(F, N, 3): a static line formation along x, `spacing_m` apart."""
    ideal = np.zeros((F, N, 3))
    ideal[:, :, 0] = np.arange(N) * spacing_m
    return ideal


# --------------------------------------------------------------------------- formation


def test_formation_frames_first_frame_all_within_tolerance() -> None:
    F, N = 12, 3
    ideal = slots(F, N)
    k = np.arange(F)[:, None]
    err = np.maximum(np.array([3.0, 6.0, 2.0])[None, :] - k, 0.0)  # agent 1 reaches 1.0 at k=5
    pos = ideal.copy()
    pos[:, :, 1] = err
    m = run(make_rec(pos, ideal_m=ideal, dt_s=0.1))
    assert m["formation_frames"] == 5
    assert m["formation_s"] == pytest.approx(0.5)
    assert m["agents"] == 3
    assert m["frames"] == 11
    assert m["duration_s"] == pytest.approx(1.1)
    assert m["final_formation_error_m"] == 0.0
    assert m["formation_complete_final"] is True


def test_formation_never_complete_is_none() -> None:
    F, N = 5, 2
    ideal = slots(F, N)
    pos = ideal + np.array([0.0, 3.0, 0.0])
    m = run(make_rec(pos, ideal_m=ideal))
    assert m["formation_frames"] is None
    assert m["formation_s"] is None
    assert m["final_formation_error_m"] == pytest.approx(3.0)
    assert m["jitter"]["formation_accel_rms_m_s2"] is None


def test_dead_agent_is_ignored_by_formation_and_separation() -> None:
    F, N = 4, 3
    ideal = slots(F, N)
    pos = ideal.copy()
    pos[:, 2] = pos[:, 0] + np.array([0.1, 50.0, 0.0])  # far from its slot, on top of agent 0 in x
    pos[:, 2, 1] = 0.2  # 0.2 m from agent 0: a collision if it counted
    alive = np.ones((F, N), bool)
    alive[:, 2] = False
    m = run(make_rec(pos, ideal_m=ideal, alive=alive))
    assert m["formation_frames"] == 0
    assert m["min_separation_m"] == pytest.approx(10.0)
    assert m["collisions"]["total"] == 0
    assert m["alive_final"] == 2


def test_formation_error_series_max_and_mean_over_alive() -> None:
    ideal = slots(2, 3)
    pos = ideal.copy()
    pos[:, 0, 2] = [1.0, 4.0]
    pos[:, 1, 2] = [3.0, 2.0]
    pos[:, 2, 2] = [8.0, 8.0]
    alive = np.array([[True, True, True], [True, True, False]])
    series = formation_error_series(make_rec(pos, ideal_m=ideal, alive=alive))
    np.testing.assert_allclose(series, [[8.0, 4.0], [4.0, 3.0]])


# --------------------------------------------------------------------------- encounters


def encounter_recording() -> tuple[Recording, ObstacleField]:
    """3 agents in a line at y = 0; a sphere at y = 50 (radius 1); risk radius 2 m.

    Agent 0 sits 0.5 m from the sphere on frames 10-19 and 40-44, is 10 m out of its slot on
    frames 20-24 (formation complete again at 25) and from 45 to the end (never complete again).
    """
    F, N = 60, 3
    ideal = slots(F, N)
    pos = ideal.copy()
    pos[10:20, 0, 1] = 48.5
    pos[20:25, 0, 1] = 10.0
    pos[40:45, 0, 1] = 48.5
    pos[45:, 0, 1] = 10.0
    field = ObstacleField((Sphere((0.0, 50.0, 0.0), 1.0), Sphere((500.0, 0.0, 0.0), 1.0)))
    return make_rec(pos, ideal_m=ideal, dt_s=0.02), field


def test_recovery_frames_per_encounter() -> None:
    rec, field = encounter_recording()
    m = run(rec, field, obstacle_radius_m=2.0)
    assert m["recovery_frames"] == [
        {
            "obstacle": 0,
            "start_frame": 10,
            "end_frame": 20,
            "recovery_frames": 5,
            "recovery_s": pytest.approx(0.1),
        },
        {
            "obstacle": 0,
            "start_frame": 40,
            "end_frame": 45,
            "recovery_frames": None,
            "recovery_s": None,
        },
    ]
    assert m["formation_frames"] == 0
    assert m["min_obstacle_clearance_m"] == pytest.approx(0.5)


def test_obstacle_encounters_helper() -> None:
    rec, field = encounter_recording()
    assert obstacle_encounters(rec, field, 2.0) == [(0, 10, 20), (0, 40, 45)]
    assert obstacle_encounters(rec, field, 0.4) == []


@pytest.mark.parametrize(
    ("second_run", "expected"),
    [
        ((17, 20), [(0, 10, 20)]),  # gap 17 - 15 = 2 < 5: one encounter
        ((19, 20), [(0, 10, 20)]),  # gap 4 < 5: merged
        ((20, 25), [(0, 10, 15), (0, 20, 25)]),  # gap 5: two encounters
    ],
)
def test_encounters_merge_short_gaps(second_run: tuple[int, int], expected: list) -> None:
    pos = np.zeros((40, 1, 3))
    pos[10:15, 0, 1] = 48.5
    pos[second_run[0] : second_run[1], 0, 1] = 48.5
    field = ObstacleField((Sphere((0.0, 50.0, 0.0), 1.0),))
    assert obstacle_encounters(make_rec(pos), field, 2.0) == expected


def test_encounter_lasting_to_the_end_has_no_recovery() -> None:
    F = 10
    pos = np.zeros((F, 1, 3))
    pos[6:, 0, 1] = 48.5
    field = ObstacleField((Sphere((0.0, 50.0, 0.0), 1.0),))
    m = run(make_rec(pos), field)
    assert m["recovery_frames"] == [
        {
            "obstacle": 0,
            "start_frame": 6,
            "end_frame": 10,
            "recovery_frames": None,
            "recovery_s": None,
        }
    ]


def test_no_obstacles() -> None:
    rec = make_rec(slots(3, 2))
    m = run(rec)
    assert m["min_obstacle_clearance_m"] is None
    assert m["recovery_frames"] == []
    assert np.all(np.isinf(clearance_series(rec, EMPTY)))


# --------------------------------------------------------------------------- separation, collisions


def test_min_separation_known_positions() -> None:
    pos = np.array(
        [
            [[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [10.0, 0.0, 0.0]],
            [[0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [10.0, 0.0, 0.0]],
            [[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [10.0, 0.0, 7.0]],
        ]
    )
    rec = make_rec(pos)
    np.testing.assert_allclose(separation_series(rec), [5.0, 2.0, np.hypot(10.0, 7.0)])
    assert run(rec)["min_separation_m"] == pytest.approx(2.0)


def test_separation_nan_with_fewer_than_two_alive() -> None:
    pos = np.zeros((2, 2, 3))
    pos[:, 1, 0] = 4.0
    alive = np.array([[True, True], [True, False]])
    series = separation_series(make_rec(pos, alive=alive))
    assert series[0] == 4.0 and np.isnan(series[1])


def test_collisions_counted_as_distinct_pairs() -> None:
    F = 4
    pos = np.zeros((F, 4, 3))
    pos[:, :, 0] = [0.0, 10.0, 20.0, 30.0]
    pos[1, 1, 0] = 0.5  # 0-1 at 0.5 m
    pos[2, 1, 0] = 0.3  # 0-1 again (same pair) at 0.3 m
    pos[2, 2, 0] = 1.1  # 1-2 at 0.8 m
    pos[3, 3, 0] = 21.0  # 2-3 at exactly the collision distance: not a collision
    m = run(make_rec(pos), collision_distance_m=1.0)
    c = m["collisions"]
    assert c["agent_pairs"] == 2
    assert c["first_pairs"] == [[0, 1, 1, pytest.approx(0.5)], [1, 2, 2, pytest.approx(0.8)]]
    assert c["obstacle_penetrations"] == 0
    assert c["total"] == 2
    assert m["min_separation_m"] == pytest.approx(0.3)


def test_obstacle_penetration_distinct_agent_obstacle_pairs() -> None:
    F = 8
    pos = np.zeros((F, 3, 3))
    pos[:, :, 0] = [10.0, 20.0, 30.0]
    pos[3:6, 0] = [0.0, 0.0, 0.5]  # inside the box for three frames: sd = -0.5
    pos[4, 1] = [1.0, 0.0, 0.0]  # exactly on the surface: sd = 0, not a penetration
    pos[:, 2] = [0.0, 0.0, 0.0]  # deep inside but dead
    alive = np.ones((F, 3), bool)
    alive[:, 2] = False
    box = Box((0.0, 0.0, 0.0), (2.0, 2.0, 2.0))
    field = ObstacleField((box,))
    m = run(make_rec(pos, alive=alive), field)
    c = m["collisions"]
    assert c["obstacle_penetrations"] == 1
    assert c["first_penetrations"] == [[0, 0, 3, pytest.approx(-0.5)]]
    assert c["total"] == 1
    assert m["min_obstacle_clearance_m"] == pytest.approx(-0.5)


def test_obstacle_pass_chunking_does_not_change_results(monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(3)
    pos = rng.uniform(-3.0, 3.0, size=(40, 5, 3))
    alive = rng.random((40, 5)) > 0.2
    field = ObstacleField((Box((0.0, 0.0, 0.0), (2.0, 2.0, 2.0), 30.0), Sphere((1, 1, 1), 1.5)))
    rec = make_rec(pos, alive=alive)
    whole = encounters.obstacle_pass(rec, field, 1.0)
    monkeypatch.setattr(encounters, "CHUNK_POINTS", 7)
    chunked = encounters.obstacle_pass(rec, field, 1.0)
    np.testing.assert_array_equal(whole.clearance_m, chunked.clearance_m)
    np.testing.assert_array_equal(whole.near, chunked.near)
    np.testing.assert_array_equal(whole.first_penetration, chunked.first_penetration)
    np.testing.assert_array_equal(whole.penetration_depth_m, chunked.penetration_depth_m)


@settings(max_examples=40, deadline=None)
@given(arrays(np.float64, (3, 6, 3), elements=st.floats(-50, 50, allow_nan=False)))
def test_separation_series_equals_brute_force(pos: np.ndarray) -> None:
    diff = pos[:, :, None, :] - pos[:, None, :, :]
    dist = np.linalg.norm(diff, axis=-1)
    dist[:, np.arange(6), np.arange(6)] = np.inf
    np.testing.assert_allclose(separation_series(make_rec(pos)), dist.min(axis=(1, 2)))


# --------------------------------------------------------------------------- arrival, centre


def arrival_recording(offset_m: float, final_error_m: float) -> Recording:
    F, N = 3, 2
    ideal = slots(F, N)
    pos = ideal.copy()
    pos[-1, 0, 2] = final_error_m
    centre = np.zeros((F, N, 3))
    centre[:, 0] = [100.0 + offset_m - 0.5, 0.0, 20.0]  # the two estimates average to the offset
    centre[:, 1] = [100.0 + offset_m + 0.5, 0.0, 20.0]
    return make_rec(pos, ideal_m=ideal, centre_m=centre)


@pytest.mark.parametrize(
    ("offset_m", "final_error_m", "expected"),
    [(1.5, 0.0, True), (2.0, 1.0, True), (2.5, 0.0, False), (0.0, 1.5, False)],
)
def test_arrived(offset_m: float, final_error_m: float, expected: bool) -> None:
    rec = arrival_recording(offset_m, final_error_m)
    m = run(rec, destination_m=np.array([100.0, 0.0, 20.0]), arrive_radius_m=2.0)
    assert m["arrived"] is expected
    assert m["centre_spread_m"] == pytest.approx(0.5)


def test_arrived_none_without_destination() -> None:
    assert run(arrival_recording(0.0, 0.0))["arrived"] is None


def test_arrived_false_when_nobody_is_alive() -> None:
    rec = arrival_recording(0.0, 0.0)
    alive = np.ones_like(rec.alive)
    alive[-1] = False
    rec2 = make_rec(rec.positions_m, ideal_m=rec.ideal_m, centre_m=rec.centre_m, alive=alive)
    m = run(rec2, destination_m=np.array([100.0, 0.0, 20.0]))
    assert m["arrived"] is False
    assert m["final_formation_error_m"] is None


def test_centre_spread_only_after_formation() -> None:
    F, N = 4, 2
    ideal = slots(F, N)
    pos = ideal.copy()
    pos[0, 0, 1] = 5.0  # formation completes at frame 1
    centre = np.zeros((F, N, 3))
    centre[0, 1] = [30.0, 0.0, 0.0]  # big disagreement before formation: not counted
    centre[2, 1] = [0.0, 4.0, 0.0]  # after formation: 2 m from the mean
    m = run(make_rec(pos, ideal_m=ideal, centre_m=centre))
    assert m["formation_frames"] == 1
    assert m["centre_spread_m"] == pytest.approx(2.0)


# --------------------------------------------------------------------------- jitter, modes


def test_jitter_zero_for_rigid_accelerating_formation() -> None:
    F, N, dt = 30, 4, 0.05
    t = np.arange(F) * dt
    vel = np.zeros((F, N, 3))
    vel[:, :, 0] = (2.0 * t)[:, None]  # all agents accelerate together at 2 m/s^2
    vel[:, :, 1] = np.sin(t)[:, None]
    ideal = slots(F, N) + (t**2)[:, None, None] * np.array([1.0, 0.0, 0.0])
    m = run(make_rec(ideal.copy(), ideal_m=ideal, velocities_m_s=vel, dt_s=dt))
    assert m["formation_frames"] == 0
    assert m["jitter"]["formation_accel_rms_m_s2"] == pytest.approx(0.0, abs=1e-12)
    assert m["jitter"]["formation_error_overshoot_m"] == 0.0
    assert m["jitter"]["frames"] == F - 1


def test_jitter_of_one_oscillating_agent() -> None:
    F, N, dt = 11, 2, 0.5
    vel = np.zeros((F, N, 3))
    vel[:, 0, 1] = (-1.0) ** np.arange(F)  # +-4 m/s^2 for agent 0; the mean is +-2
    ideal = slots(F, N)
    pos = ideal.copy()
    pos[:, 0, 1] = 0.25 * (np.arange(F) % 2)
    m = run(make_rec(pos, ideal_m=ideal, velocities_m_s=vel, dt_s=dt))
    assert m["jitter"]["formation_accel_rms_m_s2"] == pytest.approx(2.0)
    assert m["jitter"]["formation_error_overshoot_m"] == pytest.approx(0.25)


def test_jitter_skips_frames_with_avoidance() -> None:
    F, N, dt = 6, 2, 0.5
    vel = np.zeros((F, N, 3))
    vel[3, 0, 0] = 5.0  # a kick, but agent 1 is avoiding at frame 3
    modes = np.zeros((F, N), np.int8)
    modes[3, 1] = Mode.AVOIDANCE
    m = run(make_rec(slots(F, N), velocities_m_s=vel, modes=modes, dt_s=dt))
    # transitions 3->4 and 2->3 touch frame 3; 0->1, 1->2, 4->5 remain, all still
    assert m["jitter"]["frames"] == 3
    assert m["jitter"]["formation_accel_rms_m_s2"] == 0.0


def test_mode_changes_and_avoidance_frames() -> None:
    F, N = 5, 2
    modes = np.zeros((F, N), np.int8)
    modes[:, 0] = [0, 0, 1, 1, 0]
    modes[:, 1] = [1, 1, 1, 0, 0]
    alive = np.ones((F, N), bool)
    alive[:2, 1] = False  # agent 1's first two avoidance frames are not flown
    m = run(make_rec(slots(F, N), modes=modes, alive=alive))
    assert m["mode_changes"] == 3
    assert m["avoidance_frames"] == 3


def test_metrics_are_json_without_nan() -> None:
    rec, field = encounter_recording()
    m = run(rec, field, destination_m=np.array([0.0, 0.0, 0.0]))
    json.dumps(m, allow_nan=False)
