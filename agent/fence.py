"""The agent's fence: hard limits on every command, the breach rule, and a mission that fits.

API (batch-first: B agent rows; metres, seconds, ENU):
- `Fence.from_scenario(scenario)`: the agent's fence value, from the mission's `[fence]`,
  `[ground]`, `[vehicle]` and control rate. `Fence.geo` is the shared geometry
  (`protocol.geofence.Geofence`: every boundary's signed distance and outward normal).
- `limit_command(fence, pos_m, cmd_m_s) -> (cmd_m_s, breached)`: the command each agent may fly,
  (B, 3), and (B,) whether it is outside the fence. The last step before a command leaves the
  agent, whatever mode it is in. Two rules:
  - Breach: an agent outside the fence (some boundary's distance s < 0) flies straight back in,
    along the sum of the inward normals of the boundaries it is beyond, at `return_speed_m_s`
    (or faster, if its own command already went that way faster); nothing else it wanted
    counts until it is inside.
  - Braking: inside, the command's speed towards each boundary c is at most the speed from which
    the vehicle stops before the margin: u_max(s) solves u (T) + u^2 / (2 a) = s - margin, with
    T = response_time_s + dt (the vehicle's lag and one held command) and a = half the vehicle's
    `max_accel_m_s2` (the other half is left for wind and the lag). Within the margin, u_max is
    negative: the agent is pushed back, up to `return_speed_m_s` at the boundary. A measured
    drift towards the boundary (`drift_m_s`: wind) is taken off u_max. Only the excess
    component along n_c is removed (two passes over the boundaries, for corners), so where no
    limit binds the command is returned bit for bit unchanged.
- `Fence.ground_reading`: the ground's index among the obstacle readings (the world's sensor
  reads it last, `world.sensor.sense_ground`). The potential field and the escape leave it out
  (`agent.brain`): the floor is these hard limits' to keep. In the field, the ground would put
  every agent flying lower than `obstacle_radius_m` in avoidance for as long as it flies there,
  pushing it off a route the fence allows, and the escape would follow the ground's "boundary".
- `prefer_open(fence, pos_m, preference, depth_m)`: the avoidance's detour preference (B, 3),
  its vertical part turned up (down) where the floor (ceiling) is less than `depth_m` + margin
  from `pos_m`: a detour goes up or around, never into the floor. `agent.brain` passes each
  agent's slot (its ideal position; its own position before the structure exists) and
  `obstacle_radius_m`, the depth a detour round an obstacle's edge takes: a slot's preference
  does not flicker as its agent moves (from the agent's own height it did, and agents held
  between a 15 m floor and the cross's 18 m bottom turned up and down at 19 m, stuck). And
  keyed to the agent, once the floor has stopped it: `up` marks the agents whose way down the
  limit cut (`floor_stopped`) since they last were out of avoidance; `agent.brain` keeps that
  mark, so the preference turns up once and stays up for the rest of the detour, no flicker.
- `fit_mission(scenario) -> MissionFit`: the formation and route every agent flies: route points
  moved inside the fence (floor, ceiling and keep-in, with the formation's reach), legs that
  enter a charted pocket led over or around it (`agent.plan.plan_mission`, under the ceiling),
  point and waypoint routes led around keep-out volumes (inflated by the reach), and a
  formation wider than the keep-in shrunk (its spacing, down to
  `algorithm.exclusion_radius_m`); `status` says which: `fits`, `shifted`, `reshaped` or
  `cannot_fit` (the mission is flown anyway, the agents' limits still hold). The same rule on
  every agent and in the run's report.
- `fit_change(scenario, centre_m, shape=, spacing_m=, destination_m=) -> MissionFit`: a mission
  changed in flight, fitted by the same rule from where the structure is now; the agent flies
  the fitted formation and route and logs the status (`agent.node`).

Numpy, the standard library, protocol and agent's pure geometry only; no I/O. A little over
400 lines: the command limits and the mission's fit share the fence's geometry.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from agent.formation import slot_offsets
from agent.plan import plan_mission
from protocol.geofence import Geofence, Prism, inside_polygon
from protocol.scenario import FormationConfig, RouteConfig, RouteKind, Scenario, Shape

__all__ = [
    "Fence",
    "FitStatus",
    "MissionFit",
    "fit_change",
    "fit_mission",
    "floor_stopped",
    "limit_command",
    "prefer_open",
]

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Fence:
    """The agent's fence: the geometry and what braking before it needs."""

    geo: Geofence
    margin_m: float
    return_speed_m_s: float
    brake_accel_m_s2: float
    lag_s: float
    ground_reading: int = -1  # the ground's index among the obstacle readings (-1: none)

    @classmethod
    def from_scenario(cls, s: Scenario) -> Fence:
        return cls(
            geo=Geofence.from_config(s.fence, s.ground),
            margin_m=float(s.fence.margin_m),
            return_speed_m_s=float(s.fence.return_speed_m_s),
            brake_accel_m_s2=0.5 * float(s.vehicle.max_accel_m_s2),
            lag_s=float(s.vehicle.response_time_s) + s.dt_s,
            ground_reading=s.sensed_parts - 1,
        )

    def stopping_distance_m(self, speed_m_s: npt.ArrayLike) -> Array:
        """How far an agent moving at `speed_m_s` towards a boundary goes before it stops."""
        u = np.maximum(np.asarray(speed_m_s, dtype=np.float64), 0.0)
        return u * self.lag_s + u * u / (2.0 * self.brake_accel_m_s2)

    def safe_speed_m_s(self, s_m: Array) -> Array:
        """The largest speed towards a boundary `s_m` away (the inverse of the stopping
        distance beyond the margin; negative within the margin)."""
        a, t = self.brake_accel_m_s2, self.lag_s
        room = s_m - self.margin_m
        with np.errstate(invalid="ignore"):
            ahead = a * (-t + np.sqrt(t * t + 2.0 * np.maximum(room, 0.0) / a))
        back = -self.return_speed_m_s * np.minimum(1.0, -room / max(self.margin_m, 1e-9))
        return np.where(room >= 0.0, ahead, back)


def limit_command(
    fence: Fence,
    pos_m: npt.ArrayLike,
    cmd_m_s: npt.ArrayLike,
    drift_m_s: npt.ArrayLike | None = None,
) -> tuple[Array, npt.NDArray[np.bool_]]:
    """(B, 3) commands each agent may fly and (B,) breached (module docstring).

    `drift_m_s` (B, 3), optional: how much faster than its last command each vehicle moves
    (wind, mostly: measured ground velocity minus the last command); its part towards a
    boundary is taken off that boundary's allowed speed, so a gust is met before it carries the
    vehicle out."""
    pos = np.asarray(pos_m, dtype=np.float64).reshape(-1, 3)
    cmd = np.asarray(cmd_m_s, dtype=np.float64).reshape(-1, 3)
    s, n = fence.geo.boundaries(pos)
    beyond = s < 0.0
    breached = np.asarray(beyond.any(axis=1), dtype=np.bool_)
    umax = fence.safe_speed_m_s(s)
    if drift_m_s is not None:
        drift = np.asarray(drift_m_s, dtype=np.float64).reshape(-1, 3)
        umax = umax - np.maximum(np.einsum("bi,bci->bc", drift, n), 0.0)
    out = cmd
    for _ in range(2):
        moved = False
        for c in range(s.shape[1]):
            u = np.einsum("bi,bi->b", out, n[:, c])
            excess = u - umax[:, c]
            over = excess > 0.0  # -inf far from a boundary
            if over.any():  # else the command stays as it is
                amount = np.where(over, excess, 0.0)
                out = np.where(over[:, None], out - amount[:, None] * n[:, c], out)
                moved = True
        if not moved:  # a second pass over an unchanged command changes nothing either
            break
    if not breached.any():
        return (out.copy() if out is cmd else out), breached
    inward = -np.einsum("bc,bci->bi", beyond.astype(np.float64), n)
    inward = inward / np.maximum(np.linalg.norm(inward, axis=1, keepdims=True), 1e-12)
    # Back in at least at return_speed_m_s; faster if the agent was already heading in faster.
    speed = np.maximum(fence.return_speed_m_s, np.einsum("bi,bi->b", cmd, inward))
    return np.where(breached[:, None], speed[:, None] * inward, out), breached


def prefer_open(
    fence: Fence,
    pos_m: npt.ArrayLike,
    preference: npt.ArrayLike,
    depth_m: float,
    up: npt.ArrayLike | None = None,
) -> Array:
    """(B, 3) detour preferences whose vertical part points away from a near floor or ceiling;
    `up` (B,), optional: rows whose downward preference turns up whatever the height (the
    agents the floor has stopped, `floor_stopped`)."""
    pos = np.asarray(pos_m, dtype=np.float64).reshape(-1, 3)
    pref = np.array(preference, dtype=np.float64).reshape(-1, 3)
    agl = fence.geo.height_above_ground_m(pos)
    near = depth_m + fence.margin_m
    low = agl - fence.geo.min_altitude_m < near
    if up is not None:
        low = low | np.asarray(up, dtype=np.bool_)
    low = low & (pref[:, 2] < 0.0)
    high = (fence.geo.max_altitude_m - agl < near) & (pref[:, 2] > 0.0)
    if not (low.any() or high.any()):
        return pref
    pref[:, 2] = np.where(low | high, -pref[:, 2], pref[:, 2])
    return pref


def floor_stopped(cmd_m_s: npt.ArrayLike, limited_m_s: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """(B,) rows whose downward command the limit cut (`limit_command`'s output `limited_m_s`
    climbs faster, or sinks slower, than the command `cmd_m_s` asked): the floor, or a
    boundary below, forbids the way down."""
    cmd = np.asarray(cmd_m_s, dtype=np.float64).reshape(-1, 3)
    out = np.asarray(limited_m_s, dtype=np.float64).reshape(-1, 3)
    return np.asarray((cmd[:, 2] < 0.0) & (out[:, 2] > cmd[:, 2] + 1e-9), dtype=np.bool_)


# --- a mission that fits ------------------------------------------------------------------------


class FitStatus(enum.StrEnum):
    """How the mission was made to fit the fence (`fit_mission`)."""

    FITS = "fits"
    SHIFTED = "shifted"
    RESHAPED = "reshaped"
    CANNOT_FIT = "cannot_fit"


@dataclass(frozen=True)
class MissionFit:
    formation: FormationConfig
    route: RouteConfig
    fence: Fence
    status: FitStatus
    reason: str = ""

    def apply(self, s: Scenario) -> Scenario:
        """`s` flying this fit's formation and route."""
        return replace(s, formation=self.formation, route=self.route)

    def summary(self) -> dict[str, object]:
        return {
            "status": self.status.value,
            "spacing_m": self.formation.spacing_m,
            "reason": self.reason,
        }


def _reach_m(formation: FormationConfig, count: int, spacing_m: float) -> tuple[float, float]:
    """(horizontal reach, vertical half-extent) of the formation's slots from its centre."""
    slots = np.arange(count)
    off = slot_offsets(
        formation.shape, slots, np.full(count, count), spacing_m, formation.line_axis
    )
    return float(np.hypot(off[:, 0], off[:, 1]).max(initial=0.0)), float(
        np.abs(off[:, 2]).max(initial=0.0)
    )


def _edge_distance(xy: Array, prism: Prism) -> tuple[Array, Array]:
    """Distance of each (P, 2) point to the polygon's boundary and the unit direction to it."""
    a, b = prism.edges()
    ab = b - a
    t = np.einsum("pvi,vi->pv", xy[:, None] - a[None], ab) / np.maximum(
        np.einsum("vi,vi->v", ab, ab), 1e-18
    )
    foot = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    d = np.linalg.norm(foot - xy[:, None], axis=-1)
    k = np.argmin(d, axis=1)
    rows = np.arange(xy.shape[0])
    return d[rows, k], (foot[rows, k] - xy) / np.maximum(d[rows, k], 1e-12)[:, None]


def _inradius_m(prism: Prism) -> tuple[float, Array]:
    """The radius and centre of (about) the largest circle inside the polygon (a grid search)."""
    lo, hi = prism.vertices_m.min(axis=0), prism.vertices_m.max(axis=0)
    grid = np.meshgrid(*(np.linspace(lo[i], hi[i], 61) for i in range(2)))
    pts = np.stack(grid, -1).reshape(-1, 2)
    d, _ = _edge_distance(pts, prism)
    d = np.where(inside_polygon(pts, prism), d, -1.0)
    best = int(np.argmax(d))
    return float(d[best]), pts[best]


def inflate(prism: Prism, by_m: float) -> Prism:
    """The prism grown by `by_m` on every side (vertices moved out along the edge bisectors)."""
    a, b = prism.edges()
    d = b - a
    n_next = np.stack([d[:, 1], -d[:, 0]], -1)
    n_next /= np.maximum(np.linalg.norm(n_next, axis=-1, keepdims=True), 1e-18)
    n_prev = np.roll(n_next, 1, axis=0)  # the edge ending at each vertex
    bis = n_prev + n_next
    bis /= np.maximum(np.linalg.norm(bis, axis=-1, keepdims=True), 1e-18)
    scale = by_m / np.maximum(np.einsum("vi,vi->v", bis, n_next), 0.2)
    return Prism(
        prism.vertices_m + bis * scale[:, None],
        prism.floor_m - by_m,
        prism.ceiling_m + by_m,
        prism.name,
    )


def _crossings(p: Array, q: Array, prism: Prism) -> list[tuple[float, int]]:
    """(t along p->q, edge) of each crossing of the segment's horizontal track with the edges."""
    a, b = prism.edges()
    out = []
    r = q[:2] - p[:2]
    for k in range(a.shape[0]):
        e = b[k] - a[k]
        den = r[0] * e[1] - r[1] * e[0]
        if abs(den) < 1e-12:
            continue
        w = a[k] - p[:2]
        t = (w[0] * e[1] - w[1] * e[0]) / den
        u = (w[0] * r[1] - w[1] * r[0]) / den
        if 0.0 < t < 1.0 and 0.0 <= u <= 1.0:
            out.append((float(t), k))
    return sorted(out)


def _detour(p: Array, q: Array, prism: Prism) -> list[Array]:
    """The corners by which the segment p -> q goes around the prism's shorter side ([] if the
    segment does not cross it, or passes above or below it)."""
    if min(p[2], q[2]) > prism.ceiling_m or max(p[2], q[2]) < prism.floor_m:
        return []
    hits = _crossings(p, q, prism)
    if len(hits) < 2:
        return []
    (t_in, e_in), (t_out, e_out) = hits[0], hits[-1]
    v = prism.vertices_m
    count = v.shape[0]
    ccw = [(e_in + 1 + i) % count for i in range((e_out - e_in) % count)]
    cw = [(e_in - i) % count for i in range((e_in - e_out) % count)]

    def length(idx: list[int]) -> float:
        pts = [
            p[:2] + t_in * (q[:2] - p[:2]),
            *(v[i] for i in idx),
            p[:2] + t_out * (q[:2] - p[:2]),
        ]
        return float(sum(np.linalg.norm(pts[i + 1] - pts[i]) for i in range(len(pts) - 1)))

    chosen = ccw if length(ccw) <= length(cw) else cw
    z = np.linspace(p[2] + t_in * (q[2] - p[2]), p[2] + t_out * (q[2] - p[2]), len(chosen) + 2)
    return [np.array([v[i][0], v[i][1], z[j + 1]]) for j, i in enumerate(chosen)]


def _shift_point(p: Array, fence: Fence, reach_m: float, inner: list[Prism]) -> Array:
    """A route point moved into the fence with room for the formation (`reach_m`)."""
    geo, keep = fence.geo, 2.0 * fence.margin_m
    p = p.copy()
    for _ in range(4):
        if geo.keep_in is not None:
            d, to_edge = _edge_distance(p[None, :2], geo.keep_in)
            inside = bool(inside_polygon(p[None, :2], geo.keep_in)[0])
            need = reach_m + keep
            radius, centre = _inradius_m(geo.keep_in)
            if need >= radius:
                p[:2] = centre
            elif not inside:
                p[:2] += to_edge[0] * (d[0] + need)
            elif d[0] < need:
                p[:2] -= to_edge[0] * (need - d[0])
        for prism in inner:
            if prism.floor_m <= p[2] <= prism.ceiling_m and inside_polygon(p[None, :2], prism)[0]:
                d, to_edge = _edge_distance(p[None, :2], prism)
                p[:2] += to_edge[0] * (d[0] + 0.5)
    ground = float(geo.ground.height_m(p))
    lo, hi = ground + geo.min_altitude_m + keep, ground + geo.max_altitude_m - keep
    p[2] = min(max(p[2], lo), max(hi, lo))
    return p


def fit_mission(s: Scenario) -> MissionFit:
    """The formation and route that fit the scenario's fence (module docstring)."""
    fence = Fence.from_scenario(s)
    geo, formation = fence.geo, s.formation
    status, reasons = FitStatus.FITS, []
    reach, _ = _reach_m(formation, s.agents.count, formation.spacing_m)
    if geo.keep_in is not None and reach > 0.0:
        radius, _ = _inradius_m(geo.keep_in)
        room = radius - 2.0 * fence.margin_m
        if reach > room:
            spacing = formation.spacing_m * max(room, 0.0) / reach
            floor = s.algorithm.exclusion_radius_m
            if spacing >= floor:
                status = FitStatus.RESHAPED
                reasons.append(f"spacing {formation.spacing_m:g} -> {spacing:.2f} m (keep-in)")
            else:
                status, spacing = FitStatus.CANNOT_FIT, floor
                least, _ = _reach_m(formation, s.agents.count, floor)
                reasons.append(
                    f"the formation needs a radius of {least + 2 * fence.margin_m:.1f} m, the "
                    f"keep-in has {radius:.1f} m, even at spacing {floor:g} m"
                )
            formation = replace(formation, spacing_m=spacing)
            reach, _ = _reach_m(formation, s.agents.count, spacing)
    if geo.min_altitude_m + 4.0 * fence.margin_m > geo.max_altitude_m:
        status = FitStatus.CANNOT_FIT
        reasons.append("no room between the floor and the ceiling")
    route, moved = _fit_route(s, fence, reach)
    if moved and status is FitStatus.FITS:
        status = FitStatus.SHIFTED
    if moved:
        reasons.append(moved)
    return MissionFit(formation, route, fence, status, "; ".join(reasons))


def fit_change(
    s: Scenario,
    centre_m: npt.ArrayLike,
    *,
    shape: Shape | None = None,
    spacing_m: float | None = None,
    destination_m: tuple[float, float, float] | None = None,
) -> MissionFit:
    """A mission changed in flight (an operator's new shape, spacing or destination), fitted to
    the fence like the start: the same rule as `fit_mission`, from where the structure is now
    (`centre_m`) to the new destination (or the route as it was). None keeps that part."""
    formation = s.formation
    if shape is not None:
        formation = replace(formation, shape=Shape(shape))
    if spacing_m is not None:
        formation = replace(formation, spacing_m=float(spacing_m))
    route = s.route
    if destination_m is not None:
        x, y, z = map(float, destination_m)
        route = RouteConfig(kind=RouteKind.POINT, destination_m=(x, y, z))
    c = np.asarray(centre_m, dtype=np.float64).reshape(3)
    agents = replace(s.agents, start_centre_m=(float(c[0]), float(c[1]), float(c[2])))
    return fit_mission(replace(s, formation=formation, route=route, agents=agents))


def _fit_route(s: Scenario, fence: Fence, reach_m: float) -> tuple[RouteConfig, str]:
    """The route with its points inside the fence and its legs around keep-out volumes."""
    r = s.route
    inflated = [inflate(p, reach_m + 2.0 * fence.margin_m) for p in fence.geo.keep_out]
    if r.kind is RouteKind.FIGURE_EIGHT:
        c = _shift_point(np.asarray(r.centre_m, dtype=np.float64), fence, reach_m, inflated)
        centre = (float(c[0]), float(c[1]), float(c[2]))
        return replace(r, centre_m=centre), "" if centre == r.centre_m else "route centre moved"
    given = [r.destination_m] if r.kind is RouteKind.POINT else list(r.waypoints_m)
    pts = [_shift_point(np.asarray(p, dtype=np.float64), fence, reach_m, inflated) for p in given]
    path = [np.asarray(s.agents.start_centre_m, dtype=np.float64), *pts]
    geo = fence.geo
    planned = plan_mission(
        s,
        path,
        reach_m=reach_m,
        vreach_m=_reach_m(s.formation, s.agents.count, s.formation.spacing_m)[1],
        ceiling_m=min(float(geo.ground.height_m(p)) for p in path)
        + geo.max_altitude_m
        - 2.0 * fence.margin_m,
        margin_m=2.0 * fence.margin_m,
    )
    path, kept_out = planned.path, False
    for _ in range(3):
        out = [path[0]]
        for q in path[1:]:
            for prism in inflated:
                out.extend(_detour(out[-1], q, prism))
            out.append(q)
        if len(out) == len(path):
            break
        path, kept_out = out, True
    points = tuple((float(p[0]), float(p[1]), float(p[2])) for p in path[1:])
    if points == tuple(tuple(map(float, p)) for p in given):
        return r, ""
    if len(points) == len(given):
        if r.kind is RouteKind.POINT:
            return replace(r, destination_m=points[0]), "route moved inside the fence"
        return replace(r, waypoints_m=points), "route moved inside the fence"
    reasons = [planned.reason] if planned.reason else []
    reasons += ["route led around keep-out volumes"] if kept_out else []
    why = "; ".join(reasons) or "route moved inside the fence"
    return replace(r, kind=RouteKind.WAYPOINTS, waypoints_m=points), why
