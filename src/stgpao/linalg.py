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
from typing import Any, Callable

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import blas, lapack, solve_triangular
from scipy.sparse.linalg import LinearOperator, eigsh

__all__ = [
    "CholeskyError",
    "CholeskyFactor",
    "RefinedCholesky",
    "RefinementError",
    "cholesky_inplace",
    "factorize",
    "largest_eigenvalue",
]

#: Largest matrix factorised by one LAPACK call (below the 15,000 rows found safe, docs/method.md; env ``STGPAO_CHOLESKY_TILE`` overrides).
DEFAULT_TILE = int(os.environ.get("STGPAO_CHOLESKY_TILE", "14000"))
#: Panel width of the blocked factorisation above ``DEFAULT_TILE`` (env ``STGPAO_CHOLESKY_BLOCK``).
DEFAULT_BLOCK = int(os.environ.get("STGPAO_CHOLESKY_BLOCK", "2048"))


class CholeskyError(ValueError):
    """The matrix is not positive definite even after the largest allowed jitter."""


def _potrf_lower(block: NDArray[np.floating]) -> int:
    """Factor a C-ordered square block (float64 or float32) in place (lower); return LAPACK's info."""
    # block.T is Fortran-ordered: its upper triangle is block's lower triangle.
    ft = block.T
    potrf = lapack.spotrf if block.dtype == np.float32 else lapack.dpotrf
    c, info = potrf(ft, lower=0, overwrite_a=1, clean=0)
    if c is not ft and not np.shares_memory(c, block):
        block[...] = c.T
    return int(info)


def cholesky_inplace(a: NDArray[np.floating], tile: int | None = None, block: int | None = None) -> int:
    """Overwrite the lower triangle of symmetric ``a`` (C-ordered) by its Cholesky factor.

    ``a`` is float64 or float32 (``dpotrf`` / ``spotrf``, ``dtrsm`` /
    ``strsm``: the factor keeps the matrix's precision).  Only the lower
    triangle of ``a`` is read.  Returns 0 on success, otherwise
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
    if a.dtype not in (np.float64, np.float32) or not a.flags.c_contiguous:
        raise ValueError(f"a must be a C-contiguous float64 or float32 array, got {a.dtype}")
    n = a.shape[0]
    tile = DEFAULT_TILE if tile is None else int(tile)
    if n <= tile:
        return _potrf_lower(a)
    b = max(1, min(tile, DEFAULT_BLOCK if block is None else int(block)))
    trsm = blas.strsm if a.dtype == np.float32 else blas.dtrsm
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
        pt = trsm(1.0, diag.T, panel.T, side=0, lower=0, trans_a=1, diag=0, overwrite_b=1)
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

    def solve_lower(self, b: NDArray[np.floating]) -> NDArray[np.floating]:
        """``L⁻¹ b``, in the factor's precision (``b`` is cast to it: no copy of ``L`` is made)."""
        return solve_triangular(self.data, np.asarray(b, dtype=self.data.dtype), lower=True, check_finite=False)

    def solve_upper(self, b: NDArray[np.floating]) -> NDArray[np.floating]:
        """``L⁻ᵀ b``, in the factor's precision (``b`` is cast to it)."""
        return solve_triangular(self.data, np.asarray(b, dtype=self.data.dtype), lower=True, trans="T", check_finite=False)

    def solve(self, b: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(L Lᵀ)⁻¹ b``."""
        return self.solve_upper(self.solve_lower(b))

    def matmul_lower(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """``x L`` for ``x`` of shape (k, n), computed by row blocks of ``L``."""
        out = np.zeros((x.shape[0], self.n))
        step = 4096
        for r0 in range(0, self.n, step):
            r1 = min(r0 + step, self.n)
            out[:, :r1] += x[:, r0:r1] @ np.tril(self.data[r0:r1, :r1], k=r0)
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


class RefinementError(ValueError):
    """Iterative refinement did not converge: the matrix is too ill-conditioned for its low-precision factor."""


#: Relative residual ``max_j ‖b_j − A x_j‖ / ‖b_j‖`` at which :meth:`RefinedCholesky.solve` stops.
REFINEMENT_TOL = 1e-8
#: Refinement steps allowed before :class:`RefinementError`.
REFINEMENT_MAX_ITER = 12
#: Right-hand sides refined together (bounds the float64 work arrays to a few ``n × chunk``).
REFINEMENT_CHUNK = 256


@dataclass
class RefinedCholesky:
    """Solves ``A x = b`` in float64 with a float32 Cholesky factor of ``A`` and iterative refinement.

    Each step solves for the correction with the float32 factor and
    computes the residual ``r = b − A x`` in float64 by ``matmul``, a
    float64 operator that never needs ``A`` stored in float64 (e.g. FFT
    products from stationarity tables).  With ``Â = L̂ L̂ᵀ`` the float32
    factorization, the error contracts by ``ρ ≈ ‖I − Â⁻¹A‖`` per step,
    ``ρ ≲ c(n) κ(A) ε₃₂`` (``ε₃₂ = 6e-8``): refinement converges where
    ``κ(A) ε₃₂ ≪ 1`` and stops at the float64 accuracy of the residual
    (Higham, *Accuracy and Stability of Numerical Algorithms*, ch. 12).

    Attributes
    ----------
    factor : CholeskyFactor
        Float32 factor of ``A`` (its ``data`` is float32).
    matmul : callable
        ``X ↦ A X`` for ``X`` of shape ``(n, k)``, float64.
    """

    factor: CholeskyFactor
    matmul: Callable[[NDArray[np.float64]], NDArray[np.float64]]

    def _solve32(self, r: NDArray[np.float64]) -> NDArray[np.float64]:
        # scaled per column so float32 neither under- nor overflows however small the residual
        s = np.max(np.abs(r), axis=0)
        s[s == 0] = 1.0
        y = self.factor.solve_upper(self.factor.solve_lower(r / s))
        return np.asarray(y, dtype=np.float64) * s

    def solve(
        self,
        b: NDArray[np.float64],
        tol: float = REFINEMENT_TOL,
        max_iter: int = REFINEMENT_MAX_ITER,
        chunk: int = REFINEMENT_CHUNK,
        progress: bool = False,
    ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        """``A⁻¹ b`` in float64 for ``b`` of shape ``(n, k)`` (or ``(n,)``), refined to ``tol``.

        Returns the solution and a record: ``residual_history`` (the largest
        relative residual ``‖b_j − A x_j‖ / ‖b_j‖`` over the columns after
        each step, the first being the plain float32 solve),
        ``contraction`` (the largest ratio of successive residuals over the
        contracting steps, i.e. not counting a last step that met the
        float64 floor), ``steps`` (refinement steps of the slowest chunk).
        A chunk stops at ``tol`` or when its residual no longer halves
        (the float64 floor); :class:`RefinementError` is raised if the
        residual grows or ``tol`` is not met within ``max_iter`` steps while
        above ``sqrt(tol)`` (the float32 factor does not contract the error).
        """
        b = np.asarray(b, dtype=np.float64)
        vec = b.ndim == 1
        B = b[:, None] if vec else b
        n, k = B.shape
        if n != self.factor.n:
            raise ValueError(f"b must have {self.factor.n} rows, got {n}")
        X = np.empty((n, k))
        hist: list[float] = []
        ratios: list[float] = []
        steps = 0
        chunks = range(0, k, max(1, int(chunk)))
        if progress:
            from tqdm.auto import tqdm

            chunks = tqdm(chunks, desc="refined solves", unit="chunk", leave=False)
        for c0 in chunks:
            c1 = min(c0 + chunk, k)
            bc = np.ascontiguousarray(B[:, c0:c1])
            norm = np.linalg.norm(bc, axis=0)
            norm[norm == 0] = 1.0
            x = self._solve32(bc)
            it, prev = 0, np.inf
            while True:
                r = bc - self.matmul(x)
                rel = float(np.max(np.linalg.norm(r, axis=0) / norm))
                if it < len(hist):
                    hist[it] = max(hist[it], rel)
                else:
                    hist.append(rel)
                if rel <= tol or (it and rel > 0.5 * prev and rel < np.sqrt(tol)):
                    if it and rel <= 0.5 * prev:  # a contracting step (not the float64 floor)
                        ratios.append(rel / prev)
                    break
                if it:
                    ratios.append(rel / prev)
                if (it and rel > prev) or it >= max_iter:
                    raise RefinementError(
                        f"iterative refinement of the float32 factorization did not converge (relative residual "
                        f"{rel:.3e} after {it} steps, previous {prev:.3e}): the matrix is too ill-conditioned for "
                        "float32; use precision='float64'"
                    )
                x += self._solve32(r)
                prev = rel
                it += 1
            steps = max(steps, it)
            X[:, c0:c1] = x
            del x, r, bc
        contraction = max(ratios, default=0.0)
        info = {"residual_history": hist, "contraction": float(contraction), "steps": steps, "tol": tol}
        return (X[:, 0] if vec else X), info


def largest_eigenvalue(
    matmul: Callable[[NDArray[np.float64]], NDArray[np.float64]], n: int, tol: float = 1e-4, seed: int = 0
) -> float:
    """Largest eigenvalue of the symmetric operator ``matmul`` (``(n, k) → (n, k)``), by Lanczos (``eigsh``).

    The start vector is drawn from a seeded ``numpy.random.Generator``.
    """
    v0 = np.random.default_rng(seed).standard_normal(n)
    op = LinearOperator(
        (n, n),
        matvec=lambda v: matmul(np.asarray(v, float).reshape(n, 1))[:, 0],
        matmat=lambda V: matmul(np.asarray(V, float)),
        dtype=np.float64,
    )
    return float(eigsh(op, k=1, which="LA", tol=tol, v0=v0, return_eigenvectors=False)[0])
