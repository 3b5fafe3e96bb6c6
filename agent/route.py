"""Routes of the virtual structure: a polyline the structure's target point moves along.

A point route is a polyline of one point; waypoints are the polyline; a figure-eight is two
circles of radius r that touch at the centre (left circle counter-clockwise first, then the right
one clockwise), sampled finely. The target (a "carrot") advances along the polyline while it is
within `lookahead_m` of the structure's centre, so a lagging structure is waited for.

This module imports numpy, the standard library and protocol's pure type modules only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.scenario import RouteConfig, RouteKind

__all__ = ["Route", "figure_eight_points"]


def figure_eight_points(
    centre_m: np.ndarray, radius_m: float, laps: int, per_circle: int = 360
) -> np.ndarray:
    """(M, 3) points: start at the centre heading +x, left circle, then right circle."""
    t = np.linspace(0.0, 2.0 * np.pi, per_circle + 1)
    left = np.stack([radius_m * np.sin(t), radius_m * (1 - np.cos(t)), np.zeros_like(t)], -1)
    right = np.stack([radius_m * np.sin(t), -radius_m * (1 - np.cos(t)), np.zeros_like(t)], -1)
    lap = np.concatenate([left, right[1:]])
    pts = np.concatenate([lap] + [lap[1:]] * (laps - 1))
    return pts + np.asarray(centre_m, dtype=np.float64)


@dataclass(frozen=True)
class Route:
    points_m: np.ndarray  # (M, 3)
    cumulative_m: np.ndarray  # (M,) arc length at each point
    lookahead_m: float

    @classmethod
    def from_config(cls, cfg: RouteConfig, lookahead_m: float) -> Route:
        if cfg.kind == RouteKind.POINT:
            pts = np.asarray([cfg.destination_m], dtype=np.float64)
        elif cfg.kind == RouteKind.WAYPOINTS:
            pts = np.asarray(cfg.waypoints_m, dtype=np.float64)
        else:
            pts = figure_eight_points(np.asarray(cfg.centre_m), cfg.radius_m, cfg.laps)
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=-1)
        return cls(pts, np.concatenate([[0.0], np.cumsum(seg)]), lookahead_m)

    @property
    def length_m(self) -> float:
        return float(self.cumulative_m[-1])

    @property
    def end_m(self) -> np.ndarray:
        return self.points_m[-1]

    def point_at(self, s_m: np.ndarray) -> np.ndarray:
        """(B,) arc lengths -> (B, 3) points on the polyline (clamped to its ends)."""
        s = np.clip(s_m, 0.0, self.length_m)
        if self.points_m.shape[0] == 1:
            return np.broadcast_to(self.points_m[0], s.shape + (3,)).copy()
        return np.stack(
            [np.interp(s, self.cumulative_m, self.points_m[:, k]) for k in range(3)], -1
        )

    def advance(self, s_m: np.ndarray, centre_m: np.ndarray, step_m: float) -> np.ndarray:
        """Move each carrot by `step_m` while it is within the lookahead of its centre."""
        near = np.linalg.norm(self.point_at(s_m) - centre_m, axis=-1) < self.lookahead_m
        return np.where(near, np.minimum(s_m + step_m, self.length_m), s_m)

    def first_direction(self, from_m: np.ndarray) -> np.ndarray:
        """(B, 3) from `from_m` toward the route's first point (or along its first segment)."""
        d = self.points_m[0] - from_m
        if self.points_m.shape[0] > 1:
            near = np.linalg.norm(d, axis=-1) < 1.0
            d = np.where(near[:, None], self.points_m[1] - self.points_m[0], d)
        return d
