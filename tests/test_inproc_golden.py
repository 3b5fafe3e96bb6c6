"""The in-process runner reproduces recorded flights: obstacles, wind, an impaired link and the
liveness rules active (bench/inproc_golden.py wrote tests/data/inproc_golden.json; the runner's
internals may change, its trajectories may not)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = json.loads((ROOT / "tests" / "data" / "inproc_golden.json").read_text())


def _golden_module():  # type: ignore[no-untyped-def]
    spec = importlib.util.spec_from_file_location(
        "inproc_golden", ROOT / "bench" / "inproc_golden.py"
    )
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_flight_matches_golden(name: str) -> None:
    want = GOLDEN[name]
    got = _golden_module().fly(name)
    assert got["frames"] == want["frames"]
    assert got["sampled_frames"] == want["sampled_frames"]
    # Agents avoid in the recorded frames: the flight exercises the avoidance rules.
    assert sum(want["avoidance_per_frame"]) > 0
    assert got["avoidance_per_frame"] == want["avoidance_per_frame"]
    np.testing.assert_allclose(got["positions_m"], want["positions_m"], rtol=0.0, atol=1e-9)
    assert got["formation_frames"] == want["formation_frames"]
    assert got["recovery_frames"] == want["recovery_frames"]
    assert got["outcome"] == want["outcome"]
    assert got["min_separation_m"] == pytest.approx(want["min_separation_m"], abs=1e-9)
