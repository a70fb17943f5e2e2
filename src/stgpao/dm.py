"""Deformable mirror: Gaussian influence functions, least-squares fit, piston removal.

By default the actuators sit at the lenslet corners (Fried geometry),
``(N+1)²`` of them at pitch ``d``; those at a corner of a valid lenslet are
used, numbered row-major.  A real mirror is given by its actuator
coordinates instead (``actuator_xy``: metres in the pupil plane, in the
system's actuator order; any subset of a grid or arbitrary positions, dead
actuators left out).  Influence function ``IF(r) = κ^((r/p)²)`` (coupling κ
at one actuator pitch ``p``, 0.4 by default; ``p = d`` unless given),
truncated beyond ``cutoff`` pitches and stored sparse, evaluated at the
phase nodes directly from the coordinates.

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
from scipy.linalg import LinAlgError, cho_factor, cho_solve
from scipy.spatial import cKDTree

from .geometry import PhaseGrid, Telescope
from .checks import check_positive, check_range

__all__ = ["DeformableMirror", "DMLeastSquares", "check_actuator_xy"]

#: Actuators closer than this many pitches are taken as the same position.
POSITION_TOLERANCE = 1e-9
#: Actuators whose influence functions are evaluated at once (bounds the work memory).
ACTUATOR_CHUNK = 256


def check_actuator_xy(value: object, name: str = "actuator_xy") -> NDArray[np.float64]:
    """Validate actuator coordinates: an ``(n_act, 2)`` array of finite (x, y) in metres, n_act >= 1, distinct."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an (n_act, 2) array of actuator positions (x, y) in metres") from None
    if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 1:
        raise ValueError(f"{name} must be an (n_act, 2) array of actuator positions (x, y) in metres, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = np.nonzero(~np.all(np.isfinite(a), axis=1))[0]
        raise ValueError(f"{name} must be finite; actuators {bad[:10].tolist()} are not")
    _, first, counts = np.unique(a, axis=0, return_index=True, return_counts=True)
    if np.any(counts > 1):
        raise ValueError(f"{name} repeats the positions of actuators {np.sort(first[counts > 1])[:10].tolist()}")
    return a


class DeformableMirror:
    """A DM with Gaussian influence functions: the Fried geometry, or actuators at given coordinates.

    Parameters
    ----------
    telescope : Telescope
    coupling : float
        Influence at one actuator pitch, 0 < κ < 1 (default 0.4).
    cutoff : float
        Influence functions are zero beyond this many pitches (default 4:
        ``κ^16 ≈ 4e-7`` for κ = 0.4).
    actuator_xy : (n_act, 2) array-like, optional
        Actuator positions (x, y) in metres in the pupil plane (origin at
        the pupil centre), in the system's actuator order.  ``None``: the
        Fried geometry (lenslet corners of the valid lenslets, row-major).
    pitch : float, optional
        Actuator pitch ``p`` in metres, the length unit of the influence
        function ``κ^((r/p)²)`` and of ``cutoff``; default the lenslet pitch.
    """

    def __init__(
        self,
        telescope: Telescope,
        coupling: float = 0.4,
        cutoff: float = 4.0,
        actuator_xy: NDArray[np.float64] | None = None,
        pitch: float | None = None,
    ) -> None:
        self.telescope = telescope
        c = check_positive("coupling", coupling)
        if c >= 1:
            raise ValueError(f"coupling must be in (0, 1), got {coupling!r}")
        self.coupling = c
        self.cutoff = check_range(
            "cutoff",
            cutoff,
            1.0,
            100.0,
            "pitches",
            "an influence function must reach its neighbours, at the coupling's one pitch",
        )
        self.pitch = telescope.pitch if pitch is None else check_positive("pitch (DM actuator pitch, m)", pitch)
        self._given_pitch = pitch is not None
        self._xy = None if actuator_xy is None else check_actuator_xy(actuator_xy).copy()  # never the caller's array
        if self._xy is not None:
            self._xy.flags.writeable = False

    def __repr__(self) -> str:
        """One line: actuators, their layout and the influence functions."""
        where = f"{self.n_across}×{self.n_across} Fried grid" if self._xy is None else "given positions"
        return (
            f"DeformableMirror: {self.n_actuators} actuators ({where}, pitch {self.pitch:.3g} m), Gaussian influence "
            f"functions, coupling {self.coupling:g} at one pitch, cut at {self.cutoff:g} pitches"
        )

    @property
    def n_across(self) -> int:
        """Actuators across the pupil on the Fried grid, ``N + 1``."""
        return self.telescope.n_lenslets + 1

    @cached_property
    def _fried_index(self) -> NDArray[np.int64]:
        N = self.telescope.n_lenslets
        used = np.zeros((N + 1, N + 1), dtype=bool)
        v = self.telescope.valid_lenslets
        used[:-1, :-1] |= v
        used[1:, :-1] |= v
        used[:-1, 1:] |= v
        used[1:, 1:] |= v
        iy, ix = np.nonzero(used)
        return np.stack([iy, ix], axis=1)

    @cached_property
    def actuator_index(self) -> NDArray[np.int64]:
        """(n_act, 2) (row, column) of the actuators on the Fried grid of lenslet corners, in actuator order.

        Row-major for the Fried geometry.  For given coordinates, their grid
        position; ``ValueError`` when they do not lie on that grid.
        """
        if self._xy is None:
            return self._fried_index
        D, d = self.telescope.diameter, self.telescope.pitch
        g = (self._xy[:, ::-1] + D / 2) / d
        k = np.round(g)
        if np.any(np.abs(g - k) > 1e-6) or k.min() < 0 or k.max() > self.telescope.n_lenslets:
            raise ValueError(
                "actuator_xy: the actuators do not lie on the Fried grid of lenslet corners, "
                "so they have no (row, column) index on it"
            )
        return k.astype(np.int64)

    @property
    def n_actuators(self) -> int:
        return int(self.actuator_xy.shape[0])

    @property
    def actuator_xy(self) -> NDArray[np.float64]:
        """(n_act, 2) actuator positions (x, y) in metres, in actuator order."""
        if self._xy is not None:
            return self._xy
        d, D = self.telescope.pitch, self.telescope.diameter
        ai = self._fried_index
        return np.stack([-D / 2 + ai[:, 1] * d, -D / 2 + ai[:, 0] * d], axis=1)

    def match_positions(self, xy: NDArray[np.float64]) -> NDArray[np.intp]:
        """Index of the actuator at each position of ``xy`` (k, 2) in metres, −1 where there is none.

        Positions match within :data:`POSITION_TOLERANCE` pitches (e.g. the
        actuators' mirror images, :mod:`stgpao.projection`).
        """
        tree = cKDTree(self.actuator_xy)
        _, idx = tree.query(np.asarray(xy, dtype=float), distance_upper_bound=POSITION_TOLERANCE * self.pitch)
        return np.where(idx < self.n_actuators, idx, -1).astype(np.intp)

    def _lattice_coordinates(self, grid: PhaseGrid) -> NDArray[np.float64]:
        """(n_act, 2) actuator position (iy, ix) in node units: node ``k`` sits at lattice coordinate ``k``."""
        D = self.telescope.diameter
        return (self.actuator_xy[:, ::-1] + D / 2) / grid.h - grid.node_offset

    def actuator_nodes(self, grid: PhaseGrid) -> NDArray[np.int64]:
        """(n_act, 2) node index (iy, ix) of each actuator's base node on ``grid``.

        Fried actuator ``(i, j)`` lies at lattice coordinate ``stride · (i, j) − offset``
        (``offset`` 0 on the Fried grids, 1/2 on the pixel grids), so every
        such actuator sits at the same sub-node position relative to its base node
        ``stride · (i, j)`` and all their influence functions are shifts of one
        :meth:`influence_template`.  Other positions get the nearest such base node.
        """
        return np.round(self._lattice_coordinates(grid) + grid.node_offset).astype(np.int64)

    def on_template(self, grid: PhaseGrid) -> NDArray[np.bool_]:
        """(n_act,) True where the actuator sits at its base node's template position (``stride · (i, j) − offset``)."""
        a = self._lattice_coordinates(grid) + grid.node_offset
        return np.all(np.abs(a - np.round(a)) <= POSITION_TOLERANCE * grid.stride, axis=1)

    def influence_template(self, grid: PhaseGrid) -> NDArray[np.float64]:
        """Influence function at the node offsets ``u`` from an actuator's base node.

        Returns ``(2R+1, 2R+1)`` values indexed ``[R + uy, R + ux]``, with
        ``R = ceil(cutoff · p / h)``: ``κ^(r²)`` at ``r = |u + offset| h / p``
        pitches, zero beyond ``cutoff`` pitches (the cutoff circle included).
        """
        s, off = grid.stride, grid.node_offset
        scale = (self.telescope.pitch / self.pitch) ** 2  # exactly 1 at the lenslet pitch
        R = int(np.ceil(self.cutoff * s / np.sqrt(scale) - 1e-9))
        u = np.arange(-R, R + 1) + off
        r2 = (u[:, None] ** 2 + u[None, :] ** 2) / s**2 * scale  # pitches²
        return np.where(r2 <= self.cutoff**2 * (1 + 1e-12), self.coupling**r2, 0.0)

    def influence_matrix(self, grid: PhaseGrid) -> sp.csc_matrix:
        """Sparse ``H`` (n_nodes × n_act): ``κ^((r/p)²)`` of each actuator at the grid nodes within ``cutoff``.

        Evaluated directly from the actuator coordinates and the node
        positions, actuators :data:`ACTUATOR_CHUNK` at a time; nodes not in
        use are left out.
        """
        h, D, p = grid.h, self.telescope.diameter, self.pitch
        R = int(np.ceil(self.cutoff * p / h)) + 1
        pad = R + 1
        ids = np.full((grid.n_side + 2 * pad, grid.n_side + 2 * pad), -1, dtype=np.int64)
        ids[pad + grid.node_index[:, 0], pad + grid.node_index[:, 1]] = np.arange(grid.n_nodes)
        lat = self._lattice_coordinates(grid)
        centre = np.clip(np.round(lat).astype(np.int64), -R, grid.n_side - 1 + R)
        u = np.arange(-R, R + 1)
        uy, ux = (a.ravel() for a in np.meshgrid(u, u, indexing="ij"))
        xy = self.actuator_xy
        limit = self.cutoff**2 * (1 + 1e-12)
        rows, cols, vals = [], [], []
        for a0 in range(0, self.n_actuators, ACTUATOR_CHUNK):
            a1 = min(a0 + ACTUATOR_CHUNK, self.n_actuators)
            ky = centre[a0:a1, 0:1] + uy[None, :]
            kx = centre[a0:a1, 1:2] + ux[None, :]
            dx = -D / 2 + (kx + grid.node_offset) * h - xy[a0:a1, 0:1]
            dy = -D / 2 + (ky + grid.node_offset) * h - xy[a0:a1, 1:2]
            r2 = (dx**2 + dy**2) / p**2
            node = ids[np.clip(pad + ky, 0, ids.shape[0] - 1), np.clip(pad + kx, 0, ids.shape[1] - 1)]
            keep = (r2 <= limit) & (node >= 0)
            rows.append(node[keep])
            cols.append(np.broadcast_to(np.arange(a0, a1)[:, None], keep.shape)[keep])
            vals.append(self.coupling ** r2[keep])
        return sp.csc_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(grid.n_nodes, self.n_actuators)
        )

    def least_squares(self, grid: PhaseGrid) -> "DMLeastSquares":
        """The least-squares fitting operator onto this DM over ``grid``'s nodes."""
        return DMLeastSquares(self, grid)

    def to_dict(self) -> dict:
        out: dict = {"coupling": self.coupling, "cutoff": self.cutoff, "n_actuators": self.n_actuators}
        if self._given_pitch:
            out["pitch"] = self.pitch
        if self._xy is not None:
            out["actuator_xy"] = self._xy.tolist()
        return out


class DMLeastSquares:
    """Least-squares fit of piston-free phase on a grid onto the DM (``G Π``).

    Attributes
    ----------
    H : scipy.sparse.csc_matrix
        Influence matrix (n_nodes × n_act).
    template : ndarray
        The influence function on node offsets (:meth:`DeformableMirror.influence_template`).
    base_nodes : ndarray (n_act, 2)
        Base node of each actuator; for an actuator at the template position
        (:meth:`DeformableMirror.on_template`, every Fried actuator) column
        ``a`` of ``H`` is ``template`` centred there, cut to the nodes in use.
    interior : ndarray of bool (n_act,)
        Actuators at the template position whose whole template lies on
        nodes in use (their columns of ``H`` are exact shifts of one another:
        :mod:`stgpao.projection`).
    """

    def __init__(self, dm: DeformableMirror, grid: PhaseGrid) -> None:
        self.dm = dm
        self.grid = grid
        self.H = dm.influence_matrix(grid)
        self.template = dm.influence_template(grid)
        self.base_nodes = dm.actuator_nodes(grid)
        full = np.count_nonzero(self.template)
        # the whole template lies on nodes in use, at the template's sub-node position
        self.interior = (np.diff(self.H.indptr) == full) & dm.on_template(grid)
        self.Ht = self.H.T.tocsr()
        self._Hr = self.H.tocsr()
        empty = np.nonzero(np.diff(self.H.indptr) == 0)[0]
        if empty.size:
            raise ValueError(
                f"actuators {empty[:10].tolist()} have no phase node within cutoff = {dm.cutoff:g} pitches: "
                "remove them from the actuator coordinates (they cannot be fitted)"
            )
        HtH = (self.Ht @ self.H).toarray()
        try:
            self._cho = cho_factor(HtH, lower=True)
        except LinAlgError:
            raise ValueError(
                "the DM influence functions are linearly dependent on the phase nodes (HᵀH is singular): "
                "actuators too close together for the node spacing, or a subset seen by too few nodes"
            ) from None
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
