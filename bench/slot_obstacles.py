"""Slot assignment on the paper's obstacle runs: `skyflock paper obstacles`'s jobs flown with
each slot assignment, the same scenarios and seeds, and where the slots change.

Run: python bench/slot_obstacles.py [--seeds 10] [--assignments swap,id]
     [--scenarios cross,cross-upright,obstacles] [--shapes line,circle,triangle] [--jobs 1]
     [--rows FILE.jsonl]
     python bench/slot_obstacles.py --assignments swap+no-brake-first --scenarios cross

Every run is `deploy.paper.obstacles_jobs`'s, with `[algorithm] slot_assignment` set (as
`skyflock paper formation` does). `ASSIGNMENT+no-brake-first` flies it with braking first
(agent.braking, docs/algorithm.md "Braking first") switched off and the braking-distance limit
kept: no `[algorithm]` field does that alone, so this bench replaces `Brains._brake_first` by
the identity in its own process, for those runs only.

Prints per assignment and scenario/shape the runs arrived, collisions, the least
agent-obstacle and inter-agent distances, then one line per run: its least clearance, the
frame and agent of it and that agent's mode, and the slot changes read off the recording (an
agent's ideal position moved to another slot of its structure): in all, while some agent was
avoiding, and by the closest agent in the 5 s before its closest approach. `--rows` keeps each
run as it ends and resumes a run cut short.
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from agent.brain import Brains
from agent.formation import nearest_slot
from deploy.outputs import fly, scenario_metrics
from deploy.paper import _with_assignment, obstacles_jobs
from protocol.scenario import Scenario
from protocol.types import Mode
from world.encounters import clearance_series
from world.recording import Recording

BEFORE_S = 5.0  # the window before the closest approach whose slot changes are counted


def slot_series(rec: Recording, s: Scenario) -> np.ndarray:
    """(F, N) each agent's slot, read off its ideal position in its own structure."""
    f = s.formation
    d = rec.ideal_m - rec.centre_m
    c, sn = np.cos(rec.heading_rad), np.sin(rec.heading_rad)
    local = np.stack(
        [c * d[..., 0] + sn * d[..., 1], -sn * d[..., 0] + c * d[..., 1], d[..., 2]], -1
    )
    frames, n = d.shape[:2]
    flat = nearest_slot(f.shape, local.reshape(-1, 3), n, f.spacing_m, f.line_axis)
    return np.asarray(flat).reshape(frames, n)


def _no_brake_first(self: Brains, k: Any, cmd: np.ndarray, vel: np.ndarray) -> np.ndarray:
    return cmd


_BRAKE_FIRST = Brains._brake_first
NO_BRAKE_FIRST = "+no-brake-first"


def run_one(job: tuple[dict[str, Any], Scenario]) -> dict[str, Any]:
    key, scenario = job
    off = str(key["assignment"]).endswith(NO_BRAKE_FIRST)
    setattr(Brains, "_brake_first", _no_brake_first if off else _BRAKE_FIRST)  # noqa: B010
    run = fly(scenario)
    m = scenario_metrics(run)
    rec = run.recording
    clear = clearance_series(rec, run.field)
    k = int(np.nanargmin(clear))
    sd = run.field.signed_distance(rec.positions_m[k]).min(axis=-1)
    agent = int(np.argmin(sd))
    slots = slot_series(rec, scenario)
    changed = np.zeros_like(slots, dtype=bool)
    changed[1:] = slots[1:] != slots[:-1]
    avoiding = rec.modes == int(Mode.AVOIDANCE)
    any_avoiding = avoiding.any(axis=1)
    w0 = max(0, k - int(round(BEFORE_S / rec.dt_s)))
    return {
        **key,
        "arrived": bool(m["arrived"]),
        "collisions": m["collisions"]["total"],
        "min_clearance_m": float(m["min_obstacle_clearance_m"]),
        "min_separation_m": float(m["min_separation_m"]),
        "closest_frame": k,
        "closest_agent": agent,
        "closest_mode": int(rec.modes[k, agent]),
        "closest_slot": int(slots[k, agent]),
        "slot_changes": int(changed.sum()),
        "slot_changes_while_avoiding": int(changed[any_avoiding].sum()),
        "slot_changes_by_avoiders": int((changed & avoiding).sum()),
        "closest_agent_changes_before": int(changed[w0 : k + 1, agent].sum()),
        "avoidance_frames": [int(i) for i in np.flatnonzero(any_avoiding)[[0, -1]]]
        if any_avoiding.any()
        else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--assignments", default="swap,id")
    ap.add_argument("--scenarios", default="cross,cross-upright,obstacles")
    ap.add_argument("--shapes", default="line,circle,triangle")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--rows", default=None, help="append each run to this JSON-lines file")
    a = ap.parse_args()
    scenarios, shapes = a.scenarios.split(","), a.shapes.split(",")
    jobs = {(j.key["scenario"], j.key["shape"], j.key["seed"]): j for j in obstacles_jobs(a.seeds)}
    todo = [
        (
            {"assignment": asg, **j.key},
            _with_assignment(j.scenario, asg.removesuffix(NO_BRAKE_FIRST)),
        )
        for sc in scenarios
        for sh in shapes
        for seed in range(a.seeds)
        for asg in a.assignments.split(",")
        for j in [jobs[(sc, sh, seed)]]
    ]
    rows: list[dict[str, Any]] = []
    path = Path(a.rows) if a.rows else None
    if path is not None and path.exists():
        rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    done = {
        json.dumps({k: r[k] for k in ("assignment", "scenario", "shape", "seed")}) for r in rows
    }
    todo = [t for t in todo if json.dumps(t[0]) not in done]
    with ProcessPoolExecutor(max_workers=max(a.jobs, 1)) as pool:
        for row in pool.map(run_one, todo):
            rows.append(row)
            if path is not None:
                with path.open("a") as fh:
                    fh.write(json.dumps(row) + "\n")
    order = [(x, y, z) for x in a.assignments.split(",") for y in scenarios for z in shapes]
    cols = "arrived | collisions | min clearance m | min separation m"
    print(f"| assignment | scenario / shape | {cols} |")
    print("|---|---|---|---|---|---|")
    for asg, sc, sh in order:
        rs = [r for r in rows if (r["assignment"], r["scenario"], r["shape"]) == (asg, sc, sh)]
        if rs:
            print(
                f"| {asg} | {sc}/{sh} | {sum(r['arrived'] for r in rs)}/{len(rs)} "
                f"| {sum(r['collisions'] for r in rs)} "
                f"| {min(r['min_clearance_m'] for r in rs):.2f} "
                f"| {min(r['min_separation_m'] for r in rs):.2f} |"
            )
    for r in sorted(rows, key=lambda r: (r["scenario"], r["shape"], r["seed"], r["assignment"])):
        print(json.dumps(r))


if __name__ == "__main__":
    main()
