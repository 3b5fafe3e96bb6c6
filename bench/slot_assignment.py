"""Slot assignment: formation generation (Fig 7's runs) with `id` against `swap`, and each run's
time against the bottleneck-assignment bound.

Run: python bench/slot_assignment.py [--agents 3-18] [--shapes line,circle,triangle]
     [--seeds 10] [--assignments id,swap] [--objectives bottleneck] [--jobs 1] [--out FILE.json]
     python bench/slot_assignment.py --agents 50,100 --shapes line,circle,triangle --seeds 1

The bound of a run (`deploy.paper.formation_bound`, as `skyflock paper formation` reports
it): its start positions, its final slots (the ideal positions when the formation first
completes), the assignment of the one to the other that minimises the largest distance, and
the least time to fly that distance less the formation tolerance from rest to rest at the
vehicle's limits (`algorithm.v_max_m_s`, `vehicle.max_accel_m_s2`). Prints, per assignment
and shape, the success rate, the median and worst ratio of formation time to the bound,
collisions, and the minimum separation during form-up (frames 0 to formation); `--out` keeps
every run.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from typing import Any

import numpy as np

from deploy.outputs import fly, scenario_metrics
from deploy.paper import formation_bound
from deploy.progress import map_with_progress
from protocol.scenario import Scenario
from protocol.scenario_file import load_scenario, with_overrides
from world.metrics import separation_series


def run_one(job: tuple[dict[str, Any], Scenario]) -> dict[str, Any]:
    key, scenario = job
    run = fly(scenario)
    m = scenario_metrics(run)
    row: dict[str, Any] = {**key, "formation_frames": m["formation_frames"]}
    row["collisions"] = m["collisions"]["total"]
    f = m["formation_frames"]
    sep = separation_series(run.recording)
    row["min_separation_formup_m"] = float(np.nanmin(sep[: (f if f is not None else None)]))
    if f is not None:
        row.update(formation_bound(run))
        row["formation_s"] = f * run.recording.dt_s
        row["ratio"] = row["formation_s"] / max(row["bound_s"], 1e-9)
    return row


def jobs(
    counts: list[int],
    shapes: list[str],
    seeds: int,
    variants: list[tuple[str, str]],
    phase_s: float | None = None,
) -> list[tuple[dict[str, Any], Scenario]]:
    base = load_scenario("formation")
    base = replace(base, run=replace(base.run, stop_on_arrival=False, stop_on_formation=True))
    out = []
    for assignment, objective in variants:
        for shape in shapes:
            for n in counts:
                for seed in range(seeds):
                    s = with_overrides(base, agents=n, shape=shape, seed=seed)
                    alg = replace(s.algorithm, slot_assignment=assignment, slot_objective=objective)
                    if phase_s is not None:
                        alg = replace(alg, slot_phase_s=phase_s)
                    if n > 30:  # open space, a start box that grows with the swarm
                        side = 40.0 * (n / 18.0) ** 0.5
                        agents = replace(s.agents, start_extent_m=(side, side, 10.0))
                        s = replace(s, agents=agents, run=replace(s.run, max_duration_s=180.0))
                    key = {"assignment": assignment, "objective": objective}
                    key |= {"shape": shape, "agents": n, "seed": seed}
                    out.append((key, replace(s, algorithm=alg)))
    return out


def summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["assignment"], r["objective"], r["shape"]), []).append(r)
    out = []
    for (a, o, shape), rs in groups.items():
        ok = [r for r in rs if r["formation_frames"] is not None]
        ratios = [r["ratio"] for r in ok]
        out.append(
            {
                "assignment": a if a == "id" else f"{a} ({o})",
                "shape": shape,
                "runs": len(rs),
                "success": len(ok) / len(rs),
                "median_frames": float(np.median([r["formation_frames"] for r in ok]))
                if ok
                else None,
                "median_ratio": float(np.median(ratios)) if ratios else None,
                "max_ratio": max(ratios, default=None),
                "collisions": sum(r["collisions"] for r in rs),
                "min_separation_formup_m": min(r["min_separation_formup_m"] for r in rs),
            }
        )
    return out


def _parse_counts(text: str) -> list[int]:
    if "-" in text:
        lo, hi = map(int, text.split("-"))
        return list(range(lo, hi + 1))
    return [int(x) for x in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default="3-18")
    ap.add_argument("--shapes", default="line,circle,triangle")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--assignments", default="id,swap")
    ap.add_argument("--objectives", default="bottleneck")
    ap.add_argument("--phase-s", type=float, default=None, help="slot_phase_s (default: its)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    variants = []
    for assignment in a.assignments.split(","):
        for objective in a.objectives.split(",") if assignment == "swap" else ["bottleneck"]:
            variants.append((assignment, objective))
    todo = jobs(_parse_counts(a.agents), a.shapes.split(","), a.seeds, variants, a.phase_s)
    rows = map_with_progress(run_one, todo, "slot assignment", False, a.jobs)
    table = summary(rows)
    cols = list(table[0])
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for t in table:
        cells = [f"{v:.3g}" if isinstance(v, float) else str(v) for v in t.values()]
        print("| " + " | ".join(cells) + " |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"rows": rows, "table": table}, f, indent=1)
    for assignment, objective in variants:
        mine = [r for r in rows if (r["assignment"], r["objective"]) == (assignment, objective)]
        ratios = [r["ratio"] for r in mine if "ratio" in r]
        print(
            f"{assignment} ({objective}): {len(mine)} runs, median ratio "
            f"{np.median(ratios) if ratios else None}"
        )


if __name__ == "__main__":
    main()
