"""The cost of a secured bus: the same flight on plain TCP and on `--secure` (TLS with
client certificates both ways, the router's access control on), at each swarm size.

Run: nice -n 10 python bench/security_cost.py [--agents 10 30] [--seconds 20] [--repeats 1]
For each N it flies `bench/processes_scale.py`'s scenario (the `formation` scenario spread out,
the structure holding still, 20 Hz) once plain and once secured, alternating,
on the lockstep clock (the same work whatever else loads the host) and prints the CPU time of
all its processes (router, world, agents) over the frames from a quarter of the flight to nine
tenths (start-up left out), per agent and frame, and the wall time of those frames.
First the transport alone (`--pings`): two sessions of this process, agent-0 and agent-1, through
a router process, one 200-byte ping answered by a pong at a time; one-way latency is half the
round trip. Nothing here is a test.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent))

from processes_scale import cpu_s, scale_scenario  # noqa: E402

from deploy.keys import init_keys  # noqa: E402
from deploy.launcher import Launcher, wait_listening  # noqa: E402
from deploy.ports import free_port  # noqa: E402
from protocol.keys import Keys  # noqa: E402
from protocol.scenario_file import scenario_to_dict  # noqa: E402
from protocol.security import client_profile  # noqa: E402
from protocol.zenoh_bus import zenoh_config  # noqa: E402

RATE_HZ = 20.0


def _frame(out: Path) -> int:
    try:
        return int(json.loads((out / "progress.json").read_text())["frame"])
    except (OSError, ValueError, KeyError):
        return -1


def _cpu_at(out: Path, frame: int, pids: dict[str, int]) -> tuple[int, float]:
    """The frame reached and the CPU seconds of every process, once the world passes `frame`."""
    while (f := _frame(out)) < frame:
        time.sleep(0.05)
    return f, sum(cpu_s(pid) for pid in pids.values())


def fly(n: int, seconds: float, out: Path, secure: Path | None) -> dict[str, float]:
    """One lockstep flight: the CPU time of every process of it (router, world, agents) from
    the first quarter of the flight to the last tenth, which under lockstep is the work itself,
    whatever else loads the host (start-up is left out)."""
    s = scale_scenario(n, seconds, RATE_HZ)
    frames = s.frames
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    with Launcher(path, n, out, clock="lockstep", secure=secure) as launcher:
        pids = {k: p.pid for k, p in launcher.procs.items()}
        f0, c0 = _cpu_at(out, frames // 4, pids)
        t0 = time.monotonic()
        f1, c1 = _cpu_at(out, frames * 9 // 10, pids)
        wall = time.monotonic() - t0
        launcher.wait_world(seconds * 30 + 120)
    rows = sum(
        line.startswith("agent summary ")
        for log in (out / "logs").glob("agent-*.log")
        for line in log.read_text().splitlines()
    )
    return {
        "reporting": rows,
        "frames": f1 - f0,
        "cpu_s": c1 - c0,
        "cpu_ms_per_agent_frame": 1e3 * (c1 - c0) / (n * max(f1 - f0, 1)),
        "wall_s": wall,
    }


def ping(count: int, out: Path, secure: Path | None) -> dict[str, float]:
    import subprocess

    port = free_port()
    endpoint = f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}"
    argv = [sys.executable, "-m", "deploy.cli", "router", "--listen", endpoint]
    argv += ["--secure", str(secure)] if secure else []
    log = out / f"router-{port}.log"
    with open(log, "wb") as f:
        router = subprocess.Popen(argv, stdout=f, stderr=subprocess.STDOUT)
    sessions: list[zenoh.Session] = []
    try:
        wait_listening(router, port, 30.0, log)
        for name in ("agent-0", "agent-1"):
            prof = client_profile(secure, name) if secure else None
            sessions.append(zenoh.open(zenoh_config("client", [endpoint], secure=prof)))
        a, b = sessions
        keys = Keys("bench")
        ping_key, pong_key = keys.peer((0, 0, 0), 0), keys.peer((0, 0, 0), 1)
        pong = b.declare_publisher(pong_key)
        back = zenoh.handlers.FifoChannel(16)  # type: ignore[var-annotated]
        _echo = b.declare_subscriber(ping_key, lambda s: pong.put(s.payload))
        sub = a.declare_subscriber(pong_key, back)
        pub = a.declare_publisher(ping_key)
        time.sleep(1.0)
        payload = os.urandom(200)
        rtt = []
        c0, t0, p0 = cpu_s(router.pid), time.monotonic(), time.process_time()
        for _ in range(count):
            start = time.perf_counter()
            pub.put(payload)
            if sub.recv() is not None:
                rtt.append(time.perf_counter() - start)
        c1, t1, p1 = cpu_s(router.pid), time.monotonic(), time.process_time()
        _echo.undeclare()
        one_way = 0.5e3 * np.asarray(rtt)
        return {
            "p50_ms": float(np.median(one_way)),
            "p99_ms": float(np.percentile(one_way, 99)),
            "router_cpu_ms_per_ping": 1e3 * (c1 - c0) / len(rtt),
            "clients_cpu_ms_per_ping": 1e3 * (p1 - p0) / len(rtt),
            "pings_per_s": len(rtt) / (t1 - t0),
        }
    finally:
        for sess in sessions:
            sess.close()
        router.terminate()
        router.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="*", default=[10, 30])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--pings", type=int, default=5000, help="ping-pongs per bus (0: none)")
    args = ap.parse_args()
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} cores, python "
        f"{platform.python_version()}, nice {os.nice(0)}, load average "
        f"{os.getloadavg()[0]:.1f}; lockstep flights of {args.seconds:.0f} s at {RATE_HZ:.0f} Hz"
    )
    with tempfile.TemporaryDirectory() as tmp:
        creds = Path(tmp) / "creds"
        init_keys(creds, max([2, *args.agents]))
        if args.pings:
            print(
                f"{'bus':>7} {'one-way p50 ms':>14} {'p99 ms':>8} {'router CPU ms/ping':>18} "
                f"{'clients CPU ms/ping':>19}"
            )
            for _ in range(args.repeats):
                for label, secure in (("plain", None), ("secure", creds)):
                    r = ping(args.pings, Path(tmp), secure)
                    print(
                        f"{label:>7} {r['p50_ms']:>14.3f} {r['p99_ms']:>8.3f} "
                        f"{r['router_cpu_ms_per_ping']:>18.3f} "
                        f"{r['clients_cpu_ms_per_ping']:>19.3f}",
                        flush=True,
                    )
        print(
            f"{'agents':>6} {'bus':>7} {'frames':>6} {'CPU s (all processes)':>21} "
            f"{'CPU ms per agent-frame':>22} {'wall s':>7} {'reporting':>9}"
        )
        for n in args.agents:
            for k in range(args.repeats):
                for label, secure in (("plain", None), ("secure", creds)):
                    r = fly(n, args.seconds, Path(tmp) / f"{n}-{label}-{k}", secure)
                    print(
                        f"{n:>6} {label:>7} {r['frames']:>6d} {r['cpu_s']:>21.1f} "
                        f"{r['cpu_ms_per_agent_frame']:>22.3f} {r['wall_s']:>7.1f} "
                        f"{r['reporting']:>9d}",
                        flush=True,
                    )


if __name__ == "__main__":
    main()
