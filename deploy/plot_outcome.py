"""How a run ended, drawn: the top view with every stuck agent marked where it was stuck.

`stuck_top.png`: each agent's path in grey, obstacle footprints, and for every agent world.stuck
reports a red cross at the mean position of its longest stuck episode, labelled with the agent and
the episode's length. The title says whether the swarm arrived.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np

from deploy.plot_obstacles import footprint_patches
from world.obstacles import ObstacleField
from world.recording import Recording
from world.stuck import stuck_agents

__all__ = ["plot_stuck_top"]

_DPI = 120
_MAX_LINE_POINTS = 1500


def plot_stuck_top(
    rec: Recording, field: ObstacleField, path: Path, title: str, formation_tolerance_m: float
) -> Path:
    """Write the top view with stuck agents marked (see the module docstring); return `path`."""
    stuck = stuck_agents(rec, formation_tolerance_m)
    pos = np.where(rec.alive[:, :, None], rec.positions_m, np.nan)
    stride = max(1, -(-pos.shape[0] // _MAX_LINE_POINTS))
    fig, ax = plt.subplots(figsize=(10, 7))
    try:
        for obstacle in field.obstacles:
            for patch in footprint_patches(obstacle):
                ax.add_patch(patch)
        for i in range(rec.agents):
            ax.plot(pos[::stride, i, 0], pos[::stride, i, 1], color="gray", lw=0.6, alpha=0.6)
        end = rec.meta.get("route_end_m")
        if end is not None:
            ax.plot(end[0], end[1], marker="*", color="tab:green", ms=14, ls="", label="route end")
        for k, a in enumerate(stuck):
            ax.plot(
                a.at_m[0],
                a.at_m[1],
                marker="x",
                color="tab:red",
                ms=10,
                mew=2,
                ls="",
                label="stuck (longest episode)" if k == 0 else None,
            )
            ax.annotate(
                f"{a.agent}: {a.longest_s:.0f} s",
                a.at_m[:2],
                textcoords="offset points",
                xytext=(5, 5),
                fontsize=8,
                color="tab:red",
            )
        verdict = f"{len(stuck)} stuck agents" if stuck else "no stuck agents"
        ax.set_title(f"{title}\n{verdict}")
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.autoscale_view()
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize=8)
        fig.savefig(path, dpi=_DPI, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path
