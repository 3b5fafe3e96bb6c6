"""The plots of `skyflock sweep`: each metric against each axis that varies.

One PNG per axis, OUT/sweep-AXIS.png, five panels: success rate, collisions, formation frames,
recovery frames and minimum separation, each the mean over the runs at that axis value (every
other axis and every seed pooled; the minimum separation is the smallest). Runs that did not form
or recover leave those two means; the success panel counts them.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

__all__ = ["plot_sweep"]

_PANELS = (
    ("success", "success rate", "mean"),
    ("collisions", "collisions per run", "mean"),
    ("formation_frames", "formation frames", "mean"),
    ("recovery_frames", "recovery frames", "mean"),
    ("min_separation_m", "min separation (m)", "min"),
)


def _stat(values: list[Any], how: str) -> float:
    v = [float(x) for x in values if x is not None]
    if not v:
        return float("nan")
    return min(v) if how == "min" else sum(v) / len(v)


def plot_sweep(
    out: Path, rows: Sequence[Mapping[str, Any]], axes: Sequence[str], labels: Mapping[str, str]
) -> list[Path]:
    """Write one figure per axis in `axes`; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for axis in axes:
        values = sorted({r[axis] for r in rows}, key=lambda v: (isinstance(v, str), v))
        xs = list(range(len(values))) if isinstance(values[0], str) else values
        fig, panels = plt.subplots(1, len(_PANELS), figsize=(4.0 * len(_PANELS), 3.4))
        for ax, (metric, title, how) in zip(panels, _PANELS, strict=True):
            ys = [_stat([r[metric] for r in rows if r[axis] == v], how) for v in values]
            ax.plot(xs, ys, marker="o")
            ax.set_title(title)
            ax.set_xlabel(labels[axis])
            if isinstance(values[0], str):
                ax.set_xticks(xs, [str(v) for v in values])
            if metric == "success":
                ax.set_ylim(-0.05, 1.05)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        path = out / f"sweep-{axis}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        written.append(path)
    return written
