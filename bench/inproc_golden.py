"""Golden in-process flights: short flights of shipped scenarios whose trajectories the runner
must reproduce (tests/test_inproc_golden.py compares against tests/data/inproc_golden.json).

Run: python bench/inproc_golden.py [--out tests/data/inproc_golden.json]
Flies each case of `CASES` and writes, per case, the positions of every agent every
`EVERY` frames and at the last frame, the modes' per-frame counts and the run's metrics
(formation and recovery frames). Regenerate it only when the agents' behaviour changes on
purpose; the runner's speed-ups must leave it untouched.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from deploy.inproc import run_inproc
from deploy.outputs import scenario_metrics
from protocol.scenario import Scenario
from protocol.scenario_file import load_scenario

EVERY = 25
HERE = Path(__file__).resolve().parent.parent / "tests" / "data"


def _wind(s: Scenario) -> Scenario:
    return replace(s, wind=replace(s.wind, enabled=True))


def _impaired(s: Scenario) -> Scenario:
    comms = replace(s.comms, latency_ms=30.0, jitter_ms=20.0, dropout=0.1)
    return _wind(replace(s, comms=comms))


def _as_generated(s: Scenario) -> Scenario:
    return s


def _cut(s: Scenario, seconds: float) -> Scenario:
    return replace(s, run=replace(s.run, max_duration_s=seconds))


# name -> (scenario reference, how it is changed, flight time in s)
CASES: dict[str, tuple[str, Any, float]] = {
    "narrow-gap-wind": ("narrow-gap", _wind, 40.0),
    "recovery-impaired": ("recovery", _impaired, 30.0),
    "wall-37": (str(HERE / "inproc-wall.toml"), _wind, 8.0),
    # 49 agents among 33 pillars, every pillar charted (bench/environments.py forest-0-4).
    "forest-49": (str(HERE / "inproc-forest.toml"), _as_generated, 8.0),
}


def case_scenario(name: str) -> Scenario:
    ref, change, seconds = CASES[name]
    return _cut(change(load_scenario(ref)), seconds)


def fly(name: str) -> dict[str, Any]:
    run = run_inproc(case_scenario(name))
    rec = run.recording
    m = scenario_metrics(run)
    frames = sorted(set(range(0, rec.frames + 1, EVERY)) | {rec.frames})
    return {
        "frames": rec.frames,
        "sampled_frames": frames,
        "positions_m": rec.positions_m[frames].tolist(),
        "avoidance_per_frame": (rec.modes != 0).sum(axis=1).tolist(),
        "formation_frames": m["formation_frames"],
        "recovery_frames": [r["recovery_frames"] for r in m["recovery_frames"]],
        "min_separation_m": m["min_separation_m"],
        "outcome": m["outcome"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", type=Path, default=HERE / "inproc_golden.json")
    args = ap.parse_args()
    golden = {name: fly(name) for name in CASES}
    args.out.write_text(json.dumps(golden) + "\n")
    for name, g in golden.items():
        print(name, g["frames"], "frames, formed at", g["formation_frames"], g["recovery_frames"])
    _ = np  # positions are plain lists in the file


if __name__ == "__main__":
    main()
