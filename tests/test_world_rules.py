"""world.rules: the one arrival rule and formation test; world.world.World's stop rules."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from protocol.scenario import AgentsConfig, ObstacleConfig, ObstacleKind, RouteConfig, RunConfig
from protocol.scenario_file import load_scenario
from world.metrics import compute_metrics
from world.rules import Encounter, Outcome, Recovery, arrived, formation_complete, recoveries
from world.world import World

END = np.array([30.0, 0.0, 20.0])
TOL = 1.0
RADIUS = 2.0


def frame(n: int = 3) -> dict[str, np.ndarray]:
    """A formed line of `n` agents whose centre estimates sit at the route's end."""
    pos = END + np.array([[0.0, 6.0 * (i - (n - 1) / 2), 0.0] for i in range(n)])
    return {
        "pos_m": pos,
        "ideal_m": pos + [0.5, 0.0, 0.0],
        "centre_m": np.repeat(END[None], n, axis=0),
        "route_done": np.ones(n, dtype=bool),
        "alive": np.ones(n, dtype=bool),
    }


def arr(f: dict[str, np.ndarray]) -> bool:
    return arrived(**f, end_m=END, arrive_radius_m=RADIUS, tolerance_m=TOL)


def test_a_formed_swarm_at_the_end_with_its_route_done_has_arrived() -> None:
    assert arr(frame()) is True


@pytest.mark.parametrize(
    "change",
    [
        lambda f: f["route_done"].__setitem__(1, False),  # one agent's route is not done
        lambda f: f["ideal_m"].__setitem__((2, 0), f["pos_m"][2, 0] + 1.01),  # out of formation
        lambda f: f["centre_m"].__iadd__([RADIUS + 0.01, 0.0, 0.0]),  # centre short of the end
        lambda f: f["alive"].__setitem__(slice(None), False),  # nobody alive
    ],
    ids=["route_not_done", "out_of_formation", "centre_far", "nobody_alive"],
)
def test_any_missing_condition_means_not_arrived(change) -> None:
    f = frame()
    change(f)
    assert arr(f) is False


def test_only_alive_agents_count() -> None:
    f = frame()
    f["alive"][1] = False
    f["route_done"][1] = False
    f["ideal_m"][1] += 50.0
    f["centre_m"][1] += 50.0
    assert arr(f) is True


def test_the_centre_is_the_mean_of_the_estimates_and_the_bounds_are_inclusive() -> None:
    f = frame()
    f["centre_m"] = f["centre_m"] + np.array([[RADIUS + 1, 0, 0], [-(RADIUS + 1), 0, 0], [0, 0, 0]])
    assert arr(f) is True  # each estimate far, the mean on the end
    f = frame()
    f["ideal_m"] = f["pos_m"] + [TOL, 0.0, 0.0]
    assert formation_complete(f["pos_m"], f["ideal_m"], f["alive"], TOL)
    assert arr(f) is True


def world(run: RunConfig) -> World:
    s = load_scenario("formation")
    s = replace(
        s,
        agents=AgentsConfig(count=3, start_extent_m=(8.0, 8.0, 2.0)),
        route=RouteConfig(destination_m=tuple(END)),  # type: ignore[arg-type]
        run=run,
    )
    return World(s, {})


def record(w: World, f: dict[str, np.ndarray]) -> bool:
    n = w.n
    return w.record(
        commands_m_s=np.zeros((n, 3)),
        modes=np.zeros(n, np.int8),
        ideal_m=f["ideal_m"],
        centre_m=f["centre_m"],
        heading_rad=np.zeros(n),
        route_done=f["route_done"],
        alive=f["alive"],
    )


def at_end(w: World) -> dict[str, np.ndarray]:
    """What the agents would report, with the world's vehicles placed on the formed frame."""
    f = frame(w.n)
    w.pos = f["pos_m"].copy()
    return f


def test_the_world_stops_on_arrival_and_says_so() -> None:
    w = world(RunConfig(max_duration_s=1.0))
    f = at_end(w)
    f["route_done"][0] = False
    assert record(w, f) is False
    f["route_done"][0] = True
    assert record(w, f) is True
    result = w.result()
    assert result.outcome is Outcome.ARRIVED and result.arrived
    assert result.recording.frames == 1
    assert result.recording.route_done[:, 0].tolist() == [False, True]


def test_without_stop_on_arrival_the_run_times_out_arrived() -> None:
    w = world(RunConfig(max_duration_s=0.1, stop_on_arrival=False))  # 5 ticks at 50 Hz
    f = at_end(w)
    ends = [record(w, f) for _ in range(6)]
    assert ends == [False] * 5 + [True]
    assert w.outcome is Outcome.ARRIVED
    with pytest.raises(RuntimeError):
        record(w, f)


def test_stop_on_formation_stops_on_the_first_complete_frame() -> None:
    w = world(RunConfig(max_duration_s=1.0, stop_on_formation=True))
    f = at_end(w)
    f["route_done"][:] = False
    assert record(w, {**f, "ideal_m": f["ideal_m"] + [2.0, 0.0, 0.0]}) is False
    assert record(w, f) is True
    assert w.outcome is Outcome.STOPPED and not w.arrived


def test_the_run_ends_when_every_agent_has_left() -> None:
    w = world(RunConfig(max_duration_s=1.0))
    f = at_end(w)
    f["route_done"][:] = False
    assert record(w, f) is False
    assert record(w, {**f, "alive": np.zeros(3, bool)}) is True
    assert w.outcome is Outcome.AGENTS_LOST


def test_the_frame_count_is_the_scenarios() -> None:
    s = load_scenario("formation")
    s = replace(s, run=RunConfig(max_duration_s=315.0, control_rate_hz=33.3))
    assert s.frames == round(315.0 / s.dt_s) == 10489  # duration * rate would round to 10490
    assert World(s, {}).frames == s.frames


SPHERE_C = END + np.array([20.0, 0.0, 0.0])


def sphere(centre_m: np.ndarray) -> ObstacleConfig:
    return ObstacleConfig(kind=ObstacleKind.SPHERE, centre_m=tuple(centre_m), radius_m=1.0)  # type: ignore[arg-type]


def world_with_sphere(run: RunConfig, *more: ObstacleConfig) -> World:
    """`world(run)` with a sphere of 1 m, 20 m ahead of the formed line (obstacle boundary 6 m)."""
    w = world(run)
    s = replace(w.s, obstacles=(sphere(SPHERE_C), *more))
    assert s.algorithm.obstacle_radius_m == 6.0
    return World(s, {})


def place(w: World, *, near: bool, complete: bool) -> dict[str, np.ndarray]:
    """The line at the end, agent 0 within 4 m of the sphere's surface if `near`; the agents
    report ideal positions 0.5 m (complete) or 2 m (not) from where they are."""
    f = at_end(w)
    if near:
        w.pos[0] = SPHERE_C + [-5.0, 0.0, 0.0]
    f["route_done"][:] = False
    f["ideal_m"] = w.pos + [0.5 if complete else 2.0, 0.0, 0.0]
    return f


def test_stop_after_recovery_stops_on_the_frame_the_metrics_call_recovered() -> None:
    w = world_with_sphere(RunConfig(max_duration_s=1.0, stop_after_recovery=True))
    frames = [  # (near, complete) per frame; recovered at frame 6
        (False, True),  # 0: no encounter yet: complete is not a recovery
        (True, True),  # 1: the encounter starts; complete while near
        (False, False),  # 2: the last agent left: the encounter ends here
        (True, False),  # 3: back within 1 frame: the same encounter
        (False, False),  # 4: it ends again
        (False, False),  # 5
        (False, True),  # 6: complete: recovered
    ]
    ends = [record(w, place(w, near=n, complete=c)) for n, c in frames]
    assert ends == [False] * 6 + [True]
    result = w.result()
    assert result.outcome is Outcome.STOPPED and result.recording.frames == 6
    [enc] = compute_metrics(
        result.recording,
        result.field,
        formation_tolerance_m=TOL,
        obstacle_radius_m=6.0,
        collision_distance_m=1.0,
        destination_m=None,
        arrive_radius_m=RADIUS,
    )["recovery_frames"]
    assert (enc["start_frame"], enc["end_frame"], enc["recovery_frames"]) == (1, 4, 2)
    assert enc["end_frame"] + enc["recovery_frames"] == result.recording.frames


def test_without_stop_after_recovery_a_recovery_does_not_stop_the_run() -> None:
    w = world_with_sphere(RunConfig(max_duration_s=0.1, stop_on_arrival=False))  # 5 ticks
    steps = [(False, True), (True, True), (False, True), (False, True), (False, True)]
    assert [record(w, place(w, near=n, complete=c)) for n, c in steps] == [False] * 5
    assert record(w, place(w, near=False, complete=True)) is True
    assert w.outcome is Outcome.TIMED_OUT


def test_a_return_within_the_merge_gap_after_a_recovery_is_the_same_encounter() -> None:
    rule = Recovery(2)
    flags = [  # (near obstacle 0, near obstacle 1, complete)
        (True, False, False),  # 0: encounter with 0 starts
        (False, False, True),  # 1: ends and recovers at once
        (True, False, False),  # 2: back 1 frame later: reopened
        (False, True, False),  # 3: 0 ends; 1 starts
        (False, False, False),  # 4: 1 ends
        (False, False, True),  # 5: both recover
    ]
    got = [rule.update([a, b], c) for a, b, c in flags]
    assert got == [False, True, False, False, False, True]
    assert rule.result() == [Encounter(0, 0, 3, 5), Encounter(1, 3, 4, 5)]
    near = np.array([f[:2] for f in flags])
    complete = np.array([f[2] for f in flags])
    assert recoveries(near, complete) == rule.result()
    assert recoveries(near, complete, merge_gap_frames=1) == [  # gap 1: not merged
        Encounter(0, 0, 1, 1),
        Encounter(0, 2, 3, 5),
        Encounter(1, 3, 4, 5),
    ]


def test_stop_after_recovery_is_per_obstacle() -> None:
    """The encounter with the first sphere recovers while an agent is near the second one."""
    other = END + np.array([0.0, -30.0, 0.0])
    w = world_with_sphere(RunConfig(max_duration_s=1.0, stop_after_recovery=True), sphere(other))
    assert record(w, place(w, near=True, complete=False)) is False  # near the first
    f = place(w, near=False, complete=True)
    w.pos[2] = other + [0.0, 4.0, 0.0]  # near the second
    f["ideal_m"][2] = w.pos[2] + [0.5, 0.0, 0.0]
    assert record(w, f) is True
    assert w.outcome is Outcome.STOPPED and w.tick == 1
