"""Exact samples from the space-time prior, and noisy slopes from them.

Two samplers, both exact (no screen interpolation, no temporal damping):

* :func:`sample_phase` draws phase at arbitrary points and times from the
  dense joint covariance (point-by-point kernel evaluation; small problems,
  and independent of the table machinery — the tests use it as an oracle);
* :func:`sample_data_and_target` draws the stacked noisy slopes ``W`` and the
  DM coefficients ``c*`` of the predicted frame jointly, from the data-space
  factorisation a :class:`~stgpao.posterior.Predictor` already holds:
  ``W = L ξ₁``, ``c* = Zᵀ ξ₁ + chol(C_post) ξ₂`` with ``Z = L⁻¹ Bᵀ``.  That is
  cheap at any size the predictor can be built for.

Every draw goes through a seeded :class:`numpy.random.Generator`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .checks import check_int, check_nonnegative
from .kernels import Kernel
from .linalg import factorize
from .posterior import Predictor
from .wfs import ShackHartmann

__all__ = ["sample_phase", "noisy_slopes", "sample_data_and_target"]


def _generator(rng: np.random.Generator | int | None) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        raise ValueError("rng must be a numpy.random.Generator or an integer seed (got None: unseeded)")
    return np.random.default_rng(int(rng))


def sample_phase(
    kernel: Kernel,
    xy: ArrayLike,
    times: ArrayLike,
    n_draws: int,
    rng: np.random.Generator | int,
) -> NDArray[np.float64]:
    """Exact joint samples of phase at points ``xy`` (m) and ``times`` (s).

    Returns ``(n_draws, n_times, n_points)`` in rad.  Builds the dense
    ``(n_times n_points)²`` covariance point by point; meant for small grids.
    """
    n_draws = check_int("n_draws", n_draws, 1)
    gen = _generator(rng)
    xy = np.asarray(xy, dtype=float).reshape(-1, 2)
    times = np.atleast_1d(np.asarray(times, dtype=float))
    n = len(times) * len(xy)
    if n > 40_000:
        raise ValueError(f"sample_phase builds a dense {n}² covariance; use at most 40000 point-times")
    X = np.tile(xy, (len(times), 1))
    T = np.repeat(times, len(xy))

    def build() -> NDArray[np.float64]:
        C = kernel(X[:, 0][:, None] - X[:, 0][None, :], X[:, 1][:, None] - X[:, 1][None, :], T[:, None] - T[None, :])
        return np.ascontiguousarray(C)

    L = factorize(build, what="space-time prior covariance", jitter_steps=(0.0, 1e-12, 1e-10, 1e-8))
    xi = gen.standard_normal((n, n_draws))
    draws = np.tril(L.data) @ xi
    return draws.T.reshape(n_draws, len(times), len(xy))


def noisy_slopes(
    wfs: ShackHartmann,
    phase: NDArray[np.float64],
    noise_variance: float,
    rng: np.random.Generator | int,
) -> NDArray[np.float64]:
    """Slopes of phase ``(..., n_nodes)`` plus white noise of variance ``noise_variance`` (rad²/m²)."""
    gen = _generator(rng)
    s = wfs.slopes(phase)
    sigma = np.sqrt(check_nonnegative("noise_variance", noise_variance))
    return s + sigma * gen.standard_normal(s.shape)


def sample_data_and_target(
    predictor: Predictor, n_draws: int, rng: np.random.Generator | int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Joint exact draws of stacked noisy slopes and true DM coefficients of the predicted frame.

    Parameters
    ----------
    predictor : Predictor
        Built with the *true* kernel (its data covariance and DM projection
        are the joint law).
    n_draws : int
    rng : Generator or int seed

    Returns
    -------
    W : ndarray (n_draws, 2pM)
        Noisy slopes (rad/m), frames in ``predictor.lags`` order.
    c : ndarray (n_draws, n_act)
        DM coefficients ``G Π φ*`` of the predicted frame (rad).
    """
    n_draws = check_int("n_draws", n_draws, 1)
    gen = _generator(rng)
    p = predictor.factorize()
    L = np.tril(p.factor.data)
    xi1 = gen.standard_normal((p.n_data, n_draws))
    W = (L @ xi1).T
    post = p.posterior_covariance_dm
    Lp = factorize(
        lambda: np.ascontiguousarray(post.copy()), what="DM posterior covariance", jitter_steps=(0.0, 1e-12, 1e-10, 1e-8)
    )
    xi2 = gen.standard_normal((post.shape[0], n_draws))
    c = (p.whitened_cross_dm.T @ xi1 + np.tril(Lp.data) @ xi2).T
    return W, c
