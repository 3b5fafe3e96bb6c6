"""Entry points of the swarm's processes: `skyflock router`, `skyflock world`, `skyflock agent`,
and the operator's `skyflock mission`. Each is a typed function returning an exit code. The world
and an agent fly the scenario file fitted to its fence and obstacle map (`load_mission`), as
`skyflock run` hands it to them; the autopilots need no fit (they read the start, the fence and
the obstacles, which the fit leaves as they are)."""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import signal
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from agent.fence import FitStatus, fit_mission
from protocol.bus import Bus
from protocol.clock import Pacing, system_clock
from protocol.errors import ConfigError
from protocol.keys import Keys
from protocol.mavlink_signing import load_key
from protocol.messages import Mission, RunControl, encode
from protocol.scenario import Scenario
from protocol.scenario_file import load_scenario
from protocol.security import SecureProfile
from protocol.zenoh_bus import ZenohBus, open_router

__all__ = [
    "load_mission",
    "run_agent",
    "run_autopilots",
    "run_mission",
    "run_router",
    "run_world",
]

log = logging.getLogger(__name__)


def _stop_event() -> threading.Event:
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    return stop


def load_mission(scenario_ref: str, who: str) -> Scenario:
    """The scenario `scenario_ref` fitted to its fence and obstacle map (`agent.fence.fit_mission`:
    keep-out routing, the route led round charted pockets), as `skyflock run` fits it before
    handing it to every process. The fit is deterministic, so every agent and the world started
    on their own from the same file fly the same route; a scenario already fitted (the resolved
    `scenario.json` of a run) fits as it is. `who` names the process in the one log line saying
    how it fits: a warning when the route or formation flown differs from the file's."""
    scenario = load_scenario(scenario_ref)
    fit = fit_mission(scenario)
    level = logging.INFO if fit.status is FitStatus.FITS else logging.WARNING
    reason = f": {fit.reason}" if fit.reason else ""
    log.log(level, "%s: mission %s, fence fit %s%s", who, scenario.name, fit.status.value, reason)
    return fit.apply(scenario)


def _mavlink_ports(flag: str, base_port: int, n: int) -> list[int]:
    """Vehicle i's port BASE + i, for all n vehicles, or a ConfigError naming `flag`."""
    if not 1024 <= base_port <= 65535 - n:
        raise ConfigError(flag, f"a base port in 1024..{65535 - n}", base_port)
    return [base_port + i for i in range(n)]


def run_router(
    listen: Sequence[str],
    connect: Sequence[str] = (),
    zenoh_config: Path | None = None,
    secure: SecureProfile | None = None,
) -> int:
    """A Zenoh router (no zenohd binary needed) until SIGTERM or Ctrl-C; joined to the routers
    at `connect`, if any (a mesh); its other settings from the file `zenoh_config`, if given;
    with `secure`, TLS, client certificates and access control."""
    stop = _stop_event()
    session = open_router(listen, connect, config_file=zenoh_config, secure=secure)
    joined = f"; joining {', '.join(connect)}" if connect else ""
    how = f"; mTLS as {secure.name}, access control on" if secure is not None else ""
    print(
        f"skyflock router listening on {', '.join(listen) or zenoh_config}{joined} "
        f"(multicast scouting off{how})",
        flush=True,
    )
    try:
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


def run_world(
    scenario_ref: str,
    *,
    connect: Sequence[str],
    swarm: str,
    clock: str,
    out: Path,
    quiet: bool,
    mavlink_base_port: int | None = None,
    zenoh_config: Path | None = None,
    mavlink_key: Path | None = None,
    bus: Bus | None = None,
    secure: SecureProfile | None = None,
) -> int:
    """The simulated world; writes OUT/trajectories.npz and OUT/world_result.json. With
    `mavlink_base_port` the vehicles are MAVLink autopilots (vehicle i sends to BASE + i);
    with `mavlink_key` too they require signing with that key. On `bus` instead of a Zenoh
    session of its own, if given (it is closed at the end)."""
    from world.node import WorldNode

    scenario = load_mission(scenario_ref, "world")
    ports = None
    if mavlink_base_port is not None:
        ports = _mavlink_ports("--mavlink", mavlink_base_port, scenario.agents.count)
    if mavlink_key is not None and ports is None:
        raise ConfigError("--mavlink-key", "a key for autopilots on --mavlink BASE_PORT", None)
    key = load_key(mavlink_key) if mavlink_key is not None else None
    out.mkdir(parents=True, exist_ok=True)
    if bus is None:
        bus = ZenohBus(connect, config_file=zenoh_config, secure=secure)
    progress_file = out / "progress.json"
    last = [0.0]

    def progress(frame: int, frames: int) -> None:
        now = time.monotonic()
        if now - last[0] > 0.25 or frame == frames:
            last[0] = now
            tmp = progress_file.with_suffix(".tmp")
            tmp.write_text(json.dumps({"frame": frame, "frames": frames}))
            tmp.replace(progress_file)
            if not quiet:
                print(f"world: frame {frame}/{frames}", flush=True)

    node = None
    try:
        node = WorldNode(
            scenario,
            bus,
            clock=system_clock(clock),
            swarm=swarm,
            progress=progress,
            mavlink_ports=ports,
            mavlink_key=key,
        )
        result = node.run()
        result.recording.save(out / "trajectories.npz")
        (out / "world_result.json").write_text(json.dumps(result.summary()))
        time.sleep(0.2)  # let the "done" reach the agents before the session closes
    finally:
        if node is not None:
            node.close()
        bus.close()
    return 0


def run_agent(
    agent_id: int,
    scenario_ref: str,
    *,
    connect: Sequence[str],
    swarm: str,
    clock: str,
    vehicle: str = "bus",
    system: int | None = None,
    takeoff_alt_m: float | None = None,
    zenoh_config: Path | None = None,
    mavlink_key: Path | None = None,
    secure: SecureProfile | None = None,
) -> int:
    """One UAV: its own tables, fed only by what it receives; until the world says done.
    `vehicle` is "bus" (the world's simulated vehicle) or "mavlink:URL" (an autopilot);
    `mavlink_key` a key file: the MAVLink link is signed."""
    from agent.node import AgentNode

    scenario = load_mission(scenario_ref, f"agent {agent_id}")
    if not 0 <= agent_id < scenario.agents.count:
        raise ConfigError("--id", f"an agent id in 0..{scenario.agents.count - 1}", agent_id)
    if vehicle != "bus" and not vehicle.startswith("mavlink:"):
        raise ConfigError("--vehicle", "bus or mavlink:URL", vehicle)
    if takeoff_alt_m is not None and not (math.isfinite(takeoff_alt_m) and takeoff_alt_m > 0):
        raise ConfigError("--takeoff-alt", "a world altitude in metres > 0", takeoff_alt_m)
    if system is not None and not 1 <= system <= 255:
        raise ConfigError("--system", "a MAVLink system id in 1..255", system)
    key = None
    if mavlink_key is not None:
        if not vehicle.startswith("mavlink:"):
            raise ConfigError("--mavlink-key", "a key for a --vehicle mavlink:URL", vehicle)
        key = load_key(mavlink_key)
    bus = ZenohBus(connect, config_file=zenoh_config, secure=secure)
    mav = None
    node_clock = system_clock(clock)  # one clock for the node and its vehicle
    try:
        if vehicle.startswith("mavlink:"):
            from agent.mavlink_vehicle import MavlinkVehicle

            mav = MavlinkVehicle(
                vehicle.removeprefix("mavlink:"),
                agent_id,
                scenario,
                clock=node_clock,
                report=bus.publisher(Keys(swarm).vehicle_cmd(agent_id)),
                system=system,
                takeoff_z_m=takeoff_alt_m,
                key=key,
            )
        node = AgentNode(
            agent_id,
            scenario,
            bus,
            swarm=swarm,
            clock=node_clock,
            obstacle_capacity=scenario.sensed_parts,
            vehicle=mav,
        )

        def leave(*_: object) -> None:
            node.done = True  # SIGTERM: finish the tick, report, close the token

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, leave)
        node.run()
        st = node.stats
        summary = {
            "agent": agent_id,
            "ticks": st.ticks,
            "received": st.received,
            "beyond_radius": st.beyond_radius,
            "impaired_drops": node.inbox.dropped,
            "drops": dict(st.drops),
            "in_radius_received": st.in_radius_received,
            "in_radius_gaps": st.in_radius_gaps,
            "age_p50_s": float(np.percentile(st.ages_s, 50)) if st.ages_s else None,
            "age_p99_s": float(np.percentile(st.ages_s, 99)) if st.ages_s else None,
        }
        if mav is not None:
            summary["vehicle_status"] = mav.status
            summary["other_systems"] = mav.other_systems
            if key is not None:
                summary["signing_refused"] = mav.signing_refused
        print("agent summary " + json.dumps(summary), flush=True)
        node.close()
    finally:
        if mav is not None:
            mav.close()
        bus.close()
    return 0


def run_mission(
    *,
    connect: Sequence[str],
    swarm: str,
    formation: str | None,
    spacing_m: float | None,
    destination_m: tuple[float, float, float] | None,
    run_state: str | None = None,
    zenoh_config: Path | None = None,
    secure: SecureProfile | None = None,
) -> int:
    """Publish one mission message (and, with `run_state`, a run control) to a swarm."""
    if (formation, spacing_m, destination_m, run_state) == (None, None, None, None):
        raise ConfigError(
            "skyflock mission",
            "at least one of --formation, --spacing, --destination, --start, --hold, "
            "--resume, --land",
            "none",
        )
    bus = ZenohBus(connect, config_file=zenoh_config, secure=secure)
    seq = int(time.time() * 1000)
    sent: list[object] = []
    try:
        time.sleep(0.3)  # let the session's declarations reach the router
        if formation is not None or spacing_m is not None or destination_m is not None:
            msg = Mission(
                seq=seq, formation=formation, spacing_m=spacing_m, destination_m=destination_m
            )
            bus.put(Keys(swarm).mission(), encode(msg))
            sent.append(msg)
        if run_state is not None:
            ctl = RunControl(seq=seq, state=run_state, tick=0, stamp_s=0.0)
            bus.put(Keys(swarm).operator_control(), encode(ctl))
            sent.append(ctl)
        time.sleep(0.3)
    finally:
        bus.close()
    if not sent:
        raise ConfigError(
            "skyflock mission",
            "at least one of --formation, --spacing, --destination, "
            "--start, --hold, --resume, --land",
            "none",
        )
    for m in sent:
        print(f"sent to swarm {swarm!r}: {m}")
    return 0


def run_autopilots(
    scenario_ref: str,
    *,
    base_port: int,
    host: str,
    duration_s: float | None,
    mavlink_key: Path | None = None,
) -> int:
    """The scenario's vehicles as MAVLink autopilots only (no bus, no agents), in real time
    until Ctrl-C: for any MAVLink client (MAVSDK, QGroundControl, a companion under test).
    With `mavlink_key` they require signing."""
    from world.autopilot import fleet_for, serve
    from world.kinematics import VehicleLimits
    from world.obstacles import ObstacleField

    if duration_s is not None and not (math.isfinite(duration_s) and duration_s > 0):
        raise ConfigError("--duration", "a number of seconds > 0", duration_s)
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError("--host", "an IP address (default 127.0.0.1)", host) from None
    scenario = load_scenario(scenario_ref)
    n = scenario.agents.count
    ports = _mavlink_ports("--mavlink", base_port, n)
    key = load_key(mavlink_key) if mavlink_key is not None else None
    stop = _stop_event()
    clock = system_clock(Pacing.REALTIME)
    fleet = fleet_for(scenario, ports, host=host, key=key, clock=clock)
    if key is not None:
        print(f"MAVLink signing required (key {key.fingerprint()})", flush=True)
    for i, ap in enumerate(fleet.autopilots):
        print(
            f"vehicle {i}: {ap.flavour}, system id {ap.system}, sending to "
            f"{host}:{base_port + i} (connect with udpin://{host}:{base_port + i})",
            flush=True,
        )
    timer = None
    if duration_s is not None:
        timer = threading.Timer(duration_s, stop.set)
        timer.daemon = True
        timer.start()
    try:
        serve(
            fleet,
            VehicleLimits.from_config(scenario.vehicle),
            scenario.dt_s,
            stop,
            clock=clock,
            field=ObstacleField.from_configs(scenario.obstacles),
            sensor_range_m=scenario.sensor.range_m,
        )
    finally:
        if timer is not None:
            timer.cancel()
        fleet.close()
    return 0
