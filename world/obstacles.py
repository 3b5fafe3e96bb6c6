"""The obstacle shapes of the simulated world.

The geometry lives in `protocol.obstacles`, shared with the agents (an agent reads its obstacle
map with the same code the world's sensor uses); this module gives the world's side its names.
It must not import `agent` or `deploy`.
"""

from __future__ import annotations

from protocol.obstacles import (
    Box,
    Cylinder,
    Obstacle,
    ObstacleField,
    Sphere,
    Union,
    as_points,
    obstacle_from_config,
    paper_cross,
)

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
]
