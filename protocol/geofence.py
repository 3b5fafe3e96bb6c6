"""The fence's geometry, one rule for the world and the agents: where each boundary is.

`Geofence.from_config(fence, ground)` turns `[fence]` and `[ground]` into vertical prisms and
altitude limits; `boundaries(pos)` gives, for B positions and every boundary c, the signed
distance `s[b, c]` (metres, > 0 inside the fence) and the unit normal `n[b, c]` pointing out of
the fence (the direction in which s falls fastest). A position is outside the fence
(`outside(pos)`, a breach) exactly when some s < 0. The ground is always a boundary.

The boundaries, in order (C of them, fixed for one fence):
- the floor: height above ground >= `min_altitude_m` (0, the ground itself, when the fence is off);
  its normal follows the ground's slope; s is the distance to the ground's tangent plane lifted
  by the floor;
- the ceiling (fence on): height above ground <= `max_altitude_m`;
- the keep-in prism (if any): its floor, its ceiling, and one boundary per polygon edge: inside
  the polygon, s is the distance to that edge and n points to its closest point; outside, only
  the nearest edge counts (s = minus the distance to it), the others are +inf;
- each keep-out prism: s is the distance to it (negative inside: minus the distance to its
  nearest face), n points towards it (inside: away from the nearest face).
A box is the polygon of its four corners (turned by `yaw_deg`) between its bottom and top.

Pure: numpy and protocol's types only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from protocol.ground import Ground
from protocol.scenario import FenceConfig, FenceVolume, FenceVolumeKind, GroundConfig

__all__ = ["Geofence", "Prism", "inside_polygon", "prism_of"]

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Prism:
    """A vertical prism: `vertices_m` (V, 2) counter-clockwise, from `floor_m` to `ceiling_m`."""

    vertices_m: Array
    floor_m: float
    ceiling_m: float
    name: str = ""

    def edges(self) -> tuple[Array, Array]:
        """(V, 2) start and (V, 2) end of each edge."""
        a = self.vertices_m
        return a, np.roll(a, -1, axis=0)


def prism_of(v: FenceVolume) -> Prism:
    """A fence volume as a counter-clockwise prism."""
    if v.kind is FenceVolumeKind.BOX:
        cx, cy, cz = v.centre_m
        sx, sy, sz = v.size_m
        yaw = np.deg2rad(v.yaw_deg)
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.array([[-sx, -sy], [sx, -sy], [sx, sy], [-sx, sy]]) / 2.0
        pts = local @ np.array([[c, s], [-s, c]]) + np.array([cx, cy])
        return Prism(pts, cz - sz / 2.0, cz + sz / 2.0, v.name)
    pts = np.asarray(v.vertices_m, dtype=np.float64)
    x, y = pts[:, 0], pts[:, 1]
    area2 = float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    if area2 < 0:
        pts = pts[::-1].copy()
    return Prism(pts, float(v.floor_m), float(v.ceiling_m), v.name)


def inside_polygon(xy: Array, prism: Prism) -> npt.NDArray[np.bool_]:
    """(B,) whether each (B, 2) point is inside the polygon (even-odd rule)."""
    a, b = prism.edges()
    px, py = xy[:, None, 0], xy[:, None, 1]
    straddle = (a[None, :, 1] > py) != (b[None, :, 1] > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = a[None, :, 0] + (py - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
            b[None, :, 1] - a[None, :, 1]
        )
    hits = straddle & (px < x_cross)
    return np.asarray(hits.sum(axis=1) % 2 == 1)


def _edge_feet(xy: Array, prism: Prism) -> tuple[Array, Array]:
    """The closest point of each edge to each point, (B, V, 2), and its distance (B, V)."""
    a, b = prism.edges()
    ab = b - a
    t = np.einsum("bvi,vi->bv", xy[:, None, :] - a[None], ab) / np.maximum(
        np.einsum("vi,vi->v", ab, ab), 1e-18
    )
    foot = a[None] + np.clip(t, 0.0, 1.0)[..., None] * ab[None]
    return foot, np.linalg.norm(foot - xy[:, None, :], axis=-1)


def _edge_normals(prism: Prism) -> Array:
    """(V, 2) outward unit normal of each edge of a counter-clockwise polygon."""
    a, b = prism.edges()
    d = b - a
    n = np.stack([d[:, 1], -d[:, 0]], -1)
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-18)


def _unit(v: Array, fallback: Array) -> Array:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 1e-9, v / np.maximum(n, 1e-18), fallback)


def _flat3(xy: Array) -> Array:
    return np.concatenate([xy, np.zeros(xy.shape[:-1] + (1,))], axis=-1)


def keep_in_boundaries(pos: Array, prism: Prism) -> tuple[Array, Array]:
    """The keep-in prism's boundaries: (B, 2 + V) distances and (B, 2 + V, 3) normals."""
    xy = pos[:, :2]
    foot, dist = _edge_feet(xy, prism)
    inside = inside_polygon(xy, prism)
    toward = _unit(foot - xy[:, None, :], _edge_normals(prism)[None])  # towards each edge
    nearest = np.argmin(dist, axis=1)
    is_nearest = np.arange(dist.shape[1])[None, :] == nearest[:, None]
    s_edge = np.where(inside[:, None], dist, np.where(is_nearest, -dist, np.inf))
    n_edge = np.where(inside[:, None, None], toward, -toward)
    b = pos.shape[0]
    s = np.concatenate(
        [(pos[:, 2] - prism.floor_m)[:, None], (prism.ceiling_m - pos[:, 2])[:, None], s_edge], 1
    )
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), (b, 1, 3))
    n = np.concatenate([down, -down, _flat3(n_edge)], axis=1)
    return s, n


def keep_out_boundary(pos: Array, prism: Prism) -> tuple[Array, Array]:
    """A keep-out prism's boundary: (B,) distances (negative inside) and (B, 3) normals."""
    xy, z = pos[:, :2], pos[:, 2]
    foot, dist = _edge_feet(xy, prism)
    nearest = np.argmin(dist, axis=1)
    rows = np.arange(pos.shape[0])
    q, dq = foot[rows, nearest], dist[rows, nearest]
    inside_xy = inside_polygon(xy, prism)
    dh = np.where(inside_xy, -dq, dq)  # signed horizontal distance, > 0 outside
    dz = np.maximum(prism.floor_m - z, z - prism.ceiling_m)  # > 0 above or below
    outside = (dh > 0) | (dz > 0)
    closest = np.concatenate(
        [np.where((dh > 0)[:, None], q, xy), np.clip(z, prism.floor_m, prism.ceiling_m)[:, None]],
        axis=1,
    )
    out_s = np.hypot(np.maximum(dh, 0.0), np.maximum(dz, 0.0))
    edge_n = _flat3(_edge_normals(prism)[nearest])
    out_n = _unit(closest - pos, -edge_n)
    # Inside: leave by the nearest face; n points away from it.
    to_floor, to_ceiling = z - prism.floor_m, prism.ceiling_m - z
    vertical = np.where(to_floor < to_ceiling, 1.0, -1.0)
    up_down = np.stack([np.zeros_like(z), np.zeros_like(z), vertical], -1)
    side = -_unit(_flat3(q - xy), edge_n)
    side_first = -dq > np.maximum(-to_floor, -to_ceiling)  # nearer a side wall than top/bottom
    in_n = np.where(side_first[:, None], side, up_down)
    in_s = np.maximum(-dq, np.maximum(-to_floor, -to_ceiling))
    s = np.where(outside, out_s, in_s)
    n = np.where(outside[:, None], out_n, in_n)
    return s, n


@dataclass(frozen=True)
class Geofence:
    """The fence as the world and the agents evaluate it (module docstring)."""

    ground: Ground
    enabled: bool
    min_altitude_m: float
    max_altitude_m: float
    keep_in: Prism | None
    keep_out: tuple[Prism, ...]

    @classmethod
    def from_config(
        cls, fence: FenceConfig, ground: GroundConfig | Ground | None = None
    ) -> Geofence:
        g = ground if isinstance(ground, Ground) else Ground.from_config(ground or GroundConfig())
        on = fence.enabled
        return cls(
            ground=g,
            enabled=on,
            min_altitude_m=float(fence.min_altitude_m) if on else 0.0,
            max_altitude_m=float(fence.max_altitude_m) if on else np.inf,
            keep_in=prism_of(fence.keep_in[0]) if on and fence.keep_in else None,
            keep_out=tuple(prism_of(v) for v in fence.keep_out) if on else (),
        )

    @property
    def count(self) -> int:
        """C, the number of boundaries."""
        keep_in = 0 if self.keep_in is None else 2 + self.keep_in.vertices_m.shape[0]
        return 1 + int(self.enabled) + keep_in + len(self.keep_out)

    def height_above_ground_m(self, pos: npt.ArrayLike) -> Array:
        p = np.asarray(pos, dtype=np.float64)
        return p[..., 2] - self.ground.height_m(p)

    def boundaries(self, pos: npt.ArrayLike) -> tuple[Array, Array]:
        """(B, C) signed distances (> 0 inside) and (B, C, 3) outward unit normals."""
        p = np.asarray(pos, dtype=np.float64).reshape(-1, 3)
        grad = self.ground.gradient(p)
        tilt = np.concatenate([grad, -np.ones((p.shape[0], 1))], axis=1)  # (dh/dx, dh/dy, -1)
        norm = np.linalg.norm(tilt, axis=1)
        agl = self.height_above_ground_m(p)
        s = [((agl - self.min_altitude_m) / norm)[:, None]]
        n = [(tilt / norm[:, None])[:, None, :]]
        if self.enabled:
            s.append(((self.max_altitude_m - agl) / norm)[:, None])
            n.append((-tilt / norm[:, None])[:, None, :])
        if self.keep_in is not None:
            s_in, n_in = keep_in_boundaries(p, self.keep_in)
            s.append(s_in)
            n.append(n_in)
        for prism in self.keep_out:
            s_out, n_out = keep_out_boundary(p, prism)
            s.append(s_out[:, None])
            n.append(n_out[:, None, :])
        return np.concatenate(s, axis=1), np.concatenate(n, axis=1)

    def outside(self, pos: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """(B,) whether each position is outside the fence (a breach)."""
        s, _ = self.boundaries(pos)
        return np.asarray((s < 0).any(axis=1))
