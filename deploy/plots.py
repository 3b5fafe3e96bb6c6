"""PNG plots of one run: trajectories (3-D and top view), separation, clearance, error, modes.

This module owns how a `world.recording.Recording` is drawn (deploy.plot_obstacles draws the
obstacles); the numbers it plots come from `world.metrics` (the same series the run report
states), never from a second computation. It uses matplotlib's Agg backend (no display) and
closes every figure it opens. It may import `world` and `protocol`; it must not import `agent`.
"""

from __future__ import annotations

from pathlib import Path
from typing import cast

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.artist import Artist
from matplotlib.axes import Axes
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator
from mpl_toolkits.mplot3d import Axes3D
from mpl_toolkits.mplot3d.art3d import Line3DCollection
from numpy.typing import ArrayLike

from deploy.plot_obstacles import (
    OBSTACLE_COLOUR,
    draw_obstacle_3d,
    footprint_patches,
    obstacle_points,
    set_3d_limits,
)
from protocol.types import Mode
from world.metrics import (
    clearance_series,
    formation_error_series,
    separation_series,
)
from world.obstacles import ObstacleField
from world.recording import Recording

__all__ = [
    "SNAPSHOT_EVERY_FRAMES",
    "plot_formation_error",
    "plot_min_separation",
    "plot_modes",
    "plot_obstacle_clearance",
    "plot_trajectories_3d",
    "plot_trajectories_top",
    "write_run_plots",
]

SNAPSHOT_EVERY_FRAMES = 60
"""Formation snapshots on the top view, as in the paper's Fig 9."""

_DPI = 120
_MAX_LINE_POINTS = 1500  # trajectory points per agent drawn; longer runs are strided
_FORMATION_COLOUR = "tab:blue"
_AVOIDANCE_COLOUR = "tab:orange"
_DEAD_COLOUR = "lightgray"


# --------------------------------------------------------------------------- helpers


def _agent_colours(n: int) -> np.ndarray:
    """(n, 4) RGBA, one distinct colour per agent."""
    if n <= 10:
        return np.asarray(plt.get_cmap("tab10")(np.arange(n)))
    if n <= 20:
        return np.asarray(plt.get_cmap("tab20")(np.arange(n)))
    return np.asarray(plt.get_cmap("turbo")(np.linspace(0.05, 0.95, n)))


def _marker_style(n: int) -> tuple[float, str]:
    """(area scale, edge colour) for n agents: large swarms get smaller, edgeless markers so that
    they do not merge into a blot."""
    return min(1.0, 50.0 / max(n, 1)) ** 0.5, ("k" if n <= 50 else "none")


def _time_s(rec: Recording) -> np.ndarray:
    return np.arange(rec.positions_m.shape[0]) * rec.dt_s


def _masked_positions(rec: Recording) -> np.ndarray:
    """(F, N, 3) positions with NaN where the agent is not alive (breaks the drawn line)."""
    return np.where(rec.alive[:, :, None].astype(bool), rec.positions_m, np.nan)


def _stride(frames: int) -> int:
    return max(1, -(-frames // _MAX_LINE_POINTS))


def _last_alive_frame(rec: Recording) -> np.ndarray:
    """(N,) index of each agent's last alive frame (0 if never alive)."""
    alive = rec.alive.astype(bool)
    F = alive.shape[0]
    return np.where(alive.any(axis=0), F - 1 - np.argmax(alive[::-1], axis=0), 0)


def _frames_axis(ax: Axes, dt_s: float) -> None:
    """A secondary x axis on top in frames."""

    def to_frames(t_s: ArrayLike) -> ArrayLike:
        return np.asarray(t_s, dtype=float) / dt_s

    def to_seconds(frames: ArrayLike) -> ArrayLike:
        return np.asarray(frames, dtype=float) * dt_s

    top = ax.secondary_xaxis("top", functions=(to_frames, to_seconds))
    top.set_xlabel("frame")


def _save(fig: Figure, path: Path) -> Path:
    try:
        fig.savefig(path, dpi=_DPI)
    finally:
        plt.close(fig)
    return path


# --------------------------------------------------------------------------- one plot each


def plot_trajectories_3d(rec: Recording, field: ObstacleField, path: Path, title: str) -> Path:
    """Every agent's path in 3-D, start (o) and end (^) markers, the final formation in black."""
    pos = _masked_positions(rec)
    colours = _agent_colours(rec.agents)
    stride = _stride(pos.shape[0])
    scale, edge = _marker_style(rec.agents)
    fig = plt.figure(figsize=(9, 7))
    ax = cast(Axes3D, fig.add_subplot(projection="3d"))
    segments = [pos[::stride, i] for i in range(rec.agents)]
    ax.add_collection3d(Line3DCollection(segments, colors=colours, linewidths=0.8, alpha=0.8))
    start = rec.positions_m[0]
    last = _last_alive_frame(rec)
    end = rec.positions_m[last, np.arange(rec.agents)]
    ax.scatter(
        start[:, 0], start[:, 1], start[:, 2], c=colours, marker="o", s=18 * scale, label="start"
    )
    ax.scatter(
        end[:, 0],
        end[:, 1],
        end[:, 2],
        c=colours,
        marker="^",
        s=28 * scale,
        edgecolors=edge,
        label="end",
    )
    final = pos[-1]
    ax.plot(final[:, 0], final[:, 1], final[:, 2], color="k", lw=1.6, label="final formation")
    for obstacle in field.obstacles:
        draw_obstacle_3d(ax, obstacle)
    set_3d_limits(ax, np.concatenate([pos.reshape(-1, 3), obstacle_points(field)]))
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_zlabel("z up (m)")
    ax.set_title(f"{title}: trajectories")
    ax.legend(loc="upper left", fontsize=8)
    return _save(fig, path)


def plot_trajectories_top(rec: Recording, field: ObstacleField, path: Path, title: str) -> Path:
    """Top view (x-y): paths, obstacle footprints, formation snapshots every 60 frames."""
    pos = _masked_positions(rec)
    colours = _agent_colours(rec.agents)
    stride = _stride(pos.shape[0])
    scale, edge = _marker_style(rec.agents)
    fig, ax = plt.subplots(figsize=(10, 7))
    for obstacle in field.obstacles:
        for patch in footprint_patches(obstacle):
            ax.add_patch(patch)
    for i in range(rec.agents):
        ax.plot(pos[::stride, i, 0], pos[::stride, i, 1], color=colours[i], lw=0.6, alpha=0.6)
    snaps = np.arange(0, pos.shape[0], SNAPSHOT_EVERY_FRAMES)
    for k in snaps:
        ax.plot(pos[k, :, 0], pos[k, :, 1], color="k", lw=0.5, alpha=0.3)
        ax.scatter(pos[k, :, 0], pos[k, :, 1], c=colours, s=6 * scale, zorder=3)
    start = rec.positions_m[0]
    ax.scatter(
        start[:, 0], start[:, 1], c=colours, marker="o", s=30 * scale, edgecolors=edge, zorder=4
    )
    final = pos[-1]
    ax.plot(final[:, 0], final[:, 1], color="k", lw=1.5, zorder=4)
    ax.scatter(
        final[:, 0], final[:, 1], c=colours, marker="^", s=40 * scale, edgecolors=edge, zorder=5
    )
    handles: list[Artist] = [
        plt.Line2D([], [], color="gray", lw=0.8, label="trajectory"),
        plt.Line2D(
            [],
            [],
            color="k",
            lw=0.5,
            alpha=0.4,
            marker=".",
            label=f"every {SNAPSHOT_EVERY_FRAMES} frames",
        ),
        plt.Line2D([], [], color="k", marker="o", ls="", mfc="w", label="start"),
        plt.Line2D([], [], color="k", marker="^", lw=1.5, mfc="w", label="final formation"),
    ]
    if len(field):
        handles.append(Patch(facecolor=OBSTACLE_COLOUR, alpha=0.35, label="obstacle footprint"))
    ax.legend(handles=handles, loc="best", fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.set_title(f"{title}: top view")
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_min_separation(
    rec: Recording, path: Path, title: str, collision_distance_m: float
) -> Path:
    """Minimum inter-agent distance per frame, with the collision distance dashed."""
    fig, ax = plt.subplots(figsize=(9, 4.5))
    series = separation_series(rec)
    ax.plot(_time_s(rec), series, lw=1.0, label="minimum inter-agent distance")
    ax.axhline(
        collision_distance_m,
        color="tab:red",
        ls="--",
        lw=1.0,
        label=f"collision distance {collision_distance_m:g} m",
    )
    if np.isfinite(series).any():
        k = int(np.nanargmin(series))
        ax.plot(k * rec.dt_s, series[k], "v", color="tab:red", label=f"min {series[k]:.2f} m")
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance (m)")
    _frames_axis(ax, rec.dt_s)
    ax.set_title(f"{title}: minimum separation")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_obstacle_clearance(rec: Recording, field: ObstacleField, path: Path, title: str) -> Path:
    """Minimum agent-obstacle signed distance per frame (negative = inside), line at 0."""
    fig, ax = plt.subplots(figsize=(9, 4.5))
    if len(field) == 0:
        ax.text(0.5, 0.5, "no obstacles", ha="center", va="center", transform=ax.transAxes)
        ax.set_xticks([])
        ax.set_yticks([])
    else:
        series = clearance_series(rec, field)
        ax.plot(_time_s(rec), series, lw=1.0, label="minimum agent-obstacle distance")
        ax.axhline(0.0, color="tab:red", ls="--", lw=1.0, label="obstacle surface")
        if np.isfinite(series).any():
            k = int(np.nanargmin(series))
            ax.plot(k * rec.dt_s, series[k], "v", color="tab:red", label=f"min {series[k]:.2f} m")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("signed distance (m)")
        _frames_axis(ax, rec.dt_s)
        ax.legend(loc="best", fontsize=8)
        ax.grid(True, lw=0.3)
    ax.set_title(f"{title}: obstacle clearance")
    fig.tight_layout()
    return _save(fig, path)


def plot_formation_error(
    rec: Recording, path: Path, title: str, formation_tolerance_m: float
) -> Path:
    """Max and mean formation error per frame; log scale when it spans two decades."""
    fig, ax = plt.subplots(figsize=(9, 4.5))
    err = formation_error_series(rec)
    t = _time_s(rec)
    ax.plot(t, err[:, 0], lw=1.0, label="max over agents")
    ax.plot(t, err[:, 1], lw=1.0, label="mean over agents")
    ax.axhline(
        formation_tolerance_m,
        color="tab:green",
        ls="--",
        lw=1.0,
        label=f"tolerance {formation_tolerance_m:g} m",
    )
    positive = err[np.isfinite(err) & (err > 0)]
    if positive.size and positive.max() / max(positive.min(), 1e-3) > 100.0:
        ax.set_yscale("log")
        ax.set_ylim(bottom=max(positive.min(), 1e-3) * 0.5)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("formation error (m)")
    _frames_axis(ax, rec.dt_s)
    ax.set_title(f"{title}: formation error")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, lw=0.3, which="both")
    fig.tight_layout()
    return _save(fig, path)


def plot_modes(rec: Recording, path: Path, title: str) -> Path:
    """Raster of each agent's mode per frame: formation, avoidance, or not alive."""
    dead = len(Mode)
    raster = np.where(rec.alive.astype(bool), rec.modes.astype(np.int64), dead).T
    colours = [_FORMATION_COLOUR, _AVOIDANCE_COLOUR, _DEAD_COLOUR]
    fig, ax = plt.subplots(figsize=(9, max(3.0, min(8.0, 1.5 + 0.25 * rec.agents))))
    F = raster.shape[1]
    ax.imshow(
        raster,
        cmap=ListedColormap(colours),
        vmin=-0.5,
        vmax=dead + 0.5,
        aspect="auto",
        interpolation="nearest",
        origin="lower",
        extent=(-0.5 * rec.dt_s, (F - 0.5) * rec.dt_s, -0.5, rec.agents - 0.5),
    )
    labels = ["formation", "avoidance", "not alive"]
    ax.legend(
        handles=[Patch(color=c, label=lab) for c, lab in zip(colours, labels, strict=True)],
        loc="upper right",
        fontsize=8,
        framealpha=0.9,
    )
    ax.set_xlabel("time (s)")
    ax.set_ylabel("agent")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    _frames_axis(ax, rec.dt_s)
    ax.set_title(f"{title}: modes")
    fig.tight_layout()
    return _save(fig, path)


# --------------------------------------------------------------------------- entry point


def write_run_plots(
    rec: Recording,
    field: ObstacleField,
    out_dir: Path,
    *,
    title: str,
    collision_distance_m: float,
    formation_tolerance_m: float,
) -> list[Path]:
    """Write the run's PNG plots into `out_dir` (created if missing); return their paths.

    Files: trajectories_3d.png, trajectories_top.png, min_separation.png,
    obstacle_clearance.png ("no obstacles" when the field is empty), formation_error.png,
    modes.png, stuck_top.png (deploy.plot_outcome).
    """
    from deploy.plot_outcome import plot_stuck_top

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [
        plot_trajectories_3d(rec, field, out_dir / "trajectories_3d.png", title),
        plot_trajectories_top(rec, field, out_dir / "trajectories_top.png", title),
        plot_min_separation(rec, out_dir / "min_separation.png", title, collision_distance_m),
        plot_obstacle_clearance(rec, field, out_dir / "obstacle_clearance.png", title),
        plot_formation_error(rec, out_dir / "formation_error.png", title, formation_tolerance_m),
        plot_modes(rec, out_dir / "modes.png", title),
        plot_stuck_top(rec, field, out_dir / "stuck_top.png", title, formation_tolerance_m),
    ]
