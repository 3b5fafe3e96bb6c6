"""The network fault drill: a swarm flown over real IP links between network namespaces, and one
fault of the radio or of a router in mid-flight (`skyflock drill netns`).

The field (`deploy.drill_net.Field`) is a radio bridge and one namespace per host. Two layouts:

- `ground`: two ground stations, g0 (the primary router and the world, whose simulated vehicles
  belong there) and g1 (the second router, meshed with the first), and one companion namespace
  per agent; every agent and the world list both routers.
- `mesh`: a router on every companion, meshed over the radio with every other, and the agent on
  its own router (then on the others). The world simulates each aircraft's vehicle, so it is
  wired to every companion on a link of its own outside the radio (the autopilot's cable, in the
  field): one client session per companion's router (`deploy.drill_world`). The radio's faults
  never touch those wires, and clients do not route, so the world joins no half to the other.

Faults, at `FAULT_AT_S` into the flight: `link-cut` (the last companion's radio link down for
`CUT_S`), `partition` (the field in two halves for `PARTITION_S`: in the ground layout the half
without the ground stations has no bus; in the mesh layout each half flies on), `router-kill`
(SIGKILL of the primary router: g0's, or companion 0's). Every Zenoh config turns multicast and
gossip scouting off and names its endpoints, and has a short lease (`LEASE_MS`) so that a dead
link is told within two seconds. `run_drill` returns what the checks need (`DrillReport`);
every process is stopped by PID and every namespace deleted, on failure too.
"""

from __future__ import annotations

import json
import re
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from deploy.drill_net import Field, netns_unavailable
from deploy.launcher import AGENT_RUNTIME, Launcher, LaunchError, _cli
from protocol.errors import ConfigError
from protocol.scenario import AgentsConfig, RouteConfig, RunConfig, Scenario
from protocol.scenario_file import load_scenario, scenario_to_dict
from world.metrics import formation_complete_series
from world.recording import Recording

__all__ = [
    "FAULTS",
    "LAYOUTS",
    "DrillReport",
    "NetnsLauncher",
    "drill_command",
    "drill_scenario",
    "run_drill",
]

LAYOUTS = ("ground", "mesh")
FAULTS = ("link-cut", "partition", "router-kill")
PORT = 7447
LEASE_MS = 2000  # a link silent this long is dead (Zenoh's default, 10 s, outlasts the faults)
FAULT_AT_S = 6.0
CUT_S = 5.0
PARTITION_S = 10.0
RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


def _conf(mode: str, connect: list[str]) -> dict[str, Any]:
    return {
        "mode": mode,
        "connect": {
            "endpoints": connect,
            "timeout_ms": -1,
            "exit_on_failure": False,
            "retry": RETRY,
        },
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": LEASE_MS, "keep_alive": 4}}},
    }


def drill_scenario(agents: int, fault: str) -> Scenario:
    """The formation scenario, small and short: long enough to fly through the fault."""
    s = load_scenario("formation")
    busy_s = PARTITION_S if fault == "partition" else CUT_S
    return replace(
        s,
        name=f"drill-{fault}",
        agents=AgentsConfig(count=agents, start_extent_m=(12.0, 12.0, 4.0)),
        route=RouteConfig(destination_m=(60.0, 0.0, 20.0)),
        run=RunConfig(max_duration_s=FAULT_AT_S + busy_s + 30.0, stop_on_arrival=True),
    )


@dataclass
class NetnsLauncher(Launcher):
    """`Launcher` on a field of namespaces (see the module docstring for the layouts)."""

    layout: str = "ground"
    net: Field = field(default_factory=lambda: Field([]))

    def companion(self, i: int) -> str:
        return f"c{i}"

    def radio_ep(self, host: str) -> str:
        return f"tcp/{self.net.address(host)}:{PORT}"

    def _write_conf(self, name: str, conf: dict[str, Any]) -> Path:
        path = self.out_dir / "zenoh" / f"{name}.json5"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(conf, indent=1))
        return path

    def _router(self, name: str, host: str, listen: list[str], connect: list[str]) -> None:
        conf = self._write_conf(name, _conf("router", connect))
        argv = ["router", *[a for e in listen for a in ("--listen", e)]]
        argv += [*[a for e in connect for a in ("--connect", e)], "--zenoh-config", str(conf)]
        p = self._spawn(name, self.net.argv(host, _cli(*argv)))
        # Listening is checked from inside its namespace by the clients' retries; here only
        # that it did not exit at once.
        time.sleep(0.3)
        if p.poll() is not None:
            raise LaunchError(f"{name} exited with {p.returncode}; see {self.out_dir}/logs")

    def _start(self) -> None:
        if self.layout not in LAYOUTS:
            raise ConfigError("layout", f"one of {', '.join(LAYOUTS)}", self.layout)
        n = self.agents
        common = ["--swarm", self.swarm, "--clock", "realtime"]
        agents = [self.companion(i) for i in range(n)]
        if self.layout == "ground":
            self._router("router", "g0", [self.radio_ep("g0")], [])
            self._router("router-b", "g1", [self.radio_ep("g1")], [self.radio_ep("g0")])
            routers = [self.radio_ep("g0"), self.radio_ep("g1")]
            world_conf = self._write_conf("world", _conf("client", routers))
            world = ["world", str(self.scenario_path), *common, "--zenoh-config", str(world_conf)]
            self._spawn("world", self.net.argv("g0", _cli(*world, "--out", str(self.out_dir))))
            ends = {i: routers for i in range(n)}
        else:
            for i, host in enumerate(agents):
                local = f"tcp/127.0.0.1:{PORT}"
                listen = [local, self.radio_ep(host), f"tcp/{wire(i, 2)}:{PORT}"]
                name = "router" if i == 0 else f"router-{host}"
                self._router(name, host, listen, [self.radio_ep(h) for h in agents if h != host])
            others = {i: [self.radio_ep(h) for h in agents if h != agents[i]] for i in range(n)}
            ends = {i: [f"tcp/127.0.0.1:{PORT}", *others[i]] for i in range(n)}
            confs = []
            for i in range(n):
                wires = [f"tcp/{wire((i + k) % n, 2)}:{PORT}" for k in range(n)]
                confs.append(str(self._write_conf(f"world-{i}", _conf("client", wires))))
            world = [sys.executable, "-m", "deploy.drill_world", str(self.scenario_path)]
            world += [*common, "--out", str(self.out_dir), *confs]
            self._spawn("world", self.net.argv("sim", world))
        for i in range(n):
            self._check_signal()
            conf = self._write_conf(f"agent-{i}", _conf("client", ends[i]))
            argv = ["agent", "--id", str(i), str(self.scenario_path), *common]
            argv += ["--zenoh-config", str(conf)]
            self._spawn(
                f"agent-{i}",
                self.net.argv(agents[i], _cli(*argv)),
                nice=self.agent_nice,
                runtime=AGENT_RUNTIME,
            )


def wire(i: int, end: int) -> str:
    """The address of end `end` (1: the world's, 2: the companion's) of companion i's wire."""
    return f"10.77.{100 + i}.{end}"


def field_hosts(layout: str, agents: int) -> tuple[list[str], list[tuple[str, str]]]:
    """The hosts on the radio and the wires (world host, companion) of a layout."""
    companions = [f"c{i}" for i in range(agents)]
    if layout == "ground":
        return ["g0", "g1", *companions], []
    return companions, [("sim", c) for c in companions]


@dataclass
class DrillReport:
    """What a drill flew and saw: the world's result, the recording, every agent's log, and the
    frames (and wall times) the fault began and ended."""

    layout: str
    fault: str
    result: dict[str, Any]
    recording: Recording
    logs: dict[int, str]
    fault_frames: tuple[int, int]
    victims: list[int]  # the agents the fault cut off (the last companion; a half)
    collision_distance_m: float
    formation_tolerance_m: float

    def min_separation_m(self) -> float:
        """Over every frame and every pair (departed or not: the vehicles fly on)."""
        p = self.recording.positions_m
        d = np.linalg.norm(p[:, :, None] - p[:, None], axis=-1)
        n = p.shape[1]
        d[:, np.arange(n), np.arange(n)] = np.inf
        return float(d.min())

    def members(self, agent: int) -> list[list[int]]:
        """Agent `agent`'s membership, in the order it changed (its log)."""
        found = re.findall(rf"agent {agent}: members \[([\d, ]*)\]", self.logs[agent])
        return [[int(x) for x in m.split(",") if x.strip()] for m in found]

    def one_formation_after(self, frame: int) -> bool:
        """Whether, after `frame`, every agent is alive and in one complete formation (the
        formation rule holds and all agents fly about the same centre)."""
        rec = self.recording
        done = formation_complete_series(rec, self.formation_tolerance_m)
        alive = rec.alive.astype(bool).all(axis=1)
        spread = np.linalg.norm(rec.centre_m - rec.centre_m.mean(axis=1, keepdims=True), axis=-1)
        together = spread.max(axis=1) < self.formation_tolerance_m
        return bool((done & alive & together)[frame:].any())

    def dropped_by_world(self) -> list[int]:
        """The agents the world counted as gone for a while (alive, then not, mid-run)."""
        alive = self.recording.alive.astype(bool)
        out = []
        for i in range(alive.shape[1]):
            seen = np.flatnonzero(alive[:, i])
            if len(seen) and not alive[seen[0] : seen[-1] + 1, i].all():
                out.append(i)
        return out

    def lost(self) -> list[int]:
        return [i for i, t in self.logs.items() if "lost: no bus" in t]

    def resumed(self) -> list[int]:
        return [i for i, t in self.logs.items() if "the bus is back; resuming" in t]

    def check(self) -> list[str]:
        """What differs from the expected outcome of this layout and fault (empty: as expected).
        Always: the flight arrives, nobody comes within the collision distance, and every agent
        flies in one formation again after the fault. Then, by fault:
        ground link-cut: the cut agent (and only it) is lost, holds, and resumes; its peers
        drop it and take it back. ground partition: the half without the ground stations is lost
        and resumes, the other half is not. mesh partition and link-cut: nobody is lost (each
        half, or the lone agent, has its own router). router-kill: nobody is lost and nobody is
        dropped, not for a frame."""
        bad = []
        if self.result.get("outcome") != "arrived":
            bad.append(f"outcome {self.result.get('outcome')}, expected arrived")
        if self.min_separation_m() <= self.collision_distance_m:
            bad.append(f"min separation {self.min_separation_m():.2f} m: a collision")
        if not self.one_formation_after(self.fault_frames[1]):
            bad.append("no single formation of every agent after the fault")
        expect_lost = (
            self.victims if self.layout == "ground" and self.fault != "router-kill" else []
        )
        if sorted(self.lost()) != sorted(expect_lost):
            bad.append(f"lost agents {self.lost()}, expected {expect_lost}")
        if sorted(self.resumed()) != sorted(expect_lost):
            bad.append(f"resumed agents {self.resumed()}, expected {expect_lost}")
        if self.fault == "router-kill" and self.dropped_by_world():
            bad.append(f"the world dropped {self.dropped_by_world()} when a router died")
        if self.layout == "ground" and self.fault != "router-kill":
            everyone = sorted(self.logs)
            rest = [i for i in everyone if i not in self.victims]
            for i in rest:
                m = self.members(i)
                if rest not in m or m[-1] != everyone:
                    bad.append(f"agent {i}'s members {m}: expected {rest}, then {everyone}")
        return bad

    def summary(self) -> dict[str, Any]:
        return {
            "layout": self.layout,
            "fault": self.fault,
            "outcome": self.result.get("outcome"),
            "frames": self.recording.frames,
            "fault_frames": list(self.fault_frames),
            "victims": self.victims,
            "min_separation_m": round(self.min_separation_m(), 3),
            "collision_distance_m": self.collision_distance_m,
            "lost": self.lost(),
            "resumed": self.resumed(),
            "dropped_by_world": self.dropped_by_world(),
            "members": {i: self.members(i) for i in self.logs},
            "one_formation_after_fault": self.one_formation_after(self.fault_frames[1]),
            "unexpected": self.check(),
        }


def _frame(out: Path) -> int:
    try:
        return int(json.loads((out / "progress.json").read_text())["frame"])
    except (OSError, ValueError, KeyError):
        return -1


def _wait_frame(launcher: Launcher, out: Path, frame: int, timeout_s: float) -> int:
    deadline = time.monotonic() + timeout_s
    while _frame(out) < frame:
        launcher._check_signal()
        if time.monotonic() > deadline:
            raise LaunchError(f"the flight did not reach frame {frame} within {timeout_s:.0f} s")
        if launcher.procs["world"].poll() is not None:
            raise LaunchError(f"the world ended early; see {out}/logs/world.log")
        time.sleep(0.05)
    return _frame(out)


def run_drill(layout: str, fault: str, out: Path, agents: int = 4) -> DrillReport:
    """Build the field, fly `agents` agents through `fault` in `layout`, tear everything down."""
    if layout not in LAYOUTS:
        raise ConfigError("--layout", f"one of {', '.join(LAYOUTS)}", layout)
    if fault not in FAULTS:
        raise ConfigError("--fault", f"one of {', '.join(FAULTS)}", fault)
    if not 3 <= agents <= 20:
        raise ConfigError("--agents", "3..20", agents)
    s = drill_scenario(agents, fault)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "scenario.json"
    path.write_text(json.dumps(scenario_to_dict(s)))
    hosts, wires = field_hosts(layout, agents)
    victims = [agents - 1] if fault == "link-cut" else []
    if fault == "partition":
        victims = list(range(agents // 2, agents))
    links = [(a, b, wire(i, 1), wire(i, 2)) for i, (a, b) in enumerate(wires)]
    with Field(hosts, wires=links) as net:
        launcher = NetnsLauncher(path, agents, out, layout=layout, net=net)
        with launcher:
            dt = s.dt_s
            start = _wait_frame(launcher, out, round(FAULT_AT_S / dt), 120.0)
            if fault == "link-cut":
                net.cut(f"c{victims[0]}")
                time.sleep(CUT_S)
                net.restore(f"c{victims[0]}")
            elif fault == "partition":
                net.partition([f"c{i}" for i in victims])
                time.sleep(PARTITION_S)
                net.heal()
            else:
                launcher.kill("router")
            end = _frame(out)
            launcher.wait_world(s.run.max_duration_s * 3 + 60.0)
    result = json.loads((out / "world_result.json").read_text())
    logs = {i: (out / "logs" / f"agent-{i}.log").read_text() for i in range(agents)}
    return DrillReport(
        layout,
        fault,
        result,
        Recording.load(out / "trajectories.npz"),
        logs,
        (start, end),
        victims,
        s.metrics.collision_distance_m,
        s.algorithm.formation_tolerance_m,
    )


def drill_command(layout: str, fault: str, out: Path, agents: int) -> int:
    """`skyflock drill netns`: 0 if the outcome is the expected one, 1 if not, 2 if this host
    cannot build namespaces."""
    why = netns_unavailable()
    if why is not None:
        print(f"skyflock drill: {why}", file=sys.stderr)
        return 2
    report = run_drill(layout, fault, out, agents)
    summary = report.summary()
    (out / "drill.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps(summary, indent=1))
    for line in summary["unexpected"]:
        print(f"skyflock drill: unexpected: {line}", file=sys.stderr)
    return 1 if summary["unexpected"] else 0
