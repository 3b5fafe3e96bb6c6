"""Scenario files: load TOML into `protocol.scenario.Scenario`, validate it, write it as a dict.

This module owns the file format of a scenario and nothing else: the types, their bounds and
defaults live in `protocol.scenario`, the checking in `protocol.scenario_check`. It must not import
`agent` or `world`; it finds the shipped scenarios (`deploy/scenarios/*.toml`, package data of
`deploy`) with `importlib.resources` at call time, without importing anything else from `deploy`.

Rules: a relative `ground.file` is read beside the scenario file; a missing key takes the
schema's default; an unknown key is an error; every error is a
`ConfigError` whose path starts at `scenario.` (see `protocol.scenario_check`). Command-line
overrides go through the same schema as the file's field they replace.
"""

from __future__ import annotations

import json
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import replace
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path
from typing import Any

from protocol.errors import ConfigError
from protocol.scenario import ALGORITHM_PRESETS, AlgorithmPreset, Scenario
from protocol.scenario_check import check_value, convert_scenario, message_error, to_plain

__all__ = [
    "describe_scenarios",
    "load_scenario",
    "parse_scenario",
    "scenario_from_dict",
    "scenario_to_dict",
    "shipped_scenarios",
    "validate_scenario",
    "with_overrides",
]

_ROOT = "scenario"


def scenario_from_dict(data: Mapping[str, Any]) -> Scenario:
    """Decode and validate a parsed scenario (the dict `tomllib` returns, or a JSON object)."""
    return convert_scenario(data, _ROOT)


_TOML_POSITION = re.compile(r"\(at line (?P<line>\d+), column (?P<col>\d+)\)")


def parse_scenario(text: str, source: str = "<string>") -> Scenario:
    """Parse TOML `text` into a Scenario; `source` names the text in a syntax error."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        detail = str(exc)
        match = _TOML_POSITION.search(detail)
        where = f"{source}:{match['line']}:{match['col']}" if match else source
        raise message_error(
            where, "valid TOML", detail, f"{where}: invalid TOML: {detail}"
        ) from None
    try:
        return scenario_from_dict(data)
    except ConfigError as exc:
        exc.add_note(f"in scenario file {source}")
        raise


def shipped_scenarios() -> dict[str, Traversable]:
    """Name -> resource of every shipped scenario (`deploy/scenarios/NAME.toml`), sorted by name."""
    folder = resources.files("deploy") / "scenarios"  # imports `deploy` now, not at import time
    found = [f for f in folder.iterdir() if f.is_file() and f.name.endswith(".toml")]
    return {f.name.removesuffix(".toml"): f for f in sorted(found, key=lambda f: f.name)}


def _read(source: Traversable | Path) -> str:
    try:
        return source.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(_ROOT, "a readable UTF-8 scenario file", f"{source}: {exc}") from exc


def load_scenario(ref: str | os.PathLike[str]) -> Scenario:
    """Load a shipped scenario by name (`"demo"`) or a scenario file by path."""
    shipped = shipped_scenarios()
    if isinstance(ref, str) and ref in shipped:
        return parse_scenario(_read(shipped[ref]), source=str(shipped[ref]))
    path = Path(ref)
    if path.suffix not in (".toml", ".json") and not path.exists():
        expected = f"a shipped scenario ({', '.join(shipped)}) or a path to a .toml file"
        raise ConfigError(_ROOT, expected, os.fspath(ref))
    if not path.is_file():
        raise ConfigError(_ROOT, "an existing scenario file", os.fspath(ref))
    text = _read(path)
    if path.suffix == ".json":  # a resolved scenario as written to OUT/scenario.json
        try:
            data = json.loads(text)
        except ValueError as exc:
            raise ConfigError(str(path), "valid JSON", str(exc)) from exc
        return _beside(scenario_from_dict(data), path)
    return _beside(parse_scenario(text, source=str(path)), path)


def _beside(s: Scenario, path: Path) -> Scenario:
    """`s` with a relative `ground.file` read beside the scenario file (an absolute path, so
    that every process of a run reads the same file whatever its working directory)."""
    file = s.ground.file
    if not file or Path(file).is_absolute():
        return s
    ground = replace(s.ground, file=str((path.parent / file).resolve()))
    return replace(s, ground=ground)


def describe_scenarios() -> list[tuple[str, str]]:
    """(name, one-line description) of every shipped scenario, sorted by name."""
    return [(name, load_scenario(name).description) for name in shipped_scenarios()]


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """Every field of `s` as plain JSON-able data (enums as strings, tuples as lists).

    `scenario_from_dict(scenario_to_dict(s)) == s` for every valid scenario.
    """
    plain: dict[str, Any] = to_plain(s)
    return plain


def validate_scenario(s: Scenario) -> Scenario:
    """Check a Scenario built in code by the rules of a file; returns it normalised (ints in float
    fields become floats)."""
    return scenario_from_dict(scenario_to_dict(s))


def with_overrides(
    scenario: Scenario,
    agents: int | None = None,
    shape: str | None = None,
    seed: int | None = None,
    algorithm_preset: str | None = None,
) -> Scenario:
    """The scenario with command-line overrides applied, each checked like the file's field:
    `agents` is `scenario.agents.count`, `shape` `scenario.formation.shape`, `seed` `scenario.seed`,
    `algorithm_preset` `scenario.algorithm.preset`. A preset given here sets every field it names
    over the scenario's own values (the command line wins over the file); the other fields of
    `[algorithm]` stay as the scenario has them.
    """
    if agents is None and shape is None and seed is None and algorithm_preset is None:
        return scenario
    data = scenario_to_dict(scenario)
    if agents is not None:
        data["agents"]["count"] = agents
    if shape is not None:
        data["formation"]["shape"] = shape
    if seed is not None:
        data["seed"] = seed
    if algorithm_preset is not None:
        preset = check_value(f"{_ROOT}.algorithm.preset", algorithm_preset, AlgorithmPreset)
        named = to_plain(ALGORITHM_PRESETS[preset])
        data["algorithm"] = {**data["algorithm"], **named, "preset": preset.value}
    return scenario_from_dict(data)
