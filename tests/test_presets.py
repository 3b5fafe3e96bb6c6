"""`[algorithm] preset`: the paper's algorithm as printed, resolved from a file or the command line.

The table of docs/algorithm.md ("The paper's algorithm as printed") is the specification: every
field of `AlgorithmConfig` is in it with its default and its printed value, and a file that says
`preset = "printed"` resolves to exactly those values.
"""

from __future__ import annotations

import dataclasses
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agent.brain import Brains, TickInput
from agent.tables import PeerState
from deploy.outputs import fly
from protocol.errors import ConfigError
from protocol.scenario import (
    AgentsConfig,
    AlgorithmConfig,
    AlgorithmPreset,
    CommsConfig,
    FormationConfig,
    ObstacleConfig,
    ObstacleKind,
    RouteConfig,
    RunConfig,
    Scenario,
    StructureFeedback,
)
from protocol.scenario_file import (
    load_scenario,
    parse_scenario,
    scenario_from_dict,
    scenario_to_dict,
    with_overrides,
)
from protocol.types import Mode

DOCS = Path(__file__).resolve().parent.parent / "docs" / "algorithm.md"
SECTION = "## The paper's algorithm as printed"

# What the printed preset changes, written out here (not read from the code under test).
PRINTED_CHANGES: dict[str, Any] = {
    "formation_law": "paper",
    "structure_feedback": "sum",
    "w_restore": -0.5,
    "obstacle_repulsion": "mean",
    "avoidance_law": "momentum",
    "consensus_gain": 0.0,
    "w_escape": 0.0,
    "brake_accel_m_s2": 0.0,
    "peer_accel_m_s2": 0.0,
    "bounded_wait": False,
    "stuck_escape": False,
    "rally_point": False,
    "chart_route": False,
    "slot_assignment": "id",
}


def _peers(pos_m: list[tuple[float, float, float]], error_m: list[list[float]]) -> PeerState:
    """Broadcasts of peers 1..M, each with its structure set up and the given error."""
    m = len(pos_m)
    return PeerState(
        sender=np.arange(1, m + 1, dtype=np.int64),
        seq=np.ones(m, np.int64),
        stamp_s=np.zeros(m),
        pos_m=np.array(pos_m, dtype=np.float64),
        vel_m_s=np.zeros((m, 3)),
        error_m=np.array(error_m, dtype=np.float64),
        centre_m=np.zeros((m, 3)),
        heading_rad=np.zeros(m),
        mode=np.zeros(m, np.int8),
        structure_ok=np.ones(m, bool),
        formed=np.zeros(m, bool),
    )


def _docs_table() -> dict[str, tuple[Any, Any]]:
    """field -> (default, printed) from the docs table; cells are TOML values in backticks."""
    text = DOCS.read_text().split(SECTION, 1)[1].split("\n## ", 1)[0]
    rows: dict[str, tuple[Any, Any]] = {}
    for line in text.splitlines():
        m = re.match(r"^\| `(\w+)` \| `([^`]*)` \| `([^`]*)` \|", line)
        if m:
            name, default, printed = m.groups()
            rows[name] = (
                tomllib.loads(f"v = {default}")["v"],
                tomllib.loads(f"v = {printed}")["v"],
            )
    return rows


def _plain(cfg: AlgorithmConfig) -> dict[str, Any]:
    return scenario_to_dict(Scenario(algorithm=cfg))["algorithm"]


def test_the_docs_table_names_every_field_once() -> None:
    fields = {f.name for f in dataclasses.fields(AlgorithmConfig)} - {"preset"}
    missing, extra = fields - set(_docs_table()), set(_docs_table()) - fields
    assert not missing, f"fields without a row in {DOCS.name}'s printed table: {sorted(missing)}"
    assert not extra, f"rows for no field of AlgorithmConfig: {sorted(extra)}"


def test_docs_defaults_are_the_schema_defaults() -> None:
    defaults = _plain(AlgorithmConfig())
    for name, (default, _) in _docs_table().items():
        assert defaults[name] == default, name


def test_printed_preset_resolves_to_the_documented_values() -> None:
    s = parse_scenario('[algorithm]\npreset = "printed"\n')
    resolved = _plain(s.algorithm)
    assert resolved["preset"] == "printed"
    for name, (_, printed) in _docs_table().items():
        assert resolved[name] == printed, name
    changed = {k for k, (d, p) in _docs_table().items() if d != p}
    assert changed == set(PRINTED_CHANGES)
    assert {k: resolved[k] for k in PRINTED_CHANGES} == PRINTED_CHANGES


def test_defaults_preset_is_the_schema_defaults() -> None:
    s = parse_scenario('[algorithm]\npreset = "defaults"\n')
    assert s.algorithm == AlgorithmConfig()
    assert parse_scenario("").algorithm.preset == AlgorithmPreset.DEFAULTS


def test_a_field_given_in_the_file_wins_over_the_preset() -> None:
    text = '[algorithm]\npreset = "printed"\nw_escape = 0.5\nobstacle_repulsion = "sum"\n'
    a = _plain(parse_scenario(text).algorithm)
    assert a["w_escape"] == 0.5 and a["obstacle_repulsion"] == "sum"
    assert a["formation_law"] == "paper" and a["brake_accel_m_s2"] == 0.0


def test_an_unknown_preset_is_an_error_naming_the_field() -> None:
    with pytest.raises(ConfigError) as err:
        parse_scenario('[algorithm]\npreset = "as-printed"\n')
    assert str(err.value) == (
        "scenario.algorithm.preset: expected one of 'defaults', 'printed', 'no-liveness', "
        "'leader-follower', "
        "got 'as-printed'"
    )
    with pytest.raises(ConfigError, match=r"^scenario\.algorithm\.preset: .* got 3"):
        parse_scenario("[algorithm]\npreset = 3\n")
    with pytest.raises(ConfigError, match=r"^scenario\.algorithm\.preset: .*got 'x'$"):
        with_overrides(load_scenario("demo"), algorithm_preset="x")


def test_the_resolved_scenario_reads_back_the_same() -> None:
    s = parse_scenario('[algorithm]\npreset = "printed"\nw_escape = 0.5\n')
    assert scenario_from_dict(scenario_to_dict(s)) == s


def test_command_line_preset_sets_its_fields_over_the_file() -> None:
    text = "[algorithm]\nw_escape = 0.5\nobstacle_radius_m = 8.0\n"
    s = with_overrides(parse_scenario(text), algorithm_preset="printed")
    a = _plain(s.algorithm)
    assert a["w_escape"] == 0.0  # the preset names it: the command line wins
    assert a["obstacle_radius_m"] == 8.0  # the preset does not name it: the file's stays
    assert {k: a[k] for k in PRINTED_CHANGES} == PRINTED_CHANGES
    back = with_overrides(s, algorithm_preset="defaults")
    assert back.algorithm == dataclasses.replace(
        AlgorithmConfig(), obstacle_radius_m=8.0, preset=AlgorithmPreset.DEFAULTS
    )


def test_eq_18_as_printed_sums_the_errors_with_the_printed_sign() -> None:
    """One tick that initialises the structure with two peers known: V_c = +W sum D_j (printed)
    against -W mean D_j (the default reading), with no destination pull and no consensus."""

    def structure_velocity(feedback: StructureFeedback) -> np.ndarray:
        cfg = AlgorithmConfig(
            w_destination=0.0, w_restore=0.1, consensus_gain=0.0, structure_feedback=feedback
        )
        b = Brains(np.array([0]), cfg, FormationConfig(), RouteConfig(), CommsConfig(), 0.125, 1)
        b.set_members(np.arange(3))
        peers = _peers([(6.0, 0.0, 20.0), (0.0, 9.0, 23.0)], [[0.5, 0.0, 0.0], [0.0, 0.25, 0.0]])
        empty_obstacles = np.zeros((1, 1, 3)), np.zeros((1, 1), bool)
        b.tick(
            TickInput(
                0.0,
                np.array([[3.0, 3.0, 17.0]]),
                np.zeros((1, 3)),
                *empty_obstacles,
                np.zeros(2, np.int64),
                peers,
                np.zeros((2, 1, 3)),
                np.zeros((2, 1), bool),
            )
        )
        return b.structure.vel_m_s[0]

    by_mean = structure_velocity(StructureFeedback.MEAN)
    by_sum = structure_velocity(StructureFeedback.SUM)
    assert np.linalg.norm(by_mean) > 0.01
    np.testing.assert_allclose(by_sum, -3.0 * by_mean, atol=1e-12)


def test_a_short_flight_with_the_printed_preset_stays_finite() -> None:
    """3 agents, 2 s, past a pillar so that both modes run: no NaN anywhere."""
    s = Scenario(
        seed=1,
        agents=AgentsConfig(
            count=3, start_centre_m=(0.0, 0.0, 20.0), start_extent_m=(12.0, 12.0, 2.0)
        ),
        route=RouteConfig(destination_m=(40.0, 0.0, 20.0)),
        obstacles=(
            ObstacleConfig(
                kind=ObstacleKind.CYLINDER, centre_m=(6.0, 0.0, 0.0), radius_m=1.5, height_m=40.0
            ),
        ),
        run=RunConfig(max_duration_s=2.0),
    )
    s = with_overrides(s, algorithm_preset="printed")
    assert s.algorithm.formation_law.value == "paper"
    rec = fly(s).recording
    assert rec.positions_m.shape == (101, 3, 3)  # frame 0 and 100 ticks
    assert np.isfinite(rec.positions_m).all() and np.isfinite(rec.ideal_m).all()
    assert (rec.modes == Mode.AVOIDANCE).any() and (rec.modes == Mode.FORMATION).any()


def test_the_benchmark_flies_the_same_printed_preset() -> None:
    from bench.environments import apply_preset

    s = load_scenario("demo")
    assert apply_preset(s, "printed") == with_overrides(s, algorithm_preset="printed")
    assert apply_preset(s, "defaults") == s
