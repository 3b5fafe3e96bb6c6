"""radius_pairs gives the same pairs, in the same order, whether it tests every pair (few
agents) or walks KD-trees (many), and the same as the sparse matrix the tree path once built."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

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


def _sparse_matrix_pairs(
    send: np.ndarray, recv: np.ndarray, radius_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """The tree path as it was: a sparse matrix converted to sorted rows (the reference)."""
    csr = (
        cKDTree(recv)
        .sparse_distance_matrix(cKDTree(send), radius_m, output_type="coo_matrix")
        .tocsr()
    )
    csr.sort_indices()
    rows = np.repeat(np.arange(csr.shape[0], dtype=np.int64), np.diff(csr.indptr))
    cols = csr.indices.astype(np.int64)
    keep = rows != cols
    return rows[keep], cols[keep]


@pytest.mark.parametrize(("senders", "receivers"), [(300, 300), (170, 420), (900, 130)])
def test_tree_pairs_equal_the_sparse_matrix_pairs(
    senders: int, receivers: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    rng = np.random.default_rng(senders + receivers)
    send = rng.uniform(0.0, 180.0, (senders, 3))
    recv = rng.uniform(0.0, 180.0, (receivers, 3))
    send[3], recv[5] = (10.0, 10.0, 10.0), (70.0, 10.0, 10.0)  # exactly the radius
    monkeypatch.setattr(inproc, "_DENSE_PAIRS", 0)
    rows, cols = inproc.radius_pairs(send, recv, 60.0)
    ref_rows, ref_cols = _sparse_matrix_pairs(send, recv, 60.0)
    assert rows.shape[0] > 5 * receivers  # many pairs per receiver
    np.testing.assert_array_equal(rows, ref_rows, strict=True)
    np.testing.assert_array_equal(cols, ref_cols, strict=True)
    assert (5, 3) in set(zip(rows.tolist(), cols.tolist(), strict=True))
