"""Generated environments flown in-process and as processes: do they end the same way?

Run: python bench/env_processes.py [--count 3] [--max-agents 8] [--seed 0] [--obstacles map]
                                   [--families forest,wall,...] [--out out/env-processes]

Takes the first `--count` environments of bench/env_generator.py (families in turn, seed
`--seed`) that have at most `--max-agents` agents, flies each with today's defaults in the
obstacle mode `--obstacles` (bench/environments.py `OBSTACLE_MODES`) on both backends
(`inproc`; `processes`: a Zenoh router, a world process and one process per agent, lockstep)
and prints their outcomes side by side: outcome, collisions, arrival time, minimum clearance and
separation, lowest height above ground. `same` is the outcome and the collision count; the times
agree to within the processes' message timing, not bit for bit (docs/results.md "Processes and
in-process on generated environments").
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a script: the repository root, not bench/, on the path
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.env_generator import FAMILIES, Environment, environment  # noqa: E402
from bench.environments import OBSTACLE_MODES, flown_scenario  # noqa: E402
from deploy.outputs import fly, scenario_metrics  # noqa: E402

BACKENDS = ("inproc", "processes")


def small_environments(
    count: int, max_agents: int, seed: int = 0, families: tuple[str, ...] = FAMILIES
) -> list[Environment]:
    """The first `count` environments (families in turn) with at most `max_agents` agents."""
    out: list[Environment] = []
    index = 0
    while len(out) < count and index < 200:
        for family in families:
            env = environment(family, index, seed)
            if env.scenario.agents.count <= max_agents and len(out) < count:
                out.append(env)
        index += 1
    return out


def outcome(m: dict[str, Any], wall_s: float) -> dict[str, Any]:
    """The figures compared per backend, from a run's metrics."""
    return {
        "outcome": m["outcome"],
        "collisions": m["collisions"]["total"],
        "time_s": round(m["frames"] * m["dt_s"], 2),
        "clearance_m": m["min_obstacle_clearance_m"],
        "separation_m": m["min_separation_m"],
        "height_m": m["min_height_above_ground_m"],
        "wall_s": round(wall_s, 1),
    }


def fly_both(env: Environment, mode: str, out_dir: Path) -> dict[str, dict[str, Any]]:
    """One environment on each backend: {backend: outcome}."""
    s = flown_scenario(env, "defaults", mode)
    result = {}
    for backend in BACKENDS:
        t0 = time.perf_counter()
        run = fly(s, backend=backend, out_dir=out_dir / env.id / backend)
        result[backend] = outcome(scenario_metrics(run), time.perf_counter() - t0)
    return result


def same(pair: dict[str, dict[str, Any]]) -> bool:
    a, b = (pair[k] for k in BACKENDS)
    return a["outcome"] == b["outcome"] and a["collisions"] == b["collisions"]


def _fmt(x: Any) -> str:
    return "-" if x is None else f"{x:.2f}" if isinstance(x, float) else str(x)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=3)
    ap.add_argument("--max-agents", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--obstacles", choices=sorted(OBSTACLE_MODES), default="map")
    ap.add_argument("--families", default=",".join(FAMILIES))
    ap.add_argument("--out", type=Path, default=Path("out/env-processes"))
    a = ap.parse_args(argv)
    families = tuple(f for f in a.families.split(",") if f)
    envs = small_environments(a.count, a.max_agents, a.seed, families)
    cols = ("outcome", "collisions", "time_s", "clearance_m", "separation_m", "height_m", "wall_s")
    print("| environment | agents | " + " | ".join(f"{c} (in / proc)" for c in cols) + " | same |")
    print("|---|---|" + "---|" * (len(cols) + 1))
    agree = 0
    for env in envs:
        pair = fly_both(env, a.obstacles, a.out)
        agree += same(pair)
        cells = [f"{_fmt(pair['inproc'][c])} / {_fmt(pair['processes'][c])}" for c in cols]
        row = [env.id, str(env.scenario.agents.count), *cells, "yes" if same(pair) else "NO"]
        print("| " + " | ".join(row) + " |", flush=True)
    print(f"\n{agree}/{len(envs)} environments end the same way on both backends")
    return 0 if agree == len(envs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
