"""Slot assignment: formation generation (Fig 7's runs) with `id` against `swap`, and each run's
time against the bottleneck-assignment bound.

Run: python bench/slot_assignment.py --leave [--agents 9] [--seeds 2]
     python bench/slot_assignment.py [--agents 3-18] [--shapes line,circle,triangle]
     [--seeds 10] [--assignments id,swap] [--objectives sum-squares,bottleneck] [--jobs 1]
     [--out FILE.json] [--rows FILE.jsonl]
     python bench/slot_assignment.py --agents 50,100 --shapes line,circle,triangle --seeds 1

The bound of a run (`deploy.paper.formation_bound`, as `skyflock paper formation` reports
it): its start positions, its final slots (the ideal positions when the formation first
completes), the assignment of the one to the other that minimises the largest distance, and
the least time to fly that distance less the formation tolerance from rest to rest at the
vehicle's limits (`algorithm.v_max_m_s`, `vehicle.max_accel_m_s2`). Prints, per assignment
and shape, the success rate, the median and worst ratio of formation time to the bound,
collisions, and the minimum separation during form-up (frames 0 to formation); `--out` keeps
every run.

`--leave`: each N flown as N agents of one `Brains` each (B = 1, as agent processes), every
broadcast delivered the next tick; once formed (3 s after the formation completes) the agent
with the middle id leaves; the others drop it from their tables and members as the membership
watch would, and re-form. Prints, per assignment and shape, the survivors' total path from the
leave until they are settled again (m), the least total motion that closing the gap needs (the
minimum-sum assignment of their positions at the leave to the new slots), how many moved more
than 1 m, and the time to re-form.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from typing import Any

import numpy as np

from deploy.outputs import fly, scenario_metrics
from deploy.paper import formation_bound
from deploy.progress import map_with_progress
from protocol.scenario import Scenario
from protocol.scenario_file import load_scenario, with_overrides
from world.metrics import separation_series


def run_one(job: tuple[dict[str, Any], Scenario]) -> dict[str, Any]:
    key, scenario = job
    run = fly(scenario)
    m = scenario_metrics(run)
    row: dict[str, Any] = {**key, "formation_frames": m["formation_frames"]}
    row["collisions"] = m["collisions"]["total"]
    f = m["formation_frames"]
    sep = separation_series(run.recording)
    row["min_separation_formup_m"] = float(np.nanmin(sep[: (f if f is not None else None)]))
    if f is not None:
        row.update(formation_bound(run))
        row["formation_s"] = f * run.recording.dt_s
        row["ratio"] = row["formation_s"] / max(row["bound_s"], 1e-9)
    return row


def jobs(
    counts: list[int],
    shapes: list[str],
    seeds: int,
    variants: list[tuple[str, str]],
    phase_s: float | None = None,
    first_seed: int = 0,
) -> list[tuple[dict[str, Any], Scenario]]:
    base = load_scenario("formation")
    base = replace(base, run=replace(base.run, stop_on_arrival=False, stop_on_formation=True))
    out = []
    # Seeds outermost, the variants innermost: a grid cut short still covers every N and shape
    # and compares the variants on the same runs.
    for seed in range(first_seed, first_seed + seeds):
        for shape in shapes:
            for n in counts:
                for assignment, objective in variants:
                    s = with_overrides(base, agents=n, shape=shape, seed=seed)
                    alg = replace(s.algorithm, slot_assignment=assignment, slot_objective=objective)
                    if phase_s is not None:
                        alg = replace(alg, slot_phase_s=phase_s)
                    if n > 30:  # open space, a start box that grows with the swarm
                        side = 40.0 * (n / 18.0) ** 0.5
                        agents = replace(s.agents, start_extent_m=(side, side, 10.0))
                        s = replace(s, agents=agents, run=replace(s.run, max_duration_s=180.0))
                    key = {"assignment": assignment, "objective": objective}
                    key |= {"shape": shape, "agents": n, "seed": seed}
                    out.append((key, replace(s, algorithm=alg)))
    return out


KEY = ("assignment", "objective", "shape", "agents", "seed")


def summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["assignment"], r["objective"], r["shape"]), []).append(r)
    out = []
    for (a, o, shape), rs in groups.items():
        ok = [r for r in rs if r["formation_frames"] is not None]
        ratios = [r["ratio"] for r in ok]
        out.append(
            {
                "assignment": a if a == "id" else f"{a} ({o})",
                "shape": shape,
                "runs": len(rs),
                "success": len(ok) / len(rs),
                "median_frames": float(np.median([r["formation_frames"] for r in ok]))
                if ok
                else None,
                "median_ratio": float(np.median(ratios)) if ratios else None,
                "max_ratio": max(ratios, default=None),
                "collisions": sum(r["collisions"] for r in rs),
                "min_separation_formup_m": min(r["min_separation_formup_m"] for r in rs),
            }
        )
    return out


def fly_agents(
    scenario: Scenario, ticks: int, leave_after_formed_s: float | None
) -> dict[str, Any]:
    """The `--leave` flight (module docstring)."""
    from agent.brain import Brains, TickInput
    from agent.formation import slot_offsets, to_world
    from agent.tables import PeerState
    from world.kinematics import VehicleLimits, step_vehicles
    from world.spawn import spawn

    s = scenario
    n, dt = s.agents.count, s.dt_s
    pos, vel = spawn(s.agents, np.random.default_rng(s.seed))
    limits = VehicleLimits.from_config(s.vehicle)
    agents = [
        Brains(np.array([i]), s.algorithm, s.formation, s.route, s.comms, dt, 1) for i in range(n)
    ]
    for a in agents:
        a.set_members(np.arange(n))
    alive = np.ones(n, dtype=np.bool_)
    sent: PeerState | None = None
    cmd = np.zeros((n, 3))
    gone, left_at, formed_at, reformed_at = n // 2, None, None, None
    track = []
    tol = s.algorithm.formation_tolerance_m
    for k in range(ticks):
        if formed_at is not None and left_at is None and k * dt >= formed_at + leave_after_formed_s:
            left_at = k
            alive[gone] = False
            for i in np.flatnonzero(alive):
                agents[i].drop_peers(np.array([gone]))
                agents[i].set_members(np.setdiff1d(agents[i].members, [gone]))
        outs, err = [], np.zeros(n)
        for i in np.flatnonzero(alive):
            if sent is None:
                inbox = PeerState.none()
            else:
                near = np.linalg.norm(sent.pos_m - pos[i], axis=-1) <= s.comms.broadcast_radius_m
                inbox = sent.take(near & (sent.sender != i) & alive[sent.sender])
            m = len(inbox)
            sl = slice(i, i + 1)
            out = agents[i].tick(
                TickInput(
                    (k + 1) * dt,
                    pos[sl],
                    vel[sl],
                    np.zeros((1, 1, 3)),
                    np.zeros((1, 1), bool),
                    np.zeros(m, np.int64),
                    inbox,
                    np.zeros((m, 1, 3)),
                    np.zeros((m, 1), bool),
                )
            )
            cmd[i] = out.command_m_s[0]
            err[i] = (
                np.linalg.norm(out.broadcast.error_m[0])
                if out.broadcast.structure_ok[0]
                else np.inf
            )
            outs.append(out.broadcast)
        sent = PeerState(
            **{
                f.name: np.concatenate([getattr(o, f.name) for o in outs])
                for f in _fields(PeerState)
            }
        )
        done = bool((err[alive] <= tol).all())
        if formed_at is None and done:
            formed_at = k * dt
        if left_at is not None and reformed_at is None and done and k > left_at + 5:
            reformed_at = k
        if reformed_at is not None and k > reformed_at + int(2.0 / dt):
            break
        cmd = np.where(alive[:, None], cmd, 0.0)
        pos, vel = step_vehicles(pos, vel, cmd, np.zeros_like(pos), limits, dt)
        track.append(pos.copy())
    rest = np.flatnonzero(alive)
    row: dict[str, Any] = {"formed_s": formed_at, "left": left_at is not None}
    if left_at is None or reformed_at is None:
        return row | {"reformed": False}
    path = np.linalg.norm(np.diff(np.array(track[left_at:]), axis=0), axis=-1)[:, rest]
    a0 = agents[int(rest[0])]
    offsets = slot_offsets(
        a0.formation.shape, np.arange(n - 1), np.full(n - 1, n - 1), a0.formation.spacing_m
    )
    st = a0.structure
    slots = to_world(np.repeat(st.centre_m, n - 1, 0), np.repeat(st.heading_rad, n - 1), offsets)
    at_leave = np.array(track[left_at])[rest]
    from scipy.optimize import linear_sum_assignment

    d = np.linalg.norm(at_leave[:, None] - slots[None], axis=-1)
    r, c = linear_sum_assignment(d)
    moved = np.linalg.norm(np.array(track[-1])[rest] - at_leave, axis=-1)
    return row | {
        "reformed": True,
        "reform_s": (reformed_at - left_at) * dt,
        "total_path_m": float(path.sum()),
        "least_total_m": float(d[r, c].sum()),
        "moved_over_1m": int((moved > 1.0).sum()),
    }


def _fields(cls: type) -> Any:
    from dataclasses import fields

    return fields(cls)


def leave_job(job: tuple[dict[str, Any], Scenario]) -> dict[str, Any]:
    key, scenario = job
    return key | fly_agents(scenario, int(60.0 / scenario.dt_s), 3.0)


def _parse_counts(text: str) -> list[int]:
    if "-" in text:
        lo, hi = map(int, text.split("-"))
        return list(range(lo, hi + 1))
    return [int(x) for x in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--agents", default="3-18")
    ap.add_argument("--shapes", default="line,circle,triangle")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--assignments", default="id,swap")
    ap.add_argument("--objectives", default="sum-squares")  # the agents' default
    ap.add_argument("--phase-s", type=float, default=None, help="slot_phase_s (default: its)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--rows", default=None, help="append each run to this JSON-lines file")
    ap.add_argument("--leave", action="store_true", help="measure the motion on a departure")
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    variants = []
    for assignment in a.assignments.split(","):
        for objective in a.objectives.split(",") if assignment == "swap" else ["bottleneck"]:
            variants.append((assignment, objective))
    todo = jobs(
        _parse_counts(a.agents), a.shapes.split(","), a.seeds, variants, a.phase_s, a.first_seed
    )
    if a.leave:
        rows = []
        for job in todo:
            rows.append(leave_job(job))
            print(json.dumps(rows[-1]), flush=True)
        print(
            "| assignment | shape | N | runs | re-formed | total path (m) | least (m) "
            "| moved > 1 m | re-form (s) |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        seen = sorted({(r["assignment"], r["shape"], r["agents"]) for r in rows})
        for asg, shape, n in seen:
            rs = [r for r in rows if (r["assignment"], r["shape"], r["agents"]) == (asg, shape, n)]
            ok = [r for r in rs if r.get("reformed")]
            cells = [
                f"{np.median([r[k] for r in ok]):.1f}" if ok else "-"
                for k in ("total_path_m", "least_total_m", "moved_over_1m", "reform_s")
            ]
            print(f"| {asg} | {shape} | {n} | {len(rs)} | {len(ok)} | " + " | ".join(cells) + " |")
        if a.out:
            with open(a.out, "w") as f:
                json.dump({"rows": rows}, f, indent=1)
        return
    if a.rows:  # one JSON line per run as it ends: a long grid can be read while it runs
        rows = []
        try:  # and a grid started again goes on where it stopped
            with open(a.rows) as f:
                rows = [json.loads(line) for line in f if line.strip()]
        except FileNotFoundError:
            pass
        done = {tuple(r[k] for k in KEY) for r in rows}
        with open(a.rows, "a") as f:
            for job in todo:
                if tuple(job[0][k] for k in KEY) in done:
                    continue
                rows.append(run_one(job))
                f.write(json.dumps(rows[-1]) + "\n")
                f.flush()
    else:
        rows = map_with_progress(run_one, todo, "slot assignment", False, a.jobs)
    table = summary(rows)
    cols = list(table[0])
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for t in table:
        cells = [f"{v:.3g}" if isinstance(v, float) else str(v) for v in t.values()]
        print("| " + " | ".join(cells) + " |")
    if a.out:
        with open(a.out, "w") as f:
            json.dump({"rows": rows, "table": table}, f, indent=1)
    for assignment, objective in variants:
        mine = [r for r in rows if (r["assignment"], r["objective"]) == (assignment, objective)]
        ratios = [r["ratio"] for r in mine if "ratio" in r]
        print(
            f"{assignment} ({objective}): {len(mine)} runs, median ratio "
            f"{np.median(ratios) if ratios else None}"
        )


if __name__ == "__main__":
    main()
