"""Grid points of `skyflock sweep` flown as processes and in-process, side by side.

Run: nice -n 10 python bench/sweep_agreement.py [--scenario demo] [--points 0:0:0 200:0.3:5 ...]
     [--max-duration-s S] [--repeat R]
Each point is LATENCY_MS:DROPOUT:BURST (seed 0, the sweep's first seed). The in-process row is
the sweep's own run (`deploy.sweep.scenario_for` on the same base); the processes rows fly the
same scenario with a router, the world and one process per agent (lockstep clock), `--repeat`
times, to show how much the processes backend differs from itself. Prints formation frames,
recovery frames (the worst), the smallest separation, collisions and the frame count, with each
processes row's relative difference from the in-process one; exit 1 if any differs by more
than 10 %.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from deploy.outputs import fly, scenario_metrics
from deploy.sweep import Point, scenario_for
from protocol.scenario_file import load_scenario

TOLERANCE = 0.10
FIELDS = ("formation_frames", "recovery_frames", "min_separation_m", "frames")


def row(m: dict[str, Any]) -> dict[str, Any]:
    rec = [e["recovery_frames"] for e in m["recovery_frames"]]
    return {
        "formation_frames": m["formation_frames"],
        "recovery_frames": None if None in rec else max(rec, default=None),
        "min_separation_m": m["min_separation_m"],
        "collisions": m["collisions"]["total"],
        "frames": m["frames"],
    }


def rel(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return abs(a - b) / abs(b)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--scenario", default="demo")
    p.add_argument("--points", nargs="+", default=["0:0:0", "200:0.3:5", "1000:0.3:0"])
    p.add_argument("--max-duration-s", type=float)
    p.add_argument("--repeat", type=int, default=1, help="processes runs per point")
    args = p.parse_args()
    base = load_scenario(args.scenario)
    if args.max_duration_s:
        base = replace(base, run=replace(base.run, max_duration_s=args.max_duration_s))
    worst = 0.0
    print(
        "| point | backend | formation frames | recovery frames | min separation m "
        "| collisions | frames | largest difference |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for text in args.points:
        lat, drop, burst = (float(x) for x in text.split(":"))
        values = (("latency_ms", lat), ("dropout", drop), ("burst", burst))
        s = scenario_for(base, Point(values, 0))
        t0 = time.perf_counter()
        ref = row(scenario_metrics(fly(s, backend="inproc")))
        label = f"{lat:g} ms, {drop:g}, B = {burst:g}"
        cells = " | ".join(
            str(ref[k])
            for k in (
                "formation_frames",
                "recovery_frames",
                "min_separation_m",
                "collisions",
                "frames",
            )
        )
        print(
            f"| {label} | in-process ({time.perf_counter() - t0:.0f} s) | {cells} | |", flush=True
        )
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            with tempfile.TemporaryDirectory() as tmp:
                got = row(scenario_metrics(fly(s, backend="processes", out_dir=Path(tmp))))
            diffs = {k: rel(got[k], ref[k]) for k in FIELDS}
            big = max((d for d in diffs.values() if d is not None), default=0.0)
            worst = max(worst, big)
            which = max(diffs, key=lambda k: diffs[k] or 0.0)
            cells = " | ".join(
                str(got[k])
                for k in (
                    "formation_frames",
                    "recovery_frames",
                    "min_separation_m",
                    "collisions",
                    "frames",
                )
            )
            print(
                f"| {label} | processes ({time.perf_counter() - t0:.0f} s) | {cells} "
                f"| {100 * big:.1f} % ({which}) |",
                flush=True,
            )
    print(f"largest difference {100 * worst:.1f} % (tolerance {100 * TOLERANCE:.0f} %)")
    return 0 if worst <= TOLERANCE else 1


if __name__ == "__main__":
    sys.exit(main())
