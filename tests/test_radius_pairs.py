"""radius_pairs gives the same pairs, in the same order, whether it tests every pair (few
agents) or walks KD-trees (many)."""

from __future__ import annotations

import numpy as np
import pytest

from deploy import inproc


@pytest.mark.parametrize("n", [2, 37, 150])
def test_dense_and_tree_pairs_agree(n: int, monkeypatch: pytest.MonkeyPatch) -> None:
    rng = np.random.default_rng(n)
    send = rng.uniform(0.0, 200.0, (n, 3))
    recv = send + rng.normal(size=send.shape)
    send[1], recv[0] = (10.0, 10.0, 10.0), (70.0, 10.0, 10.0)  # exactly the radius: inside
    monkeypatch.setattr(inproc, "_DENSE_PAIRS", 10**9)
    dense = inproc.radius_pairs(send, recv, 60.0)
    monkeypatch.setattr(inproc, "_DENSE_PAIRS", 0)
    tree = inproc.radius_pairs(send, recv, 60.0)
    assert dense[0].shape[0] >= n - 1  # agents hear peers
    assert np.array_equal(dense[0], tree[0]) and np.array_equal(dense[1], tree[1])
    assert not (dense[0] == dense[1]).any()
    assert (0, 1) in set(zip(dense[0].tolist(), dense[1].tolist(), strict=True))
