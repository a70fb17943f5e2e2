"""Karhunen–Loève modes of the DM: the modal basis of the data-driven controllers.

The DM coefficients ``c`` (rad) make the piston-free surface ``Π H c`` at
the sensor model's nodes; its node-mean square is ``cᵀ W c`` with the
surface metric ``W = (Π H)ᵀ (Π H) / n``.  The KL modes diagonalise the DM
coefficients' prior covariance ``C`` (the S-GP prior: one frame of von
Kármán turbulence fitted onto the DM) in that metric:

    B = W^(−1/2) V,   Vᵀ (W^(1/2) C W^(1/2)) V = diag(λ),   P = Vᵀ W^(1/2),

so the surface of mode ``j`` has unit node-mean square, the modal
coefficients ``a = P c`` are uncorrelated with variances ``λ`` (rad², in
decreasing order) and ``Σ a² = cᵀ W c`` (the DM-space variance a residual
is measured in).  Directions of ``W`` below ``1e-10`` of its largest
eigenvalue (DM combinations with no piston-free surface) are left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..dm import DMLeastSquares

__all__ = ["ModalBasis", "surface_metric", "kl_basis"]


@dataclass(frozen=True)
class ModalBasis:
    """A modal basis of the DM.

    Attributes
    ----------
    modes : (n_act, n_modes)
        DM coefficients (rad) of each mode ``B``; unit node-mean-square surface.
    projection : (n_modes, n_act)
        ``P`` with ``P B = I``: DM coefficients → modal coefficients (rad).
    variance : (n_modes,)
        Prior variance of each modal coefficient (rad²), decreasing.
    """

    modes: NDArray[np.float64]
    projection: NDArray[np.float64]
    variance: NDArray[np.float64]

    @property
    def n_modes(self) -> int:
        """Number of modes."""
        return int(self.modes.shape[1])

    def truncated(self, n_modes: int) -> "ModalBasis":
        """The first ``n_modes`` modes (largest prior variance)."""
        if isinstance(n_modes, bool) or not isinstance(n_modes, (int, np.integer)) or not 1 <= n_modes <= self.n_modes:
            raise ValueError(f"n_modes must be an integer in 1..{self.n_modes}, got {n_modes!r}")
        n = int(n_modes)
        return ModalBasis(self.modes[:, :n], self.projection[:n], self.variance[:n])


def surface_metric(dm_ls: DMLeastSquares) -> NDArray[np.float64]:
    """``W = (Π H)ᵀ (Π H) / n`` (n_act × n_act): ``cᵀ W c`` is the node-mean square of the piston-free surface."""
    H = dm_ls.H.toarray()
    H -= H.mean(axis=0, keepdims=True)
    return H.T @ H / H.shape[0]


def kl_basis(prior_covariance: NDArray[np.float64], dm_ls: DMLeastSquares, rtol: float = 1e-10) -> ModalBasis:
    """KL modes of the DM coefficients' prior covariance (rad²) in the surface metric (module notes).

    Parameters
    ----------
    prior_covariance : (n_act, n_act)
        Prior covariance of the DM coefficients, e.g. the S-GP
        ``Predictor.prior_covariance_dm`` (``AOSystem.hold_baseline().spatial``).
    dm_ls : DMLeastSquares
        The DM fit whose surface the modes are orthonormal on.
    rtol : float
        Metric directions below ``rtol`` times its largest eigenvalue are dropped.
    """
    C = np.asarray(prior_covariance, dtype=np.float64)
    n_act = dm_ls.n_actuators
    if C.shape != (n_act, n_act):
        raise ValueError(f"prior_covariance must be ({n_act}, {n_act}) for this DM, got {C.shape}")
    w, U = np.linalg.eigh(surface_metric(dm_ls))
    keep = w > rtol * w.max()
    w, U = w[keep], U[:, keep]
    half = U * np.sqrt(w)  # W^(1/2) restricted: W = half halfᵀ
    K = half.T @ C @ half
    lam, V = np.linalg.eigh(0.5 * (K + K.T))
    order = np.argsort(lam)[::-1]
    lam, V = lam[order], V[:, order]
    modes = (U / np.sqrt(w)) @ V  # W^(-1/2) V
    projection = V.T @ half.T  # Vᵀ W^(1/2)
    return ModalBasis(modes, projection, np.clip(lam, 0.0, None))
