"""Plots of `skyflock paper leader-follower` (deploy.paper_leader): Fig 8 (a, b) the shortest
inter-agent distance over time, (c, d) the trajectories around the obstacle, and the leader-lost
run."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

from protocol.scenario import Controller, ObstacleConfig, ObstacleKind, Scenario  # noqa: E402

__all__ = ["plot_all"]

Rows = list[dict[str, Any]]
TITLES = {
    Controller.LEADER_FOLLOWER: "leader-follower (pilotage)",
    Controller.BOIDS: "the paper's algorithm",
}
COLOURS = {Controller.LEADER_FOLLOWER: "tab:red", Controller.BOIDS: "tab:blue"}


def _boxes(obstacles: tuple[ObstacleConfig, ...]) -> Iterator[ObstacleConfig]:
    for o in obstacles:
        if o.kind == ObstacleKind.UNION:
            yield from _boxes(o.parts)
        elif o.kind == ObstacleKind.BOX:
            yield o


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_distance(rows: Rows, spacing_m: float, path: Path) -> None:
    """Fig 8 (a) and (b): the shortest inter-agent distance over time, one line per seed."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, c in zip(axes, (Controller.LEADER_FOLLOWER, Controller.BOIDS), strict=True):
        for r in rows:
            if r["controller"] != c:
                continue
            y = np.asarray(r["series"]["shortest_m"], dtype=float)
            t = np.arange(y.shape[0]) * r["series"]["dt_s"]
            ax.plot(t, y, lw=0.9, color=COLOURS[c], alpha=0.8, label=f"seed {r['seed']}")
        ax.axhline(spacing_m, color="k", ls="--", lw=0.8, label=f"D = {spacing_m:g} m")
        ax.set_xlabel("time (s)")
        ax.set_title(TITLES[c])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        sec = ax.secondary_yaxis(
            "right", functions=(lambda y: y / spacing_m, lambda d: d * spacing_m)
        )
        sec.set_ylabel("shortest distance / D")
    axes[0].set_ylabel("shortest inter-agent distance (m)")
    _save(fig, path)


def plot_trajectories(rows: Rows, s: Scenario, path: Path) -> None:
    """Fig 8 (c) and (d): seed 0's trajectories near the obstacle, side (x-z) and top (x-y)."""
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    boxes = list(_boxes(s.obstacles))
    xs = [b.centre_m[0] for b in boxes] or [0.0]
    lo, hi = min(xs) - 60.0, max(xs) + 60.0
    for col, c in enumerate((Controller.LEADER_FOLLOWER, Controller.BOIDS)):
        run = next((r for r in rows if r["controller"] == c and r["seed"] == 0), None)
        if run is None:
            continue
        p = np.asarray(run["series"]["positions_m"], dtype=float)  # (F', N, 3)
        for row, (k, name) in enumerate(((2, "z"), (1, "y"))):
            ax = axes[row, col]
            for b in boxes:
                w, h = b.size_m[0], b.size_m[k]
                ax.add_patch(
                    Rectangle(
                        (b.centre_m[0] - w / 2, b.centre_m[k] - h / 2), w, h, color="0.6", alpha=0.6
                    )
                )
            for i in range(p.shape[1]):
                near = (p[:, i, 0] > lo) & (p[:, i, 0] < hi)
                ax.plot(p[near, i, 0], p[near, i, k], lw=0.8)
            ax.set_ylabel(f"{name} (m)")
            ax.set_title(f"{TITLES[c]}: {'side' if k == 2 else 'top'} view")
            ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("x (m)")
        ax.set_xlim(lo, hi)
    _save(fig, path)


def plot_lost(rows: Rows, lost_at_s: float, spacing_m: float, path: Path) -> None:
    """Seed 0 with agent 0 lost: the shortest distance and the mean formation error."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for r in rows:
        if "series" not in r:
            continue
        c = Controller(r["controller"])
        ser = r["series"]
        for ax, key in zip(axes, ("shortest_m", "mean_error_m"), strict=True):
            y = np.asarray(ser[key], dtype=float)
            ax.plot(np.arange(y.shape[0]) * ser["dt_s"], y, color=COLOURS[c], label=TITLES[c])
    for ax, label in zip(
        axes, ("shortest inter-agent distance (m)", "mean formation error (m)"), strict=True
    ):
        ax.axvline(lost_at_s, color="k", ls=":", label="agent 0 lost")
        ax.set_xlabel("time (s)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].axhline(spacing_m, color="k", ls="--", lw=0.8)
    axes[1].set_yscale("symlog", linthresh=1.0)
    axes[1].set_ylim(bottom=0.0)
    _save(fig, path)


def plot_all(fig8: Rows, lost: Rows, s: Scenario, out: Path) -> None:
    from deploy.paper_leader import LOST_AT_S

    d = s.formation.spacing_m
    plot_distance(fig8, d, out / "fig8_distance.png")
    plot_trajectories(fig8, s, out / "fig8_trajectories.png")
    plot_lost(lost, LOST_AT_S, d, out / "leader_lost.png")
