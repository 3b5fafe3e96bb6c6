"""A scenario as a TOML file that `skyflock run FILE` flies: only the values that differ from
protocol.scenario's defaults, so the algorithm's defaults stay the code's. Loading the text with
protocol.scenario_file gives the same Scenario back.
"""

from __future__ import annotations

import dataclasses
import enum
import json
from typing import Any

from protocol.scenario import ObstacleConfig, Scenario

__all__ = ["scenario_toml"]


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, enum.Enum):
        return json.dumps(v.value)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"no TOML form for {v!r}")


def _changed(obj: Any) -> dict[str, Any]:
    """The fields of a dataclass instance that differ from its class defaults."""
    default = type(obj)(kind=obj.kind) if isinstance(obj, ObstacleConfig) else type(obj)()
    return {
        f.name: getattr(obj, f.name)
        for f in dataclasses.fields(obj)
        if getattr(obj, f.name) != getattr(default, f.name)
    }


def _obstacle_lines(o: ObstacleConfig, table: str) -> list[str]:
    lines = [f"[[{table}]]", f"kind = {_toml_value(o.kind)}"]
    changed = _changed(o)
    parts = changed.pop("parts", ())
    lines += [f"{k} = {_toml_value(v)}" for k, v in changed.items()]
    for p in parts:
        lines += ["", *_obstacle_lines(p, f"{table}.parts")]
    return lines


def scenario_toml(s: Scenario, header: str = "") -> str:
    """A TOML text that loads (protocol.scenario_file) to `s`, holding only non-default values."""
    lines = [f"# {line}" for line in header.splitlines()]
    top = _changed(s)
    for key in ("name", "description", "seed"):
        if key in top:
            lines.append(f"{key} = {_toml_value(top.pop(key))}")
    obstacles = top.pop("obstacles", ())
    for section, value in top.items():
        lines += ["", f"[{section}]"]
        lines += [f"{k} = {_toml_value(v)}" for k, v in _changed(value).items()]
    for o in obstacles:
        lines += ["", *_obstacle_lines(o, "obstacles")]
    return "\n".join(lines) + "\n"
