"""deploy.plots writes readable PNGs for a small synthetic run with every obstacle kind."""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from deploy.plots import write_run_plots
from protocol.types import Mode
from world.obstacles import Box, Cylinder, ObstacleField, Sphere, Union, paper_cross
from world.recording import Recording

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
EXPECTED = {
    "trajectories_3d.png",
    "trajectories_top.png",
    "min_separation.png",
    "obstacle_clearance.png",
    "formation_error.png",
    "modes.png",
    "stuck_top.png",
}


def synthetic_run(F: int = 240, N: int = 6, dt_s: float = 0.05) -> Recording:
    """A line of N agents converging onto slots 6 m apart while flying +x at 5 m/s; agent 0
    swerves (avoidance) around frames 100-140; the last agent dies at frame 200."""
    t = np.arange(F) * dt_s
    ideal = np.zeros((F, N, 3))
    ideal[:, :, 0] = (5.0 * t)[:, None]
    ideal[:, :, 1] = (np.arange(N) - (N - 1) / 2) * 6.0
    ideal[:, :, 2] = 20.0
    rng = np.random.default_rng(1)
    start_offset = rng.normal(0.0, 4.0, size=(N, 3))
    decay = np.exp(-t / 2.0)[:, None, None]
    pos = ideal + decay * start_offset
    swerve = np.clip(1.0 - np.abs(np.arange(F) - 120) / 20.0, 0.0, None)
    pos[:, 0, 2] += 6.0 * swerve
    vel = np.gradient(pos, dt_s, axis=0)
    modes = np.zeros((F, N), np.int8)
    modes[100:141, 0] = Mode.AVOIDANCE
    alive = np.ones((F, N), bool)
    alive[200:, N - 1] = False
    centre = np.repeat(ideal.mean(axis=1, keepdims=True), N, axis=1)
    return Recording(
        dt_s=dt_s,
        positions_m=pos,
        velocities_m_s=vel,
        commands_m_s=vel,
        modes=modes,
        ideal_m=ideal,
        centre_m=centre,
        heading_rad=np.zeros((F, N)),
        wind_m_s=np.zeros_like(pos),
        alive=alive,
        route_done=np.zeros((F, N), bool),
    )


def every_kind_field() -> ObstacleField:
    return ObstacleField(
        (
            Box((20.0, 12.0, 20.0), (4.0, 6.0, 10.0), 30.0),
            Sphere((35.0, -14.0, 22.0), 3.0),
            Cylinder((45.0, 14.0, 0.0), 2.5, 30.0),
            Union((Box((60.0, 0.0, 30.0), (8.0, 2.0, 2.0)), Sphere((60.0, 0.0, 33.0), 2.0))),
            paper_cross((10.0, -25.0, 20.0)),
        )
    )


def assert_pngs(paths: list[Path], out_dir: Path) -> None:
    assert {p.name for p in paths} == EXPECTED
    for p in paths:
        assert p.parent == out_dir
        data = p.read_bytes()
        assert data[:8] == PNG_SIGNATURE, p.name
        assert len(data) > 5_000, p.name


def test_write_run_plots_every_obstacle_kind(tmp_path: Path) -> None:
    open_before = set(plt.get_fignums())
    paths = write_run_plots(
        synthetic_run(),
        every_kind_field(),
        tmp_path,
        title="synthetic",
        collision_distance_m=1.0,
        formation_tolerance_m=1.0,
    )
    assert_pngs(paths, tmp_path)
    assert set(plt.get_fignums()) == open_before  # every figure closed


def test_write_run_plots_without_obstacles(tmp_path: Path) -> None:
    out = tmp_path / "nested" / "run"
    paths = write_run_plots(
        synthetic_run(F=70, N=3),
        ObstacleField(),
        out,
        title="empty sky",
        collision_distance_m=1.0,
        formation_tolerance_m=1.0,
    )
    assert_pngs(paths, out)
