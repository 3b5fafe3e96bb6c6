"""Geometry of the benchmark's environments (bench/env_generator.py): formation extents, the
polyline samples and clearances the passage check reads, the places kept free, and the obstacle
shapes the families are built from (pillars, walls with a gap, U-shaped traps, buildings at the
corners of a route). Lengths in metres, ENU; every obstacle stands on the ground.
"""

from __future__ import annotations

import math

import numpy as np

from agent.formation import slot_offsets
from protocol.scenario import AgentsConfig, ObstacleConfig, ObstacleKind, RouteKind, Scenario, Shape
from world.obstacles import ObstacleField

ALTITUDE_M = 20.0
PILLAR_HEIGHT_M = 40.0


def formation_half_width_m(shape: Shape, n: int, spacing_m: float) -> float:
    """Half the formation's width across its heading (the largest lateral slot offset)."""
    off = slot_offsets(shape, np.arange(n), np.full(n, n), spacing_m)
    return float(np.abs(off[:, 1]).max())


def formation_radius_m(shape: Shape, n: int, spacing_m: float) -> float:
    off = slot_offsets(shape, np.arange(n), np.full(n, n), spacing_m)
    return float(np.linalg.norm(off[:, :2], axis=1).max())


def route_polyline(s: Scenario) -> np.ndarray:
    start = np.asarray(s.agents.start_centre_m)
    if s.route.kind == RouteKind.WAYPOINTS:
        return np.vstack([start, np.asarray(s.route.waypoints_m)])
    return np.vstack([start, np.asarray(s.route.destination_m)])


def polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def polyline_samples(polyline: np.ndarray, step_m: float = 0.5) -> np.ndarray:
    out = [polyline[:1]]
    for a, b in zip(polyline[:-1], polyline[1:], strict=True):
        k = max(1, int(math.ceil(np.linalg.norm(b - a) / step_m)))
        out.append(a + (b - a) * (np.arange(1, k + 1) / k)[:, None])
    return np.vstack(out)


def clearance(obstacles: list[ObstacleConfig], points: np.ndarray) -> float:
    if not obstacles:
        return math.inf
    return float(ObstacleField.from_configs(obstacles).min_clearance(points).min())


def start_box_points(a: AgentsConfig) -> np.ndarray:
    c, e = np.asarray(a.start_centre_m), np.asarray(a.start_extent_m) / 2.0
    g = np.linspace(-1.0, 1.0, 9)
    xx, yy, zz = np.meshgrid(g, g, np.linspace(-1.0, 1.0, 3))
    return c + np.stack([xx.ravel(), yy.ravel(), zz.ravel()], axis=1) * e


def disc(centre: np.ndarray, radius_m: float) -> np.ndarray:
    """Points filling a horizontal disc (every 2 m) at the centre's altitude."""
    g = np.arange(-radius_m, radius_m + 1e-9, 2.0)
    xx, yy = np.meshgrid(g, g)
    keep = xx**2 + yy**2 <= radius_m**2
    return np.asarray(centre) + np.stack([xx[keep], yy[keep], np.zeros(keep.sum())], axis=1)


def free_zones(a: AgentsConfig, end_m: np.ndarray, radius_m: float, spacing_m: float) -> np.ndarray:
    """The places no obstacle may come within D of: the start box, and the formation's disc
    (its radius plus D) at the start centre and at the end."""
    r = radius_m + spacing_m
    return np.vstack([start_box_points(a), disc(np.asarray(a.start_centre_m), r), disc(end_m, r)])


def pillar(x: float, y: float, r: float, name: str) -> ObstacleConfig:
    return ObstacleConfig(
        kind=ObstacleKind.CYLINDER,
        name=name,
        centre_m=(round(x, 2), round(y, 2), 0.0),
        radius_m=round(r, 2),
        height_m=PILLAR_HEIGHT_M,
    )


def box_obstacle(name: str, cx: float, cy: float, sx: float, sy: float, h: float) -> ObstacleConfig:
    return ObstacleConfig(
        kind=ObstacleKind.BOX,
        name=name,
        centre_m=(round(cx, 2), round(cy, 2), round(h / 2.0, 2)),
        size_m=(round(sx, 2), round(sy, 2), round(h, 2)),
    )


def keep_free(
    candidate: ObstacleConfig, keep: np.ndarray, zones: np.ndarray, spacing_m: float
) -> bool:
    """The candidate keeps 1.5 D (and a little) from the passage samples and D from the zones."""
    if clearance([candidate], keep) < 1.5 * spacing_m + 0.5:
        return False
    return clearance([candidate], zones) >= spacing_m


def forest(
    rng: np.random.Generator,
    count: int,
    x_range: tuple[float, float],
    passage: np.ndarray,
    spacing_m: float,
    zones: np.ndarray,
) -> list[ObstacleConfig]:
    keep = polyline_samples(passage)
    out: list[ObstacleConfig] = []
    for _ in range(count * 20):
        if len(out) == count:
            break
        p = pillar(
            float(rng.uniform(*x_range)),
            float(rng.uniform(-50.0, 50.0)),
            float(rng.uniform(1.5, 4.0)),
            f"pillar-{len(out)}",
        )
        if keep_free(p, keep, zones, spacing_m):
            out.append(p)
    return out


def zigzag(rng: np.random.Generator, x0: float, x1: float, legs: int) -> list[np.ndarray]:
    xs = np.linspace(x0, x1, legs + 1)[1:-1]
    return [np.array([x, rng.uniform(-25.0, 25.0), ALTITUDE_M]) for x in xs]


def wall(
    x: float, gap_y: float, gap_m: float, thick_m: float, name: str = "wall"
) -> ObstacleConfig:
    reach = abs(gap_y) + gap_m / 2.0 + 100.0
    lo_top, hi_bot = gap_y - gap_m / 2.0, gap_y + gap_m / 2.0
    south = box_obstacle(f"{name}-south", x, (lo_top - reach) / 2.0, thick_m, lo_top + reach, 40.0)
    north = box_obstacle(f"{name}-north", x, (hi_bot + reach) / 2.0, thick_m, reach - hi_bot, 40.0)
    return ObstacleConfig(kind=ObstacleKind.UNION, name=name, parts=(south, north))


def trap(x_back: float, inner_m: float, depth_m: float, thick_m: float) -> ObstacleConfig:
    half = inner_m / 2.0 + thick_m / 2.0
    arm_x = x_back - depth_m / 2.0
    parts = (
        box_obstacle("trap-back", x_back, 0.0, thick_m, inner_m + 2.0 * thick_m, 40.0),
        box_obstacle("trap-arm-south", arm_x, -half, depth_m, thick_m, 40.0),
        box_obstacle("trap-arm-north", arm_x, half, depth_m, thick_m, 40.0),
    )
    return ObstacleConfig(kind=ObstacleKind.UNION, name="trap", parts=parts)


def corner_route(rng: np.random.Generator, lead_m: float, tail_m: float) -> list[np.ndarray]:
    pts, heading = [np.array([0.0, 0.0, ALTITUDE_M])], 0.0
    sign = rng.choice([-1.0, 1.0])
    legs = int(rng.integers(2, 4)) + 1
    for j in range(legs):
        leg = float(rng.uniform(70.0, 100.0))
        leg = max(leg, lead_m + 30.0) if j == 0 else leg
        leg = max(leg, tail_m + 30.0) if j == legs - 1 else leg
        pts.append(pts[-1] + leg * np.array([math.cos(heading), math.sin(heading), 0.0]))
        heading += sign * math.radians(rng.uniform(60.0, 120.0))
        sign = -sign
    return pts


def building_at_corner(
    name: str,
    route: np.ndarray,
    k: int,
    near_m: float,
    size: tuple[float, float, float],
    zones: np.ndarray,
    spacing_m: float,
) -> ObstacleConfig | None:
    """A box on the inside of corner k, moved out along the bisector until it keeps `near_m`
    from the whole route polyline (None if it cannot also keep D from the zones)."""
    a, c, b = route[k - 1], route[k], route[k + 1]
    u, v = (a - c) / np.linalg.norm(a - c), (b - c) / np.linalg.norm(b - c)
    bis = (u + v) / max(float(np.linalg.norm(u + v)), 1e-9)
    keep = polyline_samples(route)
    for dist in np.arange(near_m, 120.0, 1.0):
        p = c + bis * (dist + max(size[0], size[1]) / 2.0)
        box = box_obstacle(name, float(p[0]), float(p[1]), size[0], size[1], size[2])
        if clearance([box], keep) >= near_m:
            return box if clearance([box], zones) >= spacing_m else None
    return None
