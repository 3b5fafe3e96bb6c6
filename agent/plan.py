"""A route led round charted obstacles: the structure's plan on the obstacle map (an addition).

Every agent has the mission and its obstacle map (`agent.chart`), so every agent computes the
same route from them, as `agent.fence.fit_mission` leads a route round keep-out volumes: the
structure's consensus is unchanged (its agents agree on one route without a message). The rule
(docs/algorithm.md, "Planning on the obstacle map"):

- **When a leg is replanned.** Only where local avoidance does not pass: the leg's track (the
  structure's centre, from one route point to the next) first meets a charted footprint at a
  point h after running more than the obstacle boundary R (Eq 21, `obstacle_radius_m`) inside
  the convex hull of h's group: a pocket deeper than the field's reach, a dead end entered. A
  group is the charted parts whose footprints lie closer together than R (no agent passes
  between them without being inside both boundaries). A convex obstacle, a bar of the paper's
  cross, a wall's face (a gap beside it or not), a pillar: the track meets the footprint where
  it enters the hull, depth 0, the leg is left alone and the swarm flies round or through by
  avoidance, as the paper's experiments do. A U open towards the swarm: the track runs the U's
  depth inside the hull before its back wall: replanned. Footprints are taken over the band of
  heights the structure's agents fly on that leg (the leg's heights, the formation's vertical
  extent, and R above and below).
- **The new leg.** The shorter (3D length) of two ways, each wide enough for the whole
  structure: *around*, a shortest path on a grid of the leg's region that keeps the structure's
  centre at least its reach (the formation's horizontal radius) plus R from the pocket's group
  and R from every other charted obstacle, shortened to the few points it turns at; *over*, up
  to the group's top plus the formation's vertical extent, R and the fence margin, across, and
  back down, when that height is below the fence's ceiling. A new leg is checked by the same
  rule (at most three passes); with neither way found the leg is kept (`PlanResult.reason`).
- A leg without a charted obstacle on its track costs no grid. An empty map (sensor only, or
  `charted = "none"`) plans nothing: there liveness rests on the escape and the bounded wait
  (`agent.liveness`).

Numpy, the standard library, protocol and `agent.chart` only; no I/O. Deterministic: the same
scenario gives the same route on every agent (the same floating-point operations in the same
order). A little over 400 lines: the criterion and both ways share one grid of the leg.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from agent.chart import Chart
from protocol.obstacles import Obstacle, ObstacleField
from protocol.scenario import RouteKind, Scenario

__all__ = ["PlanResult", "Pocket", "find_pocket", "plan_mission", "plan_path"]

Array = npt.NDArray[np.float64]

_MAX_CELLS = 40_000  # the grid's size cap; its cell grows (from 1 m) for larger regions
_Z_STEP_M = 1.0  # heights sampled in a leg's band
_TRACK_STEP_M = 0.5


@dataclass(frozen=True)
class Pocket:
    """Where a leg's track first meets a charted footprint and how deep in its group's hull."""

    hit_m: Array  # (2,) the first track point inside a footprint
    depth_m: float  # how far the track runs inside the group's convex hull before it (0: none)
    parts: tuple[int, ...]  # the group's parts (indices in the charted field)


@dataclass(frozen=True)
class PlanResult:
    path: list[Array]  # route points (3,), the first the leg's start
    reason: str  # "" (unchanged) or what was planned


@dataclass(frozen=True)
class _Grid:
    origin: Array  # (2,) centre of cell (0, 0)
    cell_m: float
    shape: tuple[int, int]
    parts: Array  # (P, nx, ny) each part's least signed distance over the band
    ids: tuple[int, ...]  # the charted part of each row of `parts`

    def index(self, xy: Array) -> tuple[int, int]:
        i = np.clip(np.rint((xy - self.origin) / self.cell_m), 0, np.array(self.shape) - 1)
        return int(i[0]), int(i[1])

    def centre(self, ij: tuple[int, int]) -> Array:
        return self.origin + self.cell_m * np.asarray(ij, dtype=np.float64)


def _band(p: Array, q: Array, vreach_m: float, radius_m: float) -> tuple[float, float]:
    pad = vreach_m + radius_m
    return min(p[2], q[2]) - pad, max(p[2], q[2]) + pad


def _in_band(ob: Obstacle, z_lo: float, z_hi: float) -> bool:
    lo, hi = ob.bounds()
    return bool(lo[2] <= z_hi and hi[2] >= z_lo)


def _track_hit(
    field: ObstacleField, p: Array, q: Array, z_lo: float, z_hi: float
) -> tuple[Array, int] | None:
    """The first point (2,) of the horizontal track p -> q inside a charted footprint (over the
    band of heights), and that part's index; None if the track meets none."""
    parts = [k for k, ob in enumerate(field.obstacles) if _in_band(ob, z_lo, z_hi)]
    if not parts:
        return None
    n = max(2, int(math.ceil(np.linalg.norm(q[:2] - p[:2]) / _TRACK_STEP_M)) + 1)
    xy = p[:2] + np.linspace(0.0, 1.0, n)[:, None] * (q[:2] - p[:2])
    zs = np.linspace(z_lo, z_hi, max(2, int(math.ceil((z_hi - z_lo) / _Z_STEP_M)) + 1))
    sub = ObstacleField(tuple(field.obstacles[k] for k in parts))
    d = np.full((n, len(parts)), np.inf)
    for z in zs:
        pts = np.column_stack([xy, np.full(n, z)])
        d = np.minimum(d, sub.signed_distance(pts))
    inside = (d < 0.0).any(axis=1)
    if not inside.any():
        return None
    first = int(np.argmax(inside))
    return xy[first], parts[int(np.argmin(d[first]))]


def _grid(
    field: ObstacleField, p: Array, q: Array, z_lo: float, z_hi: float, pad_m: float, near_m: float
) -> _Grid:
    """Each in-band part's least signed distance over the band, on a grid of the region that
    holds the leg and those parts, padded by `pad_m`; exact within `near_m` of each part's
    bounds (the farthest any rule reads), +inf beyond."""
    ids = tuple(k for k, ob in enumerate(field.obstacles) if _in_band(ob, z_lo, z_hi))
    lo, hi = np.minimum(p[:2], q[:2]), np.maximum(p[:2], q[:2])
    for k in ids:
        b_lo, b_hi = field.obstacles[k].bounds()
        lo, hi = np.minimum(lo, b_lo[:2]), np.maximum(hi, b_hi[:2])
    lo, hi = lo - pad_m, hi + pad_m
    cell = max(1.0, math.sqrt(float(np.prod(hi - lo)) / _MAX_CELLS))
    nx, ny = (int(math.ceil(float(e) / cell)) + 1 for e in hi - lo)
    xs, ys = lo[0] + cell * np.arange(nx), lo[1] + cell * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.column_stack([gx.ravel(), gy.ravel()])
    zs = np.linspace(z_lo, z_hi, max(2, int(math.ceil((z_hi - z_lo) / _Z_STEP_M)) + 1))
    d = np.full((len(ids), xy.shape[0]), np.inf)  # +inf: farther than `near_m`
    for row, k in enumerate(ids):
        ob = field.obstacles[k]
        b_lo, b_hi = ob.bounds()
        near = np.all((xy >= b_lo[:2] - near_m - cell) & (xy <= b_hi[:2] + near_m + cell), axis=1)
        pts = xy[near]
        for z in zs:
            got = ob.signed_distance(np.column_stack([pts, np.full(len(pts), z)]))
            d[row, near] = np.minimum(d[row, near], got)
    return _Grid(lo, cell, (nx, ny), d.reshape(len(ids), nx, ny), ids)


def _hull(pts: Array) -> Array:
    """Convex hull (H, 2), counter-clockwise (monotone chain)."""
    order = np.lexsort((pts[:, 1], pts[:, 0]))
    p = [(float(pts[i, 0]), float(pts[i, 1])) for i in order]

    def cross(o: tuple[float, float], a: tuple[float, float], b: tuple[float, float]) -> float:
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list[tuple[float, float]] = []
    for pt in p:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], pt) <= 0:
            lower.pop()
        lower.append(pt)
    upper: list[tuple[float, float]] = []
    for pt in reversed(p):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], pt) <= 0:
            upper.pop()
        upper.append(pt)
    return np.asarray(lower[:-1] + upper[:-1], dtype=np.float64)


def _run_in_hull(p: Array, hit: Array, hull: Array) -> float:
    """How far the track p -> hit runs inside the convex polygon before `hit` (Cyrus-Beck: the
    track enters the hull at the largest entering parameter); 0 if it meets the hull at hit."""
    if hull.shape[0] < 3:
        return 0.0
    a, b = hull, np.roll(hull, -1, axis=0)
    e = b - a
    n = np.column_stack([e[:, 1], -e[:, 0]])  # outward for a counter-clockwise polygon
    d = hit - p
    num = np.einsum("hi,hi->h", a - p[None], n)  # > 0: p inside that edge's half-plane
    den = n @ d
    t_in = 0.0
    for k in range(hull.shape[0]):
        if den[k] < -1e-12:  # entering across edge k
            t_in = max(t_in, float(num[k] / den[k]))
    return float(np.linalg.norm(d)) * max(0.0, 1.0 - min(t_in, 1.0))


def _group(grid: _Grid, seed: int, join_m: float) -> list[int]:
    """The rows of `grid.parts` joined to row `seed` by gaps narrower than `join_m`: parts are
    joined where some cell lies within join_m / 2 of both."""
    near = grid.parts < join_m / 2.0  # (P, nx, ny)
    group, todo = {seed}, [seed]
    while todo:
        k = todo.pop()
        touching = (near & near[k][None]).reshape(len(grid.ids), -1).any(axis=1)
        for j in np.flatnonzero(touching):
            if int(j) not in group:
                group.add(int(j))
                todo.append(int(j))
    return sorted(group)


def find_pocket(
    field: ObstacleField, p: Array, q: Array, vreach_m: float, radius_m: float, reach_m: float
) -> tuple[Pocket, _Grid] | None:
    """The leg p -> q's first charted footprint and how far the track runs inside its group's
    hull before it (module docstring); None if the track meets no charted part. `radius_m` is
    R (Eq 21); `reach_m` the formation's horizontal radius (the grid is exact that far out)."""
    z_lo, z_hi = _band(p, q, vreach_m, radius_m)
    hit = _track_hit(field, p, q, z_lo, z_hi)
    if hit is None:
        return None
    hit_xy, part = hit
    wide = reach_m + radius_m
    grid = _grid(field, p, q, z_lo, z_hi, pad_m=wide + radius_m, near_m=wide + radius_m)
    rows = _group(grid, grid.ids.index(part), radius_m)
    inside = (grid.parts[rows] < 0.0).any(axis=0)
    i, j = np.nonzero(inside)
    if i.size < 3:
        return Pocket(hit_xy, 0.0, tuple(grid.ids[r] for r in rows)), grid
    cells = grid.origin + grid.cell_m * np.column_stack([i, j]).astype(np.float64)
    depth = _run_in_hull(p[:2], hit_xy, _hull(cells))
    return Pocket(hit_xy, depth, tuple(grid.ids[r] for r in rows)), grid


def _astar(
    free: npt.NDArray[np.bool_], a: tuple[int, int], b: tuple[int, int]
) -> list[tuple[int, int]]:
    """8-connected shortest path on free cells from a to b ([] if none)."""
    nx, ny = free.shape
    steps = [(di, dj, math.hypot(di, dj)) for di in (-1, 0, 1) for dj in (-1, 0, 1) if di or dj]
    best = {a: 0.0}
    came: dict[tuple[int, int], tuple[int, int]] = {}
    heap = [(math.hypot(a[0] - b[0], a[1] - b[1]), 0.0, a)]
    while heap:
        _, g, c = heapq.heappop(heap)
        if c == b:
            path = [c]
            while c in came:
                c = came[c]
                path.append(c)
            return path[::-1]
        if g > best.get(c, math.inf):
            continue
        for di, dj, w in steps:
            n = (c[0] + di, c[1] + dj)
            if not (0 <= n[0] < nx and 0 <= n[1] < ny) or not free[n]:
                continue
            ng = g + w
            if ng < best.get(n, math.inf):
                best[n], came[n] = ng, c
                heapq.heappush(heap, (ng + math.hypot(n[0] - b[0], n[1] - b[1]), ng, n))
    return []


def _visible(free: npt.NDArray[np.bool_], a: tuple[int, int], b: tuple[int, int]) -> bool:
    n = 2 * max(abs(b[0] - a[0]), abs(b[1] - a[1])) + 1
    i = np.rint(np.linspace(a[0], b[0], n)).astype(int)
    j = np.rint(np.linspace(a[1], b[1], n)).astype(int)
    return bool(free[i, j].all())


def _around(
    grid: _Grid, rows: list[int], p: Array, q: Array, reach_m: float, radius_m: float
) -> list[Array] | None:
    """The turning points (3,) of a shortest way round the group, or None."""
    group = grid.parts[rows].min(axis=0)
    others = [r for r in range(len(grid.ids)) if r not in rows]
    rest = grid.parts[others].min(axis=0) if others else np.full(grid.shape, np.inf)
    a, b = grid.index(p[:2]), grid.index(q[:2])
    wide = reach_m + radius_m
    # a leg that starts or ends nearer the group than that keeps what room it has there
    wide = min(wide, float(group[a]) - grid.cell_m, float(group[b]) - grid.cell_m)
    if wide < radius_m:
        return None
    free = (group >= wide) & (rest >= min(radius_m, float(rest[a]), float(rest[b])))
    free[a] = free[b] = True
    cells = _astar(free, a, b)
    if not cells:
        return None
    keep, k = [], 0
    while k < len(cells) - 1:
        far = len(cells) - 1
        while far > k + 1 and not _visible(free, cells[k], cells[far]):
            far -= 1
        if far != len(cells) - 1:
            keep.append(cells[far])
        k = far
    xy = [grid.centre(c) for c in keep]
    total = float(np.linalg.norm(q[:2] - p[:2])) or 1.0
    out, prev, run = [], p[:2], 0.0
    for c in xy:
        run += float(np.linalg.norm(c - prev))
        prev = c
        z = p[2] + (q[2] - p[2]) * min(run / total, 1.0)
        out.append(np.array([c[0], c[1], z]))
    return out


def _over(
    field: ObstacleField,
    pocket: Pocket,
    p: Array,
    q: Array,
    reach_m: float,
    vreach_m: float,
    radius_m: float,
    ceiling_m: float,
    margin_m: float,
) -> list[Array] | None:
    """Up over the group, across and back down (the two points at the top), or None."""
    top = max(float(field.obstacles[k].bounds()[1][2]) for k in pocket.parts)
    z = top + vreach_m + radius_m + margin_m
    if z > ceiling_m:
        return None
    lo = np.min([field.obstacles[k].bounds()[0][:2] for k in pocket.parts], axis=0)
    hi = np.max([field.obstacles[k].bounds()[1][:2] for k in pocket.parts], axis=0)
    lo, hi = lo - reach_m - radius_m, hi + reach_m + radius_m
    d = q[:2] - p[:2]
    # the track's entry and exit of the group's bounds grown by the structure's reach and R
    t0, t1 = 0.0, 1.0
    for k in range(2):
        if abs(d[k]) < 1e-12:
            if not lo[k] <= p[k] <= hi[k]:
                return None
            continue
        ta, tb = sorted(((lo[k] - p[k]) / d[k], (hi[k] - p[k]) / d[k]))
        t0, t1 = max(t0, ta), min(t1, tb)
    if t0 >= t1:
        return None
    a, b = p[:2] + t0 * d, p[:2] + t1 * d
    return [np.array([a[0], a[1], z]), np.array([b[0], b[1], z])]


def _length(path: list[Array]) -> float:
    return float(sum(np.linalg.norm(path[i + 1] - path[i]) for i in range(len(path) - 1)))


def plan_path(
    field: ObstacleField,
    path: list[Array],
    *,
    reach_m: float,
    vreach_m: float,
    radius_m: float,
    ceiling_m: float = math.inf,
    margin_m: float = 0.0,
) -> PlanResult:
    """`path` (the route's start and points) with each leg the charted obstacles block for the
    structure led round them (module docstring). `field`: the charted convex parts
    (`agent.chart.Chart.field`); `reach_m`, `vreach_m`: the formation's horizontal radius and
    vertical half-extent; `radius_m`: R; `ceiling_m`: the highest the structure's centre may
    fly (the fence's ceiling less its margins); `margin_m`: the fence margin."""
    if not len(field) or len(path) < 2:
        return PlanResult(list(path), "")
    ways: list[str] = []
    for _ in range(3):
        out, changed = [path[0]], False
        for q in path[1:]:
            p = out[-1]
            found = find_pocket(field, p, q, vreach_m, radius_m, reach_m)
            if found is None or found[0].depth_m <= radius_m:
                out.append(q)
                continue
            pocket, grid = found
            rows = [grid.ids.index(k) for k in pocket.parts]
            options = []
            around = _around(grid, rows, p, q, reach_m, radius_m)
            if around is not None:
                options.append((_length([p, *around, q]), "around", around))
            over = _over(field, pocket, p, q, reach_m, vreach_m, radius_m, ceiling_m, margin_m)
            if over is not None:
                options.append((_length([p, *over, q]), "over", over))
            if not options:
                ways.append("no way round")
                out.append(q)
                continue
            _, way, points = min(options, key=lambda o: o[0])
            ways.append(way)
            out.extend(points)
            out.append(q)
            changed = True
        path = out
        if not changed:
            break
    if not ways:
        return PlanResult(path, "")
    return PlanResult(path, "route led round charted obstacles (" + ", ".join(ways) + ")")


def plan_mission(
    s: Scenario,
    path: list[Array],
    *,
    reach_m: float,
    vreach_m: float,
    ceiling_m: float,
    margin_m: float,
) -> PlanResult:
    """`plan_path` on the scenario's chart (`agent.chart.Chart`), with R from its `[algorithm]`;
    the path as it is with `chart_route = false`, an empty chart or a figure-eight route."""
    chart = Chart.from_scenario(s)
    if not (s.algorithm.chart_route and len(chart)) or s.route.kind is RouteKind.FIGURE_EIGHT:
        return PlanResult(list(path), "")
    return plan_path(
        chart.field,
        path,
        reach_m=reach_m,
        vreach_m=vreach_m,
        radius_m=float(s.algorithm.obstacle_radius_m),
        ceiling_m=ceiling_m,
        margin_m=margin_m,
    )
