"""How fast the in-process runner steps N agents (frames per second, one core).

Run: python bench/inproc_speed.py [--agents 10 100 300 1000] [--frames 200] [--radius 60 30]
                                  [--scenario FILE ...] [--against DIR]
Prints one row per N: CPU time per frame (this process: the machine's other load does not
count, wall time does), frames per second of CPU time, the cost per agent, and the share of
each phase (sensing, delivery pairs, agent logic, world step). The swarm starts spread out at
the density of the demo (about one agent per 2,000 m^3), so every agent has a realistic number
of peers within the broadcast radius. `--scenario FILE` adds a row per scenario file, flown as
it is (e.g. an environment of bench/environments.py written with `--write-toml`), cut to
`--frames` frames. `--against DIR` measures every row twice, in fresh processes taking turns:
once with this tree and once with the tree at DIR (for instance an unmodified checkout), and
prints the ratio of the CPU times; `--rounds K` takes K turns each (this tree, DIR, this tree,
...) and prints the medians, with the machine's load average before and after each row.
`--one '{"scenario": FILE}'` (or `'{"agents": N, "radius_m": R}'`) flies one row in this process
and prints it as JSON: under `valgrind --tool=callgrind` it gives a load-independent count.
`--digest` flies every row (and the golden flights of bench/inproc_golden.py) and prints the
SHA-256 of its whole recording instead: two trees that print the same digests flew the same
trajectories bit for bit (`--against DIR` compares them).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from protocol.scenario import AgentsConfig, CommsConfig, RunConfig, Scenario
from world.recording import ARRAY_KEYS

HERE = Path(__file__).resolve().parent.parent


def scenario(n: int, frames: int, radius_m: float = 60.0) -> Scenario:
    side = (n * 2000.0 / 10.0) ** 0.5  # 10 m thick slab at the demo's density
    return Scenario(
        name=f"bench-{n}",
        agents=AgentsConfig(count=n, start_extent_m=(side, side, 10.0)),
        comms=CommsConfig(broadcast_radius_m=radius_m, table_capacity=96),
        run=RunConfig(max_duration_s=frames / 50.0, stop_on_arrival=False),
    )


def measure(row: dict[str, Any], frames: int) -> dict[str, Any]:
    """Fly one row in this process: CPU and wall seconds per frame, phase shares of CPU."""
    from agent.brain import Brains
    from deploy import inproc
    from world.world import World

    if "scenario" in row:
        from protocol.scenario_file import load_scenario

        s = load_scenario(row["scenario"])
        s = replace(s, run=replace(s.run, max_duration_s=frames * s.dt_s))
    else:
        s = scenario(row["agents"], frames, row["radius_m"])
    totals: dict[str, float] = {}

    def wrap(name: str, fn: Any) -> Any:
        def timed(*a: Any, **k: Any) -> Any:
            t = time.process_time()
            try:
                return fn(*a, **k)
            finally:
                totals[name] = totals.get(name, 0.0) + time.process_time() - t

        return timed

    patched = [(World, "sense"), (World, "step"), (Brains, "tick"), (inproc, "radius_pairs")]
    saved = [getattr(owner, name) for owner, name in patched]
    names = ["sense", "world", "agents", "pairs"]
    for (owner, attr), fn, name in zip(patched, saved, names, strict=True):
        setattr(owner, attr, wrap(name, fn))
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        run = inproc.run_inproc(s)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        for (owner, attr), fn in zip(patched, saved, strict=True):
            setattr(owner, attr, fn)
    n_frames = run.recording.frames + 1
    pos = run.recording.positions_m[-1]
    rows, _ = inproc.radius_pairs(pos, pos, s.comms.broadcast_radius_m)
    return {
        "agents": s.agents.count,
        "radius_m": s.comms.broadcast_radius_m,
        "msgs": rows.shape[0] / s.agents.count,
        "frames": n_frames,
        "cpu_s": cpu / n_frames,
        "wall_s": wall / n_frames,
        "shares": {k: v / cpu for k, v in sorted(totals.items())},
    }


def digest(row: dict[str, Any], frames: int) -> dict[str, Any]:
    """The SHA-256 of every array of the row's recording (and the number of frames)."""
    from deploy import inproc

    if "golden" in row:
        from bench.inproc_golden import case_scenario

        s = case_scenario(row["golden"])
    elif "scenario" in row:
        from protocol.scenario_file import load_scenario

        s = load_scenario(row["scenario"])
        s = replace(s, run=replace(s.run, max_duration_s=frames * s.dt_s))
    else:
        s = scenario(row["agents"], frames, row["radius_m"])
    rec = inproc.run_inproc(s).recording
    h = hashlib.sha256()
    for key in ARRAY_KEYS:
        h.update(np.ascontiguousarray(getattr(rec, key)).tobytes())
    return {"frames": rec.frames, "sha256": h.hexdigest()}


def in_subprocess(
    tree: Path, row: dict[str, Any], frames: int, mode: str = "--one"
) -> dict[str, Any]:
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, str(Path(__file__).resolve()), mode, json.dumps(row)]
    out = subprocess.run(
        [*cmd, "--frames", str(frames)], env=env, check=True, capture_output=True, text=True
    )
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def digests(args: argparse.Namespace) -> None:
    """`--digest`: the recordings' digests of this tree (and of `--against`), row by row."""
    from bench.inproc_golden import CASES

    rows: list[dict[str, Any]] = [{"golden": name} for name in CASES]
    rows += [{"scenario": f} for f in args.scenario]  # a shipped name or a file, cut to --frames
    rows += [{"agents": n, "radius_m": r} for r in args.radius for n in args.agents]
    same = True
    for row in rows:
        here = in_subprocess(HERE, row, args.frames, "--one-digest")
        line = f"{json.dumps(row):>40} {here['frames']:>6} {here['sha256'][:16]}"
        if args.against is not None:
            there = in_subprocess(args.against, row, args.frames, "--one-digest")
            equal = here == there
            same &= equal
            line += f" {there['sha256'][:16]} {'same' if equal else 'DIFFERENT'}"
        print(line, flush=True)
    if not same:
        sys.exit(1)


def line(label: str, r: dict[str, Any]) -> str:
    per = r["cpu_s"]
    shares = " ".join(f"{k} {v:4.0%}" for k, v in r["shares"].items())
    return (
        f"{label:>16} {r['agents']:>6} {r['msgs']:>6.1f} {per * 1e3:>8.2f} {1 / per:>8.1f} "
        f"{per / r['agents'] * 1e6:>8.1f} {r['wall_s'] * 1e3:>8.2f}  {shares}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="*", default=[10, 100, 300, 1000])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument(
        "--radius",
        type=float,
        nargs="+",
        default=[60.0, 30.0],
        help="broadcast radii R to measure (m)",
    )
    ap.add_argument("--scenario", nargs="*", default=[], help="scenario files to fly as well")
    ap.add_argument("--against", type=Path, help="a second tree to measure every row with")
    ap.add_argument("--rounds", type=int, default=1, help="turns per tree with --against")
    ap.add_argument("--digest", action="store_true", help="print the recordings' SHA-256")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # one row, as JSON, printed as JSON
    ap.add_argument("--one-digest", help=argparse.SUPPRESS)  # one row's digest, as JSON
    args = ap.parse_args()
    if args.one:
        print(json.dumps(measure(json.loads(args.one), args.frames)))
        return
    if args.one_digest:
        print(json.dumps(digest(json.loads(args.one_digest), args.frames)))
        return
    if args.digest:
        digests(args)
        return
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"python {platform.python_version()}, numpy {np.__version__}"
    )
    print(
        f"{'row':>16} {'agents':>6} {'msgs':>6} {'cpu ms':>8} {'frames/s':>8} {'us/agent':>8} "
        f"{'wall ms':>8}  phases (share of CPU)"
    )
    rows: list[dict[str, Any]] = [{"scenario": str(Path(f).resolve())} for f in args.scenario]
    rows += [{"agents": n, "radius_m": r} for r in args.radius for n in args.agents]
    for row in rows:
        label = Path(row["scenario"]).stem if "scenario" in row else f"R {row['radius_m']:.0f}"
        if args.against is None:
            print(line(label, measure(row, args.frames)), flush=True)
            continue
        load = os.getloadavg()[0]
        turns: dict[str, list[dict[str, Any]]] = {"this": [], "against": []}
        for _ in range(max(args.rounds, 1)):
            turns["this"].append(in_subprocess(HERE, row, args.frames))
            turns["against"].append(in_subprocess(args.against, row, args.frames))
        here, there = (_median(turns[k]) for k in ("this", "against"))
        print(line(f"{label} this", here), flush=True)
        print(line(f"{label} against", there), flush=True)
        print(
            f"{'':>16} CPU per frame: {there['cpu_s'] / here['cpu_s']:.2f} x faster, wall "
            f"{there['wall_s'] / here['wall_s']:.2f} x (median of {len(turns['this'])}; load "
            f"average {load:.1f} -> {os.getloadavg()[0]:.1f})",
            flush=True,
        )


def _median(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run of median CPU time, with the median wall time of all runs."""
    by_cpu = sorted(runs, key=lambda r: float(r["cpu_s"]))
    mid = dict(by_cpu[len(by_cpu) // 2])
    mid["wall_s"] = float(np.median([r["wall_s"] for r in runs]))
    return mid


if __name__ == "__main__":
    main()
