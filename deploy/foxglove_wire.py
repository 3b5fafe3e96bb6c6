"""A minimal protobuf wire-format reader: enough of Foxglove's well-known messages (SceneUpdate,
PosesInFrame) to read them back from an MCAP file or the live protocol without a protobuf
library (the tests check what was written with it; deploy.mcap_picture draws a recording).

Field numbers are those of Foxglove's schemas: SceneUpdate.entities = 2; SceneEntity.id = 3,
arrows = 7, cubes = 8, spheres = 9, cylinders = 10, lines = 11; a primitive's pose = 1, its size
(cubes, spheres, cylinders) = 2 and colour = 3 (an arrow's colour = 6); Pose.position = 1;
Vector3 x, y, z = 1, 2, 3; Color r, g, b, a = 1, 2, 3, 4; PosesInFrame.frame_id = 2, poses = 3.
proto3 leaves zero numbers out: a missing number reads as 0.

`viewer_schema_problem` restates what the viewers' JSON channel reader accepts of a JSON schema.
"""

from __future__ import annotations

import struct
from typing import Any

__all__ = [
    "colour",
    "fields",
    "pose_position",
    "poses_in_frame",
    "scene_entities",
    "vector3",
    "viewer_schema_problem",
]


def _varint(data: bytes, at: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = data[at]
        at += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, at


def fields(data: bytes) -> dict[int, list[Any]]:
    """Field number -> its values (ints for varints, bytes for length-delimited, floats for
    fixed64 doubles and fixed32 floats), in order."""
    out: dict[int, list[Any]] = {}
    at = 0
    while at < len(data):
        value: Any
        key, at = _varint(data, at)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, at = _varint(data, at)
        elif wire == 1:
            (value,) = struct.unpack_from("<d", data, at)
            at += 8
        elif wire == 2:
            n, at = _varint(data, at)
            value = data[at : at + n]
            at += n
        elif wire == 5:
            (value,) = struct.unpack_from("<f", data, at)
            at += 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(number, []).append(value)
    return out


def vector3(data: bytes) -> tuple[float, float, float]:
    f = fields(data)
    return (f.get(1, [0.0])[0], f.get(2, [0.0])[0], f.get(3, [0.0])[0])


def pose_position(pose: bytes) -> tuple[float, float, float]:
    """The position of a foxglove.Pose (field 1, a Vector3)."""
    return vector3(fields(pose).get(1, [b""])[0])


def poses_in_frame(data: bytes) -> tuple[str, list[tuple[float, float, float]]]:
    """frame_id and the positions of a foxglove.PosesInFrame."""
    f = fields(data)
    return f.get(2, [b""])[0].decode(), [pose_position(p) for p in f.get(3, [])]


def colour(data: bytes) -> tuple[float, float, float, float]:
    f = fields(data)
    r, g, b, a = (float(f.get(k, [0.0])[0]) for k in (1, 2, 3, 4))
    return (r, g, b, a)


def scene_entities(data: bytes) -> list[dict[int, list[Any]]]:
    """The entities (field 2) of a foxglove.SceneUpdate, each as its fields."""
    return [fields(e) for e in fields(data).get(2, [])]


def viewer_schema_problem(schema: dict[str, Any], where: str = "") -> str | None:
    """What Foxglove's and Lichtblick's JSON channel reader (`parseJsonSchema` of their
    mcap-support) would refuse in the JSON schema of a channel, or None: the same checks, in the
    same order, for checking what skyflock writes (deploy.record_mcap.viewer_schema)."""
    if schema.get("type") != "object":
        return f'Expected "type": "object" for schema {where or "root"}, got {schema.get("type")!r}'
    for name, field in schema.get("properties", {}).items():
        path = f"{where}.{name}" if where else name
        if isinstance(field.get("oneOf"), list):
            if all(isinstance(a.get("const"), int | float) for a in field["oneOf"]):
                continue
            return f"Unsupported type for {path}: oneOf alternatives must have number values"
        kind = field.get("type")
        if kind in ("boolean", "number", "integer"):
            continue
        if kind == "string":
            if field.get("contentEncoding") not in (None, "base64"):
                return f"Unsupported contentEncoding {field['contentEncoding']!r} in {path}"
            continue
        if kind == "object":
            problem = viewer_schema_problem(field, path)
            if problem is not None:
                return problem
            continue
        if kind != "array":
            return f"Unsupported type {kind!r} for {path}"
        items = field.get("items")
        if not isinstance(items, dict):  # the reader fails on it (it reads items.type)
            return f"no items for array {path}"
        item = items.get("type")
        if item in ("boolean", "number", "integer"):
            continue
        if item == "string" and items.get("contentEncoding") is None:
            continue
        if item == "object":
            problem = viewer_schema_problem(items, path)
            if problem is not None:
                return problem
            continue
        return f"Unsupported type {item!r} for array item {path}"
    return None
