"""The leader-follower baseline (agent.leader): its tuning sweep, and the environment benchmark
flown by both controllers.

Run: python bench/leader_follower.py tune [--seeds 2] [--jobs 1]
     python bench/leader_follower.py environments [--count 12] [--max-agents N] [--seed 0]
                                                  [--jobs 1]

`tune` flies the baseline over a grid (`GRID`) of `leader_gain` (k_p, 1/s) and
`leader_feedforward` (k_ff) on the cross (Fig 8's scenario) and the figure-eight (sustained
turns) and prints, per pair, collisions, the minimum separation and clearance, the spread of
the shortest inter-agent distance once formed (5th-95th percentile) and the mean formation
error. docs/algorithm.md ("Leader-follower baseline") has the table and the chosen pair.

`environments` flies the first COUNT environments of bench/env_generator.py (the families in
turn; with `--max-agents`, only those of at most N agents) with both controllers and prints
success (arrived, zero collisions), time and minimum distances per controller;
`bench/environments.py` is the full benchmark.
"""

from __future__ import annotations

import argparse
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as a script: the repository root, not bench/, on the path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from deploy.inproc import run_inproc  # noqa: E402
from deploy.outputs import scenario_metrics  # noqa: E402
from deploy.paper_leader import CONTROLLERS, flight_summary, with_controller  # noqa: E402
from protocol.scenario import Controller, Scenario  # noqa: E402
from protocol.scenario_file import load_scenario, with_overrides  # noqa: E402

# (scenario, k_p, k_ff) flown; the figure-eight is cut to its first 150 s (one and a half
# circles of radius 65 m at 4 m/s), where every turn has been flown.
GRID: tuple[tuple[str, float, float], ...] = (
    *(("cross", k, ff) for k in (0.5, 1.0, 2.0, 3.0) for ff in (0.5, 1.0)),
    ("cross", 2.0, 0.0),
    *(("figure-eight", k, 1.0) for k in (1.0, 2.0, 3.0)),
)
TUNE_SECONDS = {"figure-eight": 150.0}


def _fly(job: tuple[dict[str, Any], Scenario]) -> dict[str, Any]:
    key, s = job
    run = run_inproc(s)
    return {**key, **flight_summary(run.recording, scenario_metrics(run), s.formation.spacing_m)}


def _map(jobs: list[tuple[dict[str, Any], Scenario]], workers: int) -> list[dict[str, Any]]:
    if workers <= 1:
        return [_fly(j) for j in jobs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_fly, jobs))


def tune(seeds: int, workers: int) -> None:
    """One markdown row per (scenario, k_p, k_ff), printed as it is flown."""
    print(
        "| scenario | k_p | k_ff | arrived | collisions | min sep (m) | min clearance (m) "
        "| shortest p5-p95 (m) | mean formation error (m) | time (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
    for name, k, ff in GRID:
        jobs = []
        for seed in range(seeds):
            base = with_controller(
                with_overrides(load_scenario(name), seed=seed), Controller.LEADER_FOLLOWER
            )
            a = replace(base.algorithm, leader_gain=k, leader_feedforward=ff)
            run = replace(base.run, max_duration_s=TUNE_SECONDS.get(name, base.run.max_duration_s))
            jobs.append(({"seed": seed}, replace(base, algorithm=a, run=run)))
        print(f"| {name} | {k:g} | {ff:g} | {_row(_map(jobs, workers))} |", flush=True)


def _med(vals: list[Any]) -> str:
    v = [x for x in vals if x is not None]
    return f"{np.median(v):.2f}" if v else "-"


def _min(vals: list[Any]) -> str:
    v = [x for x in vals if x is not None]
    return f"{min(v):.2f}" if v else "-"


def _row(mine: list[dict[str, Any]]) -> str:
    return " | ".join(
        [
            f"{sum(r['arrived'] for r in mine)}/{len(mine)}",
            str(sum(r["collisions"] for r in mine)),
            _min([r["min_separation_m"] for r in mine]),
            _min([r["min_clearance_m"] for r in mine]),
            _med([r["shortest_p5_m"] for r in mine])
            + "-"
            + _med([r["shortest_p95_m"] for r in mine]),
            _med([r["mean_formation_error_m"] for r in mine]),
            _med([r["time_s"] for r in mine]),
        ]
    )


def environments_bench(count: int, seed: int, workers: int, max_agents: int | None) -> None:
    from bench.env_generator import environments

    envs = [
        e
        for e in environments(count, seed=seed)
        if max_agents is None or e.scenario.agents.count <= max_agents
    ]
    jobs = [
        ({"id": e.id, "family": e.family, "controller": str(c)}, with_controller(e.scenario, c))
        for e in envs
        for c in CONTROLLERS
    ]
    rows = _map(jobs, workers)
    print(
        "| environment | controller | outcome | collisions | time (s) | min sep (m) "
        "| min clearance (m) |"
    )
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['id']} | {r['controller']} | {r['outcome']} | {r['collisions']} "
            f"| {r['time_s'] if r['time_s'] is not None else '-'} "
            f"| {_min([r['min_separation_m']])} | {_min([r['min_clearance_m']])} |"
        )
    print("\n| controller | success (arrived, no collision) | median time (s) |")
    print("|---|---|---|")
    for c in CONTROLLERS:
        mine = [r for r in rows if r["controller"] == c]
        ok = sum(r["arrived"] and r["collisions"] == 0 for r in mine)
        print(f"| {c} | {ok}/{len(mine)} | {_med([r['time_s'] for r in mine])} |")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("what", choices=["tune", "environments"])
    ap.add_argument("--seeds", type=int, default=2, help="tune: seeds per pair")
    ap.add_argument("--count", type=int, default=12, help="environments: how many")
    ap.add_argument("--max-agents", type=int, help="environments: only those of at most N agents")
    ap.add_argument("--seed", type=int, default=0, help="environments: the generator's seed")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    args = ap.parse_args(argv)
    if args.what == "tune":
        tune(args.seeds, args.jobs)
    else:
        environments_bench(args.count, args.seed, args.jobs, args.max_agents)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
