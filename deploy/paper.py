"""`skyflock paper EXPERIMENT`: the paper's experiments (section 5), run on the in-process backend.

Each experiment writes `OUT/EXPERIMENT.json` (settings, one row per run, the summary table) and
PNG plots in the style of the paper's figures, and prints its table beside the paper's stated
results (docs/results.md). Runs are spread over the machine's cores, one process per run.

| experiment    | paper          | what is varied                                                |
|---------------|----------------|---------------------------------------------------------------|
| formation     | Fig 7          | N = 3..18 x shapes x seeds x slot assignment; frames to form, |
|               |                | and the time over the bottleneck-assignment bound             |
| figure-eight  | Figs 9-11      | the three shapes along two circles of radius 65 m             |
| obstacles     | Figs 13-15     | the three shapes through the cross, and through several       |
| recovery      | Figs 17-19     | N = 3..18 x shapes x seeds; frames to re-form after the cross  |
| wind          | Fig 20         | line formation, no wind and the paper's two Perlin winds      |

deploy.paper_figures adds the figures and checks these leave out (Figs 4-6, 16, 19's check, the
braking trade-off) and the options that make a sweep affordable (`jobs`, `max_duration_s`,
`agents`); it registers its experiments here when this module is imported.
`leader-follower` (Fig 8, the leader-follower baseline against the algorithm) is
deploy.paper_leader; `all` does not include it.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from deploy.outputs import fly, scenario_metrics
from deploy.progress import map_with_progress
from protocol.errors import ConfigError
from protocol.scenario import Scenario, Shape, SlotAssignment, WindConfig
from protocol.scenario_file import load_scenario, with_overrides

__all__ = ["EXPERIMENTS", "PAPER_RESULTS", "run_experiments", "trimmed_mean"]

SHAPES = (Shape.LINE, Shape.CIRCLE, Shape.TRIANGLE)
COUNTS = tuple(range(3, 19))
# Fig 7 is flown with both: the paper's slots by id and the agents' own exchanges.
ASSIGNMENTS = (SlotAssignment.ID.value, SlotAssignment.SWAP.value)
# The cross as shipped (a plate lying on the path), the paper's own axis reading of it (y up: a
# sheet standing beside the path), and several obstacles.
OBSTACLE_SCENARIOS = ("cross", "cross-upright", "obstacles")

PAPER_RESULTS: dict[str, str] = {
    "formation": "line fastest, then circle, triangle far slower; mostly below 1000 frames; "
    "triangle fast only for complete layers (N = 3, 9, 18)",
    "figure-eight": "minimum inter-agent distance 6.2, all three shapes, no jitter",
    "obstacles": "minimum agent-obstacle distance greater than 0",
    "recovery": "line and triangle always under 65 frames, mostly 20-40; circle grows with N; "
    "10-agent line gap near 0 after about 150 frames",
    "wind": "largest deviation in the second segment, nearly gone by the fourth",
}


@dataclass(frozen=True)
class Job:
    """One run: a scenario, and what to keep of it besides the metrics."""

    key: dict[str, Any]
    scenario: Scenario
    series: bool = False
    # What else to keep of the run (a module-level function of it, so that a job pickles).
    extra: Callable[[Any], dict[str, Any]] | None = None


def trimmed_mean(values: Sequence[float]) -> float | None:
    """The paper's statistic: drop the highest and the lowest value, average the rest."""
    v = sorted(values)
    if len(v) >= 3:
        v = v[1:-1]
    return float(np.mean(v)) if v else None


def _run_job(job: Job) -> dict[str, Any]:
    run = fly(job.scenario)
    m = scenario_metrics(run)
    row: dict[str, Any] = {**job.key, "metrics": m}
    if job.series:
        rec = run.recording
        from world.metrics import clearance_series, separation_series

        gap = rec.ideal_m - rec.positions_m
        row["series"] = {
            "dt_s": rec.dt_s,
            "min_separation_m": separation_series(rec).tolist(),
            "clearance_m": clearance_series(rec, run.field).tolist() if len(run.field) else [],
            "gap_abs_mean_m": np.abs(gap).mean(axis=1).tolist(),
            "gap_norm_mean_m": np.linalg.norm(gap, axis=-1).mean(axis=1).tolist(),
            "mean_pos_m": rec.positions_m.mean(axis=1).tolist(),
            "positions_m": rec.positions_m[::10].tolist(),
            "modes": rec.modes[::10].tolist(),
        }
    if job.extra is not None:
        row["extra"] = job.extra(run)
    return row


def _run_all(
    jobs: list[Job], label: str, quiet: bool, workers: int | None = None
) -> list[dict[str, Any]]:
    workers = max(1, min(len(jobs), workers or os.cpu_count() or 1))
    return map_with_progress(_run_job, jobs, label, quiet, workers)


def _stop(s: Scenario, **flags: bool) -> Scenario:
    return replace(s, run=replace(s.run, stop_on_arrival=False, **flags))


# Experiments ------------------------------------------------------------------------------
def _sweep(base: Scenario, seeds: int) -> list[Job]:
    """Every shape x N = 3..18 x seed of `base` (Figs 7 and 17)."""
    return [
        Job(
            {"shape": str(shape), "agents": n, "seed": seed},
            with_overrides(base, agents=n, shape=str(shape), seed=seed),
        )
        for shape in SHAPES
        for n in COUNTS
        for seed in range(seeds)
    ]


def _counts(rows: list[dict[str, Any]]) -> list[int]:
    """The N of a sweep's rows (all of COUNTS unless the run selected some)."""
    return sorted({int(r["agents"]) for r in rows if not r.get("gap")})


def formation_jobs(seeds: int) -> list[Job]:
    """Fig 7's sweep once per slot assignment (`ASSIGNMENTS`), each run with its bound."""
    base = _stop(load_scenario("formation"), stop_on_formation=True)
    return [
        replace(
            j,
            key={"assignment": a, **j.key},
            scenario=_with_assignment(j.scenario, a),
            extra=formation_bound,
        )
        for a in ASSIGNMENTS
        for j in _sweep(base, seeds)
    ]


def _with_assignment(s: Scenario, assignment: str) -> Scenario:
    return replace(s, algorithm=replace(s.algorithm, slot_assignment=SlotAssignment(assignment)))


def formation_bound(run: Any) -> dict[str, float | None]:
    """The run's bottleneck-assignment bound (docs/algorithm.md, "Slot assignment"): from its
    start positions to its final slots (the ideal positions when the formation first
    completes), the assignment of the one to the other that minimises the largest distance, and
    the least time to fly that distance less the formation tolerance, rest to rest at the
    vehicle's limits (`algorithm.v_max_m_s`, `vehicle.max_accel_m_s2`). None if it never formed."""
    from deploy.slot_bound import bottleneck_assignment, rest_to_rest_s
    from world.metrics import formation_complete_series

    s: Scenario = run.scenario
    rec = run.recording
    tol = s.algorithm.formation_tolerance_m
    done = np.flatnonzero(formation_complete_series(rec, tol))
    if done.size == 0:
        return {"bottleneck_m": None, "bound_s": None, "own_worst_m": None}
    start, final = rec.positions_m[0], rec.ideal_m[int(done[0])]
    _, worst_m = bottleneck_assignment(start, final)
    limits = (s.algorithm.v_max_m_s, s.vehicle.max_accel_m_s2, tol)
    return {
        "bottleneck_m": worst_m,
        "bound_s": float(rest_to_rest_s(worst_m, *limits)),
        "own_worst_m": float(np.linalg.norm(final - start, axis=-1).max()),
    }


def _kept(row: dict[str, Any]) -> dict[str, Any]:
    """What OUT/EXPERIMENT.json keeps of a run: not its series; its bound and ratio (formation)."""
    kept = {k: v for k, v in row.items() if k not in ("series", "extra")}
    if "assignment" in row and isinstance(row.get("extra"), dict):
        kept |= {"bound": row["extra"], "ratio_to_bound": _ratio(row)}
    return kept


def _ratio(row: dict[str, Any]) -> float | None:
    """A run's formation time over its bound."""
    f, bound = row["metrics"]["formation_frames"], (row.get("extra") or {}).get("bound_s")
    if f is None or not bound:
        return None
    return float(f * row["metrics"]["dt_s"] / bound)


def formation_table(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per assignment and shape ("swap/line"): success, frames and the ratio to the bound."""
    table: dict[str, Any] = {}
    for a in ASSIGNMENTS:
        for shape in SHAPES:
            mine = [r for r in rows if r.get("assignment", "id") == a and r["shape"] == shape]
            if not mine:
                continue
            per_n = {}
            for n in _counts(mine):
                rs = [r for r in mine if r["agents"] == n]
                frames = [r["metrics"]["formation_frames"] for r in rs]
                ok = [f for f in frames if f is not None]
                ratios = [x for x in map(_ratio, rs) if x is not None]
                per_n[n] = {
                    "runs": len(frames),
                    "success": len(ok) / max(len(frames), 1),
                    "median_frames": float(np.median(ok)) if ok else None,
                    "max_frames": max(ok) if ok else None,
                    "median_ratio_to_bound": float(np.median(ratios)) if ratios else None,
                }
            all_ok = [v["median_frames"] for v in per_n.values() if v["median_frames"] is not None]
            ratios = [x for x in map(_ratio, mine) if x is not None]
            table[f"{a}/{shape}"] = {
                "per_agents": per_n,
                "success": float(np.mean([v["success"] for v in per_n.values()])),
                "median_of_medians_frames": float(np.median(all_ok)) if all_ok else None,
                "median_ratio_to_bound": float(np.median(ratios)) if ratios else None,
                "collisions": sum(r["metrics"]["collisions"]["total"] for r in mine),
            }
    return table


def figure_eight_jobs(seeds: int) -> list[Job]:
    base = load_scenario("figure-eight")
    return [
        Job(
            {"shape": str(shape), "seed": seed},
            with_overrides(base, shape=str(shape), seed=seed),
            series=seed == 0,
        )
        for shape in SHAPES
        for seed in range(seeds)
    ]


def figure_eight_table(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for shape in SHAPES:
        rs = [r["metrics"] for r in rows if r["shape"] == shape]
        out[str(shape)] = {
            "runs": len(rs),
            "min_separation_formed_m": min(
                (
                    m["min_separation_formed_m"]
                    for m in rs
                    if m["min_separation_formed_m"] is not None
                ),
                default=None,
            ),
            "collisions": sum(m["collisions"]["total"] for m in rs),
            "max_error_in_formation_m": max(
                (m["jitter"]["formation_error_overshoot_m"] or 0.0) for m in rs
            ),
            "jitter_rms_m_s2": float(
                np.mean([m["jitter"]["formation_accel_rms_m_s2"] or 0.0 for m in rs])
            ),
            "completed": sum(bool(m["arrived"]) for m in rs),
        }
    return out


def obstacles_jobs(seeds: int) -> list[Job]:
    jobs = []
    for name in OBSTACLE_SCENARIOS:
        base = load_scenario(name)
        for shape in SHAPES:
            for seed in range(seeds):
                jobs.append(
                    Job(
                        {"scenario": name, "shape": str(shape), "seed": seed},
                        with_overrides(base, shape=str(shape), seed=seed),
                        series=seed == 0,
                    )
                )
    return jobs


def obstacles_table(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in OBSTACLE_SCENARIOS:
        for shape in SHAPES:
            rs = [r["metrics"] for r in rows if r["scenario"] == name and r["shape"] == shape]
            out[f"{name}/{shape}"] = {
                "runs": len(rs),
                "min_obstacle_clearance_m": min(m["min_obstacle_clearance_m"] for m in rs),
                "min_separation_m": min(m["min_separation_m"] for m in rs),
                "collisions": sum(m["collisions"]["total"] for m in rs),
                "arrived": sum(bool(m["arrived"]) for m in rs),
            }
    return out


def recovery_jobs(seeds: int) -> list[Job]:
    jobs = _sweep(_stop(load_scenario("recovery"), stop_after_recovery=True), seeds)
    gap = replace(load_scenario("recovery"), seed=0)
    gap = replace(gap, run=replace(gap.run, stop_on_arrival=False, max_duration_s=60.0))
    jobs.append(Job({"shape": "line", "agents": 10, "seed": 0, "gap": True}, gap, series=True))
    return jobs


def recovery_table(rows: list[dict[str, Any]]) -> dict[str, Any]:
    from deploy.paper_figures import growth_trend

    out: dict[str, Any] = {}
    for shape in SHAPES:
        per_n = {}
        for n in _counts(rows):
            vals, missing = [], 0
            for r in rows:
                if r["shape"] != shape or r["agents"] != n or r.get("gap"):
                    continue
                enc = r["metrics"]["recovery_frames"]
                f = enc[-1]["recovery_frames"] if enc else None
                if f is None:
                    missing += 1
                else:
                    vals.append(f)
            per_n[n] = {
                "trimmed_mean_frames": trimmed_mean(vals),
                "max_frames": max(vals, default=None),
                "not_recovered": missing,
                "runs": len(vals),
            }
        means = [
            v["trimmed_mean_frames"] for v in per_n.values() if v["trimmed_mean_frames"] is not None
        ]
        out[str(shape)] = {
            "per_agents": per_n,
            "max_trimmed_mean_frames": max(means, default=None),
            "under_65": sum(m < 65 for m in means),
            "configs": len(means),
            "trend": growth_trend({n: v["trimmed_mean_frames"] for n, v in per_n.items()}),
        }
    return out


def wind_jobs(seeds: int) -> list[Job]:
    base = load_scenario("wind")
    winds = {
        "none": replace(base.wind, enabled=False),
        "curve1": WindConfig(
            enabled=True, axis=base.wind.axis, intensity_m_s=1.0, turbulence=0.3, frequency_hz=0.7
        ),
        "curve2": WindConfig(
            enabled=True, axis=base.wind.axis, intensity_m_s=2.0, turbulence=0.5, frequency_hz=1.0
        ),
    }
    return [
        Job({"wind": k, "seed": 0}, replace(base, wind=w), series=True) for k, w in winds.items()
    ]


def wind_table(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    base = next(r for r in rows if r["wind"] == "none")["series"]
    ref = np.asarray(base["mean_pos_m"])
    for r in rows:
        pos = np.asarray(r["series"]["mean_pos_m"])
        gap = np.asarray(r["series"]["gap_norm_mean_m"])
        n = min(len(pos), len(ref))
        dev = np.linalg.norm(pos[:n, :2] - ref[:n, :2], axis=1)
        segments = np.array_split(np.arange(n), 4)
        out[r["wind"]] = {
            "max_deviation_from_no_wind_m_per_segment": [float(dev[s].max()) for s in segments],
            "mean_formation_gap_m_per_segment": [float(gap[s].mean()) for s in segments],
            "collisions": r["metrics"]["collisions"]["total"],
            "arrived": r["metrics"]["arrived"],
        }
    return out


@dataclass(frozen=True)
class Experiment:
    jobs: Callable[[int], list[Job]]
    table: Callable[[list[dict[str, Any]]], dict[str, Any]]
    # Its plots (deploy.paper_plots.PLOTTERS holds those of the experiments above).
    plot: Callable[[list[dict[str, Any]], dict[str, Any], Path], None] | None = None
    # False: it varies a field of [algorithm] itself, so a preset would override what it measures.
    presets: bool = True


EXPERIMENTS: dict[str, Experiment] = {
    "formation": Experiment(formation_jobs, formation_table),
    "figure-eight": Experiment(figure_eight_jobs, figure_eight_table),
    "obstacles": Experiment(obstacles_jobs, obstacles_table),
    "recovery": Experiment(recovery_jobs, recovery_table),
    "wind": Experiment(wind_jobs, wind_table),
}


def _print_table(name: str, table: dict[str, Any]) -> None:
    print(f"\n== {name}")
    print(f"paper: {PAPER_RESULTS[name]}")
    for key, value in table.items():
        shown = {k: v for k, v in value.items() if k != "per_agents"}
        print(f"  {key}: {json.dumps(shown)}")
        if "per_agents" in value:
            cells = []
            for n, v in value["per_agents"].items():
                x = v.get("median_frames", v.get("trimmed_mean_frames"))
                cells.append(f"{n}:{'-' if x is None else round(x)}")
            print("    N:frames " + " ".join(cells))


def run_experiments(
    name: str,
    out: Path,
    *,
    seeds: int | None,
    quiet: bool,
    algorithm_preset: str | None = None,
    jobs: int | None = None,
    max_duration_s: float | None = None,
    agents: Sequence[int] | None = None,
) -> None:
    """Run one experiment or `all`; write OUT/NAME.json and plots; print the tables.
    `algorithm_preset` (an `[algorithm]` preset name) is applied to every run's scenario;
    `jobs` is the number of worker processes (default: one per core); `max_duration_s` caps
    every run's simulated time and `agents` keeps only the sweeps' runs of those N
    (deploy.paper_figures: `cap_duration`, `select_agents`)."""
    from deploy.paper_figures import cap_duration, select_agents
    from deploy.paper_plots import PLOTTERS

    if name == "leader-follower":
        from deploy.paper_leader import run_leader_follower

        if algorithm_preset is not None:
            raise ConfigError(
                "--algorithm-preset",
                "none with leader-follower (it flies both controllers)",
                algorithm_preset,
            )
        run_leader_follower(out, seeds=seeds, quiet=quiet)
        return
    names = list(EXPERIMENTS) if name == "all" else [name]
    if algorithm_preset is not None:
        fixed = [n for n in names if not EXPERIMENTS[n].presets]
        if name != "all" and fixed:
            raise ConfigError(
                "paper.algorithm_preset",
                f"no preset with {name} (it varies the [algorithm] field it measures)",
                algorithm_preset,
            )
        for n in fixed:
            print(f"skipping {n}: it varies the [algorithm] field it measures", file=sys.stderr)
        names = [n for n in names if n not in fixed]
    out.mkdir(parents=True, exist_ok=True)
    for n in names:
        exp = EXPERIMENTS[n]
        todo = select_agents(exp.jobs(10 if seeds is None else seeds), agents)
        if algorithm_preset is not None:
            todo = [
                replace(j, scenario=with_overrides(j.scenario, algorithm_preset=algorithm_preset))
                for j in todo
            ]
            # A run keyed by its slot assignment keeps it under any preset (formation).
            todo = [
                replace(j, scenario=_with_assignment(j.scenario, j.key["assignment"]))
                if "assignment" in j.key
                else j
                for j in todo
            ]
        todo = [replace(j, scenario=cap_duration(j.scenario, max_duration_s)) for j in todo]
        rows = _run_all(todo, f"paper {n}", quiet, jobs)
        table = exp.table(rows)
        doc = {
            "experiment": n,
            "paper": PAPER_RESULTS[n],
            "algorithm_preset": algorithm_preset or "scenario",
            "max_duration_s": max_duration_s,
            "agents": None if agents is None else list(agents),
            "table": table,
            "settings": rows[0]["metrics"]["settings"] if rows else {},
            "runs": [_kept(r) for r in rows],
        }
        (out / f"{n}.json").write_text(json.dumps(doc, indent=1))
        (exp.plot or PLOTTERS[n])(rows, table, out)
        _print_table(n, table)
    print(f"\nwrote {out}/", file=sys.stderr)


# The figures and checks of deploy.paper_figures register themselves in EXPERIMENTS (last, since
# that module imports this one).
from deploy import paper_figures as _paper_figures  # noqa: E402, F401
