"""Plots of `skyflock paper`, in the style of the paper's figures (one function per figure)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402

__all__ = ["PLOTTERS"]

from deploy.paper_figures import plot_fig15_separation, plot_figure_ten  # noqa: E402

Rows = list[dict[str, Any]]
COLOURS = {"line": "tab:blue", "circle": "tab:orange", "triangle": "tab:green"}


def _save(fig: Any, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _label(ax: Any, xlabel: str, ylabel: str, title: str) -> None:
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3)


def _time(series: dict[str, Any], key: str) -> tuple[np.ndarray, np.ndarray]:
    y = np.asarray(series[key], dtype=float)
    return np.arange(y.shape[0]) * series["dt_s"], y


def plot_formation(rows: Rows, table: dict[str, Any], out: Path) -> None:
    """Fig 7: frames to form vs number of agents, per shape (median, min-max band); one line
    per slot assignment (`swap/line`: solid, `id/line`: dashed)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for key, t in table.items():
        assignment, _, shape = key.rpartition("/")
        ns = sorted(int(n) for n in t["per_agents"])
        med = [t["per_agents"][n]["median_frames"] for n in ns]
        lo, hi = [], []
        for n in ns:
            f = [
                r["metrics"]["formation_frames"]
                for r in rows
                if r["shape"] == shape
                and r.get("assignment", assignment) == assignment
                and r["agents"] == n
                and r["metrics"]["formation_frames"] is not None
            ]
            lo.append(min(f) if f else np.nan)
            hi.append(max(f) if f else np.nan)
        med_f = [np.nan if m is None else m for m in med]
        style = "o--" if assignment == "id" else "o-"
        ax.plot(ns, med_f, style, color=COLOURS[shape], label=f"{key} (median)")
        if assignment != "id":
            ax.fill_between(ns, lo, hi, color=COLOURS[shape], alpha=0.15)
    ax.axhline(1000, ls="--", c="grey", lw=1, label="paper's bound (1000 frames)")
    _label(
        ax,
        "number of agents N",
        "frames to form (1 frame = 1/50 s)",
        "Formation generation (paper Fig 7), slots by id and by exchange",
    )
    _save(fig, out / "formation_fig7.png")


def _series_rows(rows: Rows, **match: Any) -> Rows:
    return [r for r in rows if "series" in r and all(r.get(k) == v for k, v in match.items())]


def _trajectory_panels(
    rows: Rows,
    out: Path,
    name: str,
    title: str,
    axes: tuple[int, int],
    labels: tuple[str, str],
    every: int = 6,
    obstacles: Any = None,
    equal: bool = True,
) -> None:
    """One panel per row; `obstacles` (an ObstacleField) drawn as the bounds of their parts."""
    fig, axs = plt.subplots(1, len(rows), figsize=(5 * len(rows), 4.5), squeeze=False)
    for ax, r in zip(axs[0], rows, strict=True):
        if obstacles is not None:
            for part in obstacles.convex_parts().obstacles:
                lo, hi = part.bounds()
                a, b = axes
                ax.add_patch(
                    Rectangle(
                        (lo[a], lo[b]), hi[a] - lo[a], hi[b] - lo[b], color="0.6", alpha=0.6, lw=0
                    )
                )
        pos = np.asarray(r["series"]["positions_m"])  # every 10th frame
        for i in range(pos.shape[1]):
            ax.plot(pos[:, i, axes[0]], pos[:, i, axes[1]], lw=0.6)
        for k in range(0, pos.shape[0], every):  # every 60 frames, as in the paper
            ax.plot(pos[k, :, axes[0]], pos[k, :, axes[1]], ".", c="k", ms=2)
        ax.set_title(r.get("shape", ""))
        ax.set_xlabel(labels[0])
        ax.set_ylabel(labels[1])
        if equal:
            ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle(title)
    _save(fig, out / name)


def plot_figure_eight(rows: Rows, table: dict[str, Any], out: Path) -> None:
    srows = _series_rows(rows)
    _trajectory_panels(
        srows,
        out,
        "figure_eight_fig9.png",
        "Figure-eight, snapshots every 60 frames (paper Fig 9)",
        (0, 1),
        ("x east (m)", "y north (m)"),
    )
    plot_figure_ten(srows, out)
    fig, ax = plt.subplots(figsize=(8, 4))
    for r in srows:
        t, y = _time(r["series"], "min_separation_m")
        ax.plot(t, y, color=COLOURS[r["shape"]], label=r["shape"])
    _label(
        ax,
        "time (s)",
        "shortest inter-agent distance (m)",
        "Figure-eight: shortest distance between agents (paper Fig 11)",
    )
    _save(fig, out / "figure_eight_fig11.png")


def plot_obstacles(rows: Rows, table: dict[str, Any], out: Path) -> None:
    from protocol.scenario_file import load_scenario
    from world.obstacles import ObstacleField

    for name, fig_no in (("cross", "13"), ("cross-upright", "13"), ("obstacles", "14")):
        srows = _series_rows(rows, scenario=name)
        field = ObstacleField.from_configs(load_scenario(name).obstacles)
        _trajectory_panels(
            srows,
            out,
            f"obstacles_{name}_side_fig{fig_no}.png",
            f"{name}: side view (paper Fig {fig_no})",
            (0, 2),
            ("x east (m)", "z up (m)"),
            every=10**9,
            obstacles=field,
            equal=False,
        )
        _trajectory_panels(
            srows,
            out,
            f"obstacles_{name}_top_fig{fig_no}.png",
            f"{name}: top view (paper Fig {fig_no})",
            (0, 1),
            ("x east (m)", "y north (m)"),
            every=10**9,
            obstacles=field,
        )
    fig, ax = plt.subplots(figsize=(8, 4))
    for r in _series_rows(rows, scenario="obstacles"):
        t, y = _time(r["series"], "clearance_m")
        ax.plot(t, y, color=COLOURS[r["shape"]], label=r["shape"])
    ax.axhline(0, c="r", lw=1, ls="--", label="contact")
    ax.set_ylim(bottom=min(-0.5, ax.get_ylim()[0]), top=20)
    _label(
        ax,
        "time (s)",
        "shortest agent-obstacle distance (m)",
        "Several obstacles: shortest agent-obstacle distance (paper Fig 15)",
    )
    _save(fig, out / "obstacles_fig15.png")
    plot_fig15_separation(_series_rows(rows, scenario="obstacles"), out)


def plot_recovery(rows: Rows, table: dict[str, Any], out: Path) -> None:
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for shape, t in table.items():
        ns = sorted(int(n) for n in t["per_agents"])
        y = [t["per_agents"][n]["trimmed_mean_frames"] for n in ns]
        ax.plot(
            ns, [np.nan if v is None else v for v in y], "o-", color=COLOURS[shape], label=shape
        )
    ax.axhline(65, ls="--", c="grey", lw=1, label="paper's bound (65 frames)")
    _label(
        ax,
        "number of agents N",
        "recovery frames (trimmed mean of 8 of 10)",
        "Formation recovery after the cross (paper Fig 17)",
    )
    _save(fig, out / "recovery_fig17.png")
    gap_rows = [r for r in rows if r.get("gap")]
    if not gap_rows:
        return
    s = gap_rows[0]["series"]
    t, per_axis = _time(s, "gap_abs_mean_m")
    _, overall = _time(s, "gap_norm_mean_m")
    fig, axs = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for k, lab in enumerate("xyz"):
        axs[0].plot(t, per_axis[:, k], label=f"{lab} axis")
    axs[0].set_ylabel("mean |gap| (m)")
    axs[0].set_title("10-agent line: recovery gap per axis (paper Fig 18)")
    axs[0].legend()
    axs[1].plot(t, overall, c="k")
    axs[1].set_ylabel("mean |gap| (m)")
    axs[1].set_xlabel("time (s)")
    axs[1].set_title("overall recovery gap (paper Fig 19)")
    for ax in axs:
        ax.grid(alpha=0.3)
    _save(fig, out / "recovery_fig18_19.png")


def plot_wind(rows: Rows, table: dict[str, Any], out: Path) -> None:
    fig, axs = plt.subplots(2, 1, figsize=(9, 6))
    ref = None
    for r in rows:
        pos = np.asarray(r["series"]["mean_pos_m"])
        if r["wind"] == "none":
            ref = pos
        axs[0].plot(pos[:, 0], pos[:, 1], label=r["wind"])
    for r in rows:
        pos = np.asarray(r["series"]["mean_pos_m"])
        if ref is not None:
            n = min(len(pos), len(ref))
            t = np.arange(n) * r["series"]["dt_s"]
            axs[1].plot(t, pos[:n, 1] - ref[:n, 1], label=r["wind"])
    axs[0].set_xlabel("x east (m)")
    axs[0].set_ylabel("y north (m)")
    axs[0].set_title("Line formation in crosswind: mean trajectory (paper Fig 20, top)")
    axs[1].set_xlabel("time (s)")
    axs[1].set_ylabel("deviation from no wind (m)")
    axs[1].set_title("deviation along the wind axis (paper Fig 20, bottom)")
    for ax in axs:
        ax.legend()
        ax.grid(alpha=0.3)
    _save(fig, out / "wind_fig20.png")


PLOTTERS: dict[str, Callable[[Rows, dict[str, Any], Path], None]] = {
    "formation": plot_formation,
    "figure-eight": plot_figure_eight,
    "obstacles": plot_obstacles,
    "recovery": plot_recovery,
    "wind": plot_wind,
}
