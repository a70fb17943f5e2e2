"""Blocked in-place Cholesky and the jitter policy."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.linalg import CholeskyError, cholesky_inplace, factorize


def _spd(n: int, rng: np.random.Generator) -> np.ndarray:
    X = rng.normal(size=(n, n))
    return X @ X.T + n * np.eye(n)


@pytest.mark.parametrize("tile", [7, 32, 1000])
def test_blocked_cholesky_matches_numpy(tile, rng):
    A = _spd(97, rng)
    ref = np.linalg.cholesky(A)
    B = A.copy()
    assert cholesky_inplace(B, tile=tile) == 0
    np.testing.assert_allclose(np.tril(B), ref, rtol=1e-10, atol=1e-10)


def test_only_the_lower_triangle_is_read(rng):
    A = _spd(40, rng)
    B = np.tril(A) + np.triu(np.full_like(A, np.nan), 1)
    assert cholesky_inplace(B, tile=16) == 0
    np.testing.assert_allclose(np.tril(B), np.linalg.cholesky(A), rtol=1e-10)


def test_failure_reports_the_minor(rng):
    A = _spd(30, rng)
    A[20, 20] = -1.0
    assert cholesky_inplace(A.copy(), tile=8) > 0
    assert cholesky_inplace(A.copy()) > 0


def test_jitter_is_added_recorded_and_warned(rng):
    v = rng.normal(size=(50, 3))
    singular = v @ v.T  # rank 3
    with pytest.warns(RuntimeWarning, match="jitter"):
        f = factorize(lambda: singular.copy(), what="test matrix")
    assert f.jitter > 0
    L = np.tril(f.data)
    assert np.all(np.isfinite(L))
    np.testing.assert_allclose(L @ L.T, singular + f.jitter * np.eye(50), atol=1e-8 * np.abs(singular).max())


def test_indefinite_matrix_is_refused_not_nan():
    A = np.diag([5.0, 5.0, -1.0])
    with pytest.raises(CholeskyError, match="not positive definite"):
        factorize(lambda: A.copy(), what="test matrix")
    assert issubclass(CholeskyError, ValueError)


def test_factor_solves(rng):
    A = _spd(25, rng)
    f = factorize(lambda: A.copy())
    b = rng.normal(size=(25, 2))
    np.testing.assert_allclose(f.solve(b), np.linalg.solve(A, b), rtol=1e-10)
    x = rng.normal(size=(3, 25))
    np.testing.assert_allclose(f.matmul_lower(x), x @ np.linalg.cholesky(A), rtol=1e-10)
    assert f.logdet() == pytest.approx(np.linalg.slogdet(A)[1])


def test_blocked_cholesky_block_widths() -> None:
    rng = np.random.default_rng(0)
    X = rng.standard_normal((300, 300))
    A = X @ X.T + 300 * np.eye(300)
    L = np.linalg.cholesky(A)
    for block in (1, 37, 128, 300):
        a = np.tril(A).copy()
        assert cholesky_inplace(a, tile=100, block=block) == 0
        assert np.allclose(np.tril(a), L, rtol=0, atol=1e-12 * np.abs(L).max())
