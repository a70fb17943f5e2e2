"""Deformable mirror: Gaussian influence functions, least-squares fit, piston removal.

Actuators sit at the lenslet corners (Fried geometry), ``(N+1)²`` of them at
pitch ``d``; those at a corner of a valid lenslet are used.  Influence
function ``IF(r) = κ^((r/d)²)`` (coupling κ at one pitch, 0.4 by default),
truncated beyond ``cutoff`` pitches and stored sparse.

The DM-space quantity is the least-squares fit of the piston-free phase onto
the influence functions over the grid nodes, ``c = G Π φ`` with
``G = (HᵀH)⁻¹ Hᵀ`` and ``Π = I − 11ᵀ/n``; its surface is ``Π H c``.  Neither
``G`` nor ``Π`` is formed as a dense node-size matrix (docs/method.md, DM space):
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
from .checks import check_positive, check_range

__all__ = ["DeformableMirror", "DMLeastSquares"]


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
        self.cutoff = check_range(
            "cutoff", cutoff, 1.0, 100.0, "pitches", "an influence function must reach its neighbours, "
            "at the coupling's one pitch"
        )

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

    def actuator_nodes(self, grid: PhaseGrid) -> NDArray[np.int64]:
        """(n_act, 2) node index (iy, ix) of each actuator's base node on ``grid``.

        Actuator ``(i, j)`` lies at lattice coordinate ``stride · (i, j) − offset``
        (``offset`` 0 on the Fried grids, 1/2 on the pixel grids), so every
        actuator sits at the same sub-node position relative to its base node
        ``stride · (i, j)`` and all influence functions are shifts of one
        :meth:`influence_template`.
        """
        return grid.stride * self.actuator_index

    def influence_template(self, grid: PhaseGrid) -> NDArray[np.float64]:
        """Influence function at the node offsets ``u`` from an actuator's base node.

        Returns ``(2R+1, 2R+1)`` values indexed ``[R + uy, R + ux]``, with
        ``R = ceil(cutoff · stride)``: ``κ^(r²)`` at ``r = |u + offset| / stride``
        pitches, zero beyond ``cutoff`` pitches (the cutoff circle included).
        """
        s, off = grid.stride, grid.node_offset
        R = int(np.ceil(self.cutoff * s))
        u = np.arange(-R, R + 1) + off
        r2 = (u[:, None] ** 2 + u[None, :] ** 2) / s**2  # pitches²
        return np.where(r2 <= self.cutoff**2 * (1 + 1e-12), self.coupling**r2, 0.0)

    def influence_matrix(self, grid: PhaseGrid) -> sp.csc_matrix:
        """Sparse ``H`` (n_nodes × n_act): influence of each actuator at the grid nodes.

        Column ``a`` is :meth:`influence_template` placed at the actuator's base
        node and cut to the nodes in use.
        """
        T = self.influence_template(grid)
        R = T.shape[0] // 2
        ty, tx = np.nonzero(T)
        pad = R + grid.stride  # base nodes reach stride · N >= n_side − 1
        ids = np.full((grid.n_side + 2 * pad, grid.n_side + 2 * pad), -1, dtype=np.int64)
        ids[pad + grid.node_index[:, 0], pad + grid.node_index[:, 1]] = np.arange(grid.n_nodes)
        base = self.actuator_nodes(grid)
        lo = pad - R
        rows = ids[lo + base[:, 0:1] + ty[None, :], lo + base[:, 1:2] + tx[None, :]]  # (n_act, taps)
        cols = np.broadcast_to(np.arange(len(base))[:, None], rows.shape)
        vals = np.broadcast_to(T[ty, tx][None, :], rows.shape)
        keep = rows >= 0
        return sp.csc_matrix((vals[keep], (rows[keep], cols[keep])), shape=(grid.n_nodes, len(base)))

    def least_squares(self, grid: PhaseGrid) -> "DMLeastSquares":
        """The least-squares fitting operator onto this DM over ``grid``'s nodes."""
        return DMLeastSquares(self, grid)

    def to_dict(self) -> dict:
        return {"coupling": self.coupling, "cutoff": self.cutoff, "n_actuators": self.n_actuators}


class DMLeastSquares:
    """Least-squares fit of piston-free phase on a grid onto the DM (``G Π``).

    Attributes
    ----------
    H : scipy.sparse.csc_matrix
        Influence matrix (n_nodes × n_act).
    template : ndarray
        The influence function on node offsets (:meth:`DeformableMirror.influence_template`).
    base_nodes : ndarray (n_act, 2)
        Base node of each actuator; column ``a`` of ``H`` is ``template``
        centred there, cut to the nodes in use.
    interior : ndarray of bool (n_act,)
        Actuators whose whole template lies on nodes in use (their columns of
        ``H`` are exact shifts of one another: :mod:`stgpao.projection`).
    """

    def __init__(self, dm: DeformableMirror, grid: PhaseGrid) -> None:
        self.dm = dm
        self.grid = grid
        self.H = dm.influence_matrix(grid)
        self.template = dm.influence_template(grid)
        self.base_nodes = dm.actuator_nodes(grid)
        full = np.count_nonzero(self.template)
        self.interior = np.diff(self.H.indptr) == full  # the whole template lies on nodes in use
        self.Ht = self.H.T.tocsr()
        self._Hr = self.H.tocsr()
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

    def project_phase(self, phase: NDArray[np.float64]) -> NDArray[np.float64]:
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

    def surface_variance(self, coef_cov: NDArray[np.float64], chunk: int = 1024) -> NDArray[np.float64]:
        """Diagonal of ``Π H C Hᵀ Π`` at the nodes for a coefficient covariance ``C`` (rad²).

        Nodes are taken ``chunk`` at a time (row-major, so spatially compact);
        each chunk only meets the actuators whose influence reaches it.
        """
        coef_cov = np.asarray(coef_cov, dtype=float)
        if coef_cov.shape != (self.n_actuators, self.n_actuators):
            raise ValueError(f"coef_cov must be {(self.n_actuators, self.n_actuators)}, got {coef_cov.shape}")
        hbar = self.col_sums / self.n
        g = hbar @ coef_cov  # (n_act,)
        const = float(hbar @ g)
        out = np.empty(self.n)
        for r0 in range(0, self.n, chunk):
            r1 = min(r0 + chunk, self.n)
            sub = self._Hr[r0:r1]
            used = np.unique(sub.indices)
            Hc = sub[:, used].toarray()
            HC = Hc @ coef_cov[np.ix_(used, used)]
            out[r0:r1] = np.einsum("ij,ij->i", HC, Hc) - 2 * Hc @ g[used] + const
        return out
