"""Node covariances projected onto the DM, from stationarity tables (docs/method.md, "Stationarity").

The DM-space quantities are ``G Π C_τ Π Gᵀ`` (prior covariance of the DM
coefficients, ``n_act × n_act``) and ``G Π C_*W(τ)`` (their cross-covariance
with a frame of slopes, ``n_act × 2M``), with ``G = (HᵀH)⁻¹Hᵀ`` and the piston
projector ``Π = I − 11ᵀ/n``.  Both need the node-size products ``Hᵀ C_τ H`` and
``Hᵀ C_*W``.

Every column of ``H`` is one influence template placed at the actuator's base
node and cut to the nodes in use (:class:`stgpao.dm.DMLeastSquares`).  For an
*interior* actuator, whose template lies wholly on nodes in use, the cut does
nothing, so the products depend only on displacements:

* ``(Hᵀ C_*W(τ))[a, (α, j)] = S_α,τ(b_a − o_j)``, with
  ``S_α,τ(D) = Σ_u T[u] U_α,τ(D + u)`` the correlation of the node–slope table
  ``U`` (:meth:`CovarianceTables.slope_target`) with the template ``T``;
* ``(Hᵀ C_τ H)[a, b] = Q_τ(b_a − b_b)`` for two interior actuators, with
  ``Q_τ(D) = Σ_w A(w) K_τ(D + w)`` and ``A`` the template's autocorrelation.

Each table is one FFT correlation per lag.  Only the edge actuators (and the
piston column ``1``) go through the per-column FFT products of
:class:`stgpao.covariance.CovarianceTables`, and the columns of edge slopes
with their own stencils (``model="lit"``) through FFT products of those
stencils; at 40×40 about half of the
actuators are interior, at 16×16 almost none.  For the symmetric ``C_τ``
(``τ = 0``), the mirror symmetries of the centred pupil (checked on ``H``
and on the kernel table) leave one edge actuator in eight to compute.  For an interior pair every
kernel argument is a displacement between two nodes in use, so the tables
need no kernel values beyond the grid's own lattice.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.signal import fftconvolve

from .covariance import CovarianceTables
from .dm import DMLeastSquares

__all__ = ["DMProjection"]


def _correlate_valid(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """``c[k] = Σ_m x[k + m] y[m]`` for ``0 <= k <= len(x) − len(y)`` (2-D, by FFT)."""
    return fftconvolve(x, y[::-1, ::-1], mode="valid")


def _orbit_representatives(members: NDArray[np.intp], gens: list[NDArray[np.intp]], n: int) -> NDArray[np.intp]:
    """The smallest index of each orbit of ``members`` under the permutations ``gens`` (of ``range(n)``)."""
    if not gens:
        return members
    parent = np.arange(n)

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for p in gens:
        for a in members:
            ra, rb = root(a), root(int(p[a]))
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    return np.unique(np.array([root(a) for a in members], dtype=np.intp))


def _fill_orbits(raw: NDArray[np.float64], reps: NDArray[np.intp], gens: list[NDArray[np.intp]]) -> None:
    """Complete the columns of each orbit from its representative: ``raw[p, p[a]] = raw[:, a]``."""
    known = np.zeros(raw.shape[1], dtype=bool)
    known[reps] = True
    todo = list(reps)
    while todo:
        a = todo.pop()
        for p in gens:
            b = int(p[a])
            if not known[b]:
                raw[p, b] = raw[:, a]
                known[b] = True
                todo.append(b)


class DMProjection:
    """DM-space prior and cross-covariances of a sensor model, kernel and DM least-squares operator.

    Parameters
    ----------
    tables : CovarianceTables
        Tables of the sensor model and kernel.
    dm_ls : DMLeastSquares
        Least-squares DM fitting operator on the same phase grid.
    """

    def __init__(self, tables: CovarianceTables, dm_ls: DMLeastSquares) -> None:
        a, b = dm_ls.grid, tables.grid
        same = a is b or (a.S == b.S and a.h == b.h and a.n_side == b.n_side and np.array_equal(a.node_index, b.node_index))
        if not same:
            raise ValueError("tables and dm_ls must be built on the same PhaseGrid (same telescope and discretization S)")
        self.tables = tables
        self.dm_ls = dm_ls
        self.interior = np.nonzero(dm_ls.interior)[0]
        self.edge = np.nonzero(~dm_ls.interior)[0]
        self._R = dm_ls.template.shape[0] // 2

    # ------------------------------------------------------------- raw products
    def _columns(self, actuators: NDArray[np.intp]) -> sp.csc_matrix:
        """``[H_a, 1]``: some actuators' columns of ``H`` and the piston column (sparse)."""
        dm_ls = self.dm_ls
        return sp.hstack([dm_ls.H[:, actuators], sp.csc_matrix(np.ones((dm_ls.n, 1)))], format="csc")

    def raw_cross(self, taus: Sequence[float]) -> list[NDArray[np.float64]]:
        """``[H, 1]ᵀ C_*W(τ)`` for each ``τ = t* − t_frame`` (s): ``(n_act + 1, 2M)`` in rad²/m."""
        t, dm_ls = self.tables, self.dm_ls
        M = t.wfs.n_lenslets
        taus = [float(x) for x in taus]
        edge_prods = t.cross_covariance_products(taus, self._columns(self.edge), edge_columns=False)
        if t.edge.size:  # edge lenslets' own stencils (model="lit"): [H_edge, 1]ᵀ C_τ A_Eᵀ by FFT products
            Ht_edge = dm_ls.Ht[self.edge]
            edge_cols = t.edge_node_products(taus, reduce=lambda Y: np.vstack([Ht_edge @ Y, Y.sum(axis=0, keepdims=True)]))
        out = []
        if self.interior.size:
            off = t.grid.stride * (t.wfs.telescope.n_lenslets - 1)
            o = t.grid.lenslet_origins()
            b = dm_ls.base_nodes[self.interior]
            iy = off + b[:, 0:1] - o[None, :, 0]
            ix = off + b[:, 1:2] - o[None, :, 1]
            R = self._R
        for tau, P in zip(taus, edge_prods):
            raw = np.empty((dm_ls.n_actuators + 1, 2 * M))
            raw[self.edge] = P[:-1]
            raw[-1] = P[-1]
            if self.interior.size:
                for k, U in enumerate(t.slope_target(tau)):
                    S = _correlate_valid(np.pad(U, R), dm_ls.template)  # S[off + D] = S_α,τ(D)
                    raw[self.interior, k * M : (k + 1) * M] = S[iy, ix]
            if t.edge.size:
                P_e = edge_cols[len(out)]
                raw[self.edge[:, None], t.edge[None, :]] = P_e[:-1]
                raw[-1, t.edge] = P_e[-1]
                if self.interior.size:
                    raw[self.interior[:, None], t.edge[None, :]] = self._interior_edge_block(tau)
            out.append(raw)
        return out

    def _interior_edge_block(self, tau: float) -> NDArray[np.float64]:
        """``H_Iᵀ C_τ A_Eᵀ`` (interior actuators × edge slopes) from one template–kernel correlation per lag.

        For an interior actuator ``(H_aᵀ C_τ)[n] = Q_τ(b_a − n)`` with
        ``Q_τ(D) = Σ_u T[u] K_τ(D + u)``, gathered over the nodes the edge
        stencils touch; slopes averaged over the exposure.
        """
        t, dm_ls = self.tables, self.dm_ls
        Z, AZ = t._edge_support
        R, Eh = self._R, t.half
        b = dm_ls.base_nodes[self.interior]
        nz = t.grid.node_index[Z]
        e = t.wfs.exposure_offsets
        acc = 0.0
        for de in e:
            Q = _correlate_valid(np.pad(t.kernel_table(tau - de), R), dm_ls.template)  # Q[Eh + D]
            acc = acc + Q[Eh + b[:, 0:1] - nz[None, :, 0], Eh + b[:, 1:2] - nz[None, :, 1]]
        return np.asarray((AZ @ (acc / len(e)).T).T)

    def cross_covariance(self, taus: Sequence[float]) -> list[NDArray[np.float64]]:
        """``G Π C_*W(τ)`` for each ``τ`` (s): ``(n_act, 2M)`` in rad²/m."""
        dm_ls = self.dm_ls
        n_act = dm_ls.n_actuators
        return [dm_ls.solve_normal(P[:n_act] - np.outer(dm_ls.col_sums, P[n_act] / dm_ls.n)) for P in self.raw_cross(taus)]

    def _mirror_symmetries(self, tau: float) -> list[NDArray[np.intp]]:
        """Actuator permutations of the pupil's mirror symmetries that leave ``H`` and ``C_τ`` unchanged.

        Candidates are the reflections ``y → −y``, ``x → −x`` and ``x ↔ y`` of
        the centred grid.  One is kept if it maps the nodes in use and the
        actuators onto themselves, ``H`` onto itself (to 1e-12) and the kernel
        table ``K_τ`` onto itself (to 1e-12 of its maximum): then
        ``(Hᵀ C_τ H)[g b, g a] = (Hᵀ C_τ H)[b, a]``.
        """
        dm_ls, g = self.dm_ls, self.tables.grid
        K = self.tables.kernel_table(tau)
        node_id = np.full((g.n_side, g.n_side), -1, dtype=np.intp)
        node_id[g.node_index[:, 0], g.node_index[:, 1]] = np.arange(g.n_nodes)
        axy = dm_ls.dm.actuator_xy  # mirror images about the pupil centre, matched by position
        candidates = {
            "flip_y": (lambda y, x, n: (n - 1 - y, x), K[::-1, :], axy * [1, -1]),
            "flip_x": (lambda y, x, n: (y, n - 1 - x), K[:, ::-1], axy * [-1, 1]),
            "transpose": (lambda y, x, n: (x, y), K.T, axy[:, ::-1]),
        }
        H = dm_ls.H.tocsr()
        out = []
        for f, Kg, mirrored in candidates.values():
            if np.max(np.abs(Kg - K)) > 1e-12 * np.max(np.abs(K)):
                continue
            pn = node_id[f(g.node_index[:, 0], g.node_index[:, 1], g.n_side)]
            pa = dm_ls.dm.match_positions(mirrored)
            if (pn < 0).any() or (pa < 0).any():
                continue
            diff = H[pn][:, pa] - H
            if diff.nnz and np.max(np.abs(diff.data)) > 1e-12 * np.max(np.abs(H.data)):
                continue
            out.append(pa)
        return out

    def raw_covariance(self, tau: float = 0.0) -> NDArray[np.float64]:
        """``Hᵀ Π C_τ Π H`` (n_act × n_act, rad²) with ``C_τ[i, j] = k(y_i − y_j, τ)``.

        Where ``C_τ`` is symmetric (``τ = 0`` or a static kernel) only one edge
        actuator per orbit of the pupil's mirror symmetries is computed (up to
        8-fold fewer FFT products); the other columns are its permutations.
        """
        t, dm_ls = self.tables, self.dm_ls
        tau = float(tau)
        n_act, n = dm_ls.n_actuators, dm_ls.n
        symmetric = tau == 0.0 or t.kernel.static
        E = self.edge
        gens = self._mirror_symmetries(tau) if symmetric else []
        reps = _orbit_representatives(E, gens, n_act)
        lags = [tau] if symmetric else [tau, -tau]
        Ys = t.node_products_many(lags, self._columns(reps))
        Yp, Ym = Ys[0], Ys[-1]  # C_τ [H_reps, 1] and C_−τ [H_reps, 1]
        raw = np.empty((n_act, n_act))
        raw[:, reps] = dm_ls.Ht @ Yp[:, :-1]  # (Hᵀ C_τ H)[:, e]
        if gens:
            _fill_orbits(raw, reps, gens)
        # (Hᵀ C_τ H)[e, :] = (H_aᵀ C_−τ H_e)ᵀ
        raw[E, :] = raw[:, E].T if symmetric else (dm_ls.Ht @ Ym[:, :-1]).T
        if self.interior.size:
            K = t.kernel_table(tau)
            Eh, R = t.half, self._R
            A = _correlate_valid(np.pad(dm_ls.template, 2 * R), dm_ls.template)  # A[2R + w]
            Q = _correlate_valid(np.pad(K, 2 * R), A)  # Q[Eh + D] = Σ_w A(w) K(D + w)
            b = dm_ls.base_nodes[self.interior]
            I = self.interior
            raw[np.ix_(I, I)] = Q[Eh + b[:, 0:1] - b[None, :, 0], Eh + b[:, 1:2] - b[None, :, 1]]
        c = dm_ls.col_sums
        m_p, m_m = Yp[:, -1], Ym[:, -1]  # C_τ 1, C_−τ 1
        raw -= np.outer(c, dm_ls.Ht @ m_m) / n  # c (1ᵀ C_τ H) / n
        raw -= np.outer(dm_ls.Ht @ m_p, c) / n  # (Hᵀ C_τ 1) cᵀ / n
        raw += np.outer(c, c) * (m_p.sum() / n**2)
        return raw

    def covariance(self, tau: float = 0.0, symmetric: bool | None = None) -> NDArray[np.float64]:
        """``G Π C_τ Π Gᵀ`` (n_act × n_act, rad²): the DM-coefficient (cross-)covariance at lag ``τ`` (s).

        At ``τ = 0`` it is the prior covariance of the DM coefficients of the
        piston-free phase; it is symmetrised against round-off unless
        ``symmetric=False`` (default: symmetrise when ``τ = 0``).
        """
        dm_ls = self.dm_ls
        raw = self.raw_covariance(tau)
        out = dm_ls.solve_normal(dm_ls.solve_normal(raw).T).T
        if symmetric is None:
            symmetric = float(tau) == 0.0 or self.tables.kernel.static
        return 0.5 * (out + out.T) if symmetric else out
