"""The `skyflock` command line: every option reaches the typed function that does the work, the
Zenoh options reach every session a command opens, and the in-process backend refuses what it
would otherwise ignore."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from deploy import cli, commands, monitor, nodes, record_bus, replay
from deploy.keys import add_router, init_keys
from deploy.launcher import free_port
from protocol.errors import ConfigError
from protocol.keys import Keys
from protocol.messages import Mission, RunControl, decode, encode
from protocol.scenario_file import load_scenario
from protocol.zenoh_bus import ZenohBus, open_router

# Every option of every subcommand, as argv, and where its value must arrive: the name of the
# keyword (or positional index) of the typed function the command calls, and the value expected
# there. A new option that is not listed here fails test_every_option_is_listed.
CFG = "zenoh.json5"
OPTIONS: dict[str, dict[str, tuple[list[str], str | int, object]]] = {
    "run": {
        "scenario": (["formation"], 0, "formation"),
        "backend": (["--backend", "inproc"], "backend", "inproc"),
        "clock": (["--clock", "realtime"], "clock", "realtime"),
        "vehicles": (["--vehicles", "mavlink"], "vehicles", "mavlink"),
        "latency_ms": (["--latency-ms", "11"], "impairment", {"latency_ms": 11.0}),
        "jitter_ms": (["--jitter-ms", "3"], "impairment", {"jitter_ms": 3.0}),
        "dropout": (["--dropout", "0.1"], "impairment", {"dropout": 0.1}),
        "burst": (["--burst", "2"], "impairment", {"burst": 2.0}),
        "agents": (["--agents", "7"], "agents", 7),
        "formation": (["--formation", "circle"], "formation", "circle"),
        "seed": (["--seed", "42"], "seed", 42),
        "algorithm_preset": (["--algorithm-preset", "printed"], "algorithm_preset", "printed"),
        "out": (["--out", "o/x"], "out", Path("o/x")),
        "no_plots": (["--no-plots"], "plots", False),
        "no_mcap": (["--no-mcap"], "mcap", False),
        "quiet": (["--quiet"], "quiet", True),
        "mavlink_key": (["--mavlink-key", "k.key"], "mavlink_key", Path("k.key")),
        "secure": (["--secure", "creds"], "secure", Path("creds")),
    },
    "record": {
        "connect": (["--connect", "tcp/127.0.0.1:9"], "connect", ["tcp/127.0.0.1:9"]),
        "swarm": (["--swarm", "s1"], "swarm", "s1"),
        "zenoh_config": (["--zenoh-config", CFG], "zenoh_config", CFG),
        "out": (["--out", "o/f.mcap"], "out", Path("o/f.mcap")),
        "duration": (["--duration", "3"], "duration_s", 3.0),
        "until_done": (["--until-done"], "until_done", True),
        "scenario": (["--scenario", "formation"], "scenario_ref", "formation"),
        "secure": (["--secure", "creds"], "secure", "profile:monitor"),
    },
    "replay": {
        "file": (["f.mcap"], 0, Path("f.mcap")),
        "out": (["--out", "o/r"], "out", Path("o/r")),
        "scenario": (["--scenario", "formation"], "scenario_ref", "formation"),
        "no_plots": (["--no-plots"], "plots", False),
        "no_mcap": (["--no-mcap"], "mcap", False),
    },
    "paper": {
        "experiment": (["wind"], 0, "wind"),
        "out": (["--out", "o/p"], "out", Path("o/p")),
        "seeds": (["--seeds", "3"], "seeds", 3),
        "algorithm_preset": (["--algorithm-preset", "printed"], "algorithm_preset", "printed"),
        "jobs": (["--jobs", "1"], "jobs", 1),
        "max_duration_s": (["--max-duration-s", "20"], "max_duration_s", 20.0),
        "agents": (["--agents", "3", "9"], "agents", [3, 9]),
        "quiet": (["--quiet"], "quiet", True),
    },
    "router": {
        "listen": (["--listen", "tcp/127.0.0.1:9"], 0, ["tcp/127.0.0.1:9"]),
        "connect": (["--connect", "tcp/127.0.0.1:8"], 1, ["tcp/127.0.0.1:8"]),
        "zenoh_config": (["--zenoh-config", CFG], "zenoh_config", CFG),
        "secure": (["--secure", "creds"], "secure", "profile:router-0"),
        "name": (["--secure", "creds", "--name", "router-1"], "secure", "profile:router-1"),
    },
    "world": {
        "scenario": (["formation"], 0, "formation"),
        "connect": (["--connect", "tcp/127.0.0.1:9"], "connect", ["tcp/127.0.0.1:9"]),
        "swarm": (["--swarm", "s1"], "swarm", "s1"),
        "zenoh_config": (["--zenoh-config", CFG], "zenoh_config", CFG),
        "clock": (["--clock", "realtime"], "clock", "realtime"),
        "out": (["--out", "o/w"], "out", Path("o/w")),
        "quiet": (["--quiet"], "quiet", True),
        "mavlink": (["--mavlink", "20000"], "mavlink_base_port", 20000),
        "mavlink_key": (["--mavlink-key", "k.key"], "mavlink_key", Path("k.key")),
        "secure": (["--secure", "creds"], "secure", "profile:world"),
    },
    "autopilots": {
        "scenario": (["formation"], 0, "formation"),
        "mavlink": (["--mavlink", "20000"], "base_port", 20000),
        "host": (["--host", "127.0.0.2"], "host", "127.0.0.2"),
        "duration": (["--duration", "4"], "duration_s", 4.0),
        "mavlink_key": (["--mavlink-key", "k.key"], "mavlink_key", Path("k.key")),
    },
    "agent": {
        "id": (["--id", "3"], 0, 3),
        "scenario": (["formation"], 1, "formation"),
        "connect": (["--connect", "tcp/127.0.0.1:9"], "connect", ["tcp/127.0.0.1:9"]),
        "swarm": (["--swarm", "s1"], "swarm", "s1"),
        "zenoh_config": (["--zenoh-config", CFG], "zenoh_config", CFG),
        "clock": (["--clock", "realtime"], "clock", "realtime"),
        "vehicle": (
            ["--vehicle", "mavlink:udpin:127.0.0.1:9"],
            "vehicle",
            "mavlink:udpin:127.0.0.1:9",
        ),
        "system": (["--system", "9"], "system", 9),
        "takeoff_alt": (["--takeoff-alt", "12"], "takeoff_alt_m", 12.0),
        "mavlink_key": (["--mavlink-key", "k.key"], "mavlink_key", Path("k.key")),
        "secure": (["--secure", "creds"], "secure", "profile:agent-3"),
    },
    "monitor": {
        "connect": (["--connect", "tcp/127.0.0.1:9"], "connect", ["tcp/127.0.0.1:9"]),
        "swarm": (["--swarm", "s1"], "swarm", "s1"),
        "zenoh_config": (["--zenoh-config", CFG], "zenoh_config", CFG),
        "interval": (["--interval", "0.5"], "interval_s", 0.5),
        "duration": (["--duration", "2"], "duration_s", 2.0),
        "secure": (["--secure", "creds"], "secure", "profile:monitor"),
    },
    "mission": {
        "connect": (["--connect", "tcp/127.0.0.1:9"], "connect", ["tcp/127.0.0.1:9"]),
        "swarm": (["--swarm", "s1"], "swarm", "s1"),
        "zenoh_config": (["--zenoh-config", CFG], "zenoh_config", CFG),
        "formation": (["--formation", "circle"], "formation", "circle"),
        "spacing": (["--spacing", "7"], "spacing_m", 7.0),
        "destination": (["--destination", "1,2,3"], "destination_m", (1.0, 2.0, 3.0)),
        "start": (["--start"], "run_state", "running"),
        "hold": (["--hold"], "run_state", "hold"),
        "resume": (["--resume"], "run_state", "running"),
        "land": (["--land"], "run_state", "land"),
        "secure": (["--secure", "creds"], "secure", "profile:operator"),
    },
}
# Which function each command calls: (module, name).
TARGETS = {
    "run": (commands, "run_run"),
    "paper": (commands, "run_paper"),
    "router": (nodes, "run_router"),
    "world": (nodes, "run_world"),
    "autopilots": (nodes, "run_autopilots"),
    "agent": (nodes, "run_agent"),
    "monitor": (monitor, "run_monitor"),
    "mission": (nodes, "run_mission"),
    "record": (record_bus, "run_record"),
    "replay": (replay, "run_replay"),
}
# `monitor --foxglove` and its options reach deploy.foxglove_live (tests/test_foxglove_live.py).
FOXGLOVE_OPTIONS = {"foxglove", "port", "host", "rate", "scenario"}
# Arguments a command cannot do without, added unless they are the option under test.
REQUIRED = {
    "world": {"scenario": ["formation"]},
    "agent": {"id": ["--id", "3"], "scenario": ["formation"]},
    "paper": {"experiment": ["wind"]},
    "record": {"out": ["--out", "o/f.mcap"]},
    "replay": {"file": ["f.mcap"]},
}


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def test_every_option_is_listed() -> None:
    subs = _subparsers(cli.build_parser())
    for command in TARGETS:
        dests = {a.dest for a in subs[command]._actions if a.dest != "help"}
        if command == "monitor":
            dests -= FOXGLOVE_OPTIONS
        assert dests == set(OPTIONS[command]), command


def _cases() -> Iterator[tuple[str, str]]:
    for command, options in OPTIONS.items():
        for dest in options:
            yield command, dest


@pytest.mark.parametrize(("command", "dest"), list(_cases()))
def test_every_option_reaches_the_function(
    command: str, dest: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / CFG).write_text("{}")
    monkeypatch.chdir(tmp_path)
    if dest in ("secure", "name"):
        init_keys(tmp_path / "creds", 4)
        add_router(tmp_path / "creds", ["127.0.0.1"])
    calls: list[tuple[tuple[Any, ...], dict[str, Any]]] = []

    def record(*args: Any, **kwargs: Any) -> int:
        calls.append((args, kwargs))
        return 0

    module, name = TARGETS[command]
    monkeypatch.setattr(module, name, record)
    argv, where, expected = OPTIONS[command][dest]
    positional = [
        arg for other, args in REQUIRED.get(command, {}).items() if other != dest for arg in args
    ]
    assert cli.main([command, *positional, *argv]) == 0
    assert len(calls) == 1
    args, kwargs = calls[0]
    got = args[where] if isinstance(where, int) else kwargs[where]
    if dest == "zenoh_config":
        expected = Path(CFG)
    if isinstance(expected, str) and expected.startswith("profile:"):  # built from creds/
        assert got.name == expected.removeprefix("profile:")
        assert got.tls["root_ca_certificate"] == str(tmp_path / "creds" / "ca.pem")
        return
    assert got == expected


@pytest.mark.parametrize("command", ["world", "agent", "monitor", "mission"])
def test_zenoh_config_reaches_the_session(
    command: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Unit level: the bus each command opens is built from the config file (and no endpoint
    is added to it when --connect is not given)."""
    cfg = tmp_path / "client.json5"
    cfg.write_text("{}")
    opened: list[tuple[list[str], Path | None]] = []

    class OpenedError(Exception):
        pass

    def bus(
        connect: list[str],
        mode: str = "client",
        config_file: Path | None = None,
        secure: object = None,
    ) -> None:
        opened.append((list(connect), config_file))
        raise OpenedError

    for module in (nodes, monitor):
        monkeypatch.setattr(module, "ZenohBus", bus)
    argv = {
        "world": ["world", "formation", "--out", str(tmp_path / "w"), "--quiet"],
        "agent": ["agent", "--id", "0", "formation"],
        "monitor": ["monitor", "--duration", "1"],
        "mission": ["mission", "--spacing", "5"],
    }[command]
    with pytest.raises(OpenedError):
        cli.main([*argv, "--zenoh-config", str(cfg)])
    assert opened == [([], cfg)]
    opened.clear()
    with pytest.raises(OpenedError):
        cli.main([*argv, "--zenoh-config", str(cfg), "--connect", "tcp/127.0.0.1:9"])
    assert opened == [(["tcp/127.0.0.1:9"], cfg)]


@pytest.fixture
def router_config(tmp_path: Path) -> Iterator[tuple[Path, str]]:
    """A router on a free loopback port and a client config whose only endpoint is it."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    cfg = tmp_path / "client.json5"
    cfg.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
            }
        )
    )
    try:
        yield cfg, endpoint
    finally:
        router.close()


def test_mission_reaches_the_router_of_its_zenoh_config(
    router_config: tuple[Path, str],
) -> None:
    cfg, endpoint = router_config
    listener = ZenohBus([endpoint])
    try:
        sub = listener.subscribe(Keys("cfg").mission())
        time.sleep(0.3)
        assert (
            cli.main(["mission", "--zenoh-config", str(cfg), "--swarm", "cfg", "--spacing", "7"])
            == 0
        )
        deadline = time.monotonic() + 5.0
        got: list[Mission] = []
        while not got and time.monotonic() < deadline:
            got = [decode(data, Mission) for _, data in sub.drain()]
            time.sleep(0.05)
        assert [m.spacing_m for m in got] == [7.0]
    finally:
        listener.close()


def test_monitor_reaches_the_router_of_its_zenoh_config(
    router_config: tuple[Path, str], capsys: pytest.CaptureFixture[str]
) -> None:
    cfg, endpoint = router_config
    world = ZenohBus([endpoint])
    stop = threading.Event()

    def say_done() -> None:
        while not stop.wait(0.1):
            world.put(Keys("cfg").world_control(), encode(RunControl(1, "done", 0, 0.0)))

    t = threading.Thread(target=say_done, daemon=True)
    t.start()
    try:
        argv = ["monitor", "--zenoh-config", str(cfg), "--swarm", "cfg", "--interval", "0.2"]
        assert cli.main([*argv, "--duration", "20"]) == 0
    finally:
        stop.set()
        t.join()
        world.close()
    assert "the world says the run is done" in capsys.readouterr().out


@pytest.mark.slow
def test_world_and_agent_fly_through_the_router_of_their_zenoh_config(
    router_config: tuple[Path, str], tmp_path: Path
) -> None:
    """`skyflock world` and `skyflock agent` as real processes with only --zenoh-config: the
    world must find the agent (through the config's router) and finish the flight."""
    cfg, _ = router_config
    scenario = tmp_path / "one.toml"
    scenario.write_text(
        'name = "one"\n[agents]\ncount = 1\n[run]\nmax_duration_s = 1.0\nstop_on_arrival = false\n'
    )
    env = {**os.environ, "PYTHONPATH": str(Path(cli.__file__).resolve().parent.parent)}
    base = [sys.executable, "-m", "deploy.cli", "-v"]
    net = ["--zenoh-config", str(cfg), "--swarm", "cfgrun"]
    out = tmp_path / "world"
    with open(tmp_path / "world.log", "wb") as wlog, open(tmp_path / "agent.log", "wb") as alog:
        world = subprocess.Popen(
            [*base, "world", str(scenario), *net, "--out", str(out), "--quiet"],
            stdout=wlog,
            stderr=subprocess.STDOUT,
            env=env,
        )
        agent = subprocess.Popen(
            [*base, "agent", "--id", "0", str(scenario), *net],
            stdout=alog,
            stderr=subprocess.STDOUT,
            env=env,
        )
        try:
            assert world.wait(120) == 0, (tmp_path / "world.log").read_text()
            assert agent.wait(60) == 0, (tmp_path / "agent.log").read_text()
        finally:
            for p in (world, agent):
                if p.poll() is None:
                    p.kill()
                    p.wait()
    result = json.loads((out / "world_result.json").read_text())
    assert result["frames"] >= 50  # the whole second at 50 Hz was flown


# --- the in-process backend refuses what it would ignore ---------------------------------------


@pytest.mark.parametrize(
    ("argv", "named", "value"),
    [
        (["--clock", "realtime"], "--clock", "realtime"),
        (["--vehicles", "mavlink"], "--vehicles", "mavlink"),
    ],
)
def test_inproc_refuses_what_it_would_ignore(
    argv: list[str], named: str, value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    code = cli.main(["run", "formation", "--backend", "inproc", "--no-plots", "--quiet", *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert f"skyflock: {named}: expected" in err
    assert value in err and "--backend inproc" in err and "processes" in err


@pytest.mark.parametrize(
    ("kwargs", "named"),
    [({"clock": "realtime"}, "--clock"), ({"vehicles": "mavlink"}, "--vehicles")],
)
def test_fly_refuses_in_process_what_it_cannot_honour(
    kwargs: dict[str, str], named: str, tmp_path: Path
) -> None:
    """Every caller of fly(), not only the command line (benchmarks, the paper's experiments)."""
    from deploy.outputs import fly

    s = load_scenario("formation")
    with pytest.raises(ConfigError, match=named):
        fly(s, backend="inproc", out_dir=tmp_path, **kwargs)  # type: ignore[arg-type]


# --- what the user reads ------------------------------------------------------------------------


def test_rounded_rounds_floats_only() -> None:
    summary = {"a": 0.9400000000000001, "b": 3, "c": True, "d": [1.23456, "x"], "e": None}
    assert commands.rounded(summary) == {"a": 0.94, "b": 3, "c": True, "d": [1.235, "x"], "e": None}


def test_run_summary_is_rounded_and_no_plots_says_so(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "run"
    argv = ["run", "formation", "--backend", "inproc", "--agents", "3", "--seed", "3"]
    assert cli.main([*argv, "--no-plots", "--quiet", "--out", str(out)]) == 0
    printed = capsys.readouterr()
    summary = json.loads(printed.out)
    for value in summary.values():
        if isinstance(value, float):
            assert value == round(value, 3)
    assert "plots" not in printed.err and "metrics.json, trajectories.npz" in printed.err
    assert not list(out.glob("*.png"))
    metrics = json.loads((out / "metrics.json").read_text())
    assert summary["min_separation_m"] == round(metrics["min_separation_m"], 3)


# --- the README's command list -----------------------------------------------------------------


def _readme_commands() -> dict[str, set[str]]:
    """The long options the README's "Commands" block shows, per subcommand."""
    import re

    text = (Path(cli.__file__).resolve().parent.parent / "README.md").read_text()
    block = text.split("## Commands", 1)[1].split("```bash", 1)[1].split("```", 1)[0]
    shown: dict[str, set[str]] = {}
    command = None
    for line in block.splitlines():
        if line.startswith("skyflock "):
            command = line.split()[1]
            if command.startswith(("-", "[")):
                command = None
        elif not line.startswith(" "):
            command = None
        if command is not None:
            shown.setdefault(command, set()).update(re.findall(r"--[a-z][a-z-]*", line))
    return shown


def test_the_readme_lists_every_command_and_option() -> None:
    shown = _readme_commands()
    subs = _subparsers(cli.build_parser())
    assert set(shown) == set(subs)
    for command, parser in subs.items():
        nested = [
            p
            for a in parser._actions
            if isinstance(a, argparse._SubParsersAction)
            for p in a.choices.values()
        ]  # `keys init|add-agent|...`: their options too
        options = {s for q in [parser, *nested] for a in q._actions for s in a.option_strings} - {
            "--help",
            "-h",
        }
        assert shown[command] == options, command
