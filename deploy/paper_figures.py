"""The paper's figures and checks that `skyflock paper`'s five experiments leave out.

| experiment      | paper       | what it flies and writes                                     |
|-----------------|-------------|--------------------------------------------------------------|
| form-up         | Figs 4-6    | 9 agents per shape from a random start; snapshots at the     |
|                 |             | start, 1/3 and 2/3 of the formation time and at completion   |
| recovery-shapes | Figs 16, 19 | 10 agents per shape through the recovery cross: trajectories |
|                 |             | around it, the gap 150 frames after the last agent left it   |
| braking         | Fig 17      | recovery with braking at several decelerations: what it buys |
|                 |             | (collisions, clearance, separation) and costs (frames)       |

Fig 10 (the figure-eight's formation snapshots) and Fig 15's inter-agent distance curve are
drawn by the `figure-eight` and `obstacles` experiments with the plotters below; the trend of
Fig 17 (circle recovery grows with N) is `growth_trend`, in the `recovery` table.

Also here: the options that make a sweep affordable, `cap_duration` (a cap on every run's
simulated time) and `select_agents` (only some N of a sweep). A capped run that has not formed
or recovered by the cap counts as not formed or not recovered; tables state the cap.

About 500 lines, over the house limit: each of the three experiments is its jobs, its table and
its plot, which read each other's keys, and kept side by side they stay in step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from deploy.paper import (
    EXPERIMENTS,
    PAPER_RESULTS,
    SHAPES,
    Experiment,
    Job,
    _stop,
    trimmed_mean,
)
from protocol.errors import ConfigError
from protocol.scenario import Scenario
from protocol.scenario_file import load_scenario, with_overrides

__all__ = [
    "GAP_AFTER_FRAMES",
    "GAP_ZERO_M",
    "cap_duration",
    "gap_check",
    "growth_trend",
    "select_agents",
    "snapshot_frames",
]

Rows = list[dict[str, Any]]

# Fig 19: "near 0 after about 150 frames"; "near 0" read as a mean gap under a tenth of the
# 1 m formation tolerance.
GAP_AFTER_FRAMES = 150
GAP_ZERO_M = 0.1
BRAKE_ACCELS_M_S2 = (0.0, 2.0, 4.0, 6.0, 10.0)
BRAKING_COUNTS = (4, 10, 16)


# Options ----------------------------------------------------------------------------------
def cap_duration(s: Scenario, max_duration_s: float | None) -> Scenario:
    """`s` with its run ending at `max_duration_s` of simulated time at the latest (a cap never
    lengthens a run). None leaves `s` as it is."""
    if max_duration_s is None:
        return s
    if not (isinstance(max_duration_s, int | float) and math.isfinite(max_duration_s)) or (
        max_duration_s <= 0
    ):
        raise ConfigError("paper.max_duration_s", "a positive number of seconds", max_duration_s)
    if max_duration_s >= s.run.max_duration_s:
        return s
    return replace(s, run=replace(s.run, max_duration_s=float(max_duration_s)))


def select_agents(jobs: list[Job], agents: Sequence[int] | None) -> list[Job]:
    """The jobs of a sweep over N whose N is in `agents`; jobs without an N (and Fig 19's gap
    run, which is the 10-agent line whatever the sweep) are kept. None keeps every job."""
    if agents is None:
        return jobs
    for n in agents:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError("paper.agents", "numbers of agents >= 1", n)
    keep = set(agents)
    return [j for j in jobs if "agents" not in j.key or j.key.get("gap") or j.key["agents"] in keep]


# Checks -----------------------------------------------------------------------------------
def growth_trend(per_n: dict[int, float | None]) -> dict[str, Any] | None:
    """How a value grows with N (Fig 17: "circle recovery grows with N"): the least-squares
    slope (per agent), the Pearson r and the Spearman rank correlation of the points that have a
    value. None with fewer than three points."""
    pts = sorted((int(n), float(v)) for n, v in per_n.items() if v is not None)
    if len(pts) < 3:
        return None
    n = np.array([p[0] for p in pts], dtype=float)
    y = np.array([p[1] for p in pts], dtype=float)
    slope, intercept = np.polyfit(n, y, 1)

    def corr(a: np.ndarray, b: np.ndarray) -> float | None:
        if np.std(a) == 0 or np.std(b) == 0:
            return None
        return float(np.corrcoef(a, b)[0, 1])

    def ranks(a: np.ndarray) -> np.ndarray:  # average ranks of ties
        order = np.argsort(a, kind="stable")
        r = np.empty(len(a))
        r[order] = np.arange(len(a), dtype=float)
        for v in np.unique(a):
            r[a == v] = r[a == v].mean()
        return r

    return {
        "points": len(pts),
        "slope_frames_per_agent": float(slope),
        "intercept_frames": float(intercept),
        "pearson_r": corr(n, y),
        "spearman_rho": corr(ranks(n), ranks(y)),
    }


def gap_check(gap_m: Sequence[float], left_frame: int | None) -> dict[str, Any]:
    """Fig 19's claim on one run: `gap_m` is the mean distance of the agents from their ideal
    positions per frame, `left_frame` the frame the last agent left the obstacle's boundary.
    Gives the gap then and GAP_AFTER_FRAMES later, and the frames from leaving until the gap is
    first under GAP_ZERO_M (None: never in the run)."""
    g = np.asarray(gap_m, dtype=float)
    if left_frame is None or not 0 <= left_frame < len(g):
        return {"gap_at_leave_m": None, "gap_after_m": None, "frames_to_zero": None}
    after = left_frame + GAP_AFTER_FRAMES
    below = np.flatnonzero(g[left_frame:] < GAP_ZERO_M)
    return {
        "gap_at_leave_m": float(g[left_frame]),
        "gap_after_m": float(g[after]) if after < len(g) else None,
        "frames_to_zero": int(below[0]) if below.size else None,
    }


def snapshot_frames(formation_frames: int) -> list[int]:
    """Figs 4-6's four time nodes: the start, a third and two thirds of the formation time, and
    the frame the formation completes."""
    f = int(formation_frames)
    return [0, round(f / 3), round(2 * f / 3), f]


# form-up (Figs 4-6) -----------------------------------------------------------------------
def _formup_extra(run: Any) -> dict[str, Any]:
    rec = run.recording
    last = rec.positions_m.shape[0] - 1
    frames = snapshot_frames(last)
    return {
        "frames": frames,
        "positions_m": rec.positions_m[frames].tolist(),
        "ideal_m": rec.ideal_m[frames].tolist(),
        "dt_s": float(rec.dt_s),
    }


def formup_jobs(seeds: int) -> list[Job]:
    base = _stop(load_scenario("formation"), stop_on_formation=True)
    return [
        Job(
            {"shape": str(shape), "seed": seed},  # N is fixed (9): not a sweep over N
            with_overrides(base, agents=9, shape=str(shape), seed=seed),
            extra=_formup_extra if seed == 0 else None,
        )
        for shape in SHAPES
        for seed in range(seeds)
    ]


def formup_table(rows: Rows) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for shape in SHAPES:
        rs = [r for r in rows if r["shape"] == shape]
        ok = [r["metrics"]["formation_frames"] for r in rs]
        ok = [f for f in ok if f is not None]
        snap = next((r["extra"]["frames"] for r in rs if "extra" in r), None)
        out[str(shape)] = {
            "runs": len(rs),
            "formed": len(ok),
            "median_frames": float(np.median(ok)) if ok else None,
            "snapshot_frames_seed0": snap,
        }
    return out


def plot_formup(rows: Rows, table: dict[str, Any], out: Path) -> None:
    """Figs 4-6: one figure per shape, the swarm at the four time nodes (top view)."""
    from deploy.paper_plots import _save, plt

    for fig_no, shape in zip((4, 5, 6), SHAPES, strict=True):
        r = next((r for r in rows if r["shape"] == shape and "extra" in r), None)
        if r is None:
            continue
        e = r["extra"]
        pos, ideal = np.asarray(e["positions_m"]), np.asarray(e["ideal_m"])
        formed = r["metrics"]["formation_frames"] is not None
        fig, axs = plt.subplots(1, 4, figsize=(12, 3.8), sharex=True, sharey=True)
        names = ("start", "1/3 of the time", "2/3 of the time", "formed" if formed else "end")
        for k, ax in enumerate(axs):
            ax.plot(ideal[k, :, 0], ideal[k, :, 1], "x", c="0.5", ms=5, label="ideal")
            ax.plot(pos[k, :, 0], pos[k, :, 1], "o", c="tab:blue", ms=4, label="agent")
            ax.set_title(f"{names[k]}: frame {e['frames'][k]}", fontsize=9)
            ax.set_xlabel("x east (m)")
            ax.set_aspect("equal", adjustable="box")
            ax.grid(alpha=0.3)
        axs[0].set_ylabel("y north (m)")
        axs[0].legend(fontsize=7)
        fig.suptitle(f"9 agents, {shape}: generation of the formation (paper Fig {fig_no})")
        _save(fig, out / f"formup_fig{fig_no}_{shape}.png")


# recovery-shapes (Figs 16, 19) ------------------------------------------------------------
def _recovery_extra(run: Any) -> dict[str, Any]:
    rec = run.recording
    gap = np.linalg.norm(rec.ideal_m - rec.positions_m, axis=-1).mean(axis=1)
    return {"gap_norm_mean_m": gap.tolist()}


def recovery_shapes_jobs(seeds: int) -> list[Job]:
    base = load_scenario("recovery")
    base = replace(base, run=replace(base.run, stop_on_arrival=False, max_duration_s=60.0))
    return [
        Job(
            {"shape": str(shape), "seed": seed},  # N is fixed (10): not a sweep over N
            with_overrides(base, shape=str(shape), seed=seed),
            series=seed == 0,
            extra=_recovery_extra,
        )
        for shape in SHAPES
        for seed in range(seeds)
    ]


def _left_frame(m: dict[str, Any]) -> int | None:
    enc = m["recovery_frames"]
    return int(enc[0]["end_frame"]) if enc else None


def recovery_shapes_table(rows: Rows) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for shape in SHAPES:
        rs = [r for r in rows if r["shape"] == shape]
        checks = [gap_check(r["extra"]["gap_norm_mean_m"], _left_frame(r["metrics"])) for r in rs]
        rec = [e["recovery_frames"] for r in rs for e in r["metrics"]["recovery_frames"][:1]]
        after = [c["gap_after_m"] for c in checks if c["gap_after_m"] is not None]
        zero = [c["frames_to_zero"] for c in checks if c["frames_to_zero"] is not None]
        out[str(shape)] = {
            "runs": len(rs),
            "recovery_frames": rec,
            "gap_at_leave_m_max": max(
                (c["gap_at_leave_m"] for c in checks if c["gap_at_leave_m"] is not None),
                default=None,
            ),
            f"gap_after_{GAP_AFTER_FRAMES}_frames_m_max": max(after, default=None),
            f"gap_after_{GAP_AFTER_FRAMES}_frames_m_median": (
                float(np.median(after)) if after else None
            ),
            f"frames_to_gap_under_{GAP_ZERO_M}_m": zero,
            "never_under": len(rs) - len(zero),
            "collisions": sum(r["metrics"]["collisions"]["total"] for r in rs),
        }
    return out


def plot_recovery_shapes(rows: Rows, table: dict[str, Any], out: Path) -> None:
    """Fig 16: per shape, the trajectories around the cross (side and top view, the formation
    every 60 frames); and Fig 19 per shape: the gap against the frames since leaving."""
    from deploy.paper_plots import COLOURS, _save, plt
    from world.obstacles import ObstacleField

    srows = [r for r in rows if "series" in r]
    if not srows:
        return
    field = ObstacleField.from_configs(load_scenario("recovery").obstacles)
    fig, axs = plt.subplots(2, len(srows), figsize=(4.6 * len(srows), 6.4), squeeze=False)
    for col, r in enumerate(srows):
        pos = np.asarray(r["series"]["positions_m"])  # every 10th frame
        left = _left_frame(r["metrics"]) or 0
        start = r["metrics"]["recovery_frames"][0]["start_frame"] if left else 0
        lo_f, hi_f = max(0, start - 300) // 10, (left + 300) // 10 + 1
        for row, (a, b, lab) in enumerate(((0, 2, "z up (m)"), (0, 1, "y north (m)"))):
            ax = axs[row][col]
            for part in field.convex_parts().obstacles:
                lo, hi = part.bounds()
                ax.add_patch(
                    plt.Rectangle(
                        (lo[a], lo[b]), hi[a] - lo[a], hi[b] - lo[b], color="0.6", alpha=0.6, lw=0
                    )
                )
            seg = pos[lo_f:hi_f]
            for i in range(seg.shape[1]):
                ax.plot(seg[:, i, a], seg[:, i, b], lw=0.6)
            for k in range(0, seg.shape[0], 6):
                ax.plot(seg[k, :, a], seg[k, :, b], ".", c="k", ms=2.5)
            ax.set_xlabel("x east (m)")
            ax.set_ylabel(lab)
            ax.grid(alpha=0.3)
        axs[0][col].set_title(f"{r['shape']}: side view")
        axs[1][col].set_title(f"{r['shape']}: top view")
        axs[1][col].set_aspect("equal", adjustable="datalim")
    fig.suptitle("10 agents through the cross: formation trajectories (paper Fig 16)")
    _save(fig, out / "recovery_shapes_fig16.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    for r in srows:
        leave = _left_frame(r["metrics"])
        if leave is None:
            continue
        g = np.asarray(r["extra"]["gap_norm_mean_m"])[leave : leave + 400]
        ax.plot(np.arange(len(g)), g, color=COLOURS[r["shape"]], label=r["shape"])
    ax.axvline(GAP_AFTER_FRAMES, c="grey", ls="--", lw=1, label=f"{GAP_AFTER_FRAMES} frames")
    ax.axhline(GAP_ZERO_M, c="r", ls=":", lw=1, label=f"{GAP_ZERO_M} m")
    ax.set_xlabel("frames since the last agent left the cross's boundary")
    ax.set_ylabel("mean |gap| (m)")
    ax.set_title("Overall recovery gap per shape, 10 agents (paper Fig 19)")
    ax.legend()
    ax.grid(alpha=0.3)
    _save(fig, out / "recovery_shapes_fig19.png")


# braking (the recovery trade-off) ---------------------------------------------------------
def braking_jobs(seeds: int) -> list[Job]:
    base = _stop(load_scenario("recovery"), stop_after_recovery=True)
    jobs = []
    for b in BRAKE_ACCELS_M_S2:
        for shape in SHAPES:
            for n in BRAKING_COUNTS:
                for seed in range(seeds):
                    s = with_overrides(base, agents=n, shape=str(shape), seed=seed)
                    s = replace(s, algorithm=replace(s.algorithm, brake_accel_m_s2=b))
                    key = {"brake_accel_m_s2": b, "shape": str(shape), "agents": n, "seed": seed}
                    jobs.append(Job(key, s))
    return jobs


def braking_table(rows: Rows) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for b in sorted({r["brake_accel_m_s2"] for r in rows}):
        rs = [r for r in rows if r["brake_accel_m_s2"] == b]
        means, worst, missing = [], [], 0
        for shape in SHAPES:
            for n in sorted({r["agents"] for r in rs}):
                vals = []
                for r in rs:
                    if r["shape"] != shape or r["agents"] != n:
                        continue
                    enc = r["metrics"]["recovery_frames"]
                    f = enc[-1]["recovery_frames"] if enc else None
                    if f is None:
                        missing += 1
                    else:
                        vals.append(f)
                m = trimmed_mean(vals)
                if m is not None:
                    means.append(m)
                    worst.append(max(vals))
        clr = [r["metrics"]["min_obstacle_clearance_m"] for r in rs]
        out[f"brake {b:g} m/s^2"] = {
            "runs": len(rs),
            "configs": len(means),
            "trimmed_mean_frames_range": [min(means), max(means)] if means else None,
            "median_of_trimmed_means": float(np.median(means)) if means else None,
            "configs_in_20_40": sum(20 <= m <= 40 for m in means),
            "configs_under_65": sum(m < 65 for m in means),
            "worst_run_frames": max(worst, default=None),
            "not_recovered": missing,
            "collisions": sum(r["metrics"]["collisions"]["total"] for r in rs),
            "runs_with_collisions": sum(r["metrics"]["collisions"]["total"] > 0 for r in rs),
            "min_separation_m": min(r["metrics"]["min_separation_m"] for r in rs),
            "min_obstacle_clearance_m": min((c for c in clr if c is not None), default=None),
        }
    return out


def plot_braking(rows: Rows, table: dict[str, Any], out: Path) -> None:
    """Recovery frames against minimum separation and clearance, one point per deceleration."""
    from deploy.paper_plots import _save, plt

    keys = list(table)
    b = [float(k.split()[1]) for k in keys]
    fig, axs = plt.subplots(1, 2, figsize=(10, 4))
    med = [table[k]["median_of_trimmed_means"] for k in keys]
    axs[0].plot(b, [np.nan if v is None else v for v in med], "o-", label="median trimmed mean")
    axs[0].axhspan(20, 40, color="tab:green", alpha=0.15, label="paper: 20-40")
    axs[0].axhline(65, c="grey", ls="--", lw=1, label="paper's bound (65)")
    axs[0].set_xlabel("braking deceleration (m/s^2; 0: off)")
    axs[0].set_ylabel("recovery frames")
    axs[0].set_title("What braking costs")
    axs[1].plot(b, [table[k]["min_separation_m"] for k in keys], "o-", label="min separation")
    axs[1].plot(
        b,
        [
            np.nan
            if table[k]["min_obstacle_clearance_m"] is None
            else table[k]["min_obstacle_clearance_m"]
            for k in keys
        ],
        "s-",
        label="min obstacle clearance",
    )
    axs[1].axhline(1.0, c="r", ls=":", lw=1, label="collision (1 m)")
    axs[1].set_xlabel("braking deceleration (m/s^2; 0: off)")
    axs[1].set_ylabel("m")
    axs[1].set_title("What braking buys")
    for ax in axs:
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    _save(fig, out / "braking_recovery.png")


# Plots the five experiments call ----------------------------------------------------------
def plot_figure_ten(srows: Rows, out: Path) -> None:
    """Fig 10: the formation along the figure-eight, every 10 s, per shape (top view), and the
    snapshots after the formation first completed overlaid in the formation's own frame
    (centred on the agents' mean, x along its direction of travel, while it travels at 1 m/s
    or more)."""
    from deploy.paper_plots import COLOURS, _save, plt

    if not srows:
        return
    fig, axs = plt.subplots(2, len(srows), figsize=(4.6 * len(srows), 8), squeeze=False)
    for col, r in enumerate(srows):
        pos = np.asarray(r["series"]["positions_m"])  # every 10th frame
        every = max(1, int(round(10.0 / (10 * r["series"]["dt_s"]))))
        top, own = axs[0][col], axs[1][col]
        c = COLOURS[r["shape"]]
        formed = r["metrics"]["formation_frames"]
        for k in range(0, pos.shape[0], every):
            p = pos[k]
            top.plot(p[:, 0], p[:, 1], ".", c="k", ms=2.5)
            if formed is not None and 10 * k >= formed and 0 < k < pos.shape[0] - 1:
                heading = pos[k + 1].mean(axis=0) - pos[k - 1].mean(axis=0)
                if np.hypot(heading[0], heading[1]) < 20 * r["series"]["dt_s"]:  # < 1 m/s
                    continue  # at rest: no direction of travel
                h = math.atan2(heading[1], heading[0])
                rel = p[:, :2] - p[:, :2].mean(axis=0)
                rot = np.array([[math.cos(-h), -math.sin(-h)], [math.sin(-h), math.cos(-h)]])
                q = rel @ rot.T
                own.plot(q[:, 0], q[:, 1], ".", c=c, ms=3, alpha=0.5)
        top.set_title(f"{r['shape']}: every 10 s")
        top.set_xlabel("x east (m)")
        top.set_ylabel("y north (m)")
        own.set_title(f"{r['shape']}: snapshots once formed, formation frame")
        own.set_xlabel("along travel (m)")
        own.set_ylabel("across (m)")
        for ax in (top, own):
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
    fig.suptitle("Figure-eight: the formations along the route (paper Fig 10)")
    _save(fig, out / "figure_eight_fig10.png")


def plot_fig15_separation(srows: Rows, out: Path) -> None:
    """Fig 15 as its caption reads: the shortest distance between agents over time."""
    from deploy.paper_plots import COLOURS, _label, _save, _time, plt

    if not srows:
        return
    fig, ax = plt.subplots(figsize=(8, 4))
    for r in srows:
        t, y = _time(r["series"], "min_separation_m")
        ax.plot(t, y, color=COLOURS[r["shape"]], label=r["shape"])
    ax.axhline(1.0, c="r", lw=1, ls="--", label="collision (1 m)")
    _label(
        ax,
        "time (s)",
        "shortest inter-agent distance (m)",
        "Several obstacles: shortest distance between agents (paper Fig 15, caption)",
    )
    _save(fig, out / "obstacles_fig15_separation.png")


PAPER_RESULTS.update(
    {
        "form-up": "9 agents from a random start form each shape (snapshots at the start, 1/3, "
        "2/3 of the formation time and at completion)",
        "recovery-shapes": "agents break formation at the obstacle and recover after it (Fig 16); "
        "10-agent line gap near 0 after about 150 frames (Fig 19)",
        "braking": "recovery mostly 20-40 frames, always under 65 (line and triangle)",
    }
)
EXPERIMENTS.update(
    {
        "form-up": Experiment(formup_jobs, formup_table, plot_formup),
        "recovery-shapes": Experiment(
            recovery_shapes_jobs, recovery_shapes_table, plot_recovery_shapes
        ),
        "braking": Experiment(braking_jobs, braking_table, plot_braking, presets=False),
    }
)
