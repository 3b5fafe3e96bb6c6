"""Seeded environments for the arrive-anywhere benchmark (bench/environments.py flies them).

An environment is a full `protocol.scenario.Scenario` plus the *passage* it was built around: a
polyline at the swarm's altitude from the start to the route's end along which every obstacle
keeps a clearance of at least 1.5 D (D = formation spacing), so a tube 3 D wide leads from start to
destination. The generator places obstacles by construction around that polyline and then checks
the guarantee with world.obstacles' signed distances on points 0.5 m apart (`check_passage`,
which raises if it fails); it also keeps the start box and the formation's place at the
destination free.

Families (`FAMILIES`), each with a difficulty `u` in [0, 1) drawn from a low-discrepancy sequence
over the environment's index (so environment j of a family is the same whatever the count):
- `forest`: vertical pillars between start and destination, 6 + 34 u of them, around a passage
  that zigzags through them;
- `wall`: a wall across the route with one gap, 3 D wide at u = 0 up to 2 D wider than the
  formation, its centre off the route by up to 15 m;
- `corners`: a waypoint route with 2 or 3 sharp turns (60-120 degrees), a building beside each
  corner on the inside of the turn, nearer the route as u grows (never nearer than 1.5 D);
- `trap`: a U-shaped union open towards the swarm on the route, the destination behind it; the
  passage goes round its side;
- `spread`: no obstacles, the start box 40 m wide at u = 0 up to 2 R (R = broadcast radius);
- `combo`: a sparser forest before a wall with a gap, with wind on the y axis.
Every environment draws N (3 to 50, log-uniform) and the shape (line, circle, triangle); the
formation turns with the travel direction. `max_duration_s` is 3 times a nominal time (route
length at the structure's speed plus 40 s to form) plus 30 s, so a trapped swarm times out.

`scenario_toml` writes a scenario as a TOML file that `skyflock run FILE` flies: only the values
that differ from protocol.scenario's defaults, so the algorithm's defaults are the code's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from bench.env_geometry import (
    ALTITUDE_M,
    building_at_corner,
    clearance,
    corner_route,
    forest,
    formation_half_width_m,
    formation_radius_m,
    free_zones,
    polyline_length,
    polyline_samples,
    route_polyline,
    trap,
    wall,
    zigzag,
)
from bench.scenario_toml import scenario_toml
from protocol.scenario import (
    AgentsConfig,
    AlgorithmConfig,
    CommsConfig,
    FormationConfig,
    ObstacleConfig,
    Orientation,
    RouteConfig,
    RouteKind,
    RunConfig,
    Scenario,
    Shape,
    WindConfig,
)
from protocol.scenario_file import validate_scenario

__all__ = [
    "FAMILIES",
    "Environment",
    "PassageError",
    "check_passage",
    "environment",
    "environments",
    "formation_half_width_m",
    "scenario_toml",
]

FAMILIES = ("forest", "wall", "corners", "trap", "spread", "combo")
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_SHAPES = (Shape.LINE, Shape.CIRCLE, Shape.TRIANGLE)


class PassageError(AssertionError):
    """An environment does not keep its promised passage free."""


@dataclass(frozen=True)
class Environment:
    """One generated environment: its id, family, difficulty, scenario and passage polyline."""

    id: str
    family: str
    index: int
    difficulty: float
    scenario: Scenario
    passage_m: tuple[tuple[float, float, float], ...]
    params: dict[str, Any] = field(default_factory=dict)

    @property
    def route_length_m(self) -> float:
        return polyline_length(route_polyline(self.scenario))


def check_passage(env: Environment) -> float:
    """Raise PassageError unless every obstacle keeps 1.5 D from the passage polyline (sampled
    every 0.5 m), the start box and the formation's place at the end; return the passage's
    clearance."""
    s, d = env.scenario, env.scenario.formation.spacing_m
    obstacles = list(s.obstacles)
    passage = np.asarray(env.passage_m)
    if not np.allclose(passage[0], s.agents.start_centre_m) or not np.allclose(
        passage[-1], s.route.end_m
    ):
        raise PassageError(f"{env.id}: the passage must run from the start centre to the end")
    free = clearance(obstacles, polyline_samples(passage))
    if free < 1.5 * d:
        raise PassageError(f"{env.id}: passage clearance {free:.2f} m < 1.5 D = {1.5 * d} m")
    radius = formation_radius_m(s.formation.shape, s.agents.count, d)
    zones = free_zones(s.agents, np.asarray(s.route.end_m), radius, d)
    if clearance(obstacles, zones) < d:
        raise PassageError(f"{env.id}: an obstacle is within D of the start or the end zone")
    return free


# --- families -------------------------------------------------------------------------------


def _build(family: str, rng: np.random.Generator, u: float, n: int, shape: Shape) -> dict[str, Any]:
    """Family-specific parts: end, route waypoints, obstacles, passage, start extent, wind."""
    d = FormationConfig().spacing_m
    start = np.array([0.0, 0.0, ALTITUDE_M])
    half_w = formation_half_width_m(shape, n, d)
    radius = formation_radius_m(shape, n, d)
    lead, tail = max(45.0, radius + 2 * d + 5.0), radius + 2 * d + 10.0
    extent = 40.0 + (u * (2 * CommsConfig().broadcast_radius_m - 40.0) if family == "spread" else 0)
    agents = AgentsConfig(start_extent_m=(extent, extent, 10.0))
    out: dict[str, Any] = {"extent": extent, "wind": WindConfig(), "params": {}}
    gap = (
        3 * d + 0.1 + u * max(2 * half_w + 2 * d - 3 * d, d)
    )  # 3 D up to 2 D wider than the formation

    def zones(end: np.ndarray) -> np.ndarray:
        return free_zones(agents, end, radius, d)

    if family in ("forest", "combo"):
        if family == "forest":
            length = max(220.0, lead + tail + 100.0)
            end = np.array([length, 0.0, ALTITUDE_M])
            count = 6 + int(round(34 * u))
            passage = [start, *zigzag(rng, 0.0, length, 4), end]
            x_range = (lead, length - tail)
            walls: list[ObstacleConfig] = []
        else:
            wx = max(200.0, lead + 150.0)
            length = wx + max(100.0, tail + 20.0)
            end = np.array([length, 0.0, ALTITUDE_M])
            count = 4 + int(round(16 * u))
            gap_y = float(rng.uniform(-10.0, 10.0))
            walls = [wall(wx, gap_y, gap, 6.0)]
            passage = [
                start,
                *zigzag(rng, 0.0, wx - 50.0, 3),
                np.array([wx - 30.0, gap_y, ALTITUDE_M]),
                np.array([wx + 30.0, gap_y, ALTITUDE_M]),
                end,
            ]
            x_range = (lead, wx - 40.0)
            out["wind"] = WindConfig(
                enabled=True, intensity_m_s=round(float(rng.uniform(0.5, 2.5)), 2)
            )
            out["params"].update(gap_m=round(gap, 2), gap_y_m=round(gap_y, 2))
        pillars = forest(rng, count, x_range, np.asarray(passage), d, zones(end))
        out.update(end=end, obstacles=walls + pillars, passage=passage)
        out["params"]["pillars"] = len(pillars)
    elif family == "wall":
        gap_y = float(rng.uniform(-15.0, 15.0))
        wx = float(rng.uniform(max(90.0, lead + 10.0), max(130.0, lead + 50.0)))
        end = np.array([wx + max(90.0, tail + 20.0), 0.0, ALTITUDE_M])
        out.update(end=end, obstacles=[wall(wx, gap_y, gap, float(rng.uniform(3.0, 10.0)))])
        out["passage"] = [
            start,
            np.array([wx - 30.0, gap_y, ALTITUDE_M]),
            np.array([wx + 30.0, gap_y, ALTITUDE_M]),
            end,
        ]
        out["params"].update(gap_m=round(gap, 2), gap_y_m=round(gap_y, 2))
        out["params"]["formation_width_m"] = round(2 * half_w, 2)
    elif family == "corners":
        route = corner_route(rng, lead, tail)
        near = 1.5 * d + (1.0 - u) * 12.0
        rp = np.asarray(route)
        obstacles = []
        for k in range(1, len(route) - 1):
            size = (
                float(rng.uniform(15.0, 30.0)),
                float(rng.uniform(15.0, 30.0)),
                float(rng.uniform(60.0, 80.0)),
            )
            b = building_at_corner(f"building-{k}", rp, k, near, size, zones(rp[-1]), d)
            if b is not None:
                obstacles.append(b)
        out.update(end=rp[-1], obstacles=obstacles, passage=route, waypoints=route[1:])
        out["params"].update(turns=len(route) - 2, buildings=len(obstacles), near_m=round(near, 2))
    elif family == "trap":
        depth, thick = float(rng.uniform(20.0, 40.0)), 4.0
        x_back = float(rng.uniform(120.0, 150.0)) + max(0.0, lead - 45.0)
        inner = 2 * half_w + 2 * d + u * 20.0
        end = np.array([x_back + max(60.0, tail + 10.0), 0.0, ALTITUDE_M])
        side = float(rng.choice([-1.0, 1.0])) * (inner / 2.0 + thick + 1.5 * d + 6.0)
        out.update(end=end, obstacles=[trap(x_back, inner, depth, thick)])
        out["passage"] = [
            start,
            np.array([x_back - depth - 30.0, side, ALTITUDE_M]),
            np.array([x_back + 30.0, side, ALTITUDE_M]),
            end,
        ]
        out["params"].update(inner_m=round(inner, 2), depth_m=round(depth, 2))
    elif family == "spread":
        end = np.array([200.0, 0.0, ALTITUDE_M])
        out.update(end=end, obstacles=[], passage=[start, end])
        out["params"]["start_extent_m"] = round(extent, 1)
    else:
        raise ValueError(f"unknown family {family!r}; expected one of {FAMILIES}")
    return out


def _vec3(p: Any) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def environment(family: str, index: int, seed: int = 0) -> Environment:
    """Environment `index` of `family` for the benchmark's `seed` (deterministic)."""
    fam = FAMILIES.index(family) if family in FAMILIES else -1
    if fam < 0:
        raise ValueError(f"unknown family {family!r}; expected one of {', '.join(FAMILIES)}")
    rng = np.random.default_rng([seed, fam, index])
    u = float((index * _GOLDEN + 0.5 * _GOLDEN) % 1.0)
    n = int(round(math.exp(rng.uniform(math.log(3.0), math.log(50.0)))))
    shape = _SHAPES[int(rng.integers(3))]
    parts = _build(family, rng, u, n, shape)
    extent = parts["extent"]
    agents = AgentsConfig(
        count=n,
        start_centre_m=(0.0, 0.0, ALTITUDE_M),
        start_extent_m=(extent, extent, 10.0),
    )
    if "waypoints" in parts:
        route = RouteConfig(
            kind=RouteKind.WAYPOINTS, waypoints_m=tuple(_vec3(w) for w in parts["waypoints"])
        )
    else:
        route = RouteConfig(destination_m=_vec3(parts["end"]))
    passage = tuple(_vec3(p) for p in parts["passage"])
    length = polyline_length(np.asarray(passage))
    speed = AlgorithmConfig().structure_speed_m_s
    nominal = (length + extent) / speed + 40.0
    scenario = Scenario(
        name=f"{family}-{seed}-{index}",
        description=f"benchmark environment: {family}, {n} agents, {shape.value}, u = {u:.2f}",
        seed=int(rng.integers(2**31)),
        agents=agents,
        formation=FormationConfig(shape=shape, orientation=Orientation.TRAVEL),
        route=route,
        obstacles=tuple(parts["obstacles"]),
        wind=parts["wind"],
        run=RunConfig(max_duration_s=float(round(3.0 * nominal + 30.0))),
    )
    env = Environment(
        id=scenario.name,
        family=family,
        index=index,
        difficulty=round(u, 4),
        scenario=validate_scenario(scenario),
        passage_m=passage,
        params={"agents": n, "shape": shape.value, **parts["params"]},
    )
    check_passage(env)
    return env


def environments(
    count: int, families: tuple[str, ...] = FAMILIES, seed: int = 0
) -> list[Environment]:
    """`count` environments, the families taken in turn (environment i is index i // F of family
    i % F)."""
    return [
        environment(families[i % len(families)], i // len(families), seed) for i in range(count)
    ]


def with_algorithm(s: Scenario, **changes: Any) -> Scenario:
    """`s` with `[algorithm]` fields changed (the hook for algorithm presets)."""
    return validate_scenario(replace(s, algorithm=replace(s.algorithm, **changes)))
