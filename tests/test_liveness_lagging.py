"""agent.liveness.any_lagging: the lag test of the bounded wait, alone, is restore_error's
second value for every `released` (random errors about the lag bound, masked peers)."""

from __future__ import annotations

import numpy as np
import pytest

from agent.liveness import any_lagging, restore_error


@pytest.mark.parametrize("seed", range(5))
def test_any_lagging_is_restore_errors_lag_flag(seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows, cols, lag = 40, 7, 1.0
    peer = rng.normal(0.0, 0.35, (rows, cols, 3))
    own = rng.normal(0.0, 0.35, (rows, 3))
    known = rng.random((rows, cols)) < 0.6
    got = any_lagging(peer, known, own, lag)
    assert 0 < got.sum() < rows  # both outcomes occur
    for released in (np.ones(rows, np.bool_), np.zeros(rows, np.bool_), rng.random(rows) < 0.5):
        np.testing.assert_array_equal(got, restore_error(peer, known, own, released, lag)[1])
