"""`skyflock sweep SCENARIO`: robustness curves, a grid of network and swarm settings flown
in-process over several seeds.

The grid is the product of the axis values (`AXES`: latency, jitter, dropout, burst, broadcast
radius, agent count, shape) and the seeds 0..K-1; an axis not given keeps the scenario's value,
unless it has a default below (`DEFAULT_GRID`). Each run is flown by `deploy.inproc` (the
receive path's impairment decisions) in a process pool and written to OUT/runs/RUN.json as soon
as it ends, with a fingerprint of its resolved scenario: a sweep started again skips every run
whose file matches, so an interrupted sweep keeps its finished runs. At the end the runs are
summed up per grid point (over the seeds) in OUT/sweep.csv and OUT/sweep.json, and plotted
against each axis that has more than one value (deploy.sweep_plots).

A run succeeds when it arrives with zero collisions.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from protocol.errors import ConfigError
from protocol.scenario import Scenario, Shape
from protocol.scenario_file import (
    load_scenario,
    scenario_to_dict,
    validate_scenario,
    with_overrides,
)

__all__ = ["AXES", "DEFAULT_GRID", "Point", "build_grid", "parse_axis", "run_sweep"]

# Axis name -> (flag, unit label). Numbers except `shape`.
AXES: dict[str, tuple[str, str]] = {
    "latency_ms": ("--latency-ms", "latency (ms)"),
    "jitter_ms": ("--jitter-ms", "jitter (ms)"),
    "dropout": ("--dropout", "dropout"),
    "burst": ("--burst", "mean burst (messages)"),
    "radius_m": ("--radius-m", "broadcast radius (m)"),
    "agents": ("--agents", "agents"),
    "shape": ("--formation", "shape"),
}
# The grid flown when no axis is given: 3 x 3 x 2 points x 2 seeds = 36 runs of the scenario.
DEFAULT_GRID: dict[str, tuple[Any, ...]] = {
    "latency_ms": (0.0, 200.0, 1000.0),
    "dropout": (0.0, 0.3, 0.8),
    "burst": (0.0, 5.0),
}
DEFAULT_SEEDS = 2
METRICS = ("success", "collisions", "formation_frames", "recovery_frames", "min_separation_m")


@dataclass(frozen=True)
class Point:
    """One run of the grid: the axis values and the seed."""

    values: tuple[tuple[str, Any], ...]
    seed: int

    @property
    def key(self) -> dict[str, Any]:
        return dict(self.values)

    @property
    def name(self) -> str:
        """The run's file name (without .json): every axis value and the seed."""
        parts = [f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.values]
        return "_".join([*parts, f"seed={self.seed}"])


def parse_axis(name: str, text: str) -> tuple[Any, ...]:
    """The values of axis `name` from a comma-separated flag value, refused with the flag's name."""
    flag = AXES[name][0]
    items = [t.strip() for t in text.split(",")]
    if not text.strip() or any(not t for t in items):
        raise ConfigError(flag, "comma-separated values, e.g. 0,100,200", text)
    if name == "shape":
        shapes = [s.value for s in Shape]
        for t in items:
            if t not in shapes:
                raise ConfigError(flag, f"shapes among {', '.join(shapes)}", t)
        return tuple(dict.fromkeys(items))
    out: list[Any] = []
    for t in items:
        try:
            v = float(t)
        except ValueError:
            raise ConfigError(flag, "numbers, comma-separated", t) from None
        if not math.isfinite(v) or v < 0:
            raise ConfigError(flag, "finite numbers >= 0", t)
        if name == "agents":
            if v != int(v) or v < 1:
                raise ConfigError(flag, "whole numbers of agents >= 1", t)
            v = int(v)
        out.append(v)
    return tuple(dict.fromkeys(out))


def scenario_for(base: Scenario, point: Point) -> Scenario:
    """`base` with the point's values and seed, checked like a file (the flag named on error)."""
    k = point.key
    try:
        s = with_overrides(base, agents=k.get("agents"), shape=k.get("shape"), seed=point.seed)
    except ConfigError as exc:
        field = "agents" if "agents" in exc.path else "shape"
        raise ConfigError(AXES[field][0], exc.expected, exc.got) from None
    comms: dict[str, Any] = {
        f: k[f] for f in ("latency_ms", "jitter_ms", "dropout", "burst") if f in k
    }
    if "radius_m" in k:
        comms["broadcast_radius_m"] = k["radius_m"]
    try:
        return validate_scenario(replace(s, comms=replace(s.comms, **comms)))
    except ConfigError as exc:
        field = exc.path.rsplit(".", 1)[-1]
        field = "radius_m" if field == "broadcast_radius_m" else field
        if field not in AXES:
            raise
        also = " (with burst = {:g})".format(k.get("burst", s.comms.burst))
        raise ConfigError(
            AXES[field][0], exc.expected + (also if field == "dropout" else ""), exc.got
        ) from None


def build_grid(axes: Mapping[str, Sequence[Any]], seeds: int) -> tuple[list[str], list[Point]]:
    """(the axes that vary, every point of the product x seeds), in a stable order."""
    if seeds < 1:
        raise ConfigError("--seeds", "a number of seeds >= 1", seeds)
    names = [n for n in AXES if n in axes]
    points: list[Point] = [Point((), 0)]
    for n in names:
        points = [Point((*p.values, (n, v)), 0) for p in points for v in axes[n]]
    runs = [Point(p.values, seed) for p in points for seed in range(seeds)]
    return [n for n in names if len(axes[n]) > 1], runs


def _fingerprint(s: Scenario) -> str:
    text = json.dumps(scenario_to_dict(s), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _fly(job: tuple[Scenario, Point, str, Path]) -> dict[str, Any]:
    """Fly one run and write its file (in the worker, so a finished run survives the sweep)."""
    from deploy.inproc import run_inproc
    from deploy.outputs import scenario_metrics

    scenario, point, fingerprint, path = job
    t0 = time.perf_counter()
    m = scenario_metrics(run_inproc(scenario))
    recoveries = [e["recovery_frames"] for e in m["recovery_frames"]]
    collisions = int(m["collisions"]["total"])
    row = {
        **point.key,
        "seed": point.seed,
        "arrived": bool(m["arrived"]),
        "outcome": m["outcome"],
        "success": bool(m["arrived"]) and collisions == 0,
        "collisions": collisions,
        "formation_frames": m["formation_frames"],
        "recovery_frames": None if None in recoveries else max(recoveries, default=None),
        "min_separation_m": m["min_separation_m"],
        "frames": m["frames"],
        "wall_s": time.perf_counter() - t0,
    }
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps({"fingerprint": fingerprint, "row": row}, indent=1))
    tmp.replace(path)  # whole or absent, never half-written
    return row


def _finished(path: Path, fingerprint: str) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("fingerprint") != fingerprint:
        return None
    row = data.get("row")
    return row if isinstance(row, dict) else None


def _mean(values: Sequence[float | None]) -> float | None:
    v = [float(x) for x in values if x is not None]
    return sum(v) / len(v) if v else None


def summarise(rows: Sequence[Mapping[str, Any]], names: Sequence[str]) -> list[dict[str, Any]]:
    """One row per grid point (over its seeds): success rate, mean collisions, mean formation
    and recovery frames (of the runs that formed / recovered, with how many did), the smallest
    separation."""
    groups: dict[tuple[Any, ...], list[Mapping[str, Any]]] = {}
    for r in rows:
        groups.setdefault(tuple(r[n] for n in names), []).append(r)
    out = []
    for key, runs in groups.items():
        seps = [r["min_separation_m"] for r in runs if r["min_separation_m"] is not None]
        out.append(
            {
                **dict(zip(names, key, strict=True)),
                "runs": len(runs),
                "success_rate": sum(bool(r["success"]) for r in runs) / len(runs),
                "collisions": _mean([r["collisions"] for r in runs]),
                "formed": sum(r["formation_frames"] is not None for r in runs),
                "formation_frames": _mean([r["formation_frames"] for r in runs]),
                "recovered": sum(r["recovery_frames"] is not None for r in runs),
                "recovery_frames": _mean([r["recovery_frames"] for r in runs]),
                "min_separation_m": min(seps) if seps else None,
            }
        )
    return out


def _report(done: int, total: int, resumed: int, quiet: bool, t0: float) -> None:
    if quiet:
        return
    bar = "#" * (30 * done // max(total, 1))
    line = f"sweep [{bar:<30}] {done}/{total} runs ({resumed} resumed) {time.time() - t0:.0f} s"
    end = "\r" if sys.stderr.isatty() and done < total else "\n"
    if sys.stderr.isatty() or done == total or done % max(1, total // 20) == 0:
        print(line, end=end, file=sys.stderr, flush=True)


def _pending(jobs: list[tuple[Scenario, Point, str, Path]], workers: int) -> Iterator[Any]:
    """The rows of `jobs` as they finish (any order), `workers` at a time."""
    if workers == 1:
        for job in jobs:
            yield _fly(job)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        todo = iter(jobs)
        running: set[Future[dict[str, Any]]] = set()
        try:
            for job in todo:
                running.add(pool.submit(_fly, job))
                if len(running) >= 2 * workers:
                    break
            while running:
                done, running = wait(running, return_when=FIRST_COMPLETED)
                for f in done:
                    yield f.result()
                    nxt = next(todo, None)
                    if nxt is not None:
                        running.add(pool.submit(_fly, nxt))
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)  # the running ones still write
            raise


def run_sweep(
    scenario_ref: str,
    out: Path,
    *,
    axes: Mapping[str, Sequence[Any]] | None = None,
    seeds: int = DEFAULT_SEEDS,
    jobs: int | None = None,
    max_duration_s: float | None = None,
    plots: bool = True,
    quiet: bool = False,
) -> list[dict[str, Any]]:
    """Fly the grid (`axes`, default `DEFAULT_GRID`) over `seeds` seeds; write OUT/runs/*.json,
    OUT/sweep.csv, OUT/sweep.json and the plots. Returns the per-point table."""
    if jobs is not None and jobs < 1:
        raise ConfigError("--jobs", "a number of worker processes >= 1", jobs)
    base = load_scenario(scenario_ref)
    if max_duration_s is not None:
        if not (math.isfinite(max_duration_s) and max_duration_s > 0):
            raise ConfigError("--max-duration-s", "a number of seconds > 0", max_duration_s)
        base = replace(base, run=replace(base.run, max_duration_s=max_duration_s))
    grid = dict(DEFAULT_GRID) if axes is None else dict(axes)
    varying, points = build_grid(grid, seeds)
    scenarios = [scenario_for(base, p) for p in points]  # every value checked before flying
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    todo = []
    for s, p in zip(scenarios, points, strict=True):
        fp, path = _fingerprint(s), runs_dir / f"{p.name}.json"
        row = _finished(path, fp)
        if row is None:
            todo.append((s, p, fp, path))
        else:
            rows.append(row)
    resumed, t0 = len(rows), time.time()
    workers = max(1, min(len(todo) or 1, jobs or os.cpu_count() or 1))
    _report(len(rows), len(points), resumed, quiet, t0)
    for row in _pending(todo, workers):
        rows.append(row)
        _report(len(rows), len(points), resumed, quiet, t0)
    names = [n for n in AXES if n in grid]
    order = {p.name: i for i, p in enumerate(points)}
    rows.sort(key=lambda r: order[Point(tuple((n, r[n]) for n in names), r["seed"]).name])
    table = summarise(rows, names)
    _write(out, base, grid, seeds, table, rows, names)
    if plots and varying:
        from deploy.sweep_plots import plot_sweep

        plot_sweep(out, rows, varying, {n: AXES[n][1] for n in varying})
    return table


def _write(
    out: Path,
    base: Scenario,
    grid: Mapping[str, Sequence[Any]],
    seeds: int,
    table: list[dict[str, Any]],
    rows: list[dict[str, Any]],
    names: list[str],
) -> None:
    settings = {
        "scenario": base.name,
        "max_duration_s": base.run.max_duration_s,
        "axes": {n: list(grid[n]) for n in names},
        "seeds": seeds,
    }
    doc = {"settings": settings, "table": table, "runs": rows}
    (out / "sweep.json").write_text(json.dumps(doc, indent=1))
    with (out / "sweep.csv").open("w", newline="") as f:
        cols = list(table[0]) if table else names
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in table:
            w.writerow({k: "" if v is None else v for k, v in r.items()})
