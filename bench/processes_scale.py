"""Scale of the distributed runtime: N agent processes, a world and a router, real time, 20 Hz.

Run: python bench/processes_scale.py [--agents 10 30 60 100] [--seconds 20] [--rate 20]
                                    [--clock realtime|lockstep] [--against DIR]
For each N (and each agent niceness given with --nice) it flies the `formation` scenario (spread
start, the structure holding still) on the realtime clock and prints: real-time factor (the
world's simulated time over its wall time), ticks (agent ticks achieved / world frames), age at
receipt p50/p99 (sender's stamp to receiver's clock, both the wall clock of this host),
in-radius loss (sequence numbers missing from peers within R), per agent process the CPU share
(of one core) and resident memory, and the router's and the world's CPU share, sampled near the
end of the flight. Nothing here is a test.

`--clock lockstep` flies the same swarm as fast as the processes can (the world steps when every
agent has answered) and prints, over a window of `--seconds` of wall time: frames per second,
the CPU an agent process, the router and the world take per frame, their wake-ups per frame
(voluntary context switches, every thread) and the agents' memory.
`--against DIR` flies each row on the code in DIR too (a checkout of another commit, on
PYTHONPATH in a child process), interleaved with this tree's, so both are measured in one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from deploy.launcher import Launcher
from protocol.scenario import AgentsConfig, RouteConfig, RunConfig, Scenario
from protocol.scenario_file import load_scenario, scenario_to_dict

TICK_S = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK_S


def memory_mb(pid: int) -> dict[str, float]:
    """RSS, PSS (shared pages split among the processes sharing them) and private memory."""
    out = {}
    for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines()[1:]:
        key, value = line.split(":", 1)
        out[key] = int(value.split()[0]) / 1024
    return {
        "rss": out["Rss"],
        "pss": out["Pss"],
        "private": out["Private_Clean"] + out["Private_Dirty"],
    }


def side_m(n: int) -> float:
    """The side of the square n agents start in: 160 m^2 each, at least 40 m."""
    return max(40.0, (n * 1600.0 / 10.0) ** 0.5)


def scale_scenario(n: int, seconds: float, rate_hz: float) -> Scenario:
    """`formation` with n agents spread over side_m(n), the structure holding still."""
    s = load_scenario("formation")
    side = side_m(n)
    return replace(
        s,
        agents=AgentsConfig(count=n, start_extent_m=(side, side, 10.0)),
        route=RouteConfig(destination_m=s.agents.start_centre_m),
        run=RunConfig(control_rate_hz=rate_hz, max_duration_s=seconds, stop_on_arrival=False),
    )


def fly(n: int, seconds: float, rate_hz: float, out: Path, nice: int = 0) -> dict[str, float]:
    s = scale_scenario(n, seconds, rate_hz)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    with Launcher(path, n, out, clock="realtime", agent_nice=nice) as launcher:
        t_start = time.monotonic()
        while not (out / "progress.json").exists():
            time.sleep(0.1)
        agents = {k: p.pid for k, p in launcher.procs.items() if k.startswith("agent-")}
        others = {k: launcher.procs[k].pid for k in ("router", "world")}
        c0 = {k: cpu_s(pid) for k, pid in agents.items()}
        o0 = {k: cpu_s(pid) for k, pid in others.items()}
        t0 = time.monotonic()
        time.sleep(seconds * 0.8)
        c1 = {k: cpu_s(pid) for k, pid in agents.items() if Path(f"/proc/{pid}").exists()}
        o1 = {k: cpu_s(pid) for k, pid in others.items()}
        mem = [memory_mb(pid) for pid in agents.values() if Path(f"/proc/{pid}").exists()]
        t1 = time.monotonic()
        world_cpu = cpu_s(launcher.procs["world"].pid)
        launcher.wait_world(seconds * 10 + 120)
    rows = []
    for log in (out / "logs").glob("agent-*.log"):
        for line in log.read_text().splitlines():
            if line.startswith("agent summary "):
                rows.append(json.loads(line.removeprefix("agent summary ")))
    world = json.loads((out / "world_result.json").read_text())
    rtf = world["frames"] * (1.0 / rate_hz) / world["wall_s"]
    ticks = float(np.mean([r["ticks"] for r in rows])) / max(world["frames"], 1) if rows else 0.0
    got = sum(r["in_radius_received"] for r in rows)
    gaps = sum(r["in_radius_gaps"] for r in rows)
    p50 = [r["age_p50_s"] for r in rows if r["age_p50_s"] is not None]
    p99 = [r["age_p99_s"] for r in rows if r["age_p99_s"] is not None]
    share = [(c1[k] - c0[k]) / (t1 - t0) for k in c1]
    return {
        "agents": n,
        "agents_reporting": len(rows),
        "rtf": rtf,
        "ticks": ticks,
        "age_p50_ms": 1e3 * float(np.median(p50)) if p50 else float("nan"),
        "age_p99_ms": 1e3 * float(np.max(p99)) if p99 else float("nan"),
        "in_radius_loss": gaps / max(got + gaps, 1),
        "deliveries_per_s": got / seconds,
        "cpu_per_agent": float(np.mean(share)) if share else float("nan"),
        "rss_mb": float(np.median([m["rss"] for m in mem])) if mem else float("nan"),
        "pss_mb": float(np.median([m["pss"] for m in mem])) if mem else float("nan"),
        "private_mb": float(np.median([m["private"] for m in mem])) if mem else float("nan"),
        "world_cpu_s": world_cpu,
        "router_cpu": (o1["router"] - o0["router"]) / (t1 - t0),
        "world_cpu": (o1["world"] - o0["world"]) / (t1 - t0),
        "startup_s": t0 - t_start,
    }


def wakeups(pid: int) -> int:
    """Voluntary context switches of every thread of `pid` so far: its sleeps and wake-ups."""
    total = 0
    for status in Path(f"/proc/{pid}/task").glob("*/status"):
        try:
            for line in status.read_text().splitlines():
                if line.startswith("voluntary_ctxt_switches:"):
                    total += int(line.split()[1])
        except OSError:  # a thread that ended meanwhile
            continue
    return total


def frame_now(out: Path) -> int:
    """The world's newest frame, from its progress file (written at most every 0.25 s)."""
    while True:
        try:
            return int(json.loads((out / "progress.json").read_text())["frame"])
        except (FileNotFoundError, json.JSONDecodeError):
            time.sleep(0.05)


def fly_lockstep(n: int, seconds: float, rate_hz: float, out: Path) -> dict[str, float]:
    """Lockstep: frames per second and CPU per frame over `seconds` of wall time, mid-flight."""
    s = scale_scenario(n, 1e5 / rate_hz, rate_hz)  # far longer than the window: stopped after it
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    with Launcher(path, n, out, clock="lockstep") as launcher:
        t_start = time.monotonic()
        while frame_now(out) < 20:  # past the start-up: every agent has answered a few ticks
            time.sleep(0.1)
        agents = {k: p.pid for k, p in launcher.procs.items() if k.startswith("agent-")}
        others = {k: launcher.procs[k].pid for k in ("router", "world")}
        f0, t0 = frame_now(out), time.monotonic()
        c0 = {k: cpu_s(pid) for k, pid in agents.items()}
        o0 = {k: cpu_s(pid) for k, pid in others.items()}
        w0 = {k: wakeups(pid) for k, pid in {**agents, **others}.items()}
        time.sleep(seconds)
        f1, t1 = frame_now(out), time.monotonic()
        c1 = {k: cpu_s(pid) for k, pid in agents.items()}
        o1 = {k: cpu_s(pid) for k, pid in others.items()}
        w1 = {k: wakeups(pid) for k, pid in {**agents, **others}.items()}
        mem = [memory_mb(pid) for pid in agents.values()]
        launcher.stop()
    frames = max(f1 - f0, 1)
    return {
        "agents": n,
        "fps": frames / (t1 - t0),
        "agent_ms_per_frame": 1e3 * float(np.mean([c1[k] - c0[k] for k in c1])) / frames,
        "router_ms_per_frame": 1e3 * (o1["router"] - o0["router"]) / frames,
        "world_ms_per_frame": 1e3 * (o1["world"] - o0["world"]) / frames,
        "agent_wakeups_per_frame": float(np.mean([w1[k] - w0[k] for k in agents])) / frames,
        "router_wakeups_per_frame": (w1["router"] - w0["router"]) / frames,
        "world_wakeups_per_frame": (w1["world"] - w0["world"]) / frames,
        "rss_mb": float(np.median([m["rss"] for m in mem])),
        "startup_s": t0 - t_start,
    }


def measured(n: int, args: argparse.Namespace, nice: int, tree: str | None) -> dict[str, float]:
    """One row on this tree, or (tree given) on the code in `tree`, in a child process."""
    if tree is None:
        with tempfile.TemporaryDirectory() as tmp:
            if args.clock == "lockstep":
                return fly_lockstep(n, args.seconds, args.rate, Path(tmp))
            return fly(n, args.seconds, args.rate, Path(tmp), nice)
    here = str(Path(__file__).resolve())
    cmd = [sys.executable, here, "--agents", str(n), "--nice", str(nice), "--json"]
    cmd += ["--seconds", str(args.seconds), "--rate", str(args.rate), "--clock", args.clock]
    env = {**os.environ, "PYTHONPATH": str(Path(tree).resolve())}
    # In the tree's own folder: the processes it starts run `python -m`, which puts the working
    # folder ahead of PYTHONPATH, so from another folder they would run that folder's code.
    done = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 30, 60, 100])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--rate", type=float, default=20.0)
    ap.add_argument(
        "--nice", type=int, nargs="+", default=[0], help="agent niceness values to compare"
    )
    ap.add_argument(
        "--clock",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="realtime: the table above; lockstep: frames per second and CPU per frame",
    )
    ap.add_argument(
        "--against",
        metavar="DIR",
        help="a checkout of another commit: each row is flown on it too, interleaved",
    )
    ap.add_argument("--json", action="store_true", help=argparse.SUPPRESS)  # a child's one row
    args = ap.parse_args()
    if args.against is not None and not (Path(args.against) / "deploy" / "launcher.py").is_file():
        ap.error(f"--against: expected a skyflock checkout, got {args.against!r}")
    if args.json:
        print(json.dumps(measured(args.agents[0], args, args.nice[0], None)))
        return
    trees: list[tuple[str, str | None]] = [("this", None)]
    if args.against is not None:
        trees.insert(0, (Path(args.against).name, args.against))
    if args.clock == "lockstep":
        main_lockstep(args, trees)
        return
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; realtime clock, {args.rate:.0f} Hz, {args.seconds:.0f} s"
    )
    print(
        f"{'agents':>6} {'nice':>4} {'RTF':>6} {'ticks':>6} {'age p50 ms':>10} "
        f"{'age p99 ms':>10} {'in-R loss':>9} "
        f"{'deliv/s':>8} {'CPU/agent':>9} {'RSS MB':>7} {'PSS MB':>7} {'priv MB':>7} "
        f"{'start s':>7} {'router CPU':>10} {'world CPU':>9}"
    )
    for n in args.agents:
        for nice in args.nice:
            for name, tree in trees:
                r = measured(n, args, nice, tree)
                code = f" {name}" if args.against is not None else ""
                print(
                    f"{n:>6} {nice:>4} {r['rtf']:>6.3f} {r['ticks']:>6.3f} "
                    f"{r['age_p50_ms']:>10.1f} {r['age_p99_ms']:>10.1f} "
                    f"{r['in_radius_loss']:>9.4f} {r['deliveries_per_s']:>8.0f} "
                    f"{r['cpu_per_agent']:>9.1%} {r['rss_mb']:>7.1f} {r['pss_mb']:>7.1f} "
                    f"{r['private_mb']:>7.1f} {r['startup_s']:>7.1f} {r['router_cpu']:>10.1%} "
                    f"{r['world_cpu']:>9.1%}{code}",
                    flush=True,
                )


def main_lockstep(args: argparse.Namespace, trees: list[tuple[str, str | None]]) -> None:
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}; lockstep clock, {args.rate:.0f} Hz frames, "
        f"{args.seconds:.0f} s wall per row"
    )
    print(
        f"{'agents':>6} {'code':>14} {'frames/s':>8} {'agent ms/frame':>14} "
        f"{'router ms/frame':>15} {'world ms/frame':>14} {'wake-ups/frame a/r/w':>21} "
        f"{'RSS MB':>7} {'start s':>7}"
    )
    for n in args.agents:
        for name, tree in trees:
            r = measured(n, args, 0, tree)
            wake = "/".join(
                f"{r[f'{who}_wakeups_per_frame']:.0f}" for who in ("agent", "router", "world")
            )
            print(
                f"{n:>6} {name:>14} {r['fps']:>8.2f} {r['agent_ms_per_frame']:>14.2f} "
                f"{r['router_ms_per_frame']:>15.2f} {r['world_ms_per_frame']:>14.2f} "
                f"{wake:>21} {r['rss_mb']:>7.1f} {r['startup_s']:>7.1f}",
                flush=True,
            )


if __name__ == "__main__":
    main()
