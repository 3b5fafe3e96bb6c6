"""The arrive-anywhere benchmark: fly generated environments in-process and say which arrive.

Run: python bench/environments.py [--count 60] [--families forest,wall,...] [--seed 0]
                                  [--jobs 2] [--out out/environments] [--write-toml DIR]
                                  [--algorithm-preset defaults] [--dry-run]

Environments come from bench/env_generator.py (seeded; each keeps a passage 3 D wide from start
to destination). Each is flown in-process (deploy.inproc through deploy.outputs.fly) and, once,
without its obstacles (same route, start, wind and seed) for the obstacle-free time. Success is
arriving (world.rules.arrived) with zero collisions. Prints per family and overall: success rate,
the median and 90th percentile of arrival time over obstacle-free time (arrived runs), stuck
agent-seconds (world.stuck), the minimum obstacle clearance and agent separation, and wall time.

Writes OUT/results.json (one record per environment and preset; environments already there are
skipped, so an interrupted run resumes) and OUT/plots/FAMILY.png. `--write-toml DIR` writes
each environment as DIR/ID.toml, which `skyflock run DIR/ID.toml --backend inproc` flies alone.
`--algorithm-preset` names an `[algorithm]` preset (`PRESETS`: `defaults`, the shipped
defaults; `printed`, the paper's algorithm as printed; `no-liveness`, the defaults without the
liveness rules; `protocol.scenario.ALGORITHM_PRESETS`);
a new preset is one entry there.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from multiprocessing import Pool
from pathlib import Path
from typing import Any

import numpy as np

if __package__ in (None, ""):  # run as a script: the repository root, not bench/, on the path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.env_generator import (  # noqa: E402
    FAMILIES,
    environment,
    environments,
    scenario_toml,
    with_algorithm,
)
from deploy.outputs import fly, outcome_text, scenario_metrics  # noqa: E402
from protocol.scenario import ALGORITHM_PRESETS, AlgorithmPreset, Scenario  # noqa: E402
from protocol.scenario_file import load_scenario  # noqa: E402

PRESETS: dict[str, dict[str, Any]] = {
    "defaults": {},
    "bounded-wait": {"bounded_wait": True},
    "escape": {"stuck_escape": True},
    "liveness": {"bounded_wait": True, "stuck_escape": True},
}
"""`[algorithm]` changes per preset name, applied to every environment before it flies."""
PRINTED = AlgorithmPreset.PRINTED
PRESETS[PRINTED.value] = {**ALGORITHM_PRESETS[PRINTED], "preset": PRINTED}
OFF = AlgorithmPreset.NO_LIVENESS
PRESETS[OFF.value] = {**ALGORITHM_PRESETS[OFF], "preset": OFF}


def apply_preset(s: Scenario, preset: str) -> Scenario:
    return with_algorithm(s, **PRESETS[preset]) if PRESETS[preset] else s


def _flight(s: Scenario) -> tuple[dict[str, Any], float]:
    t0 = time.perf_counter()
    m = scenario_metrics(fly(s))
    return m, time.perf_counter() - t0


def fly_environment(job: tuple[str, int, int, str]) -> dict[str, Any]:
    """Fly one environment (family, index, seed, preset) and its obstacle-free twin; the record."""
    family, index, seed, preset = job
    env = environment(family, index, seed)
    s = apply_preset(env.scenario, preset)
    m, wall = _flight(s)
    if s.obstacles:
        free, free_wall = _flight(replace(s, obstacles=()))
    else:
        free, free_wall = m, 0.0
    t = m["duration_s"] if m["arrived"] else None
    t_free = free["duration_s"] if free["arrived"] else None
    collisions = m["collisions"]["total"]
    return {
        "id": env.id,
        "preset": preset,
        "family": family,
        "index": index,
        "seed": seed,
        "difficulty": env.difficulty,
        "params": env.params,
        "agents": s.agents.count,
        "shape": s.formation.shape.value,
        "route_length_m": round(env.route_length_m, 1),
        "max_duration_s": s.run.max_duration_s,
        "outcome": m["outcome"],
        "arrived": bool(m["arrived"]),
        "collisions": collisions,
        "success": bool(m["arrived"]) and collisions == 0,
        "time_s": t,
        "free_time_s": t_free,
        "free_outcome": free["outcome"],
        "time_ratio": None if t is None or not t_free else round(t / t_free, 3),
        "stuck_agent_s": round(sum(a["stuck_s"] for a in m["stuck"]), 2),
        "stuck": sorted(m["stuck"], key=lambda a: -a["longest_s"])[:5],
        "stuck_agents": len(m["stuck"]),
        "summary": outcome_text(m),
        "min_clearance_m": m["min_obstacle_clearance_m"],
        "min_separation_m": m["min_separation_m"],
        "final_formation_error_m": m["final_formation_error_m"],
        "wall_s": round(wall, 2),
        "free_wall_s": round(free_wall, 2),
    }


# --- results -----------------------------------------------------------------------------------


def load_results(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    records: list[dict[str, Any]] = json.loads(path.read_text())["records"]
    return records


def save_results(path: Path, records: list[dict[str, Any]]) -> None:
    meta = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"meta": meta, "records": records}, indent=1))
    tmp.replace(path)


def _fmt(x: float | None, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}"


def _row(name: str, rs: list[dict[str, Any]]) -> str:
    ratios = [r["time_ratio"] for r in rs if r["time_ratio"] is not None]
    clr = [r["min_clearance_m"] for r in rs if r["min_clearance_m"] is not None]
    sep = [r["min_separation_m"] for r in rs if r["min_separation_m"] is not None]
    ok = sum(r["success"] for r in rs)
    return (
        f"| {name} | {len(rs)} | {ok}/{len(rs)} ({100.0 * ok / len(rs):.0f} %) | "
        f"{sum(r['arrived'] for r in rs)} | {sum(r['collisions'] > 0 for r in rs)} | "
        f"{_fmt(float(np.median(ratios)) if ratios else None)} | "
        f"{_fmt(float(np.percentile(ratios, 90)) if ratios else None)} | "
        f"{sum(r['stuck_agent_s'] for r in rs):.0f} | {sum(r['stuck_agents'] > 0 for r in rs)} | "
        f"{_fmt(min(clr) if clr else None)} | {_fmt(min(sep) if sep else None)} | "
        f"{np.median([r['wall_s'] + r['free_wall_s'] for r in rs]):.0f} |"
    )


def table(records: list[dict[str, Any]], families: tuple[str, ...]) -> str:
    """The markdown table: one row per family and one overall."""
    lines = [
        "| family | envs | success | arrived | runs with collisions | median T/T_free | "
        "p90 T/T_free | stuck agent-s | runs with stuck agents | min clearance m | "
        "min separation m | median wall s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for fam in families:
        rs = [r for r in records if r["family"] == fam]
        if rs:
            lines.append(_row(fam, rs))
    if records:
        lines.append(_row("**all**", records))
    return "\n".join(lines)


def plot_family(records: list[dict[str, Any]], family: str, path: Path) -> None:
    """T/T_free against difficulty (failures as red crosses on top) and stuck agent-seconds
    against the number of agents."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rs = [r for r in records if r["family"] == family]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    try:
        ok = [r for r in rs if r["success"] and r["time_ratio"] is not None]
        bad = [r for r in rs if not r["success"]]
        top = max([r["time_ratio"] for r in ok] + [1.5]) * 1.1
        a.scatter([r["difficulty"] for r in ok], [r["time_ratio"] for r in ok], c="tab:blue")
        a.scatter([r["difficulty"] for r in bad], [top] * len(bad), c="tab:red", marker="x")
        a.axhline(1.5, color="gray", ls="--", lw=0.8)
        a.set(xlabel="difficulty u", ylabel="arrival time / obstacle-free time")
        a.set_title(f"{family}: {len(ok)}/{len(rs)} succeed (failures at top)")
        b.scatter(
            [r["agents"] for r in rs],
            [r["stuck_agent_s"] for r in rs],
            c=["tab:blue" if r["success"] else "tab:red" for r in rs],
        )
        b.set_xscale("log")
        b.set(xlabel="agents", ylabel="stuck agent-seconds", title="stuck time (red: failed)")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
    finally:
        plt.close(fig)


# --- command line ------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--count", type=int, default=60, help="environments, families in turn")
    ap.add_argument("--families", default=",".join(FAMILIES), help="comma-separated")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--out", type=Path, default=Path("out/environments"))
    ap.add_argument("--write-toml", type=Path, metavar="DIR", help="write DIR/ID.toml")
    ap.add_argument("--algorithm-preset", choices=sorted(PRESETS), default="defaults")
    ap.add_argument("--dry-run", action="store_true", help="generate (and write) only")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    families = tuple(f for f in args.families.split(",") if f)
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        ap.error(f"--families: unknown {unknown}; expected some of {', '.join(FAMILIES)}")
    envs = environments(args.count, families, args.seed)
    if args.write_toml is not None:
        args.write_toml.mkdir(parents=True, exist_ok=True)
        for e in envs:
            header = f"{e.id}: generated by bench/environments.py --seed {args.seed}\n{e.params}"
            toml = args.write_toml / f"{e.id}.toml"
            toml.write_text(scenario_toml(e.scenario, header))
            if load_scenario(toml) != e.scenario:
                raise AssertionError(f"{toml} does not load to the scenario it was written from")
        print(f"wrote {len(envs)} scenario files to {args.write_toml}", file=sys.stderr)
    if args.dry_run:
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "results.json"
    records = load_results(path)
    done = {(r["id"], r["preset"]) for r in records}
    jobs = [
        (e.family, e.index, args.seed, args.algorithm_preset)
        for e in envs
        if (e.id, args.algorithm_preset) not in done
    ]
    print(f"{len(envs)} environments, {len(jobs)} to fly ({args.jobs} jobs)", file=sys.stderr)
    t0 = time.perf_counter()
    if jobs:
        from tqdm import tqdm

        quiet = args.quiet or not sys.stderr.isatty()
        with (
            Pool(args.jobs) as pool,
            tqdm(total=len(jobs), unit="env", disable=quiet, file=sys.stderr) as bar,
        ):
            for rec in pool.imap_unordered(fly_environment, jobs):
                records.append(rec)
                save_results(path, records)
                bar.update(1)
                if not rec["success"]:
                    bar.write(f"{rec['id']}: {rec['summary']}", file=sys.stderr)
    wall = time.perf_counter() - t0
    ids = {e.id for e in envs}
    mine = [r for r in records if r["id"] in ids and r["preset"] == args.algorithm_preset]
    print(f"\npreset {args.algorithm_preset}, seed {args.seed}, {len(mine)} environments")
    print(table(mine, families))
    print(f"\nflown in {wall:.0f} s wall with {args.jobs} jobs", file=sys.stderr)
    (args.out / "plots").mkdir(exist_ok=True)
    for fam in families:
        if any(r["family"] == fam for r in mine):
            plot_family(mine, fam, args.out / "plots" / f"{fam}.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
