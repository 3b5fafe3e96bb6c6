"""What `flight.mcap` costs: run time with and without it, and its size per agent-minute.

Run: nice -n 10 python bench/recording_cost.py [--agents 10 1000] [--frames 250]
Flies the in-process runner N agents for F frames (the swarm spread at the demo's density, as
bench/inproc_speed.py), then writes the run's flight.mcap (deploy.record_mcap, as `skyflock
run` does after the flight) and reads it back with `skyflock replay`'s reader. Prints per N:
the flight's wall time (no MCAP), the MCAP's write time and the share it adds, the file size,
its size per agent-minute of flight, and the replay's read time.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

from deploy import inproc
from deploy.outputs import scenario_metrics
from deploy.record_mcap import write_run_mcap
from deploy.replay import read_flight
from protocol.scenario import AgentsConfig, CommsConfig, RunConfig, Scenario


def scenario(n: int, frames: int) -> Scenario:
    side = (n * 2000.0 / 10.0) ** 0.5  # 10 m thick slab at the demo's density
    return Scenario(
        name=f"mcap-{n}",
        agents=AgentsConfig(count=n, start_extent_m=(side, side, 10.0)),
        comms=CommsConfig(broadcast_radius_m=60.0, table_capacity=96),
        run=RunConfig(max_duration_s=frames / 50.0, stop_on_arrival=False),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 1000])
    ap.add_argument("--frames", type=int, default=250)
    args = ap.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"python {platform.python_version()}, nice {os.nice(0)}"
    )
    print(
        f"{'agents':>6} {'frames':>6} {'flight s':>8} {'mcap s':>7} {'+share':>7} "
        f"{'with s':>7} {'MB':>7} {'kB/agent-min':>12} {'read s':>7}"
    )
    for n in args.agents:
        s = scenario(n, args.frames)
        t0 = time.perf_counter()
        run = inproc.run_inproc(s)
        flight = time.perf_counter() - t0
        metrics = scenario_metrics(run)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "flight.mcap"
            t0 = time.perf_counter()
            write_run_mcap(path, run, metrics)
            write = time.perf_counter() - t0
            size = path.stat().st_size
            t0 = time.perf_counter()
            read_flight(path)
            read = time.perf_counter() - t0
        frames = run.recording.frames + 1
        agent_min = n * frames * s.dt_s / 60.0
        print(
            f"{n:>6} {frames:>6} {flight:>8.1f} {write:>7.1f} {write / flight:>7.0%} "
            f"{flight + write:>7.1f} {size / 1e6:>7.2f} {size / 1e3 / agent_min:>12.0f} "
            f"{read:>7.1f}",
            flush=True,
        )


if __name__ == "__main__":
    main()
