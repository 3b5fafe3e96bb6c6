"""`skyflock sweep`: the grid, its files, resuming, and bad flag values."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from deploy import cli
from deploy.sweep import build_grid, parse_axis, run_sweep
from protocol.errors import ConfigError

TINY = ["formation", "--agents", "3", "--seeds", "1", "--max-duration-s", "2", "--jobs", "1"]


def test_the_smallest_grid_writes_table_json_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sw"
    code = cli.main(["sweep", *TINY, "--latency-ms", "0,400", "--out", str(out), "--quiet"])
    assert code == 0
    with (out / "sweep.csv").open() as f:
        table = list(csv.DictReader(f))
    assert [r["latency_ms"] for r in table] == ["0.0", "400.0"]
    assert all(r["runs"] == "1" and r["agents"] == "3" for r in table)
    doc = json.loads((out / "sweep.json").read_text())
    assert doc["settings"]["axes"] == {"latency_ms": [0.0, 400.0], "agents": [3]}
    assert len(doc["runs"]) == 2 and {r["seed"] for r in doc["runs"]} == {0}
    assert all(r["frames"] == 100 for r in doc["runs"])  # 2 s at 50 Hz
    assert (out / "sweep-latency_ms.png").stat().st_size > 1000
    assert not (out / "sweep-agents.png").exists()  # one value: nothing to plot against
    assert len(list((out / "runs").glob("*.json"))) == 2
    assert '"latency_ms": 400.0' in capsys.readouterr().out


def test_resume_skips_finished_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    axes = {"agents": (3,), "dropout": (0.0, 0.5)}
    first = run_sweep("formation", tmp_path, axes=axes, seeds=1, jobs=1, max_duration_s=2.0,
                      plots=False, quiet=True)  # fmt: skip
    files = sorted((tmp_path / "runs").glob("*.json"))
    assert len(files) == 2
    files[1].unlink()  # as if the sweep was interrupted before its last run ended
    flown: list[str] = []
    import deploy.sweep as sweep

    real = sweep._fly

    def counting(job):  # type: ignore[no-untyped-def]
        flown.append(job[1].name)
        return real(job)

    monkeypatch.setattr(sweep, "_fly", counting)
    again = run_sweep("formation", tmp_path, axes=axes, seeds=1, jobs=1, max_duration_s=2.0,
                      plots=False, quiet=True)  # fmt: skip
    assert flown == [files[1].stem]
    assert again == first
    # A different scenario (here a longer run) is not a finished run of this sweep.
    flown.clear()
    run_sweep("formation", tmp_path, axes=axes, seeds=1, jobs=1, max_duration_s=2.5,
              plots=False, quiet=True)  # fmt: skip
    assert len(flown) == 2


@pytest.mark.parametrize(
    ("argv", "named", "value"),
    [
        (["--latency-ms", "0,fast"], "--latency-ms", "fast"),
        (["--latency-ms", "0,,100"], "--latency-ms", "0,,100"),
        (["--jitter-ms", "-5"], "--jitter-ms", "-5"),
        (["--dropout", "0,1.5"], "--dropout", "1.5"),
        (["--dropout", "0.8", "--burst", "3"], "--dropout", "0.8"),
        (["--burst", "nan"], "--burst", "nan"),
        (["--agents", "2.5"], "--agents", "2.5"),
        (["--agents", "0"], "--agents", "0"),
        (["--radius-m", "0"], "--radius-m", "0"),
        (["--formation", "line,blob"], "--formation", "blob"),
        (["--seeds", "0"], "--seeds", "0"),
        (["--jobs", "0"], "--jobs", "0"),
        (["--max-duration-s", "-1"], "--max-duration-s", "-1"),
    ],
)
def test_bad_values_are_refused_naming_the_flag(
    argv: list[str], named: str, value: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = cli.main(["sweep", "formation", "--out", str(tmp_path / "x"), "--quiet", *argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert f"skyflock: {named}: expected" in err and value in err
    assert not (tmp_path / "x" / "runs").exists() or not list((tmp_path / "x" / "runs").iterdir())


def test_the_grid_is_the_product_over_seeds() -> None:
    varying, runs = build_grid({"latency_ms": (0.0, 100.0), "shape": ("line", "circle")}, 3)
    assert varying == ["latency_ms", "shape"]
    assert len(runs) == 12 and len({r.name for r in runs}) == 12
    assert runs[0].name == "latency_ms=0_shape=line_seed=0"
    assert parse_axis("latency_ms", "0, 100,100") == (0.0, 100.0)
    with pytest.raises(ConfigError, match="--formation"):
        parse_axis("shape", "")


def test_sweep_help_states_the_default_grid(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(["sweep", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--latency-ms 0,200,1000" in text and "36 runs" in text and "resume" in text


def test_a_pool_of_workers_gives_the_same_table(tmp_path: Path) -> None:
    axes = {"agents": (3,), "latency_ms": (0.0, 200.0)}
    kw = {"axes": axes, "seeds": 1, "max_duration_s": 2.0, "plots": False, "quiet": True}
    one = run_sweep("formation", tmp_path / "one", jobs=1, **kw)  # type: ignore[arg-type]
    two = run_sweep("formation", tmp_path / "two", jobs=2, **kw)  # type: ignore[arg-type]
    assert one == two
