"""The 3-D scene of a swarm in Foxglove's well-known schemas, for files and the live view alike.

One module builds every scene message skyflock shows: `deploy.record_mcap` writes them into a
run's `flight.mcap`, `deploy.foxglove_live` streams them over the Foxglove WebSocket protocol, and
`deploy.replay` reads them back under the same topic names. Everything is in one ENU frame,
`FRAME_ID` ("world", metres), so Foxglove's or Lichtblick's 3D panel shows it with no set-up.

Topics (`TOPICS`), all `foxglove.SceneUpdate` unless stated:
- `/scene/agents`: one entity `agent/{i}` per agent, a sphere coloured by mode (`MODE_COLOURS`:
  formation blue, avoidance orange, not flying grey) and an arrow along its velocity;
- `/scene/slots`: entity `slot/{i}`, a translucent cube where agent i puts its formation slot
  (its own ideal position);
- `/scene/structure`: entity `structure/{i}`, agent i's estimate of the virtual structure's
  centre (a small sphere) and heading (an arrow);
- `/scene/obstacles`: entity `obstacle/{j}` per obstacle (boxes as cubes, cylinders, spheres; a
  union's parts in one entity), and `/scene/links` (live view): one line list, the pairs of
  agents within the broadcast radius R;
- `/agents/poses` (`foxglove.PosesInFrame`): every agent's position, turned to its velocity.

Entities have no lifetime (they stay until replaced by the next update of the same id).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Final

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    LinePrimitive,
    LinePrimitiveLineType,
    Point3,
    Pose,
    PosesInFrame,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector3,
)
from scipy.spatial import cKDTree

from protocol.obstacles import Box, Cylinder, Obstacle, ObstacleField, Sphere, Union
from protocol.types import Mode

__all__ = [
    "FRAME_ID",
    "MODE_COLOURS",
    "TOPICS",
    "agents_update",
    "links_update",
    "obstacles_update",
    "poses",
    "slots_update",
    "structure_update",
    "timestamp",
    "yaw_quaternion",
]

FRAME_ID: Final = "world"
TOPICS: Final = {
    "agents": "/scene/agents",
    "slots": "/scene/slots",
    "structure": "/scene/structure",
    "obstacles": "/scene/obstacles",
    "links": "/scene/links",
    "poses": "/agents/poses",
}
MODE_COLOURS: Final = {
    int(Mode.FORMATION): (0.12, 0.47, 0.90, 1.0),
    int(Mode.AVOIDANCE): (1.0, 0.50, 0.05, 1.0),
}
DOWN_COLOUR: Final = (0.55, 0.55, 0.55, 0.6)
SLOT_COLOUR: Final = (0.2, 0.8, 0.3, 0.35)
STRUCTURE_COLOUR: Final = (0.8, 0.2, 0.8, 0.8)
OBSTACLE_COLOUR: Final = (0.6, 0.35, 0.25, 0.75)
LINK_COLOUR: Final = (0.3, 0.3, 0.3, 0.35)
AGENT_DIAMETER_M: Final = 1.0
_IDENTITY: Final = Quaternion(w=1.0)


def timestamp(t_s: float) -> Timestamp:
    """`t_s` seconds (>= 0) as a Foxglove timestamp."""
    sec = math.floor(t_s)
    return Timestamp(int(sec), min(int(round((t_s - sec) * 1e9)), 999_999_999))


def _colour(rgba: Sequence[float]) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


def _vec(v: Sequence[float]) -> Vector3:
    return Vector3(x=v[0], y=v[1], z=v[2])


def yaw_quaternion(yaw_rad: float) -> Quaternion:
    """The rotation by `yaw_rad` about +z (ENU), as a unit quaternion."""
    return Quaternion(z=math.sin(yaw_rad / 2.0), w=math.cos(yaw_rad / 2.0))


def _directions(v_m_s: np.ndarray) -> list[Quaternion]:
    """For each row of `v_m_s` (M, 3), the rotation taking +x to its direction (the identity
    for a zero vector, a half turn about z for -x)."""
    v = np.asarray(v_m_s, dtype=np.float64).reshape(-1, 3)
    n = np.linalg.norm(v, axis=1)
    u = v / np.where(n > 1e-9, n, 1.0)[:, None]
    # the half-way quaternion between +x and u: (0, -uz, uy, 1 + ux), normalised
    q = np.stack([np.zeros(len(u)), -u[:, 2], u[:, 1], 1.0 + u[:, 0]], axis=1)
    qn = np.linalg.norm(q, axis=1)
    back = qn < 1e-9  # u = -x
    q = q / np.where(back, 1.0, qn)[:, None]
    q[back] = (0.0, 0.0, 1.0, 0.0)
    q[n <= 1e-9] = (0.0, 0.0, 0.0, 1.0)
    return [Quaternion(x=a, y=b, z=c, w=d) for a, b, c, d in q.tolist()]


def _arrows(
    origin_m: list[list[float]], v_m_s: np.ndarray, colours: Sequence[Color]
) -> list[ArrowPrimitive]:
    """One arrow per row: from `origin_m` along `v_m_s`, as long as it."""
    length = np.linalg.norm(v_m_s, axis=1)
    head = np.minimum(0.4, 0.5 * length)
    shaft = np.maximum(length - head, 0.0).tolist()
    return [
        ArrowPrimitive(
            pose=Pose(position=_vec(o), orientation=q),
            shaft_length=sh,
            shaft_diameter=0.12,
            head_length=hd,
            head_diameter=0.3,
            color=c,
        )
        for o, q, sh, hd, c in zip(
            origin_m, _directions(v_m_s), shaft, head.tolist(), colours, strict=True
        )
    ]


def _sphere(centre: Sequence[float], size: Vector3, colour: Color) -> SpherePrimitive:
    return SpherePrimitive(
        pose=Pose(position=_vec(centre), orientation=_IDENTITY), size=size, color=colour
    )


def _size(d: float) -> Vector3:
    return Vector3(x=d, y=d, z=d)


def agents_update(
    t_s: float,
    pos_m: np.ndarray,
    vel_m_s: np.ndarray,
    modes: np.ndarray,
    alive: np.ndarray,
    ids: Iterable[int] | None = None,
    gone: Iterable[int] = (),
) -> SceneUpdate:
    """Every agent as a sphere coloured by mode (grey when not flying) with its velocity arrow;
    `ids` names the rows (default 0..N-1), `gone` the agents to take out of the scene."""
    ts = timestamp(t_s)
    pos = pos_m.tolist()
    names = range(len(pos)) if ids is None else ids
    palette = {m: _colour(rgba) for m, rgba in MODE_COLOURS.items()}
    down = _colour(DOWN_COLOUR)
    colours = [
        palette.get(m, down) if a else down
        for m, a in zip(modes.tolist(), alive.tolist(), strict=True)
    ]
    arrows = _arrows(pos, vel_m_s, colours)
    size = _size(AGENT_DIAMETER_M)
    entities = [
        SceneEntity(
            timestamp=ts,
            frame_id=FRAME_ID,
            id=f"agent/{i}",
            spheres=[_sphere(p, size, c)],
            arrows=[arrow] if a else [],
        )
        for i, p, c, arrow, a in zip(names, pos, colours, arrows, alive.tolist(), strict=True)
    ]
    deletions = [SceneEntityDeletion(timestamp=ts, id=f"agent/{i}") for i in gone]
    return SceneUpdate(entities=entities, deletions=deletions)


def slots_update(
    t_s: float, ideal_m: np.ndarray, alive: np.ndarray, ids: Iterable[int] | None = None
) -> SceneUpdate:
    """Each flying agent's own formation slot (its ideal position) as a translucent cube."""
    ts = timestamp(t_s)
    ideal = ideal_m.tolist()
    names = range(len(ideal)) if ids is None else ids
    size, colour = _size(0.8), _colour(SLOT_COLOUR)
    entities = [
        SceneEntity(
            timestamp=ts,
            frame_id=FRAME_ID,
            id=f"slot/{i}",
            cubes=[
                CubePrimitive(
                    pose=Pose(position=_vec(p), orientation=_IDENTITY), size=size, color=colour
                )
            ]
            if a
            else [],
        )
        for i, p, a in zip(names, ideal, alive.tolist(), strict=True)
    ]
    return SceneUpdate(entities=entities)


def structure_update(
    t_s: float,
    centre_m: np.ndarray,
    heading_rad: np.ndarray,
    alive: np.ndarray,
    ids: Iterable[int] | None = None,
) -> SceneUpdate:
    """Each flying agent's estimate of the structure's centre (a small sphere) and heading."""
    ts = timestamp(t_s)
    centre = centre_m.tolist()
    names = range(len(centre)) if ids is None else ids
    colour, size = _colour(STRUCTURE_COLOUR), _size(0.5)
    h = np.asarray(heading_rad, dtype=np.float64)
    ahead = np.stack([2.0 * np.cos(h), 2.0 * np.sin(h), np.zeros_like(h)], axis=1)
    arrows = _arrows(centre, ahead, [colour] * len(centre))
    entities = [
        SceneEntity(
            timestamp=ts,
            frame_id=FRAME_ID,
            id=f"structure/{i}",
            spheres=[_sphere(c, size, colour)] if a else [],
            arrows=[arrow] if a else [],
        )
        for i, c, arrow, a in zip(names, centre, arrows, alive.tolist(), strict=True)
    ]
    return SceneUpdate(entities=entities)


def _obstacle_primitives(ob: Obstacle, entity: dict[str, list[object]]) -> None:
    rgba = _colour(OBSTACLE_COLOUR)
    if isinstance(ob, Box):
        entity["cubes"].append(
            CubePrimitive(
                pose=Pose(
                    position=_vec(ob.centre_m), orientation=yaw_quaternion(math.radians(ob.yaw_deg))
                ),
                size=_vec(ob.size_m),
                color=rgba,
            )
        )
    elif isinstance(ob, Cylinder):
        cx, cy, cz = ob.centre_m
        d = 2.0 * ob.radius_m
        entity["cylinders"].append(
            CylinderPrimitive(
                pose=Pose(position=_vec((cx, cy, cz + ob.height_m / 2.0)), orientation=_IDENTITY),
                size=Vector3(x=d, y=d, z=ob.height_m),
                bottom_scale=1.0,
                top_scale=1.0,
                color=rgba,
            )
        )
    elif isinstance(ob, Sphere):
        entity["spheres"].append(_sphere(ob.centre_m, _size(2.0 * ob.radius_m), rgba))
    elif isinstance(ob, Union):
        for part in ob.parts:
            _obstacle_primitives(part, entity)


def obstacles_update(t_s: float, field: ObstacleField) -> SceneUpdate:
    """The obstacles of `field`, one entity each (a union's parts together)."""
    ts = timestamp(t_s)
    entities = []
    for j, ob in enumerate(field.obstacles):
        parts: dict[str, list[object]] = {"cubes": [], "cylinders": [], "spheres": []}
        _obstacle_primitives(ob, parts)
        entities.append(
            SceneEntity(timestamp=ts, frame_id=FRAME_ID, id=f"obstacle/{j}", **parts)  # type: ignore[arg-type]
        )
    return SceneUpdate(entities=entities)


def links_update(t_s: float, pos_m: np.ndarray, radius_m: float) -> SceneUpdate:
    """One line list joining every pair of agents (rows of `pos_m`) within `radius_m`."""
    points: list[Point3] = []
    if len(pos_m) >= 2:
        pairs = cKDTree(pos_m).query_pairs(radius_m, output_type="ndarray")
        flat = pos_m[pairs.reshape(-1)].tolist()
        points = [Point3(x=p[0], y=p[1], z=p[2]) for p in flat]
    line = LinePrimitive(
        type=LinePrimitiveLineType.LineList,
        pose=Pose(position=Vector3(), orientation=_IDENTITY),
        thickness=0.08,
        points=points,
        color=_colour(LINK_COLOUR),
    )
    entity = SceneEntity(timestamp=timestamp(t_s), frame_id=FRAME_ID, id="links", lines=[line])
    return SceneUpdate(entities=[entity])


def poses(t_s: float, pos_m: np.ndarray, vel_m_s: np.ndarray) -> PosesInFrame:
    """Every agent's position (in row order), turned to face along its velocity."""
    return PosesInFrame(
        timestamp=timestamp(t_s),
        frame_id=FRAME_ID,
        poses=[
            Pose(position=_vec(p), orientation=q)
            for p, q in zip(pos_m.tolist(), _directions(vel_m_s), strict=True)
        ],
    )
