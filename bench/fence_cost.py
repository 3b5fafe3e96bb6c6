"""What the fence costs the paper's metrics: the `obstacles` and `recovery` experiments flown with
a fence that binds, beside the same runs with the shipped fence (off: the ground only).

    PYTHONPATH=. nice -n 10 python bench/fence_cost.py --seeds 1 --out out/fence-cost.json

Variants: `ground` (the scenarios as shipped), `floor` (`[fence]` on, 15 m above ground at
least: the cross's lower passers, who dip to about 11 m, must stay 3 m under its 18 m bottom),
`band` (15 to 25 m: neither side of the cross has its usual room). Each run is fitted and flown
as `skyflock run` would (`deploy.outputs.fly`); the table gives, per experiment and variant:
runs, arrived (obstacles) or recovered (recovery), collisions (ground included), the minimum
obstacle clearance, separation and height above ground, fence breaches, and for recovery the
trimmed-mean recovery frames over all configurations. One worker, in this process.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

from deploy.outputs import fly, scenario_metrics
from deploy.paper import obstacles_jobs, recovery_jobs, trimmed_mean
from protocol.scenario import FenceConfig, Scenario

VARIANTS: dict[str, FenceConfig | None] = {
    "ground": None,
    "floor": FenceConfig(enabled=True, min_altitude_m=15.0, max_altitude_m=120.0),
    "band": FenceConfig(enabled=True, min_altitude_m=15.0, max_altitude_m=25.0),
}


def _with_fence(s: Scenario, fence: FenceConfig | None) -> Scenario:
    return s if fence is None else replace(s, fence=fence)


def _summary(rows: list[dict[str, Any]], recovery: bool) -> dict[str, Any]:
    ms = [r["metrics"] for r in rows]
    out: dict[str, Any] = {
        "runs": len(ms),
        "arrived": sum(bool(m["arrived"]) for m in ms),
        "collisions": sum(m["collisions"]["total"] for m in ms),
        "ground_impacts": sum(m["collisions"]["ground_impacts"] for m in ms),
        "breaches": sum(m["fence"]["breaches"] for m in ms),
        "min_obstacle_clearance_m": min(m["min_obstacle_clearance_m"] for m in ms),
        "min_separation_m": min(m["min_separation_m"] for m in ms),
        "min_height_above_ground_m": min(m["min_height_above_ground_m"] for m in ms),
    }
    if recovery:
        frames = [
            m["recovery_frames"][-1]["recovery_frames"]
            for m in ms
            if m["recovery_frames"] and m["recovery_frames"][-1]["recovery_frames"] is not None
        ]
        out["recovered"] = len(frames)
        out["trimmed_mean_recovery_frames"] = trimmed_mean(frames)
        out["max_recovery_frames"] = max(frames, default=None)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--experiments", nargs="+", default=["obstacles", "recovery"])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--out", type=Path, default=Path("out/fence-cost.json"))
    args = p.parse_args(argv)
    table: dict[str, dict[str, Any]] = {}
    for exp in args.experiments:
        jobs = obstacles_jobs(args.seeds) if exp == "obstacles" else recovery_jobs(args.seeds)
        jobs = [j for j in jobs if not j.key.get("gap")]
        for name in args.variants:
            rows = [
                {**j.key, "metrics": scenario_metrics(fly(_with_fence(j.scenario, VARIANTS[name])))}
                for j in jobs
            ]
            table[f"{exp}/{name}"] = _summary(rows, exp == "recovery")
            print(f"{exp}/{name}: {json.dumps(table[f'{exp}/{name}'])}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"seeds": args.seeds, "table": table}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
