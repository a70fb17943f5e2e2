"""Deformable mirror: Gaussian influence functions, least-squares fit, piston removal.

Actuators sit at the lenslet corners (Fried geometry), ``(N+1)²`` of them at
pitch ``d``; those at a corner of a valid lenslet are used.  Influence
function ``IF(r) = κ^((r/d)²)`` (coupling κ at one pitch, 0.4 by default),
truncated beyond ``cutoff`` pitches and stored sparse.

The DM-space quantity is the least-squares fit of the piston-free phase onto
the influence functions over the grid nodes, ``c = G Π φ`` with
``G = (HᵀH)⁻¹ Hᵀ`` and ``Π = I − 11ᵀ/n``; its surface is ``Π H c``.  Neither
``G`` nor ``Π`` is formed as a dense node-size matrix (DESIGN.md, core idea 3):
products go through sparse ``H``, a rank-one piston correction and a small
Cholesky of ``HᵀH``.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve

from .geometry import PhaseGrid, Telescope
from .checks import check_positive

__all__ = ["DeformableMirror", "DMFit"]


class DeformableMirror:
    """A Fried-geometry DM with Gaussian influence functions.

    Parameters
    ----------
    telescope : Telescope
    coupling : float
        Influence at one actuator pitch, 0 < κ < 1 (default 0.4).
    cutoff : float
        Influence functions are zero beyond this many pitches (default 4:
        ``κ^16 ≈ 4e-7`` for κ = 0.4).
    """

    def __init__(self, telescope: Telescope, coupling: float = 0.4, cutoff: float = 4.0) -> None:
        self.telescope = telescope
        c = check_positive("coupling", coupling)
        if c >= 1:
            raise ValueError(f"coupling must be in (0, 1), got {coupling!r}")
        self.coupling = c
        self.cutoff = check_positive("cutoff", cutoff)

    @property
    def n_across(self) -> int:
        """Actuators across the pupil, ``N + 1``."""
        return self.telescope.n_lenslets + 1

    @cached_property
    def actuator_index(self) -> NDArray[np.int64]:
        """(n_act, 2) (row, column) of the used actuators, row-major."""
        N = self.telescope.n_lenslets
        used = np.zeros((N + 1, N + 1), dtype=bool)
        v = self.telescope.valid_lenslets
        used[:-1, :-1] |= v
        used[1:, :-1] |= v
        used[:-1, 1:] |= v
        used[1:, 1:] |= v
        iy, ix = np.nonzero(used)
        return np.stack([iy, ix], axis=1)

    @property
    def n_actuators(self) -> int:
        return int(self.actuator_index.shape[0])

    @property
    def actuator_xy(self) -> NDArray[np.float64]:
        """(n_act, 2) actuator positions (x, y) in metres."""
        d, D = self.telescope.pitch, self.telescope.diameter
        return np.stack([-D / 2 + self.actuator_index[:, 1] * d, -D / 2 + self.actuator_index[:, 0] * d], axis=1)

    def influence_matrix(self, grid: PhaseGrid) -> sp.csc_matrix:
        """Sparse ``H`` (n_nodes × n_act): influence of each actuator at the grid nodes."""
        xy = grid.xy
        act = self.actuator_xy
        d = self.telescope.pitch
        rows, cols, vals = [], [], []
        r_cut = self.cutoff * d
        for a, (ax, ay) in enumerate(act):
            sel = np.nonzero((np.abs(xy[:, 0] - ax) <= r_cut) & (np.abs(xy[:, 1] - ay) <= r_cut))[0]
            r2 = ((xy[sel, 0] - ax) ** 2 + (xy[sel, 1] - ay) ** 2) / d**2
            keep = r2 <= self.cutoff**2
            rows.append(sel[keep])
            cols.append(np.full(int(keep.sum()), a))
            vals.append(self.coupling ** r2[keep])
        return sp.csc_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(grid.n_nodes, len(act))
        )

    def fit(self, grid: PhaseGrid) -> "DMFit":
        """The least-squares fitting operator onto this DM over ``grid``'s nodes."""
        return DMFit(self, grid)

    def to_dict(self) -> dict:
        return {"coupling": self.coupling, "cutoff": self.cutoff, "n_actuators": self.n_actuators}


class DMFit:
    """Least-squares fit of piston-free phase on a grid onto the DM (``G Π``)."""

    def __init__(self, dm: DeformableMirror, grid: PhaseGrid) -> None:
        self.dm = dm
        self.grid = grid
        self.H = dm.influence_matrix(grid)
        self.Ht = self.H.T.tocsr()
        HtH = (self.Ht @ self.H).toarray()
        self._cho = cho_factor(HtH, lower=True)
        self.col_sums = np.asarray(self.H.sum(axis=0)).ravel()  # Hᵀ1
        self.n = grid.n_nodes

    @property
    def n_actuators(self) -> int:
        return int(self.H.shape[1])

    def project(self, X: NDArray[np.float64]) -> NDArray[np.float64]:
        """``G Π X`` for node-space columns ``X`` (n_nodes × k) → (n_act × k)."""
        X = np.asarray(X, dtype=float)
        one_d = X.ndim == 1
        X2 = X[:, None] if one_d else X
        rhs = self.Ht @ X2 - np.outer(self.col_sums, X2.sum(axis=0) / self.n)
        out = cho_solve(self._cho, rhs)
        return out[:, 0] if one_d else out

    def solve_normal(self, rhs: NDArray[np.float64]) -> NDArray[np.float64]:
        """``(HᵀH)⁻¹ rhs`` for actuator-space right-hand sides ``(n_act, k)``."""
        return cho_solve(self._cho, rhs)

    def fit_phase(self, phase: NDArray[np.float64]) -> NDArray[np.float64]:
        """DM coefficients of phase vector(s) ``(..., n_nodes)`` → ``(..., n_act)``."""
        phase = np.asarray(phase, dtype=float)
        flat = phase.reshape(-1, self.n)
        return self.project(flat.T).T.reshape(phase.shape[:-1] + (self.n_actuators,))

    def surface(self, coefs: NDArray[np.float64]) -> NDArray[np.float64]:
        """Piston-free DM surface ``Π H c`` at the nodes for coefficients ``(..., n_act)``."""
        coefs = np.asarray(coefs, dtype=float)
        flat = coefs.reshape(-1, self.n_actuators)
        s = (self.H @ flat.T).T
        s -= s.mean(axis=1, keepdims=True)
        return s.reshape(coefs.shape[:-1] + (self.n,))

    def surface_variance(self, coef_cov: NDArray[np.float64], chunk: int = 4096) -> NDArray[np.float64]:
        """Diagonal of ``Π H C Hᵀ Π`` at the nodes for a coefficient covariance ``C`` (rad²)."""
        hbar = self.col_sums / self.n
        g = hbar @ coef_cov  # (n_act,)
        const = float(hbar @ g)
        out = np.empty(self.n)
        Hr = self.H.tocsr()
        for r0 in range(0, self.n, chunk):
            r1 = min(r0 + chunk, self.n)
            Hc = Hr[r0:r1].toarray()
            HC = Hc @ coef_cov
            out[r0:r1] = np.einsum("ij,ij->i", HC, Hc) - 2 * Hc @ g + const
        return out

    def project_covariance(self, node_products, symmetric: bool = True) -> NDArray[np.float64]:
        """``G Π C Π Gᵀ`` for a node covariance given by ``node_products(X) = C X``.

        ``node_products`` must accept a sparse or dense ``(n_nodes, k)`` matrix.
        Returns the ``(n_act, n_act)`` coefficient (cross-)covariance; with
        ``symmetric`` the result is symmetrised against round-off.
        """
        Y = node_products(self.H)  # C H
        m = node_products(np.ones((self.n, 1)))[:, 0]  # C 1
        Z = Y - np.outer(m, self.col_sums / self.n)  # C Π H
        raw = self.Ht @ Z - np.outer(self.col_sums, Z.sum(axis=0) / self.n)  # Hᵀ Π C Π H
        out = cho_solve(self._cho, cho_solve(self._cho, raw).T).T
        return 0.5 * (out + out.T) if symmetric else out
