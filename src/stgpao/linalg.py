"""In-place Cholesky factorisation with recorded jitter, safe at any size.

The factor overwrites the lower triangle of the matrix (no second copy of the
data covariance is ever held).  Above ``tile`` rows the factorisation is
blocked: LAPACK ``potrf`` on diagonal blocks, in-place ``trsm`` on panels and
``gemm`` trailing updates, so no single BLAS call sees a square matrix larger
than the tile (no ``syrk`` of the full size).
This sidesteps the OpenBLAS 0.3.31 SkylakeX ``dsyrk`` crash from n ≈ 16,000
noted in docs/method.md ("Numerical safeguards"), whatever kernel set OpenBLAS picked.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import blas, lapack, solve_triangular

__all__ = ["CholeskyError", "CholeskyFactor", "cholesky_inplace", "factorize"]

#: Largest matrix factorised by one LAPACK call (below the 15,000 rows found safe, docs/method.md; env ``STGPAO_CHOLESKY_TILE`` overrides).
DEFAULT_TILE = int(os.environ.get("STGPAO_CHOLESKY_TILE", "14000"))
#: Panel width of the blocked factorisation above ``DEFAULT_TILE`` (env ``STGPAO_CHOLESKY_BLOCK``).
DEFAULT_BLOCK = int(os.environ.get("STGPAO_CHOLESKY_BLOCK", "2048"))


class CholeskyError(ValueError):
    """The matrix is not positive definite even after the largest allowed jitter."""


def _potrf_lower(block: NDArray[np.float64]) -> int:
    """Factor a C-ordered square block in place (lower); return LAPACK's info."""
    # block.T is Fortran-ordered: its upper triangle is block's lower triangle.
    ft = block.T
    c, info = lapack.dpotrf(ft, lower=0, overwrite_a=1, clean=0)
    if c is not ft and not np.shares_memory(c, block):
        block[...] = c.T
    return int(info)


def cholesky_inplace(a: NDArray[np.float64], tile: int | None = None, block: int | None = None) -> int:
    """Overwrite the lower triangle of symmetric ``a`` (C-ordered) by its Cholesky factor.

    Only the lower triangle of ``a`` is read.  Returns 0 on success, otherwise
    the (1-based) order of the leading minor that is not positive definite.

    Up to ``tile`` rows this is one LAPACK ``potrf``.  Above, a right-looking
    blocked factorisation with ``block``-wide panels (default
    ``min(tile, DEFAULT_BLOCK)``): ``potrf`` of the diagonal block, an
    in-place ``trsm`` of the panel below it, and ``gemm`` updates of the
    trailing lower block columns.  Work memory is one panel and one
    block-column product, ``2 n · block`` doubles; no BLAS call sees more
    than ``n × block`` operands.
    """
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"a must be a square matrix, got shape {a.shape}")
    if a.dtype != np.float64 or not a.flags.c_contiguous:
        raise ValueError("a must be a C-contiguous float64 array")
    n = a.shape[0]
    tile = DEFAULT_TILE if tile is None else int(tile)
    if n <= tile:
        return _potrf_lower(a)
    b = max(1, min(tile, DEFAULT_BLOCK if block is None else int(block)))
    for k0 in range(0, n, b):
        k1 = min(k0 + b, n)
        diag = np.ascontiguousarray(a[k0:k1, k0:k1])
        info = _potrf_lower(diag)
        if info:
            return k0 + info
        a[k0:k1, k0:k1] = diag
        if k1 == n:
            break
        # panel: A[k1:, k0:k1] ← A[k1:, k0:k1] L_kk^{-T}, i.e. (its transpose, Fortran-ordered) ← L_kk⁻¹ ·
        panel = np.ascontiguousarray(a[k1:, k0:k1])
        pt = blas.dtrsm(1.0, diag.T, panel.T, side=0, lower=0, trans_a=1, diag=0, overwrite_b=1)
        if not np.shares_memory(pt, panel):  # pragma: no cover - f2py copied after all
            panel[...] = pt.T
        a[k1:, k0:k1] = panel
        for j0 in range(k1, n, b):
            j1 = min(j0 + b, n)
            a[j0:, j0:j1] -= panel[j0 - k1 :] @ panel[j0 - k1 : j1 - k1].T
        del panel, pt
    return 0


@dataclass
class CholeskyFactor:
    """Lower Cholesky factor stored in the lower triangle of ``data``, with its jitter.

    Attributes
    ----------
    data : ndarray
        Square array whose lower triangle holds ``L`` (the upper part is not meaningful).
    jitter : float
        Absolute value added to the diagonal before factorising (0 if none).
    """

    data: NDArray[np.float64]
    jitter: float = 0.0

    @property
    def n(self) -> int:
        return int(self.data.shape[0])

    def solve_lower(self, b: NDArray[np.float64]) -> NDArray[np.float64]:
        """``L⁻¹ b``."""
        return solve_triangular(self.data, b, lower=True, check_finite=False)

    def solve_upper(self, b: NDArray[np.float64]) -> NDArray[np.float64]:
        """``L⁻ᵀ b``."""
        return solve_triangular(self.data, b, lower=True, trans="T", check_finite=False)

    def solve(self, b: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(L Lᵀ)⁻¹ b``."""
        return self.solve_upper(self.solve_lower(b))

    def matmul_lower(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``x L`` for ``x`` of shape (k, n), computed by row blocks of ``L``."""
        out = np.zeros((x.shape[0], self.n))
        step = 4096
        for r0 in range(0, self.n, step):
            r1 = min(r0 + step, self.n)
            out[:, : r1] += x[:, r0:r1] @ np.tril(self.data[r0:r1, :r1], k=r0)
        return out

    def logdet(self) -> float:
        """``log det(L Lᵀ)``."""
        return float(2 * np.sum(np.log(np.diag(self.data))))


JITTER_STEPS = (0.0, 1e-12, 1e-10, 1e-8, 1e-6)


def factorize(
    build: Callable[[], NDArray[np.float64]],
    what: str = "matrix",
    jitter_steps: tuple[float, ...] = JITTER_STEPS,
    tile: int | None = None,
) -> CholeskyFactor:
    """Factor the matrix made by ``build()`` in place, adding jitter if it must.

    ``build`` is called again for every retry (the failed factorisation has
    overwritten the matrix, and only one copy is ever held).  Jitter is
    relative to the mean diagonal; a warning names it and the factor records
    it.  If even the largest step fails a :class:`CholeskyError` is raised.
    """
    for rel in jitter_steps:
        a = build()
        mean_diag = float(np.mean(np.diag(a)))
        if not np.isfinite(mean_diag) or mean_diag <= 0:
            raise CholeskyError(f"{what} has a non-positive or non-finite mean diagonal ({mean_diag!r})")
        jit = rel * mean_diag
        if jit:
            a[np.diag_indices_from(a)] += jit
        if cholesky_inplace(a, tile=tile) == 0:
            if jit:
                warnings.warn(
                    f"{what} was not numerically positive definite; added jitter {jit:.3e} "
                    f"({rel:g} × mean diagonal) to its diagonal",
                    RuntimeWarning,
                    stacklevel=2,
                )
            return CholeskyFactor(a, jit)
        del a
    raise CholeskyError(
        f"{what} is not positive definite even with jitter {jitter_steps[-1]:g} × mean diagonal; "
        "check the noise variance (> 0) and the kernel parameters"
    )
