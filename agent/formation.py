"""Formation geometry, Eqs 4-13: the ideal offset of every slot from the virtual structure's centre.

Pure numpy, batch-first: `slot` and `count` are arrays (B,), the result is (B, 3). Offsets are in
the structure's local frame (x forward, y left, z up) and are turned into the world frame (ENU) by
`to_world`. Formations are horizontal (docs/algorithm.md, note 1: the paper's Unity y axis is up).

Readings of the printed equations (docs/algorithm.md):
- Eq 4 (line) adds a scalar to a vector; the axis is a named option (`LineAxis`).
- Eq 5-6 (circle): sector angle 360/N, radius (D/2)/sin(sector/2): neighbours exactly D apart.
- Eqs 7-8 (triangle): layer k holds 3k slots; the 0-based Id within the layer gives
  Side = Id mod 3 and the position along that side j = floor(Id / 3).
- Eqs 9-12: the vertex of side S of layer L is at distance D*L, angle S*120 deg from forward.
- Eq 13 is dimensionally wrong as printed; its evident intent, interpolation along the edge,
  P = V(S) + (j / L) (V(S+1) - V(S)), gives minimum spacing exactly D.

This module imports numpy, the standard library and protocol's pure type modules only.
"""

from __future__ import annotations

import numpy as np

from protocol.scenario import LineAxis, Shape

__all__ = [
    "circle_offsets",
    "line_offsets",
    "nearest_slot",
    "rotation_z",
    "slot_offsets",
    "to_world",
    "triangle_layer",
    "triangle_offsets",
]

_TWO_PI_3 = 2.0 * np.pi / 3.0


def line_offsets(
    slot: np.ndarray, count: np.ndarray, spacing_m: float, axis: LineAxis = LineAxis.LATERAL
) -> np.ndarray:
    """Eq 4: slot i of N at (i*D - (N-1)*D/2) along the chosen axis. (B,) -> (B, 3)."""
    s = np.asarray(slot, dtype=np.float64)
    n = np.asarray(count, dtype=np.float64)
    along = s * spacing_m - (n - 1.0) * spacing_m / 2.0
    out = np.zeros(s.shape + (3,))
    out[..., 1 if axis == LineAxis.LATERAL else 0] = along
    return out


def circle_offsets(slot: np.ndarray, count: np.ndarray, spacing_m: float) -> np.ndarray:
    """Eqs 5-6: sector 360/N, radius (D/2)/sin(sector/2), slot i at angle i*sector from forward.

    A single agent sits at the centre. (B,) -> (B, 3).
    """
    s = np.asarray(slot, dtype=np.float64)
    n = np.maximum(np.asarray(count, dtype=np.float64), 1.0)
    sector = 2.0 * np.pi / n
    with np.errstate(divide="ignore"):
        radius = np.where(n > 1, (spacing_m / 2.0) / np.sin(sector / 2.0), 0.0)
    angle = s * sector
    out = np.zeros(s.shape + (3,))
    out[..., 0] = radius * np.cos(angle)
    out[..., 1] = radius * np.sin(angle)
    return out


def triangle_layer(slot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eqs 7-8: (layer L >= 1, 0-based Id within the layer) of 0-based slots.

    Layers 1, 2, 3, ... hold 3, 6, 9, ... slots; complete triangles have 3, 9, 18, ... agents.
    """
    s = np.asarray(slot, dtype=np.int64)
    # Smallest L with 3 L (L + 1) / 2 > s, i.e. the cumulative capacity exceeds the slot index.
    layer = np.ceil((-1.0 + np.sqrt(1.0 + 8.0 * (s + 1) / 3.0)) / 2.0 - 1e-9).astype(np.int64)
    layer = np.maximum(layer, 1)
    below = 3 * (layer - 1) * layer // 2
    # Guard the float root against an off-by-one at exact layer boundaries.
    over = s >= below + 3 * layer
    layer = np.where(over, layer + 1, layer)
    below = 3 * (layer - 1) * layer // 2
    return layer, s - below


def _triangle_vertex(layer: np.ndarray, side: np.ndarray, spacing_m: float) -> np.ndarray:
    angle = side * _TWO_PI_3
    r = spacing_m * layer
    return np.stack([r * np.cos(angle), r * np.sin(angle), np.zeros_like(r, dtype=float)], -1)


def triangle_offsets(slot: np.ndarray, spacing_m: float) -> np.ndarray:
    """Eqs 7-13 (Eq 13 read as edge interpolation): (B,) -> (B, 3)."""
    layer, idx = triangle_layer(slot)
    side = idx % 3
    along = (idx // 3).astype(np.float64) / layer
    v0 = _triangle_vertex(layer, side, spacing_m)
    v1 = _triangle_vertex(layer, (side + 1) % 3, spacing_m)
    return v0 + along[..., None] * (v1 - v0)


def slot_offsets(
    shape: Shape,
    slot: np.ndarray,
    count: np.ndarray,
    spacing_m: float,
    line_axis: LineAxis = LineAxis.LATERAL,
) -> np.ndarray:
    """Offset of each slot from the structure's centre in the local frame. (B,) -> (B, 3)."""
    if shape == Shape.LINE:
        return line_offsets(slot, count, spacing_m, line_axis)
    if shape == Shape.CIRCLE:
        return circle_offsets(slot, count, spacing_m)
    if shape == Shape.TRIANGLE:
        return triangle_offsets(slot, spacing_m)
    raise ValueError(f"unknown formation shape {shape!r}")


def nearest_slot(
    shape: Shape,
    local_m: np.ndarray,
    count: int,
    spacing_m: float,
    line_axis: LineAxis = LineAxis.LATERAL,
) -> np.ndarray:
    """The slot of `count` whose offset is nearest each local point (M, 3): the inverse of
    `slot_offsets` near a slot, in O(M) (agent.assignment reads peers' slots with it). Far
    from every slot the answer is some slot; the caller checks the distance."""
    p = np.asarray(local_m, dtype=np.float64)
    if shape == Shape.LINE:
        along = p[:, 1 if line_axis == LineAxis.LATERAL else 0]
        idx = np.rint(along / spacing_m + (count - 1) / 2.0)
    elif shape == Shape.CIRCLE:
        angle = np.mod(np.arctan2(p[:, 1], p[:, 0]), 2.0 * np.pi)
        idx = np.mod(np.rint(angle / (2.0 * np.pi / max(count, 1))), max(count, 1))
    elif shape == Shape.TRIANGLE:
        return _nearest_triangle_slot(p, count, spacing_m)
    else:
        raise ValueError(f"unknown formation shape {shape!r}")
    return np.clip(idx, 0, max(count - 1, 0)).astype(np.int64)


def _nearest_triangle_slot(p: np.ndarray, count: int, spacing_m: float) -> np.ndarray:
    """`nearest_slot` of the triangle: layer L's slots lie on the triangle whose edge S (vertex S
    to S + 1) has its outward normal at 60 + 120 S degrees, D L / 2 from the centre; of the two
    layers either side of a point, the nearer slot."""
    normals = np.array([[np.cos(a), np.sin(a)] for a in np.pi / 3.0 + _TWO_PI_3 * np.arange(3)])
    reach = p[:, :2] @ normals.T
    side0 = reach.argmax(axis=1)
    lo = np.maximum(np.floor(2.0 * reach.max(axis=1) / spacing_m), 1).astype(np.int64)
    best = np.zeros(p.shape[0], dtype=np.int64)
    best_d2 = np.full(p.shape[0], np.inf)
    for layer in (lo, lo + 1):
        v0 = _triangle_vertex(layer, side0, spacing_m)[:, :2]
        v1 = _triangle_vertex(layer, (side0 + 1) % 3, spacing_m)[:, :2]
        edge = v1 - v0
        frac = ((p[:, :2] - v0) * edge).sum(-1) / np.maximum((edge * edge).sum(-1), 1e-12)
        j = np.clip(np.rint(frac * layer), 0, layer).astype(np.int64)
        wrap = j == layer  # the far end of an edge is the next side's first slot
        side, j = np.where(wrap, (side0 + 1) % 3, side0), np.where(wrap, 0, j)
        idx = 3 * (layer - 1) * layer // 2 + 3 * j + side
        d2 = ((triangle_offsets(idx, spacing_m) - p) ** 2).sum(-1)
        better = (idx < count) & (d2 < best_d2)
        best, best_d2 = np.where(better, idx, best), np.where(better, d2, best_d2)
    return best


def rotation_z(heading_rad: np.ndarray) -> np.ndarray:
    """(B,) yaw angles -> (B, 3, 3) rotations about the vertical axis (ENU, counter-clockwise)."""
    c, s = np.cos(heading_rad), np.sin(heading_rad)
    rot = np.zeros(np.shape(heading_rad) + (3, 3))
    rot[..., 0, 0], rot[..., 0, 1] = c, -s
    rot[..., 1, 0], rot[..., 1, 1] = s, c
    rot[..., 2, 2] = 1.0
    return rot


def to_world(centre_m: np.ndarray, heading_rad: np.ndarray, offset_m: np.ndarray) -> np.ndarray:
    """Ideal position: centre (B, 3) + R(heading) (B,) applied to local offset (B, 3)."""
    return centre_m + np.einsum("bij,bj->bi", rotation_z(heading_rad), offset_m)
