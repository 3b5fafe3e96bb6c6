"""How obstacles are drawn: 3-D faces and wireframes, top-view footprints, and axis limits that
keep the flight and its obstacles in view.

Part of the run plots (deploy.plots); matplotlib only, no figure of its own. It may import
`world`; it must not import `agent`.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from matplotlib.patches import Circle, Patch, Polygon
from mpl_toolkits.mplot3d import Axes3D
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from world.obstacles import Box, Cylinder, Obstacle, ObstacleField, Sphere, Union

__all__ = [
    "OBSTACLE_COLOUR",
    "box_corners",
    "draw_obstacle_3d",
    "flat_parts",
    "footprint_patches",
    "obstacle_points",
    "set_3d_limits",
]

OBSTACLE_COLOUR = "tab:gray"


def flat_parts(obstacle: Obstacle) -> Iterator[Obstacle]:
    """The primitives of an obstacle (a union's parts, recursively)."""
    if isinstance(obstacle, Union):
        for part in obstacle.parts:
            yield from flat_parts(part)
    else:
        yield obstacle


def box_corners(box: Box) -> np.ndarray:
    """(8, 3) world corners; bit b of the corner index is the sign (0 -, 1 +) along axis b."""
    half = np.asarray(box.size_m) / 2.0
    signs = ((np.arange(8)[:, None] >> np.arange(3)) & 1) * 2 - 1
    yaw = np.radians(box.yaw_deg)
    rot = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0, 0, 1]])
    return (signs * half) @ rot.T + np.asarray(box.centre_m)


BOX_FACES = ((0, 1, 3, 2), (4, 5, 7, 6), (0, 1, 5, 4), (2, 3, 7, 6), (0, 2, 6, 4), (1, 3, 7, 5))


def draw_obstacle_3d(ax: Axes3D, obstacle: Obstacle) -> None:
    for part in flat_parts(obstacle):
        if isinstance(part, Box):
            corners = box_corners(part)
            faces = [corners[list(f)] for f in BOX_FACES]
            ax.add_collection3d(
                Poly3DCollection(
                    faces, facecolor=OBSTACLE_COLOUR, edgecolor="dimgray", alpha=0.25, lw=0.5
                )
            )
        elif isinstance(part, Sphere):
            u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 25), np.linspace(0, np.pi, 13))
            c, r = np.asarray(part.centre_m), part.radius_m
            ax.plot_wireframe(
                c[0] + r * np.cos(u) * np.sin(v),
                c[1] + r * np.sin(u) * np.sin(v),
                c[2] + r * np.cos(v),
                color="dimgray",
                lw=0.4,
                alpha=0.6,
            )
        elif isinstance(part, Cylinder):
            u, h = np.meshgrid(np.linspace(0, 2 * np.pi, 25), np.linspace(0, part.height_m, 5))
            c, r = np.asarray(part.centre_m), part.radius_m
            ax.plot_wireframe(
                c[0] + r * np.cos(u),
                c[1] + r * np.sin(u),
                c[2] + h,
                color="dimgray",
                lw=0.4,
                alpha=0.6,
            )


def footprint_patches(obstacle: Obstacle) -> list[Patch]:
    """Top-view (x-y) outlines of an obstacle's primitives."""
    style = {"facecolor": OBSTACLE_COLOUR, "edgecolor": "dimgray", "alpha": 0.35, "lw": 0.8}
    out: list[Patch] = []
    for part in flat_parts(obstacle):
        if isinstance(part, Box):
            xy = box_corners(part)[[0, 1, 3, 2], :2]
            out.append(Polygon(xy, closed=True, **style))
        elif isinstance(part, Sphere | Cylinder):
            out.append(Circle(part.centre_m[:2], part.radius_m, **style))
    return out


def set_3d_limits(ax: Axes3D, points: np.ndarray) -> None:
    """Equal scale on x and y; z stretched to at least a quarter of the larger horizontal span
    so that flat flights still show their height."""
    lo, hi = np.nanmin(points, axis=0), np.nanmax(points, axis=0)
    span = np.maximum(hi - lo, 1.0)
    mid = (lo + hi) / 2.0
    horiz = max(span[0], span[1]) * 1.05
    z_span = max(span[2] * 1.1, 0.25 * horiz)
    ax.set_xlim(mid[0] - horiz / 2, mid[0] + horiz / 2)
    ax.set_ylim(mid[1] - horiz / 2, mid[1] + horiz / 2)
    ax.set_zlim(mid[2] - z_span / 2, mid[2] + z_span / 2)
    ax.set_box_aspect((1.0, 1.0, z_span / horiz))


def obstacle_points(field: ObstacleField) -> np.ndarray:
    """(k, 3) bounding-box corners of the obstacles, for axis limits."""
    if len(field) == 0:
        return np.empty((0, 3))
    lo, hi = field.bounds()
    return np.stack([lo, hi])
