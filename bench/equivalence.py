"""Two ways of flying the same scenario, side by side (lockstep clock, no impairment).

Run: python bench/equivalence.py [--scenarios demo cross ...] [--pair inproc processes]
     python bench/equivalence.py --scenarios demo --pair processes mavlink
Variants: `inproc` (the whole swarm in one process), `processes` (router, world and one process
per agent, bus vehicles), `mavlink` (processes, the world posing as ArduPilot and PX4 autopilots
and each agent flying its own over MAVLink on UDP). Flies each scenario both ways and prints
success, collisions, frames to form, recovery frames and minimum separation side by side, with
the relative difference of the frame counts.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from deploy.outputs import fly, scenario_metrics
from protocol.scenario_file import load_scenario, shipped_scenarios

VARIANTS: dict[str, dict[str, str]] = {
    "inproc": {"backend": "inproc"},
    "processes": {"backend": "processes"},
    "mavlink": {"backend": "processes", "vehicles": "mavlink"},
}


def summary(m: dict) -> dict:
    rec = [e["recovery_frames"] for e in m["recovery_frames"]]
    return {
        "outcome": m["outcome"],
        "arrived": m["arrived"],
        "collisions": m["collisions"]["total"],
        "formation_frames": m["formation_frames"],
        "recovery_frames": rec,
        "min_separation_m": m["min_separation_m"],
        "frames": m["frames"],
    }


def rel(a: float | None, b: float | None) -> str:
    if a is None or b is None:
        return "-"
    return f"{abs(a - b) / max(abs(b), 1):.1%}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", nargs="+", default=sorted(shipped_scenarios()))
    ap.add_argument(
        "--pair",
        nargs=2,
        choices=sorted(VARIANTS),
        default=["inproc", "processes"],
        help="the two variants to compare (default: inproc processes)",
    )
    ap.add_argument(
        "--out",
        type=Path,
        help="keep every run's output (logs, metrics, trajectories) in OUT/SCENARIO-VARIANT "
        "(default: a temporary folder, removed)",
    )
    args = ap.parse_args()
    first, second = args.pair
    print(
        "| scenario | backend | outcome | collisions | formation frames | recovery frames | "
        "min separation m | frames | wall s |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name in args.scenarios:
        s = load_scenario(name)
        rows = {}
        for variant in (first, second):
            with tempfile.TemporaryDirectory() as tmp:
                out = Path(tmp) if args.out is None else args.out / f"{name}-{variant}"
                t = time.monotonic()
                m = scenario_metrics(fly(s, out_dir=out, **VARIANTS[variant]))
                rows[variant] = (summary(m), time.monotonic() - t)
        for backend, (r, wall) in rows.items():
            print(
                f"| {name} | {backend} | {r['outcome']} | {r['collisions']} | "
                f"{r['formation_frames']} | {r['recovery_frames']} | "
                f"{r['min_separation_m']:.2f} | {r['frames']} | {wall:.0f} |"
            )
        a, b = rows[second][0], rows[first][0]
        recs = ", ".join(
            rel(x, y) for x, y in zip(a["recovery_frames"], b["recovery_frames"], strict=False)
        )
        print(
            f"| {name} | difference | | | {rel(a['formation_frames'], b['formation_frames'])} "
            f"| {recs or '-'} | | {rel(a['frames'], b['frames'])} | |",
            flush=True,
        )


if __name__ == "__main__":
    main()
