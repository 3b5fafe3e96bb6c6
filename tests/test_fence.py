"""The fence: its schema, its geometry, the agent's command limit and breach rule, and the fit."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.fence import (
    Fence,
    FitStatus,
    fit_change,
    fit_mission,
    floor_stopped,
    limit_command,
    prefer_open,
)
from protocol.errors import ConfigError
from protocol.geofence import Geofence
from protocol.ground import Ground
from protocol.scenario import FenceConfig, FenceVolume, FenceVolumeKind, GroundConfig, GroundKind
from protocol.scenario_check import check_section
from protocol.scenario_file import parse_scenario, scenario_from_dict

BOX_OUT = {"kind": "box", "centre_m": [75.0, 0.0, 20.0], "size_m": [20.0, 20.0, 60.0]}


def fenced(**fence: object) -> Fence:
    return Fence.from_scenario(scenario_from_dict({"fence": {"enabled": True, **fence}}))


# --- schema -------------------------------------------------------------------------------------


def test_fence_is_off_and_ground_flat_by_default() -> None:
    s = scenario_from_dict({})
    assert s.fence == FenceConfig() and not s.fence.enabled
    assert s.ground.kind is GroundKind.FLAT
    geo = Geofence.from_config(s.fence, s.ground)
    assert geo.count == 1  # the ground floor only
    assert geo.outside(np.array([[0.0, 0.0, -0.1], [0.0, 0.0, 0.1]])).tolist() == [True, False]


def test_fence_from_toml() -> None:
    s = parse_scenario(
        "[fence]\nenabled = true\nmin_altitude_m = 5\nmax_altitude_m = 60\nmargin_m = 2\n"
        "[[fence.keep_out]]\nkind = 'polygon'\nvertices_m = [[0, 0], [10, 0], [0, 10]]\n"
        "floor_m = 0\nceiling_m = 30\n"
        "[[fence.keep_in]]\nkind = 'box'\ncentre_m = [0, 0, 30]\nsize_m = [300, 200, 60]\n"
    )
    assert s.fence.min_altitude_m == 5.0 and s.fence.margin_m == 2.0
    assert s.fence.keep_out[0].vertices_m == ((0.0, 0.0), (10.0, 0.0), (0.0, 10.0))
    assert s.fence.keep_in[0].kind is FenceVolumeKind.BOX


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (
            {"fence": {"min_altitude_m": 50, "max_altitude_m": 40}},
            "scenario.fence.min_altitude_m: expected number < max_altitude_m (40), got 50",
        ),
        ({"fence": {"margin_m": -1}}, "scenario.fence.margin_m: expected number >= 0, got -1"),
        (
            {"fence": {"max_altitude_m": 0}},
            "scenario.fence.max_altitude_m: expected number > 0, got 0",
        ),
        (
            {"fence": {"keep_in": [{"kind": "box"}, {"kind": "box"}]}},
            "scenario.fence.keep_in: expected at most 1 volume",
        ),
        (
            {"fence": {"keep_out": [{"kind": "cone"}]}},
            "scenario.fence.keep_out[0].kind: expected one of 'box', 'polygon', got 'cone'",
        ),
        (
            {"fence": {"keep_out": [{"kind": "box", "size_m": [1, 0, 1]}]}},
            "scenario.fence.keep_out[0].size_m: expected 3 numbers > 0, got [1, 0, 1]",
        ),
        (
            {"fence": {"keep_out": [{"kind": "polygon", "vertices_m": [[0, 0], [1, 1]]}]}},
            "scenario.fence.keep_out[0].vertices_m: expected at least 3 [x, y] vertices",
        ),
        (
            {
                "fence": {
                    "keep_out": [
                        {"kind": "polygon", "vertices_m": [[0, 0], [4, 0], [0, 3], [5, 5]]}
                    ]
                }
            },
            "scenario.fence.keep_out[0].vertices_m: expected a simple polygon, got edges 1 and 3",
        ),
        (
            {
                "fence": {
                    "keep_in": [
                        {
                            "kind": "polygon",
                            "vertices_m": [[0, 0], [4, 0], [0, 3]],
                            "floor_m": 10,
                            "ceiling_m": 5,
                        }
                    ]
                }
            },
            "scenario.fence.keep_in[0].floor_m: expected number < ceiling_m (5), got 10",
        ),
        (
            {"fence": {"keep_out": [{"kind": "box", "centre_m": [0, 0, math.nan]}]}},
            "scenario.fence.keep_out[0].centre_m[2]: expected finite number, got nan",
        ),
        ({"fence": {"keepout": []}}, "did you mean 'keep_out'?"),
        (
            {"ground": {"kind": "heightmap"}},
            "scenario.ground.file: expected a .npy or .csv file when kind = 'heightmap', got ''",
        ),
        ({"ground": {"relief_m": -2}}, "scenario.ground.relief_m: expected number >= 0, got -2"),
    ],
)
def test_schema_errors_name_field_and_value(data: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        scenario_from_dict(data)
    assert message in str(info.value)


def test_check_section_checks_a_fence_built_in_code() -> None:
    bad = FenceConfig(min_altitude_m=10.0, max_altitude_m=5.0)
    with pytest.raises(ConfigError, match="scenario.fence.min_altitude_m"):
        check_section(bad, "scenario.fence")
    bad_volume = FenceVolume(kind=FenceVolumeKind.POLYGON, vertices_m=((0.0, 0.0),))
    with pytest.raises(ConfigError, match=r"scenario.fence.keep_out\[0\].vertices_m"):
        check_section(FenceConfig(keep_out=(bad_volume,)), "scenario.fence")


def test_heightmap_file_errors_name_the_file(tmp_path: object) -> None:
    with pytest.raises(ConfigError, match="scenario.ground.file"):
        Ground.from_config(GroundConfig(kind=GroundKind.HEIGHTMAP, file="/nonexistent.npy"))


# --- ground ------------------------------------------------------------------------------------


def test_heightmap_is_bilinear_with_its_slope(tmp_path: pytest.TempPathFactory) -> None:
    path = f"{tmp_path}/h.csv"
    np.savetxt(path, np.array([[0.0, 2.0], [4.0, 6.0]]), delimiter=",")
    g = Ground.from_config(GroundConfig(kind=GroundKind.HEIGHTMAP, file=path, cell_m=10.0))
    assert g.height_m(np.array([5.0, 5.0, 99.0])) == pytest.approx(3.0)
    assert g.gradient(np.array([5.0, 5.0])) == pytest.approx([0.2, 0.4])
    assert g.height_m(np.array([-50.0, 0.0])) == pytest.approx(0.0)  # held at the edge


def test_terrain_is_seeded_bounded_and_its_gradient_is_the_derivative() -> None:
    cfg = GroundConfig(kind=GroundKind.TERRAIN, relief_m=8.0, feature_m=40.0, seed=3)
    g, again = Ground.from_config(cfg), Ground.from_config(cfg)
    xy = np.random.default_rng(0).uniform(-200, 200, (500, 2))
    h = g.height_m(xy)
    assert np.array_equal(h, again.height_m(xy))
    assert h.min() >= 0.0 and h.max() <= 8.0 and h.max() - h.min() > 2.0
    eps = 1e-5
    numeric = np.stack(
        [
            (g.height_m(xy + [eps, 0]) - g.height_m(xy - [eps, 0])) / (2 * eps),
            (g.height_m(xy + [0, eps]) - g.height_m(xy - [0, eps])) / (2 * eps),
        ],
        -1,
    )
    assert np.allclose(g.gradient(xy), numeric, atol=1e-6)


# --- geometry ----------------------------------------------------------------------------------


def test_keep_out_box_distances_and_normals() -> None:
    geo = fenced(keep_out=[BOX_OUT]).geo
    pos = np.array([[60.0, 0.0, 20.0], [75.0, 0.0, 20.0], [75.0, 20.0, 20.0], [75.0, 0.0, 60.0]])
    s, n = geo.boundaries(pos)
    assert s[:, -1] == pytest.approx([5.0, -10.0, 10.0, 10.0])
    assert n[0, -1] == pytest.approx([1.0, 0.0, 0.0])  # towards the box
    assert n[2, -1] == pytest.approx([0.0, -1.0, 0.0])
    assert n[3, -1] == pytest.approx([0.0, 0.0, -1.0])  # above it: down towards its top
    assert geo.outside(pos).tolist() == [False, True, False, False]


def test_keep_in_polygon_nearest_edge_outside() -> None:
    keep_in = {"kind": "polygon", "vertices_m": [[0, 0], [0, 50], [50, 0]], "ceiling_m": 80}
    geo = fenced(keep_in=[keep_in]).geo
    s, _ = geo.boundaries(np.array([[10.0, 10.0, 20.0], [-3.0, 10.0, 20.0]]))
    edges = s[:, 4:]  # floor, ceiling, keep-in floor and ceiling, then the three edges
    assert np.sort(edges[0]) == pytest.approx([10.0, 10.0, 30.0 / math.sqrt(2)])
    assert np.isinf(edges[1]).sum() == 2 and np.nanmin(edges[1]) == pytest.approx(-3.0)


# --- the command limit ---------------------------------------------------------------------------


def test_safe_speed_is_the_inverse_of_the_stopping_distance() -> None:
    f = fenced(margin_m=1.0)
    s = np.array([1.0, 2.0, 5.0, 30.0])
    u = f.safe_speed_m_s(s)
    assert u[0] == 0.0
    assert f.stopping_distance_m(u) + 1.0 == pytest.approx(s)


def test_limit_removes_only_the_excess_towards_the_floor() -> None:
    f = fenced()  # margin 1, brake 5 m/s^2, lag 0.17 s
    pos = np.array([[0.0, 0.0, 20.0], [0.0, 0.0, 3.0], [0.0, 0.0, 3.0]])
    cmd = np.array([[3.0, 1.0, -4.0], [3.0, 1.0, -4.0], [3.0, 1.0, 2.0]])
    out, breached = limit_command(f, pos, cmd)
    assert not breached.any()
    assert np.array_equal(out[0], cmd[0]) and np.array_equal(out[2], cmd[2])  # bit for bit
    assert out[1, :2] == pytest.approx([3.0, 1.0])  # the horizontal part stays
    assert -out[1, 2] == pytest.approx(f.safe_speed_m_s(np.array([3.0]))[0])


def test_breach_returns_inside_before_anything_else() -> None:
    f = fenced(max_altitude_m=40.0, keep_out=[BOX_OUT], return_speed_m_s=2.5)
    pos = np.array([[0.0, 0.0, -0.5], [0.0, 0.0, 41.0], [70.0, 0.0, 20.0], [0.0, 0.0, -0.5]])
    cmd = np.array([[3.0, 3.0, -7.0], [3.0, 3.0, 7.0], [7.0, 3.0, 3.0], [3.0, 3.0, 4.0]])
    out, breached = limit_command(f, pos, cmd)
    assert breached.tolist() == [True, True, True, True]
    expected = [[0, 0, 2.5], [0, 0, -2.5], [-2.5, 0, 0], [0, 0, 4.0]]  # faster if it was
    assert out == pytest.approx(np.array(expected, dtype=float))


def test_default_fence_keeps_the_ground_only() -> None:
    f = Fence.from_scenario(scenario_from_dict({}))
    out, breached = limit_command(f, np.array([[0.0, 0.0, 500.0]]), np.array([[0.0, 0.0, 9.0]]))
    assert not breached.any() and out[0, 2] == 9.0  # no ceiling


@settings(max_examples=60, deadline=None)
@given(
    z=st.floats(1.0, 60.0),
    vz=st.floats(-12.0, 12.0),
    vx=st.floats(-12.0, 12.0),
)
def test_a_limited_command_stops_before_the_margin(z: float, vz: float, vx: float) -> None:
    """From inside the margin band, a vehicle that flies the limited command and then brakes at
    the planned deceleration stops inside the fence (floor and ceiling)."""
    f = fenced(max_altitude_m=61.0)
    out, _ = limit_command(f, np.array([[0.0, 0.0, z]]), np.array([[vx, 0.0, vz]]))
    down, up = max(-out[0, 2], 0.0), max(out[0, 2], 0.0)
    assert z - f.stopping_distance_m(down) >= -1e-9
    assert z + f.stopping_distance_m(up) <= 61.0 + 1e-9
    assert np.linalg.norm(out) <= max(np.linalg.norm([vx, vz]), f.return_speed_m_s) + 1e-9


def test_batch_equals_per_agent() -> None:
    f = fenced(max_altitude_m=50.0, keep_out=[BOX_OUT])
    rng = np.random.default_rng(1)
    pos = rng.uniform([0, -30, -2], [100, 30, 55], (40, 3))
    cmd = rng.normal(0, 6, (40, 3))
    batch, b_breach = limit_command(f, pos, cmd)
    for i in range(40):
        one, one_breach = limit_command(f, pos[i : i + 1], cmd[i : i + 1])
        assert np.array_equal(one[0], batch[i]) and one_breach[0] == b_breach[i]


def test_prefer_open_turns_a_downward_detour_up_near_the_floor() -> None:
    f = fenced(min_altitude_m=2.0)
    pref = np.array([[0.0, 0.6, -0.8], [0.0, 0.6, -0.8]])
    out = prefer_open(f, np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 30.0]]), pref, 6.0)
    assert out[0] == pytest.approx([0.0, 0.6, 0.8]) and out[1] == pytest.approx(pref[1])


def test_an_agent_the_floor_stopped_turns_its_detour_up_at_any_height() -> None:
    """Keyed to the agent: a downward command the limit cut marks the agent, and its downward
    preference turns up even with the slot far above the floor."""
    f = fenced()
    pos = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 20.0], [0.0, 0.0, 2.0]])
    cmd = np.array([[2.0, 0.0, -5.0], [2.0, 0.0, -5.0], [2.0, 0.0, 3.0]])
    out, _ = limit_command(f, pos, cmd)
    assert floor_stopped(cmd, out).tolist() == [True, False, False]
    pref = np.array([[0.0, 0.6, -0.8]] * 3)
    slots = np.array([[0.0, 0.0, 30.0]] * 3)
    turned = prefer_open(f, slots, pref, 6.0, up=np.array([True, False, False]))
    assert turned[0] == pytest.approx([0.0, 0.6, 0.8])
    assert np.array_equal(turned[1:], pref[1:])


# --- the fit ------------------------------------------------------------------------------------


def test_a_route_through_a_keep_out_is_led_around_it() -> None:
    s = scenario_from_dict({"fence": {"enabled": True, "keep_out": [BOX_OUT]}})
    fit = fit_mission(s)
    assert fit.status is FitStatus.SHIFTED and fit.route.waypoints_m[-1] == (150.0, 0.0, 20.0)
    geo = fit.fence.geo
    path = np.array([s.agents.start_centre_m, *fit.route.waypoints_m])
    t = np.linspace(0.0, 1.0, 200)[:, None]
    for a, b in zip(path[:-1], path[1:], strict=True):
        s_out, _ = geo.boundaries(a + t * (b - a))
        assert s_out[:, -1].min() > 27.0  # the line's reach (27 m) plus the margins


def test_a_keep_in_smaller_than_the_formation_reshapes_it() -> None:
    s = scenario_from_dict(
        {
            "agents": {"count": 6},
            "route": {"destination_m": [0.0, 0.0, 20.0]},
            "fence": {
                "enabled": True,
                "keep_in": [{"kind": "box", "centre_m": [0, 0, 20], "size_m": [30, 30, 40]}],
            },
        }
    )
    fit = fit_mission(s)
    assert fit.status is FitStatus.RESHAPED and 3.0 <= fit.formation.spacing_m < 6.0
    assert "spacing 6 ->" in fit.reason


def test_a_keep_in_far_too_small_cannot_fit() -> None:
    s = scenario_from_dict(
        {
            "fence": {
                "enabled": True,
                "keep_in": [{"kind": "box", "centre_m": [0, 0, 20], "size_m": [8, 8, 40]}],
            }
        }
    )
    fit = fit_mission(s)
    assert fit.status is FitStatus.CANNOT_FIT and "keep-in has 4.0 m" in fit.reason
    assert fit.summary()["status"] == "cannot_fit"


def test_a_route_below_the_floor_is_shifted_up() -> None:
    s = scenario_from_dict(
        {
            "route": {"destination_m": [150.0, 0.0, 1.0]},
            "fence": {"enabled": True, "min_altitude_m": 10.0},
        }
    )
    fit = fit_mission(s)
    assert fit.status is FitStatus.SHIFTED and fit.route.destination_m == (150.0, 0.0, 12.0)


def test_shipped_defaults_fit_unchanged() -> None:
    s = scenario_from_dict({})
    fit = fit_mission(s)
    assert fit.status is FitStatus.FITS and fit.route == s.route and fit.formation == s.formation


# --- the world: the ground reading and the run's metrics ----------------------------------------


def test_the_sensor_reads_the_ground_last_like_an_obstacle() -> None:
    from world.sensor import sense_ground
    from world.world import World

    pts, mask = sense_ground(Ground(), np.array([[3.0, 4.0, 10.0], [0.0, 0.0, 40.0]]), 15.0)
    assert pts[:, 0] == pytest.approx(np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 0.0]]))
    assert mask[:, 0].tolist() == [True, False]
    slope = Ground(GroundKind.TERRAIN, wave_k=np.array([[0.1, 0.0]]), wave_phase=np.zeros(1))
    tilted, _ = sense_ground(slope, np.array([[5.0, 0.0, 3.0]]), 15.0)
    assert tilted[0, 0, 2] == pytest.approx(0.0)  # zero relief: flat
    world = World(scenario_from_dict({"obstacles": [{"kind": "sphere"}]}), {})
    points, m = world.sense()
    assert points.shape[1] == world.readings == 2 and m.shape == (10, 2)


def test_metrics_count_ground_impacts_and_breaches_with_their_durations() -> None:
    from world.metrics import compute_metrics
    from world.obstacles import ObstacleField
    from world.recording import Recording

    f, n = 10, 2
    pos = np.zeros((f, n, 3))
    pos[:, 0] = [0.0, 0.0, 20.0]
    pos[:, 1] = [50.0, 0.0, 20.0]
    pos[3:5, 0, 2] = -0.5  # below the ground for 2 frames
    pos[6:9, 1, 2] = 31.0  # above the ceiling for 3 frames
    rec = Recording(
        dt_s=0.1,
        positions_m=pos,
        velocities_m_s=np.zeros_like(pos),
        commands_m_s=np.zeros_like(pos),
        modes=np.zeros((f, n), np.int8),
        ideal_m=pos.copy(),
        centre_m=np.zeros_like(pos),
        heading_rad=np.zeros((f, n)),
        wind_m_s=np.zeros_like(pos),
        alive=np.ones((f, n), bool),
        route_done=np.ones((f, n), bool),
    )
    geo = fenced(max_altitude_m=30.0).geo
    m = compute_metrics(
        rec,
        ObstacleField(),
        formation_tolerance_m=1.0,
        obstacle_radius_m=2.0,
        collision_distance_m=1.0,
        destination_m=None,
        arrive_radius_m=2.0,
        geofence=geo,
    )
    assert m["min_height_above_ground_m"] == pytest.approx(-0.5)
    assert m["collisions"]["ground_impacts"] == 1 and m["collisions"]["total"] == 1
    assert m["collisions"]["first_ground_impacts"] == [[0, 3, -0.5]]
    fence = m["fence"]
    assert fence["breaches"] == 2 and fence["breach_agents"] == 2
    assert fence["breach_s"] == pytest.approx({"0": 0.2, "1": 0.3})
    assert fence["max_breach_depth_m"] == pytest.approx(1.0)


def test_every_shipped_scenario_fits_its_fence_unchanged() -> None:
    from protocol.scenario_file import load_scenario, shipped_scenarios

    for name in shipped_scenarios():
        s = load_scenario(name)
        fit = fit_mission(s)
        assert fit.status is FitStatus.FITS, name
        assert fit.apply(s) == s, name


def test_a_measured_drift_towards_a_boundary_is_taken_off_the_allowed_speed() -> None:
    f = fenced(max_altitude_m=40.0)
    pos, cmd = np.array([[0.0, 0.0, 37.0]]), np.array([[0.0, 0.0, 5.0]])
    still, _ = limit_command(f, pos, cmd)
    gust, _ = limit_command(f, pos, cmd, drift_m_s=np.array([[0.0, 0.0, 2.0]]))
    away, _ = limit_command(f, pos, cmd, drift_m_s=np.array([[0.0, 0.0, -2.0]]))
    assert still[0, 2] < 5.0 and gust[0, 2] == pytest.approx(still[0, 2] - 2.0)
    assert np.array_equal(away, still)


def test_a_heightmap_file_is_read_beside_its_scenario(tmp_path: pytest.TempPathFactory) -> None:
    from pathlib import Path

    from protocol.scenario_file import load_scenario

    d = Path(str(tmp_path))
    np.save(d / "hills.npy", np.array([[0.0, 10.0], [0.0, 10.0]]))
    (d / "s.toml").write_text('[ground]\nkind = "heightmap"\nfile = "hills.npy"\ncell_m = 50\n')
    s = load_scenario(d / "s.toml")
    assert s.ground.file == str((d / "hills.npy").resolve())
    assert Ground.from_config(s.ground).height_m(np.array([25.0, 0.0])) == pytest.approx(5.0)
    geo = Geofence.from_config(s.fence, s.ground)
    assert geo.outside(np.array([[40.0, 0.0, 7.0], [10.0, 0.0, 7.0]])).tolist() == [True, False]


def test_a_mission_changed_in_flight_is_fitted_like_the_start() -> None:
    """fit_change: from where the structure is, a new destination behind a keep-out is led
    round it, one below the floor is lifted, a spacing too wide for the keep-in is shrunk, and a
    change that fits is flown as asked."""
    s = scenario_from_dict(
        {
            "agents": {"count": 6},
            "route": {"destination_m": [0.0, 0.0, 20.0]},
            "fence": {
                "enabled": True,
                "min_altitude_m": 5.0,
                "keep_out": [BOX_OUT],
                "keep_in": [{"kind": "box", "centre_m": [75, 0, 20], "size_m": [300, 60, 80]}],
            },
        }
    )
    here = (0.0, 0.0, 20.0)
    behind = fit_change(s, here, destination_m=(150.0, 0.0, 20.0))
    assert behind.status is FitStatus.SHIFTED and "keep-out" in behind.reason
    assert behind.route.waypoints_m[-1] == (150.0, 0.0, 20.0)
    low = fit_change(s, here, destination_m=(-40.0, 0.0, 1.0))
    assert low.status is FitStatus.SHIFTED and low.route.destination_m[2] > 5.0
    wide = fit_change(s, here, spacing_m=40.0)
    assert wide.status is FitStatus.RESHAPED and wide.formation.spacing_m < 40.0
    same = fit_change(s, here, destination_m=(-40.0, 0.0, 20.0), shape="line")
    assert same.status is FitStatus.FITS and same.formation.shape.value == "line"
    assert same.route.destination_m == (-40.0, 0.0, 20.0)
