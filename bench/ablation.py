"""The measurements behind the choices in docs/algorithm.md: each named option against the others.

Run: python bench/ablation.py [--seeds 3] [--only OPTION] [--jobs J]
Prints one markdown table per choice: for each variant, over the seeds, the share of runs that
formed, the median frames to form, the worst recovery, the minimum separation and obstacle
clearance, collisions, and whether the swarm arrived. Settings are the shipped scenarios'.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from typing import Any

import numpy as np

from deploy.outputs import fly, scenario_metrics
from protocol.scenario_file import load_scenario

CHOICES: list[tuple[str, str, str, list[dict[str, Any]]]] = [
    (
        "Eqs 15-17: formation law",
        "formation",
        "formation_law",
        [{"formation_law": "structure"}, {"formation_law": "paper"}],
    ),
    (
        "Eqs 22-23: avoidance law",
        "demo",
        "avoidance_law",
        [{"avoidance_law": "damped"}, {"avoidance_law": "momentum"}],
    ),
    (
        "Eq 19: obstacle repulsion",
        "obstacles",
        "obstacle_repulsion",
        [{"obstacle_repulsion": "sum"}, {"obstacle_repulsion": "mean"}],
    ),
    (
        "Eq 19: obstacle repulsion in a slot narrower than 2 R",
        "narrow-gap",
        "obstacle_repulsion",
        [{"obstacle_repulsion": "sum"}, {"obstacle_repulsion": "mean"}],
    ),
    ("Tangential escape", "demo", "w_escape", [{"w_escape": 1.0}, {"w_escape": 0.0}]),
    (
        "Braking-distance limit",
        "demo",
        "brake_accel_m_s2",
        [{"brake_accel_m_s2": 4.0}, {"brake_accel_m_s2": 0.0}, {"brake_accel_m_s2": 6.0}],
    ),
    (
        "Braking-distance limit, several obstacles",
        "obstacles",
        "brake_accel_m_s2",
        [{"brake_accel_m_s2": 4.0}, {"brake_accel_m_s2": 6.0}],
    ),
    (
        "Braking-distance limit in a slot narrower than 2 R",
        "narrow-gap",
        "brake_accel_m_s2",
        [{"brake_accel_m_s2": 4.0}, {"brake_accel_m_s2": 6.0}],
    ),
    (
        "Section 3.2: initial formation",
        "demo",
        "initial_formation",
        [
            {"initial_formation": "virtual-target"},
            {"initial_formation": "hold"},
            {"initial_formation": "none"},
        ],
    ),
    *[
        (
            f"Slot assignment, {name}",
            name,
            "slot_assignment",
            [
                {"slot_assignment": "swap"},
                {"slot_assignment": "swap", "slot_phase_s": 0.04},
                {"slot_assignment": "id"},
            ],
        )
        for name in ("formation", "recovery", "cross", "obstacles", "figure-eight")
    ],
]


def one(job: tuple[str, dict[str, Any], int]) -> dict[str, Any]:
    name, change, seed = job
    s = load_scenario(name)
    s = replace(s, seed=seed, algorithm=replace(s.algorithm, **change))
    m = scenario_metrics(fly(s))
    rec = [e["recovery_frames"] for e in m["recovery_frames"]]
    return {
        "formed": m["formation_frames"] is not None,
        "frames": m["formation_frames"],
        "recovery": None if not rec else (None if None in rec else max(rec)),
        "unrecovered": sum(r is None for r in rec),
        "sep": m["min_separation_m"],
        "clr": m["min_obstacle_clearance_m"],
        "collisions": m["collisions"]["total"],
        "arrived": bool(m["arrived"]),
        "final_err": m["final_formation_error_m"],
    }


def _fmt(x: float | None, digits: int = 1) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    options = sorted({c[2] for c in CHOICES})
    ap.add_argument("--only", choices=options, help="only the tables of this option")
    ap.add_argument("--jobs", type=int, help="worker processes (default: one per core)")
    args = ap.parse_args()
    choices = [c for c in CHOICES if args.only in (None, c[2])]
    jobs = [
        (name, change, seed)
        for _, name, _, variants in choices
        for change in variants
        for seed in range(args.seeds)
    ]
    with ProcessPoolExecutor(max_workers=max(1, args.jobs or os.cpu_count() or 1)) as pool:
        results = dict(
            zip([(n, tuple(c.items()), s) for n, c, s in jobs], pool.map(one, jobs), strict=True)
        )
    for title, name, _, variants in choices:
        print(f"\n### {title} (scenario `{name}`, {args.seeds} seeds)\n")
        print(
            "| variant | formed | median frames to form | worst recovery frames | "
            "min separation m | min clearance m | collisions | arrived | final error m |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        for change in variants:
            rs = [results[(name, tuple(change.items()), s)] for s in range(args.seeds)]
            frames = [r["frames"] for r in rs if r["frames"] is not None]
            recs = [r["recovery"] for r in rs if r["recovery"] is not None]
            unrec = sum(r["unrecovered"] for r in rs)
            clr = [r["clr"] for r in rs if r["clr"] is not None]
            label = ", ".join(f"{k} = {v!s}" for k, v in change.items())
            rec_s = _fmt(max(recs) if recs else None, 0) + (f" ({unrec} never)" if unrec else "")
            print(
                f"| {label} | {sum(r['formed'] for r in rs)}/{len(rs)} | "
                f"{_fmt(float(np.median(frames)) if frames else None, 0)} | {rec_s} | "
                f"{_fmt(min(r['sep'] for r in rs), 2)} | {_fmt(min(clr) if clr else None, 2)} | "
                f"{sum(r['collisions'] for r in rs)} | {sum(r['arrived'] for r in rs)}/{len(rs)} | "
                f"{_fmt(max(r['final_err'] or 0 for r in rs), 2)} |"
            )


if __name__ == "__main__":
    main()
