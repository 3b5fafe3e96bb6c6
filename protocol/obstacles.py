"""Obstacle geometry: primitives, unions, and a field of obstacles, queried in batches, and the
one sensing rule every obstacle reading is computed with.

This module owns the shapes obstacles have and their distance queries: closest surface point,
signed distance (negative inside, 0 on the surface, positive outside) and axis-aligned bounds,
each vectorised over M query points (M, 3), and `sense`, the range-limited reading of a field
(a whole convex part is one reading: its closest point, docs/algorithm.md, notes). It lives in
`protocol` because both sides read obstacles with it: the world's simulated sensor
(`world.sensor`, `world.obstacles` re-exports the shapes) and each agent's obstacle map
(`agent.chart`), so that an agent's reading of a charted obstacle is the sensor's, bit for bit.
A pure kernel: numpy and the standard library only, no I/O, no clocks, no logging; it reads only
`protocol`.

World frame ENU (x east, y north, z up), metres. Primitives:

- `Box(centre_m, size_m, yaw_deg)`: full extents `size_m`, turned by `yaw_deg` about the vertical
  axis through its centre (ENU yaw: counter-clockwise from +x seen from above).
- `Sphere(centre_m, radius_m)`.
- `Cylinder(centre_m, radius_m, height_m)`: vertical axis, `centre_m` is the centre of the base.
- `Union(parts)`: one obstacle made of several primitives. Signed distance is the minimum over the
  parts: exact outside the union; inside it is the usual approximation (its magnitude, the depth in
  the deepest part, is a lower bound of the true depth). The closest point is that of the part with
  the minimum signed distance: exact outside; inside, it is the closest surface point of the part
  that contains the point most deeply, which may lie inside another part.

Degenerate queries (a point at a sphere's centre, on a cylinder's axis, at a box's centre) give a
finite surface point, never NaN: ties are broken toward +z (sphere), +x (cylinder side), and the
thinnest box axis, positive side.

Over 400 lines: the batched forms of the box and cylinder queries (`_AlignedBoxes`, `_Cylinders`,
one array operation for every obstacle of a kind, the sensor's per-frame cost) sit beside the
shapes whose floats they must reproduce, so that the two are read and changed together.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Protocol, cast, runtime_checkable

import numpy as np
import numpy.typing as npt

from protocol.scenario import ObstacleConfig, ObstacleKind
from protocol.scenario_check import check_section

__all__ = [
    "Box",
    "Cylinder",
    "Obstacle",
    "ObstacleField",
    "Sphere",
    "Union",
    "as_points",
    "obstacle_from_config",
    "paper_cross",
    "sense",
]

FloatArray = npt.NDArray[np.float64]
Vec3 = tuple[float, float, float]


@runtime_checkable
class Obstacle(Protocol):
    """What every obstacle answers, for M query points (M, 3) in metres ENU."""

    def closest_point(self, points_m: npt.ArrayLike) -> FloatArray:
        """The closest point on the surface (M, 3), also for points inside."""
        ...

    def signed_distance(self, points_m: npt.ArrayLike) -> FloatArray:
        """Signed distance (M,) in metres: negative inside, 0 on the surface."""
        ...

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounding box `(lo (3,), hi (3,))` in metres."""
        ...


def as_points(points_m: npt.ArrayLike) -> FloatArray:
    """Query points as a float64 (M, 3) array; a single (3,) point becomes (1, 3)."""
    p = np.asarray(points_m, dtype=np.float64)
    if p.ndim == 1:
        p = p.reshape(1, -1)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {np.shape(points_m)}")
    return p


def _vec3(values: Sequence[float]) -> Vec3:
    x, y, z = (float(v) for v in values)
    return (x, y, z)


@dataclass(frozen=True)
class Sphere:
    """A ball of `radius_m` around `centre_m`."""

    centre_m: Vec3
    radius_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre_m", _vec3(self.centre_m))
        object.__setattr__(self, "radius_m", float(self.radius_m))

    def closest_point(self, points_m: npt.ArrayLike) -> FloatArray:
        d = as_points(points_m) - np.asarray(self.centre_m)
        return np.asarray(self.centre_m) + _unit_rows(d, fallback=(0.0, 0.0, 1.0)) * self.radius_m

    def signed_distance(self, points_m: npt.ArrayLike) -> FloatArray:
        d = as_points(points_m) - np.asarray(self.centre_m)
        return np.linalg.norm(d, axis=1) - self.radius_m

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        c = np.asarray(self.centre_m)
        return c - self.radius_m, c + self.radius_m


def _unit_rows(v: FloatArray, fallback: Sequence[float]) -> FloatArray:
    """Each row of `v` (M, k) divided by its norm; zero rows become `fallback` (a unit vector).

    Rows are first scaled by their largest component so that tiny (subnormal) rows still give an
    accurate unit vector instead of one whose squared norm underflowed.
    """
    scale = np.max(np.abs(v), axis=1, keepdims=True)
    safe = scale > 0.0
    w = np.divide(v, scale, out=np.zeros_like(v), where=safe)
    norm = np.linalg.norm(w, axis=1, keepdims=True)
    unit = np.divide(w, norm, out=np.zeros_like(w), where=safe)
    return np.where(safe, unit, np.asarray(fallback, dtype=np.float64))


@dataclass(frozen=True)
class Box:
    """A box of full extents `size_m` centred at `centre_m`, turned `yaw_deg` about +z."""

    centre_m: Vec3
    size_m: Vec3
    yaw_deg: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre_m", _vec3(self.centre_m))
        object.__setattr__(self, "size_m", _vec3(self.size_m))
        object.__setattr__(self, "yaw_deg", float(self.yaw_deg))

    def _rotation(self) -> FloatArray:
        """Local-to-world rotation matrix (3, 3)."""
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def _half_m(self) -> FloatArray:
        return np.asarray(self.size_m, dtype=np.float64) / 2.0

    def _to_local(self, points_m: npt.ArrayLike) -> FloatArray:
        # Row vectors: local = R^T d  <=>  d @ R.
        return (as_points(points_m) - np.asarray(self.centre_m)) @ self._rotation()

    def _to_world(self, local_m: FloatArray) -> FloatArray:
        return local_m @ self._rotation().T + np.asarray(self.centre_m)

    def closest_point(self, points_m: npt.ArrayLike) -> FloatArray:
        q = self._to_local(points_m)
        half = self._half_m()
        inside = np.all(np.abs(q) <= half, axis=1, keepdims=True)
        local = np.where(inside, _push_to_nearest_face(q, half), np.clip(q, -half, half))
        return self._to_world(local)

    def signed_distance(self, points_m: npt.ArrayLike) -> FloatArray:
        excess = np.abs(self._to_local(points_m)) - self._half_m()
        outside = np.linalg.norm(np.maximum(excess, 0.0), axis=1)
        inside = np.minimum(np.max(excess, axis=1), 0.0)
        return outside + inside

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        reach = np.abs(self._rotation()) @ self._half_m()
        c = np.asarray(self.centre_m)
        return c - reach, c + reach


def _push_to_nearest_face(q: FloatArray, half: FloatArray) -> FloatArray:
    """For local points inside a box (M, 3): move each onto the face it is nearest to.

    Ties go to the lowest axis index; a point on a mid-plane goes to the positive face.
    """
    axis = np.argmax(np.abs(q) - half, axis=1)
    rows = np.arange(q.shape[0])
    side = np.where(q[rows, axis] < 0.0, -1.0, 1.0)
    out = q.copy()
    out[rows, axis] = side * half[axis]
    return out


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder: base centre `centre_m`, `radius_m`, `height_m` (base to top)."""

    centre_m: Vec3
    radius_m: float
    height_m: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre_m", _vec3(self.centre_m))
        object.__setattr__(self, "radius_m", float(self.radius_m))
        object.__setattr__(self, "height_m", float(self.height_m))

    def _radial_axial(self, points_m: npt.ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Unit radial direction (M, 2), radial distance (M,), height above the base (M,)."""
        d = as_points(points_m) - np.asarray(self.centre_m)
        return _unit_rows(d[:, :2], fallback=(1.0, 0.0)), np.hypot(d[:, 0], d[:, 1]), d[:, 2]

    def _excess(self, r_m: FloatArray, z_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        """How far outside the side (r) and the caps (z) a point is; negative inside."""
        half_h = self.height_m / 2.0
        return r_m - self.radius_m, np.abs(z_m - half_h) - half_h

    def closest_point(self, points_m: npt.ArrayLike) -> FloatArray:
        u, r, z = self._radial_axial(points_m)
        ex_r, ex_z = self._excess(r, z)
        inside = (ex_r <= 0.0) & (ex_z <= 0.0)
        to_side = inside & (ex_r >= ex_z)
        to_cap = inside & ~to_side
        cap_z = np.where(z >= self.height_m / 2.0, self.height_m, 0.0)
        r_out = np.where(to_side, self.radius_m, np.minimum(r, self.radius_m))
        z_out = np.where(to_cap, cap_z, np.clip(z, 0.0, self.height_m))
        local = np.column_stack([u * r_out[:, None], z_out])
        return local + np.asarray(self.centre_m)

    def signed_distance(self, points_m: npt.ArrayLike) -> FloatArray:
        _, r, z = self._radial_axial(points_m)
        ex_r, ex_z = self._excess(r, z)
        outside = np.hypot(np.maximum(ex_r, 0.0), np.maximum(ex_z, 0.0))
        return outside + np.minimum(np.maximum(ex_r, ex_z), 0.0)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        c = np.asarray(self.centre_m)
        lo = c - np.array([self.radius_m, self.radius_m, 0.0])
        hi = c + np.array([self.radius_m, self.radius_m, self.height_m])
        return lo, hi


@dataclass(frozen=True)
class Union:
    """Several obstacles treated as one (see the module docstring for the inside approximation)."""

    parts: tuple[Obstacle, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "parts", tuple(self.parts))
        if not self.parts:
            raise ValueError("a Union needs at least one part")

    def _distances(self, points_m: FloatArray) -> FloatArray:
        return np.stack([part.signed_distance(points_m) for part in self.parts], axis=1)

    def closest_point(self, points_m: npt.ArrayLike) -> FloatArray:
        p = as_points(points_m)
        best = np.argmin(self._distances(p), axis=1)
        candidates = np.stack([part.closest_point(p) for part in self.parts], axis=1)
        return candidates[np.arange(p.shape[0]), best]

    def signed_distance(self, points_m: npt.ArrayLike) -> FloatArray:
        return np.min(self._distances(as_points(points_m)), axis=1)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        los, his = zip(*(part.bounds() for part in self.parts), strict=True)
        return np.min(np.stack(los), axis=0), np.max(np.stack(his), axis=0)


def paper_cross(
    centre_m: Sequence[float], bar_width_m: float = 10.0, thickness_m: float = 4.0
) -> Union:
    """The paper's cross obstacle (extent 34 x 50 x 4 m): two perpendicular bars centred together.

    One bar is 34 m along x by `bar_width_m` along y, the other `bar_width_m` along x by 50 m along
    y; both are `thickness_m` along z and centred at `centre_m`.
    """
    c = _vec3(centre_m)
    return Union(
        (
            Box(c, (34.0, bar_width_m, thickness_m)),
            Box(c, (bar_width_m, 50.0, thickness_m)),
        )
    )


def obstacle_from_config(cfg: ObstacleConfig, path: str = "obstacle") -> Obstacle:
    """Build the primitive (or union) a scenario's `ObstacleConfig` describes.

    `path` names the config in errors, e.g. `scenario.obstacles[2]`. Raises `ConfigError` for a
    config that breaks the scenario schema's rules (non-positive sizes, non-finite numbers, an
    empty union, ...), which `check_section` applies.
    """
    return _build(check_section(cfg, path))


def _build(cfg: ObstacleConfig) -> Obstacle:
    if cfg.kind == ObstacleKind.BOX:
        return Box(cfg.centre_m, cfg.size_m, cfg.yaw_deg)
    if cfg.kind == ObstacleKind.SPHERE:
        return Sphere(cfg.centre_m, cfg.radius_m)
    if cfg.kind == ObstacleKind.CYLINDER:
        return Cylinder(cfg.centre_m, cfg.radius_m, cfg.height_m)
    return Union(tuple(_build(part) for part in cfg.parts))


# The last `ObstacleField.closest_and_distance` query: (obstacles, points' bytes, answers).
_LAST: list[tuple[tuple[Obstacle, ...], bytes, FloatArray, FloatArray]] = []


@dataclass(frozen=True)
class ObstacleField:
    """All obstacles of a world; an obstacle's id is its index in `obstacles`.

    Queries return one column per obstacle; an empty field gives (M, 0) and (M, 0, 3) arrays.
    Axis-aligned boxes and cylinders are each queried together, one array operation for all of
    a kind (`_AlignedBoxes`, `_Cylinders`: the floats of each shape's own query); the rest
    (unions, spheres, turned boxes) one by one.
    """

    obstacles: tuple[Obstacle, ...] = ()
    _groups: tuple[tuple[npt.NDArray[np.int64], _Batch], ...] = field(
        init=False, repr=False, compare=False
    )
    _rest: list[int] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        obs = self.obstacles
        boxes = [i for i, ob in enumerate(obs) if isinstance(ob, Box) and ob.yaw_deg == 0]
        cylinders = [i for i, ob in enumerate(obs) if isinstance(ob, Cylinder)]
        groups: list[tuple[npt.NDArray[np.int64], _Batch]] = []
        if len(boxes) > 1:
            groups.append((np.array(boxes), _AlignedBoxes([cast(Box, obs[i]) for i in boxes])))
        if len(cylinders) > 1:
            batch = _Cylinders([cast(Cylinder, obs[i]) for i in cylinders])
            groups.append((np.array(cylinders), batch))
        together = {int(i) for idx, _ in groups for i in idx}
        object.__setattr__(self, "_groups", tuple(groups))
        object.__setattr__(self, "_rest", [i for i in range(len(self)) if i not in together])

    @classmethod
    def from_configs(
        cls, configs: Iterable[ObstacleConfig], path: str = "scenario.obstacles"
    ) -> ObstacleField:
        return cls(
            tuple(obstacle_from_config(cfg, f"{path}[{i}]") for i, cfg in enumerate(configs))
        )

    def convex_parts(self) -> ObstacleField:
        """The same obstacles with every union split into its convex parts.

        The sensor reads this field: a union's single closest point hides its other faces (in
        the cross's concave corners an agent sliding along one bar cannot see the other).
        """
        flat: list[Obstacle] = []
        for ob in self.obstacles:
            flat.extend(ob.parts if isinstance(ob, Union) else (ob,))
        return ObstacleField(tuple(flat))

    def __len__(self) -> int:
        return len(self.obstacles)

    def signed_distance(self, points_m: npt.ArrayLike) -> FloatArray:
        """Signed distance (M, n_obs) in metres from each point to each obstacle."""
        p = as_points(points_m)
        out = np.empty((p.shape[0], len(self.obstacles)))
        for idx, batch in self._groups:
            out[:, idx] = batch.signed_distance(p)
        for i in self._rest:
            out[:, i] = self.obstacles[i].signed_distance(p)
        return out

    def closest_points(self, points_m: npt.ArrayLike) -> FloatArray:
        """Closest surface point (M, n_obs, 3) of each obstacle to each point, metres ENU."""
        return self.closest_and_distance(points_m)[0]

    def closest_and_distance(self, points_m: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """`closest_points` and `signed_distance` together, sharing their work (read-only
        arrays). The last answer is kept for the next query of equal obstacles from the same
        points: in one in-process frame the world's sensor and the agents' obstacle map read
        the same parts from the same positions."""
        p = as_points(points_m)
        key = p.tobytes()
        if _LAST and _LAST[0][1] == key:
            obstacles, _, closest, distance = _LAST[0]
            if obstacles is self.obstacles or obstacles == self.obstacles:
                return closest, distance
        closest = np.empty((p.shape[0], len(self.obstacles), 3))
        distance = np.empty((p.shape[0], len(self.obstacles)))
        for idx, batch in self._groups:
            closest[:, idx], distance[:, idx] = batch.closest_and_distance(p)
        for i in self._rest:
            closest[:, i] = self.obstacles[i].closest_point(p)
            distance[:, i] = self.obstacles[i].signed_distance(p)
        closest.flags.writeable = distance.flags.writeable = False
        _LAST[:] = [(self.obstacles, key, closest, distance)]
        return closest, distance

    def min_clearance(self, points_m: npt.ArrayLike) -> FloatArray:
        """Smallest signed distance (M,) to any obstacle; +inf where there are none."""
        d = self.signed_distance(points_m)
        return np.min(d, axis=1, initial=np.inf)

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Bounding box of every obstacle; an empty field gives `(+inf (3,), -inf (3,))`."""
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for obs in self.obstacles:
            o_lo, o_hi = obs.bounds()
            lo, hi = np.minimum(lo, o_lo), np.maximum(hi, o_hi)
        return lo, hi


class _Batch(Protocol):
    """Obstacles of one kind queried together: (M, n) and (M, n, 3) answers."""

    def signed_distance(self, p: FloatArray) -> FloatArray: ...

    def closest_and_distance(self, p: FloatArray) -> tuple[FloatArray, FloatArray]: ...


class _AlignedBoxes:
    """Several boxes with yaw 0 queried at once: (M, n) and (M, n, 3) answers, the floats of
    each `Box`'s own query (its rotation is then the identity, and a product with it is exact)."""

    def __init__(self, boxes: Sequence[Box]) -> None:
        self.centre_m = np.array([b.centre_m for b in boxes], dtype=np.float64)  # (n, 3)
        self.half_m = np.array([b._half_m() for b in boxes])  # (n, 3)

    def _local(self, p: FloatArray) -> FloatArray:
        return p[:, None, :] - self.centre_m  # (M, n, 3)

    def closest_point(self, p: FloatArray) -> FloatArray:
        q = self._local(p)
        half = self.half_m
        inside = np.all(np.abs(q) <= half, axis=2, keepdims=True)
        local = np.minimum(np.maximum(q, -half), half)
        if inside.any():
            # Box._push_to_nearest_face: onto the nearest face, ties to the lowest axis.
            axis = np.argmax(np.abs(q) - half, axis=2)[..., None]
            side = np.where(np.take_along_axis(q, axis, 2) < 0.0, -1.0, 1.0)
            pushed = q.copy()
            face = side * np.take_along_axis(np.broadcast_to(half, q.shape), axis, 2)
            np.put_along_axis(pushed, axis, face, 2)
            local = np.where(inside, pushed, local)
        return local + self.centre_m

    def closest_and_distance(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        return self.closest_point(p), self.signed_distance(p)

    def signed_distance(self, p: FloatArray) -> FloatArray:
        excess = np.abs(self._local(p)) - self.half_m
        outside = np.sqrt(np.add.reduce(np.square(np.maximum(excess, 0.0)), axis=2))
        inside = np.minimum(np.max(excess, axis=2), 0.0)
        return outside + inside


class _Cylinders:
    """Several cylinders queried at once: the floats of each `Cylinder`'s own query, each
    operation elementwise over (M, n) (its `_unit_rows` on two components, its `_excess`)."""

    def __init__(self, cylinders: Sequence[Cylinder]) -> None:
        self.centre_m = np.array([c.centre_m for c in cylinders], dtype=np.float64)  # (n, 3)
        self.radius_m = np.array([c.radius_m for c in cylinders], dtype=np.float64)  # (n,)
        self.height_m = np.array([c.height_m for c in cylinders], dtype=np.float64)  # (n,)
        self.half_h_m = self.height_m / 2.0

    def _radial_axial(
        self, p: FloatArray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """Unit radial direction (x, y), radial distance, height above the base, (M, n) each,
        and the offset from the centres (M, n, 3)."""
        d = p[:, None, :] - self.centre_m
        dx, dy = d[..., 0], d[..., 1]
        # Cylinder._radial_axial's `_unit_rows` of (dx, dy), fallback (1, 0).
        scale = np.maximum(np.abs(dx), np.abs(dy))
        safe = scale > 0.0
        wx = np.divide(dx, scale, out=np.zeros_like(dx), where=safe)
        wy = np.divide(dy, scale, out=np.zeros_like(dy), where=safe)
        n = np.sqrt(wx * wx + wy * wy)
        ux = np.where(safe, np.divide(wx, n, out=np.zeros_like(wx), where=safe), 1.0)
        uy = np.where(safe, np.divide(wy, n, out=np.zeros_like(wy), where=safe), 0.0)
        return ux, uy, np.hypot(dx, dy), d[..., 2], d

    def _signed(self, ex_r: FloatArray, ex_z: FloatArray) -> FloatArray:
        outside = np.hypot(np.maximum(ex_r, 0.0), np.maximum(ex_z, 0.0))
        return outside + np.minimum(np.maximum(ex_r, ex_z), 0.0)

    def signed_distance(self, p: FloatArray) -> FloatArray:
        d = p[:, None, :] - self.centre_m
        r = np.hypot(d[..., 0], d[..., 1])
        ex_r, ex_z = r - self.radius_m, np.abs(d[..., 2] - self.half_h_m) - self.half_h_m
        return self._signed(ex_r, ex_z)

    def closest_and_distance(self, p: FloatArray) -> tuple[FloatArray, FloatArray]:
        ux, uy, r, z, d = self._radial_axial(p)
        ex_r, ex_z = r - self.radius_m, np.abs(z - self.half_h_m) - self.half_h_m
        inside = (ex_r <= 0.0) & (ex_z <= 0.0)
        to_side = inside & (ex_r >= ex_z)
        to_cap = inside & ~to_side
        cap_z = np.where(z >= self.half_h_m, self.height_m, 0.0)
        r_out = np.where(to_side, self.radius_m, np.minimum(r, self.radius_m))
        z_out = np.where(to_cap, cap_z, np.clip(z, 0.0, self.height_m))
        closest = np.empty_like(d)
        closest[..., 0] = ux * r_out + self.centre_m[:, 0]
        closest[..., 1] = uy * r_out + self.centre_m[:, 1]
        closest[..., 2] = z_out + self.centre_m[:, 2]
        return closest, self._signed(ex_r, ex_z)


def sense(
    field: ObstacleField, pos_m: npt.ArrayLike, range_m: float
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]:
    """Read the obstacles of `field` from N points at once, as a range-limited sensor would.

    pos_m (N, 3) metres ENU; `range_m` >= 0 (may be +inf). Returns `(points_m, mask)`:
    points_m (N, n_obs, 3), the closest surface point of obstacle j seen from point i, and
    mask (N, n_obs) bool, True where that point's signed distance is <= `range_m` (a point inside
    an obstacle always sees it). Masked-out points are 0.0.
    """
    if math.isnan(range_m) or range_m < 0.0:
        raise ValueError(f"range_m must be >= 0, got {range_m!r}")
    points_m, distance_m = field.closest_and_distance(pos_m)
    mask = distance_m <= range_m
    return np.where(mask[..., None], points_m, 0.0), mask
