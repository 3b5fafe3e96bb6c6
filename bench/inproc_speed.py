"""How fast the in-process runner steps N agents (frames per second of wall time, one core).

Run: python bench/inproc_speed.py [--agents 10 100 300 1000] [--frames 200]
Prints one row per N: wall time per frame, frames per second, and the cost per agent, plus the
share of each phase (sensing, delivery, agent logic, world) measured with cProfile-free timers.
The swarm starts spread out at the density of the demo (about one agent per 2,000 m^3), so
every agent has a realistic number of peers within the broadcast radius.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from deploy import inproc
from protocol.scenario import AgentsConfig, CommsConfig, RunConfig, Scenario


def scenario(n: int, frames: int, radius_m: float = 60.0) -> Scenario:
    side = (n * 2000.0 / 10.0) ** 0.5  # 10 m thick slab at the demo's density
    return Scenario(
        name=f"bench-{n}",
        agents=AgentsConfig(count=n, start_extent_m=(side, side, 10.0)),
        comms=CommsConfig(broadcast_radius_m=radius_m, table_capacity=96),
        run=RunConfig(max_duration_s=frames / 50.0, stop_on_arrival=False),
    )


class PhaseTimer:
    """Wraps the runner's phases (module-level functions) to add up their wall time."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = {}

    def wrap(self, name: str, fn):  # type: ignore[no-untyped-def]
        def timed(*a, **k):  # type: ignore[no-untyped-def]
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                self.totals[name] = self.totals.get(name, 0.0) + time.perf_counter() - t

        return timed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 100, 300, 1000])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument(
        "--radius",
        type=float,
        nargs="+",
        default=[60.0, 30.0],
        help="broadcast radii R to measure (m)",
    )
    args = ap.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"python {platform.python_version()}, numpy {np.__version__}"
    )
    print(
        f"{'R m':>5} {'agents':>7} {'msgs/agent':>10} {'ms/frame':>9} {'frames/s':>9} "
        f"{'us/agent':>9}  phases (share of wall)"
    )
    for radius, n in [(r, n) for r in args.radius for n in args.agents]:
        timer = PhaseTimer()
        originals = {k: getattr(inproc, k) for k in ("sense", "radius_pairs", "step_vehicles")}
        brains_tick = inproc.Brains.tick
        for k, fn in originals.items():
            setattr(inproc, k, timer.wrap(k, fn))
        inproc.Brains.tick = timer.wrap("agents", brains_tick)  # type: ignore[method-assign]
        try:
            s = scenario(n, args.frames, radius)
            t0 = time.perf_counter()
            run = inproc.run_inproc(s)
            wall = time.perf_counter() - t0
        finally:
            for k, fn in originals.items():
                setattr(inproc, k, fn)
            inproc.Brains.tick = brains_tick  # type: ignore[method-assign]
        frames = run.recording.frames + 1
        per = wall / frames
        shares = " ".join(f"{k} {v / wall:4.0%}" for k, v in sorted(timer.totals.items()))
        pos = run.recording.positions_m[-1]
        rows, _ = inproc.radius_pairs(pos, pos, radius)
        msgs = rows.shape[0] / n
        print(
            f"{radius:>5.0f} {n:>7} {msgs:>10.1f} {per * 1e3:>9.2f} {1 / per:>9.1f} "
            f"{per / n * 1e6:>9.1f}  {shares}"
        )


if __name__ == "__main__":
    main()
