"""Every Zenoh key expression of skyflock, built and parsed here and nowhere else.

This module owns the key space; it is plain string work and must not import zenoh, agent, world
or deploy. Layout, under `skyflock/{swarm}/`:

    peer/{cx}/{cy}/{cz}/{id}    an agent's broadcast, on the spatial cell it is in (cells.py)
    vehicle/{i}/state           the world to agent i: its vehicle state and sensor reading
    vehicle/{i}/cmd             agent i to the world: its velocity command
    mission                     the operator's mission changes, to all
    control/world               the world's run control (its start tick and its "done")
    control/operator            the operator's run commands (start, hold, resume, land)
    alive/{i}                   agent i's liveliness token
    monitor/...                 reserved for monitoring tools

Cell coordinates are written as plain decimal ints, negatives with a leading '-' (`-3`): Zenoh
allows '-' anywhere in a chunk, and only `*`, `$`, `?`, `#` and empty chunks are special, so a
negative number needs no escaping. Numbers are canonical (no '+', no leading zeros, no `-0`);
parsing rejects anything else, so one agent has exactly one key per cell.
"""

from __future__ import annotations

import operator
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Final, SupportsIndex

from protocol.errors import ConfigError, PeerMessageError
from protocol.limits import INT64_MAX

__all__ = ["ROOT", "Keys"]

ROOT: Final = "skyflock"
_SWARM = re.compile(r"[A-Za-z0-9_-]+")
_UINT = r"(?:0|[1-9][0-9]{0,18})"  # at most 19 digits: int64 is checked after the match
_SINT = r"(?:0|-?[1-9][0-9]{0,18})"

Cell = tuple[int, int, int]


def _int(value: object) -> int | None:
    """`value` as an int if it is one (numpy ints included, bools and 3.0 not), else None."""
    if isinstance(value, bool):
        return None
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        return None


def _uint(value: SupportsIndex, what: str) -> int:
    out = _int(value)
    if out is None or out < 0:
        raise ValueError(f"{what}: expected int >= 0, got {value!r}")
    return out


def _cell(cell: Iterable[SupportsIndex]) -> Cell:
    ints = [_int(c) for c in cell]
    if len(ints) != 3 or ints[0] is None or ints[1] is None or ints[2] is None:
        raise ValueError(f"cell: expected 3 ints, got {cell!r}")
    return (ints[0], ints[1], ints[2])


@dataclass(frozen=True)
class Keys:
    """The key expressions of one swarm; `swarm` keeps runs on one router apart."""

    swarm: str
    _peer_re: re.Pattern[str] = field(init=False, repr=False, compare=False)
    _cmd_re: re.Pattern[str] = field(init=False, repr=False, compare=False)
    _alive_re: re.Pattern[str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.swarm, str) or not _SWARM.fullmatch(self.swarm):
            raise ConfigError("--swarm", "letters, digits, '-' or '_'", self.swarm)
        p = re.escape(self.prefix)
        cell = rf"({_SINT})/({_SINT})/({_SINT})"
        # frozen: the patterns are derived once from `swarm`, never assigned again
        object.__setattr__(self, "_peer_re", re.compile(rf"{p}/peer/{cell}/({_UINT})"))
        object.__setattr__(self, "_cmd_re", re.compile(rf"{p}/vehicle/({_UINT})/cmd"))
        object.__setattr__(self, "_alive_re", re.compile(rf"{p}/alive/({_UINT})"))

    @property
    def prefix(self) -> str:
        """`skyflock/{swarm}`: every key of this swarm starts with it."""
        return f"{ROOT}/{self.swarm}"

    # --- agent broadcasts, by spatial cell ---

    def peer(self, cell: Iterable[SupportsIndex], agent_id: SupportsIndex) -> str:
        """Where agent `agent_id` publishes its broadcast while it is in `cell` (cx, cy, cz)."""
        cx, cy, cz = _cell(cell)
        return f"{self.prefix}/peer/{cx}/{cy}/{cz}/{_uint(agent_id, 'agent_id')}"

    def peer_cell_sub(self, cell: Iterable[SupportsIndex]) -> str:
        """Every agent's broadcast from `cell`: subscribe to the 27 cells around oneself."""
        cx, cy, cz = _cell(cell)
        return f"{self.prefix}/peer/{cx}/{cy}/{cz}/*"

    def peer_all(self) -> str:
        """Every broadcast of the swarm, whatever its cell (monitoring only, not agents)."""
        return f"{self.prefix}/peer/**"

    def parse_peer(self, key: str) -> tuple[Cell, int]:
        """`(cell, agent_id)` of a `peer` key, or `PeerMessageError("bad_key")`."""
        cx, cy, cz, agent_id = _match(self._peer_re, key)
        return (cx, cy, cz), agent_id

    # --- one vehicle and its agent ---

    def vehicle_state(self, vehicle: SupportsIndex) -> str:
        """The world's state and sensor reading for `vehicle`, read by its agent only."""
        return f"{self.prefix}/vehicle/{_uint(vehicle, 'vehicle')}/state"

    def vehicle_cmd(self, vehicle: SupportsIndex) -> str:
        """The velocity command of `vehicle`'s agent."""
        return f"{self.prefix}/vehicle/{_uint(vehicle, 'vehicle')}/cmd"

    def vehicle_cmd_all(self) -> str:
        """Every vehicle's command: the world subscribes to this."""
        return f"{self.prefix}/vehicle/*/cmd"

    def parse_vehicle_cmd(self, key: str) -> int:
        """The vehicle id of a `vehicle_cmd` key, or `PeerMessageError("bad_key")`."""
        return _match(self._cmd_re, key)[0]

    # --- swarm-wide ---

    def swarm_all(self) -> str:
        """Every key of the swarm (recorders only: `skyflock record` taps the whole bus)."""
        return f"{self.prefix}/**"

    def mission(self) -> str:
        return f"{self.prefix}/mission"

    def world_control(self) -> str:
        """The world's `RunControl`: the start of the flight and its end."""
        return f"{self.prefix}/control/world"

    def operator_control(self) -> str:
        """The operator's `RunControl` (`skyflock mission --start/--hold/--resume/--land`)."""
        return f"{self.prefix}/control/operator"

    def control_all(self) -> str:
        """Both run-control keys: agents and monitors subscribe to this. Two keys, so that
        access control can let the world and the operator, and no one else, publish each."""
        return f"{self.prefix}/control/*"

    def monitor(self) -> str:
        """Everything agents publish for monitoring tools, under `monitor/`."""
        return f"{self.prefix}/monitor/*"

    def monitor_agent(self, agent_id: SupportsIndex) -> str:
        """Where agent `agent_id` publishes its `AgentStatus`."""
        return f"{self.prefix}/monitor/{_uint(agent_id, 'agent_id')}"

    # --- membership (liveliness tokens) ---

    def alive(self, agent_id: SupportsIndex) -> str:
        """The liveliness token agent `agent_id` declares while it runs."""
        return f"{self.prefix}/alive/{_uint(agent_id, 'agent_id')}"

    def alive_all(self) -> str:
        return f"{self.prefix}/alive/*"

    def parse_alive(self, key: str) -> int:
        """The agent id of an `alive` key, or `PeerMessageError("bad_key")`."""
        return _match(self._alive_re, key)[0]


def _match(pattern: re.Pattern[str], key: object) -> list[int]:
    """The numbers in `key`, which must match `pattern` and fit in int64 (numpy tables)."""
    m = pattern.fullmatch(key) if isinstance(key, str) else None
    numbers = [int(g) for g in m.groups()] if m is not None else []
    if m is None or any(abs(n) > INT64_MAX for n in numbers):
        raise PeerMessageError("bad_key", repr(key)[:200])
    return numbers
