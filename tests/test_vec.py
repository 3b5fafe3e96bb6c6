"""protocol.vec.norm gives exactly the floats of np.linalg.norm(axis=-1)."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.vec import dot, norm


@pytest.mark.parametrize("shape", [(1, 3), (5, 3), (37, 3), (37, 64, 3), (200, 96, 3), (4, 2)])
def test_norm_is_linalg_norm_bit_for_bit(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(len(shape) * 100 + shape[0])
    x = rng.normal(size=shape) * rng.exponential(size=shape) * 100.0
    assert np.array_equal(norm(x), np.linalg.norm(x, axis=-1))
    sliced = x[..., ::-1]  # a non-contiguous view
    assert np.array_equal(norm(sliced), np.linalg.norm(sliced, axis=-1))


def test_norm_of_3_vectors_across_magnitudes_is_linalg_norm() -> None:
    rng = np.random.default_rng(7)
    x = rng.normal(size=(200_000, 3)) * 10.0 ** rng.uniform(-160.0, 140.0, size=(200_000, 1))
    x[:10] = [[1e-310, 3e-320, 0.0]] * 10  # subnormal components
    assert np.array_equal(norm(x), np.linalg.norm(x, axis=-1))


def test_norm_of_zero_and_inf() -> None:
    x = np.array([[0.0, 0.0, 0.0], [np.inf, 0.0, 1.0]])
    assert norm(x).tolist() == [0.0, np.inf]


@pytest.mark.parametrize("shape", [(1, 3), (40, 3), (37, 64, 3)])
def test_dot_is_the_sum_of_products_bit_for_bit(shape: tuple[int, ...]) -> None:
    rng = np.random.default_rng(shape[0])
    a = rng.normal(size=shape) * 10.0 ** rng.uniform(-5.0, 5.0, size=shape)
    b = rng.normal(size=shape) * 10.0 ** rng.uniform(-5.0, 5.0, size=shape)
    assert np.array_equal(dot(a, b), (a * b).sum(-1))
    row = b[..., :1, :]  # broadcast against one row
    assert np.array_equal(dot(a, row), (a * row).sum(-1))
