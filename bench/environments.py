"""The arrive-anywhere benchmark: fly generated environments in-process and say which arrive.

Run: python bench/environments.py [--count 60] [--families forest,wall,...] [--seed 0]
                                  [--jobs 2] [--out out/environments] [--write-toml DIR]
                                  [--algorithm-preset defaults] [--obstacles map|sensor|both]
                                  [--dry-run] [--quiet]

Environments come from bench/env_generator.py (seeded; each keeps a passage 3 D wide from start
to destination). Each is flown in-process (deploy.inproc through deploy.outputs.fly) in each
obstacle mode (`OBSTACLE_MODES`: `map`, every obstacle charted in `[obstacle_map]` and read as
far as `MAP_RANGE_M`; `sensor`, none charted, every obstacle known only through the sensor,
today's flights) and, once, without its obstacles (same route, start, wind and seed) for the
obstacle-free time. Success is arriving (world.rules.arrived) with zero collisions. Prints per
mode, family and overall: success rate, the median and 90th percentile of arrival time over
obstacle-free time (arrived runs), stuck agent-seconds (world.stuck), the minimum obstacle
clearance, agent separation and height above ground (ground impacts count as collisions), and
wall time; with both modes, their headline figures side by
side (bench/env_report.py).

Writes OUT/results.json (one record per environment, preset and mode, saved after each
environment; those already there are skipped, so an interrupted run resumes with the same
command) and OUT/plots/FAMILY.png (success, T/T_free and clearance, per mode). A progress line
per environment goes to stderr (a bar on a terminal). `--write-toml DIR` writes each environment
as flown, DIR/ID-MODE.toml, which `skyflock run DIR/ID-MODE.toml --backend inproc` flies alone.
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
    Environment,
    environment,
    environments,
    scenario_toml,
    with_algorithm,
)
from bench.env_report import mode_of, plot_family, side_by_side, table  # noqa: E402
from deploy.outputs import fly, outcome_text, scenario_metrics  # noqa: E402
from protocol.scenario import (  # noqa: E402
    ALGORITHM_PRESETS,
    AlgorithmPreset,
    ObstacleMapConfig,
    Scenario,
)
from protocol.scenario_file import load_scenario, validate_scenario  # noqa: E402

_NONE = {"bounded_wait": False, "stuck_escape": False, "rally_point": False}
PRESETS: dict[str, dict[str, Any]] = {
    "defaults": {},
    # One liveness rule at a time, then the first two (as measured before they became defaults).
    "bounded-wait": {**_NONE, "bounded_wait": True},
    "escape": {**_NONE, "stuck_escape": True},
    "liveness": {**_NONE, "bounded_wait": True, "stuck_escape": True},
}
"""`[algorithm]` changes per preset name, applied to every environment before it flies; every
named preset of `protocol.scenario.ALGORITHM_PRESETS` is one too."""
for _p in AlgorithmPreset:
    if _p != AlgorithmPreset.DEFAULTS:
        PRESETS[_p.value] = {**ALGORITHM_PRESETS[_p], "preset": _p}
PRINTED = AlgorithmPreset.PRINTED
OFF = AlgorithmPreset.NO_LIVENESS


MAP_RANGE_M = 30.0
"""How far around itself an agent reads its map in the `map` mode: twice the sensor's 15 m (a map
has no physical reach; 30 m covers the obstacle boundary and the braking distance at v_max, 14 m
with its margin, with room to spare). docs/results.md, "Obstacle map", measures it."""
OBSTACLE_MODES: dict[str, ObstacleMapConfig] = {
    "map": ObstacleMapConfig(charted="all", range_m=MAP_RANGE_M),
    "sensor": ObstacleMapConfig(charted="none"),
}
"""`[obstacle_map]` per obstacle mode: `map`, every obstacle charted (with the sensor on, as in
every simulated flight); `sensor`, none, every obstacle known only through the sensor."""


def apply_preset(s: Scenario, preset: str) -> Scenario:
    return with_algorithm(s, **PRESETS[preset]) if PRESETS[preset] else s


def _flight(s: Scenario) -> tuple[dict[str, Any], float]:
    t0 = time.perf_counter()
    m = scenario_metrics(fly(s))
    return m, time.perf_counter() - t0


def flown_scenario(env: Environment, preset: str, mode: str) -> Scenario:
    """The scenario an environment is flown as: its preset and its obstacle mode applied."""
    s = apply_preset(env.scenario, preset)
    return validate_scenario(replace(s, obstacle_map=OBSTACLE_MODES[mode]))


def fly_environment(job: tuple[str, int, int, str, tuple[str, ...]]) -> list[dict[str, Any]]:
    """Fly one environment (family, index, seed, preset) in each of its obstacle modes, and its
    obstacle-free twin once (no obstacles, so the same flight in every mode); one record each."""
    family, index, seed, preset, modes = job
    env = environment(family, index, seed)
    flights = {mode: _flight(flown_scenario(env, preset, mode)) for mode in modes}
    s = flown_scenario(env, preset, modes[0])
    if s.obstacles:
        free, free_wall = _flight(replace(s, obstacles=(), obstacle_map=OBSTACLE_MODES["sensor"]))
    else:
        free, free_wall = flights[modes[0]]
    return [_record(env, seed, s, preset, mode, *flights[mode], free, free_wall) for mode in modes]


def _record(
    env: Environment,
    seed: int,
    s: Scenario,
    preset: str,
    mode: str,
    m: dict[str, Any],
    wall: float,
    free: dict[str, Any],
    free_wall: float,
) -> dict[str, Any]:
    t = m["duration_s"] if m["arrived"] else None
    t_free = free["duration_s"] if free["arrived"] else None
    collisions = m["collisions"]["total"]
    return {
        "id": env.id,
        "preset": preset,
        "obstacles": mode,
        "family": env.family,
        "index": env.index,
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
        "ground_impacts": m["collisions"].get("ground_impacts", 0),
        "min_height_m": m.get("min_height_above_ground_m"),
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


# --- command line ------------------------------------------------------------------------------


def write_tomls(
    envs: list[Environment], out: Path, preset: str, modes: list[str], seed: int
) -> None:
    """Each environment as flown, OUT/ID-MODE.toml, checked to load back to that scenario."""
    out.mkdir(parents=True, exist_ok=True)
    for e in envs:
        for mode in modes:
            s = flown_scenario(e, preset, mode)
            header = (
                f"{e.id}: generated by bench/environments.py --seed {seed} "
                f"--algorithm-preset {preset} --obstacles {mode}\n{e.params}"
            )
            toml = out / f"{e.id}-{mode}.toml"
            toml.write_text(scenario_toml(s, header))
            if load_scenario(toml) != s:
                raise AssertionError(f"{toml} does not load to the scenario it was written from")
    print(f"wrote {len(envs) * len(modes)} scenario files to {out}", file=sys.stderr)


def progress_line(done: int, total: int, elapsed_s: float, recs: list[dict[str, Any]]) -> str:
    """`[12/300] wall-0-3: map ok 1.21, sensor timed_out; 2 min, about 48 min left`."""
    left = elapsed_s / done * (total - done) if done else 0.0
    said = ", ".join(
        f"{r['obstacles']} "
        + (f"ok {_ratio(r)}" if r["success"] else f"{r['outcome']}, {r['collisions']} collisions")
        for r in recs
    )
    return (
        f"[{done}/{total}] {recs[0]['id']}: {said}; "
        f"{elapsed_s / 60.0:.0f} min, about {left / 60.0:.0f} min left"
    )


def _ratio(r: dict[str, Any]) -> str:
    return "-" if r["time_ratio"] is None else f"{r['time_ratio']:.2f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--count", type=int, default=60, help="environments, families in turn")
    ap.add_argument("--families", default=",".join(FAMILIES), help="comma-separated")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    ap.add_argument("--out", type=Path, default=Path("out/environments"))
    ap.add_argument("--write-toml", type=Path, metavar="DIR", help="write DIR/ID-MODE.toml")
    ap.add_argument("--algorithm-preset", choices=sorted(PRESETS), default="defaults")
    ap.add_argument(
        "--obstacles",
        choices=("map", "sensor", "both"),
        default="both",
        help="map: every obstacle charted; sensor: none (sensor only); both (default)",
    )
    ap.add_argument("--dry-run", action="store_true", help="generate (and write) only")
    ap.add_argument("--quiet", action="store_true", help="no progress")
    args = ap.parse_args(argv)
    families = tuple(f for f in args.families.split(",") if f)
    unknown = [f for f in families if f not in FAMILIES]
    if unknown:
        ap.error(f"--families: unknown {unknown}; expected some of {', '.join(FAMILIES)}")
    if args.count < 1 or args.jobs < 1:
        ap.error("--count and --jobs: at least 1")
    modes = list(OBSTACLE_MODES) if args.obstacles == "both" else [args.obstacles]
    preset = args.algorithm_preset
    envs = environments(args.count, families, args.seed)
    if args.write_toml is not None:
        write_tomls(envs, args.write_toml, preset, modes, args.seed)
    if args.dry_run:
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "results.json"
    records = load_results(path)
    done = {(r["id"], r["preset"], mode_of(r)) for r in records}
    jobs = []
    for e in envs:
        todo = tuple(m for m in modes if (e.id, preset, m) not in done)
        if todo:
            jobs.append((e.family, e.index, args.seed, preset, todo))
    print(
        f"{len(envs)} environments x {'/'.join(modes)}, {len(jobs)} to fly ({args.jobs} jobs); "
        f"records in {path} (rerun the same command to resume)",
        file=sys.stderr,
    )
    t0 = time.perf_counter()
    if jobs:
        from tqdm import tqdm

        bar_on = not args.quiet and sys.stderr.isatty()
        with (
            Pool(args.jobs) as pool,
            tqdm(total=len(jobs), unit="env", disable=not bar_on, file=sys.stderr) as bar,
        ):
            for k, recs in enumerate(pool.imap_unordered(fly_environment, jobs), 1):
                records.extend(recs)
                save_results(path, records)
                bar.update(1)
                line = progress_line(k, len(jobs), time.perf_counter() - t0, recs)
                if bar_on:
                    bar.set_postfix_str(line.split("] ", 1)[1][:60])
                    for r in recs:
                        if not r["success"]:
                            bar.write(f"{r['id']} ({r['obstacles']}): {r['summary']}")
                elif not args.quiet:
                    print(line, file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    ids = {e.id for e in envs}
    mine = [r for r in records if r["id"] in ids and r["preset"] == preset and mode_of(r) in modes]
    for mode in modes:
        rs = [r for r in mine if mode_of(r) == mode]
        print(f"\npreset {preset}, obstacles {mode}, seed {args.seed}, {len(rs)} environments")
        print(table(rs, families))
    if len(modes) > 1:
        print(f"\npreset {preset}, seed {args.seed}: {' / '.join(modes)} side by side")
        print(side_by_side(mine, families, modes))
    print(f"\nflown in {wall:.0f} s wall with {args.jobs} jobs", file=sys.stderr)
    (args.out / "plots").mkdir(exist_ok=True)
    for fam in families:
        if any(r["family"] == fam for r in mine):
            plot_family(mine, fam, args.out / "plots" / f"{fam}.png")
    print(f"plots in {args.out / 'plots'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
