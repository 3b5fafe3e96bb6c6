"""The trajectories file: its format version, and reading the older and refusing the newer."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from world.recording import (
    ARRAY_KEYS,
    FORMAT_VERSION,
    Recorder,
    Recording,
    RecordingFormatError,
)


def recording(frames: int = 4, n: int = 2) -> Recording:
    rec = Recorder(0.02, {"scenario": "t"})
    rng = np.random.default_rng(0)
    for k in range(frames):
        rec.append(
            **{key: rng.normal(size=(n, 3)) for key in ARRAY_KEYS if key.endswith("_m")},
            velocities_m_s=rng.normal(size=(n, 3)),
            commands_m_s=rng.normal(size=(n, 3)),
            wind_m_s=rng.normal(size=(n, 3)),
            modes=np.full(n, k % 2),
            heading_rad=rng.normal(size=n),
            alive=np.ones(n, dtype=bool),
            route_done=np.array([k >= 2] * n),
        )
    return rec.finish()


def assert_same(a: Recording, b: Recording) -> None:
    assert a.dt_s == b.dt_s and a.meta == b.meta
    for key in ARRAY_KEYS:
        got, want = getattr(a, key), getattr(b, key)
        assert got.dtype == want.dtype and np.array_equal(got, want), key


def write(path: Path, arrays: dict[str, np.ndarray], **extra: np.ndarray) -> None:
    np.savez_compressed(
        path,
        dt_s=np.float64(0.02),
        meta_json=np.array(json.dumps({"scenario": "t"})),
        **arrays,
        **extra,
    )


def test_a_saved_file_says_its_version_and_loads_back(tmp_path: Path) -> None:
    rec = recording()
    rec.save(tmp_path / "t.npz")
    with np.load(tmp_path / "t.npz") as z:
        assert int(z["format_version"]) == FORMAT_VERSION == 2
    assert_same(Recording.load(tmp_path / "t.npz"), rec)


def test_a_version_1_file_loads_with_route_done_false_and_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rec = recording()
    old = {k: getattr(rec, k) for k in ARRAY_KEYS if k != "route_done"}  # no version, no key
    write(tmp_path / "old.npz", old)
    with caplog.at_level(logging.WARNING, logger="world.recording"):
        loaded = Recording.load(tmp_path / "old.npz")
    assert loaded.route_done.dtype == np.bool_ and loaded.route_done.shape == rec.alive.shape
    assert not loaded.route_done.any()
    for key in old:
        assert np.array_equal(getattr(loaded, key), old[key])
    assert "format version 1 has no route_done; taken as False" in caplog.text


def test_a_version_1_file_with_route_done_keeps_it(tmp_path: Path) -> None:
    rec = recording()
    write(tmp_path / "old.npz", {k: getattr(rec, k) for k in ARRAY_KEYS})
    assert_same(Recording.load(tmp_path / "old.npz"), rec)


def test_a_newer_version_is_refused_clearly(tmp_path: Path) -> None:
    rec = recording()
    arrays = {k: getattr(rec, k) for k in ARRAY_KEYS}
    write(tmp_path / "new.npz", arrays, format_version=np.int64(FORMAT_VERSION + 1))
    with pytest.raises(RecordingFormatError, match=r"format version 3; this skyflock reads"):
        Recording.load(tmp_path / "new.npz")


def test_a_current_file_missing_an_array_is_refused_clearly(tmp_path: Path) -> None:
    rec = recording()
    arrays = {k: getattr(rec, k) for k in ARRAY_KEYS if k != "route_done"}
    write(tmp_path / "bad.npz", arrays, format_version=np.int64(FORMAT_VERSION))
    with pytest.raises(RecordingFormatError, match="version 2 lacks route_done"):
        Recording.load(tmp_path / "bad.npz")
