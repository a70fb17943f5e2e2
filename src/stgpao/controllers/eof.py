"""Data-driven predictive control with empirical orthogonal functions (EOF).

The method of Guyon & Males (2017, arXiv:1707.00570), as run on sky at
SCExAO and Keck (van Kooten et al., Jensen-Clem et al.): a linear filter,
learned from (pseudo-)open-loop telemetry alone, predicts the modal
wavefront ``d`` frames ahead from the modal coefficients of the latest ``p``
frames.

* Each frame's (pseudo-open-loop) slopes ``s_k`` are reconstructed,
  ``c_k = R₀ s_k`` (``R₀`` the latest-frame reconstructor, here the S-GP
  one), and projected on a truncated modal basis, ``m_k = P c_k`` (the DM's
  KL modes, :mod:`stgpao.controllers.modes`).
* Regressors ``x_k = [m_k, m_{k−1}, …, m_{k−p+1}]`` (``n p`` values), target
  ``y_k = m_{k+d}``; the filter ``F`` (``n × n p``) minimises
  ``Σ_k |y_k − F x_k|² + α |F|²`` (Tikhonov):
  ``F = Yᵀ X (Xᵀ X + α I)⁻¹``.  The target holds the future frame's noise,
  which is independent of the regressors, so it costs variance but no bias.
* The regressors are scaled to unit RMS over the training frames (so that
  one ``α`` suits modes whose variances span decades)
  and the filter is written ``F = [I 0 … 0] + F̃``: the regression fits the
  change since the latest frame, so that strong regularisation tends to
  reconstruct-and-hold rather than to no correction at all.
* ``α = ρ · tr(X̃ᵀX̃) / (n p)`` with ``ρ`` chosen on a grid by K-fold
  cross-validation over contiguous time blocks of the training telemetry
  (no shuffling: the choice is deterministic and frames of one block are
  not predicted from their own neighbours).
* :class:`RecursiveEOF` updates ``F`` frame by frame by recursive least
  squares with a forgetting factor ``γ`` (exponentially weighted, memory
  about ``1/(1 − γ)`` frames); with ``γ = 1`` and the same ``α`` it equals
  the batch solution.

Departures from the published method: the scaled regressors and the
shrinkage toward the hold (neither changes the unregularised solution); the regularisation is Tikhonov with
its strength cross-validated inside the training set (Guyon & Males
regularise the pseudo-inverse of the history covariance by truncating its
singular values; the Keck implementation uses a Tikhonov term set by hand);
the modes beyond the truncated basis are not left uncorrected but
reconstructed and held (the S-GP hold, which a non-predictive loop would
apply); the filter is learned on pseudo-open-loop slopes reconstructed by
the S-GP reconstructor rather than on a least-squares one.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..checks import check_int, check_positive
from .modes import ModalBasis

__all__ = [
    "EOFPredictor",
    "RecursiveEOF",
    "modal_series",
    "regression_data",
    "ridge_cv",
    "cv_blocks",
    "train_eof",
    "DEFAULT_RHO_GRID",
    "REGRESSORS",
]

#: Relative Tikhonov strengths ``ρ`` tried by the cross-validation (``α = ρ tr(XᵀX)/q``).
DEFAULT_RHO_GRID: tuple[float, ...] = tuple(float(x) for x in np.logspace(-6, 3, 19))


#: What the filter regresses on: the modal coefficients of each frame's reconstruction, or the slopes themselves.
REGRESSORS = ("modal", "slopes")


def _check_slopes(slopes: Any, R0: NDArray[np.float64]) -> NDArray[np.float64]:
    s = np.asarray(slopes, dtype=np.float64)
    if s.ndim != 2 or s.shape[1] != R0.shape[1]:
        raise ValueError(f"slopes must be (T, {R0.shape[1]}) for this reconstructor, got shape {s.shape}")
    return s


def modal_series(slopes: NDArray[np.float64], R0: NDArray[np.float64], basis: ModalBasis) -> NDArray[np.float64]:
    """Modal coefficients ``m_k = P R₀ s_k`` of every frame → (T, n_modes) (NaN rows stay NaN)."""
    s = _check_slopes(slopes, R0)
    return s @ (basis.projection @ R0).T


def complete_windows(valid: NDArray[np.bool_], order: int, delay: int) -> NDArray[np.int64]:
    """Latest frames ``k`` whose ``order`` past frames and target ``k + delay`` are all valid."""
    T = valid.size
    k = np.arange(order - 1, T - delay)
    good = valid[k + delay].copy()
    for l in range(order):
        good &= valid[k - l]
    return k[good]


def regression_data(
    regressors: NDArray[np.float64], targets: NDArray[np.float64], order: int, delay: int, frames: NDArray[np.int64] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Regressors ``X`` (N × r p, latest frame first) and targets ``Y`` (N × n) for latest frames ``frames``.

    ``regressors`` (T, r) and ``targets`` (T, n) are per-frame series;
    ``frames`` defaults to every complete window of valid (finite) frames.
    """
    order = check_int("order", order, 1)
    delay = check_int("delay", delay, 0)
    if frames is None:
        valid = np.isfinite(regressors).all(axis=1) & np.isfinite(targets).all(axis=1)
        frames = complete_windows(valid, order, delay)
    frames = np.asarray(frames, dtype=np.int64)
    X = np.concatenate([regressors[frames - l] for l in range(order)], axis=1)
    Y = targets[frames + delay]
    if not (np.isfinite(X).all() and np.isfinite(Y).all()):
        raise ValueError("the training windows hold dropout (NaN) frames; pass frames with complete windows only")
    return X, Y


class _Design:
    """Regressor operator ``Q`` (r × 2M), the hold on regressors ``Hq`` (n × r), scale and target operator ``P R₀``."""

    def __init__(
        self, basis: ModalBasis, R0: NDArray[np.float64], regressors: str, order: int, scale: NDArray[np.float64] | None = None
    ) -> None:
        if regressors not in REGRESSORS:
            raise ValueError(f"regressors must be one of {list(REGRESSORS)}, got {regressors!r}")
        self.PR = basis.projection @ R0
        n = basis.n_modes
        if regressors == "modal":
            self.Q = self.PR
            self.Hq = np.eye(n)
        else:
            self.Q = np.eye(R0.shape[1])
            self.Hq = self.PR
        self.r = self.Q.shape[0]
        if scale is None:
            scale = np.ones(self.r)
        scale = np.asarray(scale, dtype=np.float64)
        if scale.shape != (self.r,) or not np.all(np.isfinite(scale) & (scale > 0)):
            raise ValueError(f"scale must hold {self.r} positive numbers (one per regressor), got shape {scale.shape}")
        self.unit_scale = scale
        self.scale = np.tile(scale, order)

    def series(self, slopes: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        return slopes @ self.Q.T, slopes @ self.PR.T

    def transform(self, X: NDArray[np.float64], Y: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Scaled regressors and the targets less the hold (``y − m_k``)."""
        return X * self.scale, Y - X[:, : self.r] @ self.Hq.T

    def physical(self, F_tilde: NDArray[np.float64]) -> NDArray[np.float64]:
        """``F = [Hq 0 … 0] + F̃ diag(scale)``: the filter on unscaled regressors."""
        F = F_tilde * self.scale[None, :]
        F[:, : self.r] += self.Hq
        return F


def cv_blocks(n: int, folds: int) -> list[slice]:
    """The ``folds`` contiguous blocks of ``range(n)`` (as equal as rounding allows) the cross-validation holds out in turn."""
    edges = np.linspace(0, n, folds + 1).round().astype(int)
    return [slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:])]


def ridge_cv(
    X: NDArray[np.float64], Y: NDArray[np.float64], rho_grid: tuple[float, ...] = DEFAULT_RHO_GRID, folds: int = 5
) -> dict[str, Any]:
    """Tikhonov strength for ``min |Y − X Fᵀ|² + α |F|²`` by K-fold cross-validation over contiguous row blocks.

    For each fold the filter is fitted on the other blocks and its squared
    prediction error summed over the fold, for every ``ρ`` at once (one
    eigendecomposition per fold).

    Returns
    -------
    dict
        ``rho`` (chosen), ``alpha`` (``ρ tr(XᵀX)/q``), ``rho_grid``, ``cv_error``
        (mean squared error per frame, summed over targets, rad², per ``ρ``).
    """
    folds = check_int("folds", folds, 2)
    N, q = X.shape
    if N < 2 * folds:
        raise ValueError(f"cross-validation with {folds} folds needs at least {2 * folds} training frames, got {N}")
    rho = np.asarray(rho_grid, dtype=np.float64)
    if rho.ndim != 1 or rho.size < 1 or not np.all(rho > 0):
        raise ValueError(f"rho_grid must be positive numbers, got {rho_grid!r}")
    G = X.T @ X
    C = X.T @ Y
    scale = float(np.trace(G)) / q
    err = np.zeros(rho.size)
    for blk in cv_blocks(N, folds):
        Xj, Yj = X[blk], Y[blk]
        s, U = np.linalg.eigh(G - Xj.T @ Xj)
        Bm = U.T @ (C - Xj.T @ Yj)  # (q, n)
        A = Xj @ U  # (N_j, q)
        lin = np.einsum("ij,ij->i", A.T @ Yj, Bm)
        quad = (A.T @ A) * (Bm @ Bm.T)
        yy = float(np.sum(Yj**2))
        for i, r in enumerate(rho):
            w = 1.0 / (np.clip(s, 0.0, None) + r * scale)
            err[i] += yy - 2.0 * float(w @ lin) + float(w @ quad @ w)
    err /= N
    best = int(np.argmin(err))
    return {"rho": float(rho[best]), "alpha": float(rho[best] * scale), "rho_grid": rho.tolist(), "cv_error": err.tolist()}


def _ridge(X: NDArray[np.float64], Y: NDArray[np.float64], alpha: float) -> NDArray[np.float64]:
    G = X.T @ X
    G[np.diag_indices_from(G)] += alpha
    return np.linalg.solve(G, X.T @ Y).T  # F (n, q)


@dataclass(frozen=True)
class EOFPredictor:
    """A trained EOF filter and how to apply it to slopes.

    Attributes
    ----------
    filter : (n_modes, r · order)
        ``F``: regressors ``[x_k, …, x_{k−p+1}]`` → ``m_{k+d}`` (rad); ``x_k``
        is ``m_k`` (``regressors="modal"``, ``r = n_modes``) or ``s_k`` (``"slopes"``, ``r = 2M``).
    basis : ModalBasis
    R0 : (n_act, 2M)
        Latest-frame reconstructor, slopes (rad/m) → DM coefficients (rad).
    order : int
        ``p``, past frames used (lags ``0 … p−1``).
    delay : int
        Frames predicted ahead.
    alpha : float
        Tikhonov strength used (on the scaled regressors).
    regressors : str
        ``"modal"`` or ``"slopes"``.
    info : dict
        Training record (frames, cross-validation).
    """

    filter: NDArray[np.float64]
    basis: ModalBasis
    R0: NDArray[np.float64]
    order: int
    delay: int
    alpha: float
    regressors: str = "modal"
    info: dict = field(default_factory=dict)

    @property
    def lags(self) -> tuple[int, ...]:
        """Frame lags of the stacked data vector (0 = latest), stgpao's layout."""
        return tuple(range(self.order))

    def reconstructor_dm(self) -> NDArray[np.float64]:
        """``R`` (n_act × 2pM): stacked slopes ``[s_k, …, s_{k−p+1}]`` → predicted DM coefficients of frame ``k + d``.

        ``ĉ = B F [Q s_{k−ℓ}]_ℓ + (I − B P) R₀ s_k`` (``Q = P R₀`` or ``I``):
        the modes outside the basis are reconstructed and held.
        """
        B = self.basis.modes
        design = _Design(self.basis, self.R0, self.regressors, self.order)
        r = design.r
        blocks = [B @ self.filter[:, l * r : (l + 1) * r] @ design.Q for l in range(self.order)]
        blocks[0] = blocks[0] + self.R0 - B @ design.PR
        return np.concatenate(blocks, axis=1)

    def predict(self, slopes: NDArray[np.float64]) -> NDArray[np.float64]:
        """Predicted DM coefficients of frame ``k + d`` for every complete window (latest frame ``k``) of ``slopes`` (T, 2M).

        Returns ``(T − p + 1, n_act)``: row ``j`` is the prediction from frames ``j … j + p − 1``.
        """
        s = _check_slopes(slopes, self.R0)
        R = self.reconstructor_dm()
        k = np.arange(self.order - 1, s.shape[0])
        return np.concatenate([s[k - l] for l in self.lags], axis=1) @ R.T


def train_eof(
    slopes: NDArray[np.float64],
    R0: NDArray[np.float64],
    basis: ModalBasis,
    order: int = 5,
    delay: int = 2,
    regularization: float | str = "cv",
    frames: NDArray[np.int64] | None = None,
    rho_grid: tuple[float, ...] = DEFAULT_RHO_GRID,
    folds: int = 5,
    regressors: str = "modal",
) -> EOFPredictor:
    """Batch-train an EOF predictor on (pseudo-open-loop) slopes (module notes).

    Parameters
    ----------
    slopes : (T, 2M)
        Training slopes, rad/m; dropout frames NaN.
    R0 : (n_act, 2M)
        Latest-frame reconstructor (rad per rad/m).
    basis : ModalBasis
        Truncated modal basis (e.g. ``kl_basis(...).truncated(n)``).
    order, delay : int
        Past frames ``p`` (>= 1) and frames ahead ``d`` (>= 0).
    regularization : "cv" or float
        ``"cv"``: ``ρ`` from :func:`ridge_cv`; a number: that ``ρ`` (> 0).
    frames : array of int, optional
        Latest frames of the training windows (default: every complete window).
    rho_grid, folds :
        Cross-validation grid and number of contiguous folds.
    regressors : "modal" or "slopes"
        Regress on the modal coefficients of each frame's reconstruction
        (the published modal EOF) or on the slopes themselves (more
        information per frame, ``2M/n`` times more regressors).
    """
    R0 = np.asarray(R0, dtype=np.float64)
    if R0.ndim != 2 or R0.shape[0] != basis.projection.shape[1]:
        raise ValueError(f"R0 must be (n_act = {basis.projection.shape[1]}, 2M), got shape {R0.shape}")
    order = check_int("order", order, 1)
    delay = check_int("delay", delay, 0)
    design = _Design(basis, R0, regressors, order)
    X, Y = regression_data(*design.series(_check_slopes(slopes, R0)), order, delay, frames)
    if X.shape[0] < 1:
        raise ValueError(f"no complete training window of {order + delay} valid frames in {np.shape(slopes)[0]} frames")
    rms = np.sqrt(np.mean(X[:, : design.r] ** 2, axis=0))
    design = _Design(basis, R0, regressors, order, 1.0 / np.maximum(rms, max(float(rms.max()), 1e-300) * 1e-6))
    X, Y = design.transform(X, Y)
    info: dict[str, Any] = {
        "training_frames": int(X.shape[0]),
        "n_modes": basis.n_modes,
        "order": order,
        "delay": delay,
        "regressors": regressors,
        "scale": design.unit_scale,
    }
    if isinstance(regularization, str):
        if regularization != "cv":
            raise ValueError(f"regularization must be 'cv' or a relative strength > 0, got {regularization!r}")
        cv = ridge_cv(X, Y, rho_grid, folds)
        rho, alpha = cv["rho"], cv["alpha"]
        info["cross_validation"] = cv
    else:
        rho = check_positive("regularization", regularization)
        alpha = rho * float(np.einsum("ij,ij->", X, X)) / X.shape[1]
    info["rho"] = rho
    return EOFPredictor(design.physical(_ridge(X, Y, alpha)), basis, R0, order, delay, float(alpha), regressors, info)


class RecursiveEOF:
    """Recursive least-squares EOF filter with a forgetting factor.

    On the scaled regressors and the targets less the hold (module notes) it
    minimises ``Σ_k γ^(N−k) |y_k − F x_k|² + γ^N α |F|²`` after ``N``
    updates: ``P₀ = I/α``, ``F₀ = 0``, and for each new pair
    ``g = P x / (γ + xᵀ P x)``, ``F ← F + (y − F x) gᵀ``,
    ``P ← (P − g xᵀ P) / γ``.  Per frame it costs ``O((r p)² + n r p)``.

    Parameters
    ----------
    basis, R0, order, delay, regressors :
        As for :func:`train_eof`.
    scale : (r,) or None
        Scale of each regressor (default 1; a batch predictor's ``info["scale"]``,
        its regressors' inverse RMS, makes ``alpha`` mean the same).
    alpha : float
        Initial Tikhonov strength ``α`` (> 0; e.g. a batch predictor's ``alpha``).
    forgetting : float
        ``γ`` in (0, 1]; 1 weights all frames alike.
    """

    def __init__(
        self,
        basis: ModalBasis,
        R0: NDArray[np.float64],
        order: int = 5,
        delay: int = 2,
        alpha: float = 1.0,
        forgetting: float = 1.0,
        regressors: str = "modal",
        scale: NDArray[np.float64] | None = None,
    ) -> None:
        self.basis = basis
        self.R0 = np.asarray(R0, dtype=np.float64)
        self.order = check_int("order", order, 1)
        self.delay = check_int("delay", delay, 0)
        self.alpha = check_positive("alpha", alpha)
        g = float(forgetting)
        if not (0.0 < g <= 1.0):
            raise ValueError(f"forgetting must be in (0, 1], got {forgetting!r}")
        self.forgetting = g
        self.regressors = regressors
        self._design = _Design(basis, self.R0, regressors, self.order, scale)
        q = self._design.r * self.order
        self.P = np.eye(q) / self.alpha
        self._F = np.zeros((basis.n_modes, q))  # on scaled regressors, target less the hold
        self.n_updates = 0

    @property
    def F(self) -> NDArray[np.float64]:
        """The current filter on unscaled regressors (n × r p)."""
        return self._design.physical(self._F)

    def update(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> None:
        """One RLS step with stacked regressors ``x`` (r p) and modal target ``y`` (n), rad."""
        xs, ys = self._design.transform(x[None, :], y[None, :])
        x, y = xs[0], ys[0]
        Px = self.P @ x
        g = Px / (self.forgetting + float(x @ Px))
        self._F += np.outer(y - self._F @ x, g)
        self.P -= np.outer(g, Px)
        self.P /= self.forgetting
        self.P = 0.5 * (self.P + self.P.T)
        self.n_updates += 1

    def update_slopes(self, slopes: NDArray[np.float64], frames: NDArray[np.int64] | None = None) -> None:
        """Update on every complete window of ``slopes`` (T, 2M) in time order (or the latest frames ``frames``)."""
        X, Y = regression_data(*self._design.series(_check_slopes(slopes, self.R0)), self.order, self.delay, frames)
        for x, y in zip(X, Y):
            self.update(x, y)

    def predictor(self) -> EOFPredictor:
        """The current filter as an :class:`EOFPredictor`."""
        info = {"training_frames": self.n_updates, "forgetting": self.forgetting, "recursive": True}
        return EOFPredictor(self.F, self.basis, self.R0, self.order, self.delay, self.alpha, self.regressors, info)
