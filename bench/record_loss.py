"""What `skyflock record` loses of a processes flight: messages missing from its MCAP file.

Run: PYTHONPATH=$PWD nice -n 10 python bench/record_loss.py [--agents 10 30] [--duration-s 40]
     [--clock realtime]
Flies the demo (its cross, the agents' count set to N, `--duration-s` of flight, no stop on
arrival) as processes (deploy.launcher: a router, the world, one process per agent) with
`skyflock record --until-done` started on the router before the world and the agents, as a
ground station would. The recorder drains its subscription (a Zenoh ring buffer of 65,536
samples, deploy.record_bus) every 10 ms; a sample that finds the ring full pushes the oldest out,
silently. Every message carries its sender's sequence number, so what the file lacks is counted
per sender: for each message type and sender, the numbers between its first and last recorded
one that are not in the file (the messages sent before the recorder subscribed and after it
stopped are not counted). Vehicle states are also checked against the world's own record (one
per live agent per frame of trajectories.npz). Prints, per N: the numbered messages per second of
flight, and per numbered type the messages recorded, missing and duplicated.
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
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

from deploy.launcher import Launcher
from deploy.replay import iter_json
from protocol.scenario import Scenario
from protocol.scenario_file import load_scenario, scenario_to_dict
from world.recording import Recording

# Topics whose messages are numbered one by one per sender (an agent's status is sent once a
# second with its tick's number: it is counted, not checked for gaps).
SENDER = {"/bus/broadcast": "sender", "/bus/vehicle_state": "vehicle", "/bus/command": "vehicle"}


class RecordedLauncher(Launcher):
    """A launcher that starts `skyflock record` on its router before the world and agents."""

    recording: Path | None = None
    recorder: subprocess.Popen[bytes] | None = None

    def _start_router(self) -> None:
        super()._start_router()
        assert self.recording is not None
        argv = ["record", "--connect", self.endpoint, "--swarm", self.swarm, "--until-done"]
        argv += ["--out", str(self.recording), "--scenario", str(self.scenario_path)]
        self.recorder = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", *argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 60.0
        while not self.recording.exists():  # subscribed once its file exists
            if self.recorder.poll() is not None:
                raise RuntimeError(self.recorder.communicate()[0].decode())
            if time.monotonic() > deadline:
                raise RuntimeError("the recorder did not start")
            time.sleep(0.05)


def scenario(n: int, duration_s: float) -> Scenario:
    s = load_scenario("demo")
    return replace(
        s,
        agents=replace(s.agents, count=n),
        run=replace(s.run, max_duration_s=duration_s, stop_on_arrival=False),
    )


def losses(path: Path) -> dict[str, tuple[int, int, int]]:
    """Per topic: (recorded, missing, duplicated), from the senders' sequence numbers."""
    seqs: dict[str, dict[int, list[int]]] = defaultdict(lambda: defaultdict(list))
    for topic, _, msg in iter_json(path, topics=list(SENDER)):
        seqs[topic][int(msg[SENDER[topic]])].append(int(msg["seq"]))
    out = {}
    for topic in SENDER:
        recorded = missing = dup = 0
        for got in seqs[topic].values():
            distinct = set(got)
            recorded += len(got)
            dup += len(got) - len(distinct)
            missing += max(distinct) - min(distinct) + 1 - len(distinct)
        out[topic] = (recorded, missing, dup)
    return out


def fly(n: int, duration_s: float, clock: str, tmp: Path) -> None:
    s = scenario(n, duration_s)
    out = tmp / f"n{n}"
    out.mkdir()
    path = out / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    launcher = RecordedLauncher(path, n, out, clock=clock)
    launcher.recording = out / "bus.mcap"
    t0 = time.monotonic()
    try:
        with launcher:
            launcher.wait_world(600.0 + 40.0 * duration_s)
        assert launcher.recorder is not None
        said, _ = launcher.recorder.communicate(timeout=120.0)
        wall = time.monotonic() - t0
    finally:
        if launcher.recorder is not None and launcher.recorder.poll() is None:
            launcher.recorder.terminate()
            launcher.recorder.wait(30.0)
    rec = Recording.load(out / "trajectories.npz")
    expected_states = int(rec.alive.sum())
    table = losses(launcher.recording)
    total = sum(r for r, _, _ in table.values())
    flight_s = rec.alive.shape[0] * s.dt_s
    print(
        f"N = {n}: {rec.alive.shape[0]} frames ({flight_s:.0f} s of flight, {wall:.0f} s wall), "
        f"{total / flight_s:.0f} numbered messages per flight second; "
        f"recorder: {said.decode().strip()}"
    )
    print(f"  {'topic':<20} {'recorded':>9} {'missing':>8} {'dup':>5}")
    for topic, (r, m, d) in table.items():
        print(f"  {topic:<20} {r:>9} {m:>8} {d:>5}")
    print(
        f"  vehicle states in the world's record: {expected_states}, in the file: "
        f"{table['/bus/vehicle_state'][0]}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--agents", type=int, nargs="+", default=[10, 30])
    ap.add_argument("--duration-s", type=float, default=40.0)
    ap.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    args = ap.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"python {platform.python_version()}, nice {os.nice(0)}, clock {args.clock}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.agents:
            fly(n, args.duration_s, args.clock, Path(tmp))


if __name__ == "__main__":
    main()
