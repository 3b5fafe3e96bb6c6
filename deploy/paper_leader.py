"""`skyflock paper leader-follower`: the paper's Fig 8, the leader-follower baseline against the
paper's algorithm, run on the in-process backend.

Three parts, each with both controllers (`[algorithm] controller`, agent.leader), the same
scenarios and seeds:
- Fig 8: the cross scenario (10 agents, line), the shortest inter-agent distance over time
  (`fig8_distance.png`, in metres and in units of the spacing D) and the trajectories around the
  obstacle, side and top views (`fig8_trajectories.png`), and a table of the distances over the
  flight once the formation is first complete.
- Every shipped scenario flown by both (table).
- The leader lost: agent 0 (the leader) is cut off in mid-flight on the cross scenario, before
  the obstacle (`deploy.inproc.run_inproc(lost=...)`: its broadcasts stop, the others notice by
  the peer timeout); the same agent is lost under the paper's algorithm (table, and
  `leader_lost.png`). A killed agent process is tested in tests/test_leader.py.

Writes OUT/leader-follower.json and the plots; prints the tables beside the paper's claim.
`bench/leader_follower.py` flies the environment benchmark with both, and the tuning sweep.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from deploy.inproc import run_inproc
from deploy.outputs import scenario_metrics
from deploy.progress import map_with_progress
from protocol.scenario import Controller, Scenario
from protocol.scenario_file import load_scenario, shipped_scenarios, with_overrides
from world.metrics import separation_series
from world.recording import Recording

__all__ = ["CONTROLLERS", "PAPER_CLAIM", "flight_summary", "run_leader_follower", "with_controller"]

CONTROLLERS = (Controller.BOIDS, Controller.LEADER_FOLLOWER)
PAPER_CLAIM = (
    "inter-agent distance mostly 10-80 units with the pilotage (leader-follower) method "
    "against 20-40 with the algorithm; the algorithm spreads the agents above and below the "
    "obstacle, the pilotage method passes it en masse"
)
FIG8_SCENARIO = "cross"
LOST_AT_S = 15.0  # in cruise, before the cross (the structure reaches it after about 25 s)
_TRAJ_EVERY = 5


def with_controller(s: Scenario, controller: Controller | str) -> Scenario:
    return replace(s, algorithm=replace(s.algorithm, controller=Controller(controller)))


@dataclass(frozen=True)
class Job:
    key: dict[str, Any]
    scenario: Scenario
    lost: dict[int, float] = field(default_factory=dict)
    keep_series: bool = False


def nearest_neighbour_m(rec: Recording) -> np.ndarray:
    """(F, N): each alive agent's distance to its nearest alive peer; NaN for dead agents."""
    p = rec.positions_m
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
    alive = rec.alive.astype(bool)
    both = alive[:, :, None] & alive[:, None, :]
    n = p.shape[1]
    d[:, np.arange(n), np.arange(n)] = np.inf
    nn = np.where(both, d, np.inf).min(axis=2)
    return np.where(alive & np.isfinite(nn), nn, np.nan)


def flight_summary(rec: Recording, m: Mapping[str, Any], spacing_m: float) -> dict[str, Any]:
    """The distances once the formation is first complete (the whole run if never)."""
    start = m["formation_frames"] or 0
    short = separation_series(rec)[start:]
    nn = nearest_neighbour_m(rec)[start:]
    short, nn = short[np.isfinite(short)], nn[np.isfinite(nn)]

    def q(x: np.ndarray, p: float) -> float | None:
        return round(float(np.percentile(x, p)), 2) if x.size else None

    def per_d(x: float | None) -> float | None:
        return None if x is None else round(x / spacing_m, 3)

    err = np.linalg.norm(rec.ideal_m - rec.positions_m, axis=-1)[start:]
    err = err[rec.alive[start:].astype(bool)]
    return {
        "arrived": bool(m["arrived"]),
        "outcome": m["outcome"],
        "time_s": round(m["duration_s"], 2) if m["arrived"] else None,
        "formation_frames": m["formation_frames"],
        "collisions": m["collisions"]["total"],
        "min_separation_m": m["min_separation_m"],
        "min_clearance_m": m["min_obstacle_clearance_m"],
        "shortest_p5_m": q(short, 5),
        "shortest_p50_m": q(short, 50),
        "shortest_p95_m": q(short, 95),
        "nn_p5_m": q(nn, 5),
        "nn_p95_m": q(nn, 95),
        "shortest_p5_D": per_d(q(short, 5)),
        "shortest_p95_D": per_d(q(short, 95)),
        "mean_formation_error_m": round(float(err.mean()), 3) if err.size else None,
        "final_formation_error_m": m["final_formation_error_m"],
    }


def _run(job: Job) -> dict[str, Any]:
    run = run_inproc(job.scenario, lost=job.lost)
    m = scenario_metrics(run)
    rec = run.recording
    row: dict[str, Any] = {**job.key, **flight_summary(rec, m, job.scenario.formation.spacing_m)}
    if job.keep_series:
        err = np.linalg.norm(rec.ideal_m - rec.positions_m, axis=-1)
        err = np.where(rec.alive.astype(bool), err, np.nan)
        row["series"] = {
            "dt_s": rec.dt_s,
            "shortest_m": separation_series(rec).tolist(),
            "mean_error_m": np.nanmean(err, axis=1).tolist(),
            "positions_m": rec.positions_m[::_TRAJ_EVERY].tolist(),
            "every": _TRAJ_EVERY,
        }
    return row


def run_jobs(jobs: list[Job], label: str, quiet: bool, workers: int = 1) -> list[dict[str, Any]]:
    return map_with_progress(_run, jobs, label, quiet, workers)


def fig8_jobs(seeds: int) -> list[Job]:
    base = load_scenario(FIG8_SCENARIO)
    return [
        Job(
            {"part": "fig8", "controller": str(c), "seed": seed},
            with_controller(with_overrides(base, seed=seed), c),
            keep_series=True,
        )
        for c in CONTROLLERS
        for seed in range(seeds)
    ]


def scenario_jobs() -> list[Job]:
    return [
        Job({"part": "scenarios", "controller": str(c), "scenario": name}, with_controller(s, c))
        for name in shipped_scenarios()
        for s in [load_scenario(name)]
        for c in CONTROLLERS
    ]


def lost_jobs(seeds: int) -> list[Job]:
    base = load_scenario(FIG8_SCENARIO)
    return [
        Job(
            {"part": "lost", "controller": str(c), "seed": seed, "lost": {"0": LOST_AT_S}},
            with_controller(with_overrides(base, seed=seed), c),
            lost={0: LOST_AT_S},
            keep_series=seed == 0,
        )
        for c in CONTROLLERS
        for seed in range(seeds)
    ]


_COLUMNS = (
    "arrived",
    "collisions",
    "time_s",
    "min_separation_m",
    "shortest_p5_m",
    "shortest_p50_m",
    "shortest_p95_m",
    "shortest_p5_D",
    "shortest_p95_D",
    "nn_p5_m",
    "nn_p95_m",
    "min_clearance_m",
    "mean_formation_error_m",
)


def summarise(rows: list[dict[str, Any]], by: str) -> dict[str, dict[str, Any]]:
    """Per (`by` value, controller): runs, arrived, collisions; the worst minimum distances and
    the median of the rest over the runs."""
    out: dict[str, dict[str, Any]] = {}
    for key in dict.fromkeys(str(r[by]) for r in rows):
        for c in CONTROLLERS:
            mine = [r for r in rows if str(r[by]) == key and r["controller"] == c]
            if not mine:
                continue
            cell: dict[str, Any] = {"runs": len(mine)}
            for col in _COLUMNS:
                vals = [r[col] for r in mine if r[col] is not None]
                if col == "arrived":
                    cell[col] = sum(bool(v) for v in vals)
                elif col == "collisions":
                    cell[col] = int(sum(vals))
                elif col in ("min_separation_m", "min_clearance_m", "shortest_p5_m", "nn_p5_m"):
                    cell[col] = round(float(min(vals)), 2) if vals else None
                else:
                    cell[col] = round(float(np.median(vals)), 3) if vals else None
            out[f"{key} / {c}"] = cell
    return out


def _print(title: str, table: dict[str, dict[str, Any]]) -> None:
    print(f"\n== {title}")
    for key, cell in table.items():
        print(f"  {key}: {json.dumps(cell)}")


def run_leader_follower(out: Path, *, seeds: int | None, quiet: bool, workers: int = 1) -> int:
    """Fly the three parts, write OUT/leader-follower.json and the plots, print the tables."""
    from deploy.paper_leader_plots import plot_all

    n = 3 if seeds is None else seeds
    out.mkdir(parents=True, exist_ok=True)
    fig8 = run_jobs(fig8_jobs(n), "fig 8", quiet, workers)
    scen = run_jobs(scenario_jobs(), "scenarios", quiet, workers)
    lost = run_jobs(lost_jobs(n), "leader lost", quiet, workers)
    s = load_scenario(FIG8_SCENARIO)
    tables = {
        "fig8": summarise(fig8, "part"),
        "scenarios": summarise(scen, "scenario"),
        "lost": summarise(lost, "part"),
    }
    doc = {
        "experiment": "leader-follower",
        "paper": PAPER_CLAIM,
        "spacing_m": s.formation.spacing_m,
        "seeds": n,
        "lost_at_s": LOST_AT_S,
        "tables": tables,
        "runs": [{k: v for k, v in r.items() if k != "series"} for r in fig8 + scen + lost],
    }
    (out / "leader-follower.json").write_text(json.dumps(doc, indent=1))
    plot_all(fig8, lost, s, out)
    print(f"paper: {PAPER_CLAIM}")
    print(f"spacing D = {s.formation.spacing_m} m; distances once the formation is complete")
    _print(f"Fig 8: {FIG8_SCENARIO}, {n} seeds", tables["fig8"])
    _print("shipped scenarios", tables["scenarios"])
    _print(f"leader (agent 0) lost at {LOST_AT_S} s on {FIG8_SCENARIO}", tables["lost"])
    print(f"\nwrote {out}/", file=sys.stderr)
    return 0
