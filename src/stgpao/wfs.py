"""Shack–Hartmann wavefront sensor: the linear map from phase nodes to slopes.

A slope is the lenslet's average phase gradient (paper eq. SHS_map) in rad/m.
Because the average gradient over a square lenslet of width ``d`` equals
``(1/d) · [mean of φ on the right edge − mean of φ on the left edge]``
(likewise for y), each discretization uses a stencil of that form:

* ``S = 1`` (Fried): ``s_x = [(φ_{0,1} − φ_{0,0}) + (φ_{1,1} − φ_{1,0})] / (2d)``,
  the mean of the two edge differences (corners indexed [row, column]).
* ``S = "2+1"``: the edges are sampled at 3 points, trapezoid weights
  ``(1/4, 1/2, 1/4)``: ``s_x = Σ_r w_r (φ_{r,2} − φ_{r,0}) / d``.
* ``S >= 2`` pixels: the mean over the ``S × (S−1)`` horizontal neighbour
  differences inside the lenslet, divided by the pixel size ``h = d/S``.  It
  telescopes to ``s_x = (1/S) Σ_r (φ_{r,S−1} − φ_{r,0}) / ((S−1) h)``.

All three are exact for tilt, blind to piston, and converge to the continuous
average gradient as ``S`` grows (tests check all three).  The slope vector of
one frame is ``[s_x of the M valid lenslets, s_y of the M valid lenslets]``, the
lenslets in the telescope's order (:attr:`stgpao.geometry.Telescope.lenslet_index`:
row-major, or a subaperture map's numbering).

These are ``model="stencil"``, the paper's discretizations.  On the pixel
grids the telescoped stencil differences the first and last pixel-centre
columns, so it senses the gradient over the inner ``(S−1)/S`` of the lenslet
only, and it averages over the whole square, lit or not.

``model="lit"``: the gradient averaged over the lenslet's **lit** area, as a
physical centroid measures it (``s = ∫ I ∇φ / ∫ I`` with ``I`` the pupil
illumination inside the lenslet).  The phase between the nodes is the
bilinear interpolant of the node values; its gradient is averaged over the
lit sub-points of an ``n_q × n_q`` mid-point quadrature of the lenslet
(``n_q = 8 S`` on the pixel grids, 32 on the vertex grids; sub-points lie
on whole fractions of the node spacing, so on a fully lit lenslet the
quadrature integrates the bilinear interpolant exactly).  On a pixel grid a
lenslet's border half-pixels lie between its own nodes and its neighbour's,
so the lit stencil reaches one node beyond the lenslet: for a fully lit
lenslet ``(F' = S + 2``, node ``−1 … S`` relative to its first pixel)

    s_x = (1/d) Σ_r ω_r [ (φ_{r,S} + φ_{r,S−1})/2 − (φ_{r,0} + φ_{r,−1})/2 ],
    ω = (1/8, 7/8, 1, …, 1, 7/8, 1/8) / S,

the difference of the interpolated edge values ``φ(x1) − φ(x0)``,
integrated along the edge (rows ``−1 … S``; ``ω`` is the exact integral of
the piecewise-linear interpolant over ``[y0, y1]``).  That *interior* stencil
is the same in every fully lit lenslet whose neighbour nodes are in use
(the stationary part, covariance tables as for ``model="stencil"``).  The
others (*edge* lenslets: partly lit, or next to a lenslet without nodes) get
their own weights from the same quadrature, with the interpolation cell
moved onto the lenslet's own nodes where a neighbour node is missing (linear
extrapolation).  Every lit stencil is exact for tilt and blind to piston; on
the vertex grids (``S = 1``, ``"2+1"``) the interior lit stencil equals the
plain one, because their nodes already lie on the lenslet edges.

Which model to use: ``"lit"`` is right about an ideal lenslet (a sensor that
averages the exact gradient over the lit area; at S/N 100 the phase below the
node spacing still shows on large apertures), ``"stencil"`` is pessimistic
about it.  On a physical centre-of-gravity sensor (spot truncation, pixels),
operated against its flat-wavefront reference slopes, the stencil with the
gain measured on the turbulence matches the measured error, and ``"lit"`` is
too optimistic (docs/VALIDATION.md).

Measured edge rows (``edge_rows``, :class:`EdgeRows`): a partly lit lenslet's
centroid is not a stencil of the node phase but a response of its own (a
broader, truncated spot, light from its lit neighbour); measured on
calibration turbulence (:mod:`stgpao.endtoend.edge_response`) it replaces
those lenslets' rows of ``A``.  They stay edge rows of the covariance tables,
exactly as the lit model's.

Gain: the model slope is ``gain ×`` the average gradient (the sensor's optical
gain; 1 for an ideal sensor); every stencil carries the factor.

Noise (the slope-noise variance ``σ²`` is always the **mean** over the slopes;
with an S/N, ``σ² = mean(diag(A C Aᵀ)) / S/N²`` over the valid slopes):

* ``noise="uniform"``: every slope has the variance ``σ²``;
* ``noise="photon"``: a centroid's photon-noise variance goes as 1/(photons),
  so slope ``i`` of a lenslet with lit fraction ``f`` has ``σ² w_i`` with
  ``w ∝ 1/f`` normalised to ``mean(w) = 1`` (:attr:`ShackHartmann.noise_weights`).

Exposure averaging: with ``exposure_time = Δτ > 0`` a frame taken at ``t``
averages the slopes over ``[t, t + Δτ]`` with ``exposure_substeps`` equally
weighted mid-point sub-steps (frozen-flow motion inside the exposure).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .geometry import Discretization, PhaseGrid, Telescope
from .checks import check_choice, check_int, check_nonnegative, check_positive

__all__ = ["ShackHartmann", "EdgeRows", "save_edge_rows", "load_edge_rows", "slope_stencils", "WFS_MODELS", "WFS_NOISE"]

#: Slope models: the paper's stencils, or the gradient averaged over each lenslet's lit area.
WFS_MODELS = ("stencil", "lit")
#: Slope-noise distributions over the lenslets (the mean variance is σ² for both).
WFS_NOISE = ("uniform", "photon")


def slope_stencils(grid: PhaseGrid) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The x and y slope stencils of one lenslet, each ``(F, F)`` indexed [row, column], in 1/m.

    ``slope = Σ stencil[p] · φ(origin + p)`` (``model="stencil"``, unit gain).
    """
    F, d = grid.footprint, grid.telescope.pitch
    ax = np.zeros((F, F))
    if grid.kind == "fried":
        ax[:, 1], ax[:, 0] = 1 / (2 * d), -1 / (2 * d)
    elif grid.kind == "extended_fried":
        w = np.array([0.25, 0.5, 0.25])
        ax[:, 2], ax[:, 0] = w / d, -w / d
    else:
        S, h = F, grid.h
        ax[:, S - 1] = 1 / (S * (S - 1) * h)
        ax[:, 0] = -1 / (S * (S - 1) * h)
    ay = ax.T.copy()
    return ax, ay


def _quadrature_points(grid: PhaseGrid) -> int:
    """Mid-point sub-samples per lenslet side for the lit-area average."""
    return 8 * int(grid.S) if grid.kind == "pixel" else 32


def _lit_gradient_weights(
    grid: PhaseGrid,
    origins: NDArray[np.int64],
    lit: NDArray[np.float64],
    in_use: NDArray[np.bool_] | None,
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Quadrature of the bilinear interpolant's gradient over lit sub-points of lenslets.

    Parameters
    ----------
    grid : PhaseGrid
    origins : (L, 2)
        Lattice index (iy, ix) of each lenslet's first footprint node.
    lit : (L, n_q, n_q)
        Illumination weight of each sub-point (the pupil transmission, 0 … 1).
    in_use : (n_side, n_side) bool or None
        Nodes that exist; ``None``: an unbounded lattice (no cell is moved).

    Returns
    -------
    lenslet, node_y, node_x : (L · n_q² · 4,) int
        Lenslet and lattice node of each weight.
    wx, wy : float arrays
        Weights of ``∂φ/∂x`` and ``∂φ/∂y`` (1/m), summing per lenslet to the lit-area mean.
    moved : (L,) bool
        Lenslets where a cell was moved onto the lenslet's own nodes.
    """
    L, n_q = lit.shape[0], lit.shape[1]
    F, h = grid.footprint, grid.h
    d = grid.telescope.pitch
    u = (np.arange(n_q) + 0.5) / n_q * d  # sub-point offset from the lenslet corner (m)
    # lattice coordinate of a sub-point: node k sits at corner(origin) + (k − origin + node_offset) h
    f = u / h - grid.node_offset  # relative to the origin node, in node spacings
    fy = origins[:, 0, None, None] + f[None, :, None] + np.zeros((1, 1, n_q))
    fx = origins[:, 1, None, None] + np.zeros((1, n_q, 1)) + f[None, None, :]
    ky, kx = np.floor(fy).astype(np.intp), np.floor(fx).astype(np.intp)
    moved = np.zeros(L, dtype=bool)
    if in_use is not None:
        n = in_use.shape[0]
        ok = (ky >= 0) & (kx >= 0) & (ky + 1 < n) & (kx + 1 < n)
        cy, cx = np.clip(ky, 0, n - 2), np.clip(kx, 0, n - 2)
        ok &= in_use[cy, cx] & in_use[cy + 1, cx] & in_use[cy, cx + 1] & in_use[cy + 1, cx + 1]
        oy, ox = origins[:, 0, None, None], origins[:, 1, None, None]
        ky = np.where(ok, ky, np.clip(ky, oy, oy + F - 2))
        kx = np.where(ok, kx, np.clip(kx, ox, ox + F - 2))
        moved = ~np.all(ok | (lit == 0), axis=(1, 2))
    ty, tx = fy - ky, fx - kx
    norm = lit / lit.sum(axis=(1, 2), keepdims=True)  # lit-area mean
    lens = np.broadcast_to(np.arange(L)[:, None, None], lit.shape)
    # bilinear φ = Σ over the cell corners (dy, dx) of (dy ? ty : 1−ty)(dx ? tx : 1−tx) φ[ky+dy, kx+dx]
    parts = []
    for dy in (0, 1):
        for dx in (0, 1):
            by = ty if dy else 1 - ty
            bx = tx if dx else 1 - tx
            gx = (1 if dx else -1) * by / h  # ∂/∂x of the corner's basis function
            gy = (1 if dy else -1) * bx / h
            parts.append((lens, ky + dy, kx + dx, norm * gx, norm * gy))
    cat = lambda i: np.concatenate([np.ravel(p[i]) for p in parts])  # noqa: E731
    return cat(0), cat(1), cat(2), cat(3), cat(4), moved


@dataclass(frozen=True)
class EdgeRows:
    """Measured slope responses of some lenslets, replacing their rows of the sensor operator ``A``.

    A partly lit lenslet's centroid is not the stencil's (nor the lit area's)
    average gradient: its diffraction pattern is broader, the detector field
    cuts it, and light from its lit neighbour reaches its pixels.  Its
    response to the phase at the nodes around it is therefore *measured*
    (e.g. :func:`stgpao.endtoend.edge_response.measure_edge_rows`: the
    least-squares response of the physical sensor to the node phase on
    calibration turbulence) and used as its row of ``A``.

    Attributes
    ----------
    lenslets : (n_e,) int
        Valid-lenslet indices (0 … M−1) whose rows are replaced, distinct.
    rows : sparse (2 n_e, n_nodes)
        Their x rows then their y rows, in the order of ``lenslets``:
        slope (rad/m) per node phase (rad).  Absolute: the sensor's ``gain``
        does not scale them (they were measured with their own gain).
    source : str
        How the rows were obtained (recorded in result files).
    """

    lenslets: NDArray[np.intp]
    rows: sp.csr_matrix
    source: str = "measured"


def _check_edge_rows(e: EdgeRows, n_valid: int, n_nodes: int) -> EdgeRows:
    if not isinstance(e, EdgeRows):
        raise ValueError(f"edge_rows must be an EdgeRows (lenslets, rows) or None, got {type(e).__name__}")
    lens = np.asarray(e.lenslets)
    if lens.ndim != 1 or lens.size == 0 or not np.issubdtype(lens.dtype, np.integer):
        raise ValueError(f"edge_rows.lenslets must be a non-empty 1-D integer array, got shape {lens.shape}")
    if lens.min() < 0 or lens.max() >= n_valid or np.unique(lens).size != lens.size:
        raise ValueError(f"edge_rows.lenslets must be distinct valid-lenslet indices in [0, {n_valid}), got {lens}")
    rows = sp.csr_matrix(e.rows, dtype=float)
    if rows.shape != (2 * lens.size, n_nodes):
        raise ValueError(
            f"edge_rows.rows must be (2 × {lens.size} lenslets, {n_nodes} nodes) = {(2 * lens.size, n_nodes)}, got {rows.shape}"
        )
    if not np.all(np.isfinite(rows.data)):
        raise ValueError("edge_rows.rows must be finite")
    return EdgeRows(lens.astype(np.intp), rows, str(e.source))


#: ``(units, description)`` of the datasets of an edge-rows file (:func:`save_edge_rows`).
EDGE_ROWS_DATASETS = {
    "lenslets": ("1", "(n_e,) valid-lenslet indices whose rows of A are replaced"),
    "row": ("1", "(nnz,) row of each weight: 0 … n_e − 1 the x slopes of `lenslets`, n_e … 2 n_e − 1 their y slopes"),
    "node": ("1", "(nnz,) node of each weight, in the sensor grid's node order"),
    "weight": ("(rad/m) / rad", "(nnz,) slope per node phase"),
}


def save_edge_rows(path, rows: EdgeRows, config: dict) -> None:
    """Write ``rows`` to HDF5 (:data:`EDGE_ROWS_DATASETS`; ``n_nodes`` and ``source`` as attributes) with ``config``."""
    from .files import write_hdf5

    R = rows.rows.tocoo()
    data = {
        "lenslets": rows.lenslets.astype(np.int64),
        "row": R.row.astype(np.int64),
        "node": R.col.astype(np.int64),
        "weight": R.data,
        "n_nodes": int(R.shape[1]),
        "source": rows.source,
    }
    write_hdf5(path, data, config, describe=EDGE_ROWS_DATASETS)


def load_edge_rows(path) -> EdgeRows:
    """Read an :class:`EdgeRows` written by :func:`save_edge_rows` (checked against a sensor when it is used)."""
    from pathlib import Path

    from .files import read_hdf5

    if not Path(path).is_file():
        raise ValueError(f"edge_rows file {str(path)!r} does not exist (an HDF5 file written by save_edge_rows)")
    try:
        d = read_hdf5(path)
        lens = np.asarray(d["lenslets"], dtype=np.intp)
        R = sp.csr_matrix((np.asarray(d["weight"], dtype=float), (d["row"], d["node"])), shape=(2 * lens.size, int(d["n_nodes"])))
        source = str(d.get("source", "file"))
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"edge_rows file {str(path)!r} is not an edge-rows file: {exc}") from None
    return EdgeRows(lens, R, f"{source} ({path})")


class ShackHartmann:
    """Linear Shack–Hartmann sensor model on a discretization ``S``.

    Parameters
    ----------
    telescope : Telescope
    S : 1, "2+1" or int >= 2
        Discretization of the phase (see :mod:`stgpao.geometry`).
    exposure_time : float
        Exposure ``Δτ`` in seconds over which slopes are averaged (0: instantaneous).
    exposure_substeps : int
        Number of mid-point sub-steps that sample the exposure (>= 1).
    model : "stencil" or "lit"
        Slope model: the paper's stencil over the lenslet square, or the
        gradient averaged over the lenslet's lit area (module docstring).
    noise : "uniform" or "photon"
        How the (mean) slope-noise variance is shared among the slopes:
        equally, or in proportion to 1/lit fraction (photon noise).
    gain : float
        Optical gain (> 0): model slopes are ``gain ×`` the average gradient.
    edge_rows : EdgeRows, optional
        Measured responses that replace the rows of some lenslets (the partly
        lit ones): they become edge lenslets with their own rows
        (:class:`EdgeRows`); the others keep the model's stencil.
    """

    def __init__(
        self,
        telescope: Telescope,
        S: Discretization = 4,
        exposure_time: float = 0.0,
        exposure_substeps: int = 1,
        model: str = "stencil",
        noise: str = "uniform",
        gain: float = 1.0,
        edge_rows: "EdgeRows | None" = None,
    ) -> None:
        self.telescope = telescope
        self.grid = PhaseGrid(telescope, S)
        self.S = self.grid.S
        self.exposure_time = check_nonnegative("exposure_time", exposure_time)
        self.exposure_substeps = check_int("exposure_substeps", exposure_substeps, 1)
        self.model = check_choice("wfs model", model, WFS_MODELS)
        self.noise = check_choice("wfs noise", noise, WFS_NOISE)
        self.gain = check_positive("wfs gain", gain)
        if self.model == "stencil":
            ax, ay = slope_stencils(self.grid)
            self.stencil_shift = 0
        else:
            ax, ay = self._interior_lit_stencils()
        #: The stationary stencils ``(F', F')``: ``slope = Σ stencil[p] φ(origin − stencil_shift + p)`` (1/m, gain included).
        self.stencil_x, self.stencil_y = self.gain * ax, self.gain * ay
        self.edge_rows = None if edge_rows is None else _check_edge_rows(edge_rows, self.telescope.n_valid, self.grid.n_nodes)
        if self.model == "lit" or self.noise == "photon":
            dark = np.nonzero(self.lit_fraction <= 0)[0]
            if dark.size:
                raise ValueError(
                    f"subapertures {dark[:10].tolist()} (slope-vector indices) receive no light from the pupil, "
                    f"which wfs model={self.model!r} / noise={self.noise!r} need: mark them −1 in the subaperture "
                    "map, or use model='stencil' with noise='uniform'"
                )

    def __repr__(self) -> str:
        """Two or three lines: lenslets and slopes, the discretization and the noise model."""
        n = self.telescope.n_lenslets
        lines = [
            f"ShackHartmann: {self.n_lenslets} valid lenslets of {n}×{n} (pitch {self.telescope.pitch:.3g} m), "
            f"{self.n_slopes} slopes (x then y, rad/m)",
            f"  model {self.model!r} at S = {self.S} ({self.grid.n_nodes} phase nodes, spacing {self.grid.h * 1e3:.3g} mm), "
            f"noise {self.noise!r}, gain {self.gain:g}",
        ]
        extra = []
        if self.exposure_time:
            extra.append(f"exposure {self.exposure_time * 1e3:.3g} ms in {self.exposure_substeps} steps")
        if self.edge_rows is not None:
            extra.append("measured edge-lenslet rows")
        if extra:
            lines.append("  " + ", ".join(extra))
        return "\n".join(lines)

    # ---------------------------------------------------------------- lit model
    def _interior_lit_stencils(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        g = self.grid
        shift = 1 if g.kind == "pixel" else 0
        self.stencil_shift = shift
        n_q = _quadrature_points(g)
        F2 = g.footprint + 2 * shift
        lens, ny, nx, wx, wy, _ = _lit_gradient_weights(g, np.array([[shift, shift]]), np.ones((1, n_q, n_q)), None)
        ax, ay = np.zeros((F2, F2)), np.zeros((F2, F2))
        np.add.at(ax, (ny, nx), wx)
        np.add.at(ay, (ny, nx), wy)
        ax[np.abs(ax) < 1e-13 * np.abs(ax).max()] = 0.0
        ay[np.abs(ay) < 1e-13 * np.abs(ay).max()] = 0.0
        return ax, ay

    @cached_property
    def _lit_rows(self) -> tuple[sp.csr_matrix, NDArray[np.bool_]]:
        """Lit-area rows of ``A`` for every lenslet (unit gain) and which lenslets are edge lenslets."""
        g, tel = self.grid, self.telescope
        n_q = _quadrature_points(g)
        d, D = tel.pitch, tel.diameter
        li = tel.lenslet_index
        u = (np.arange(n_q) + 0.5) / n_q * d
        x = -D / 2 + li[:, 1, None, None] * d + u[None, None, :]
        y = -D / 2 + li[:, 0, None, None] * d + u[None, :, None]
        lit = tel.transmission(x + 0 * y, y + 0 * x)
        lens, ny, nx, wx, wy, moved = _lit_gradient_weights(g, g.lenslet_origins(), lit, g.mask)
        node_id = -np.ones((g.n_side, g.n_side), dtype=np.int64)
        node_id[g.node_index[:, 0], g.node_index[:, 1]] = np.arange(g.n_nodes)
        keep = (wx != 0) | (wy != 0)
        cols = node_id[ny[keep], nx[keep]]
        if np.any(cols < 0):
            raise RuntimeError("internal error: a lit-stencil node is outside the phase grid")
        M = li.shape[0]
        r = lens[keep]
        A = sp.csr_matrix(
            (np.concatenate([wx[keep], wy[keep]]), (np.concatenate([r, r + M]), np.concatenate([cols, cols]))),
            shape=(2 * M, g.n_nodes),
        )
        A.sum_duplicates()
        edge = moved | (lit.min(axis=(1, 2)) < 1)
        return A, edge

    # -------------------------------------------------------------- properties
    @property
    def n_lenslets(self) -> int:
        """Valid subapertures ``M``."""
        return self.telescope.n_valid

    @property
    def n_slopes(self) -> int:
        """Slopes per frame, ``2M``."""
        return 2 * self.telescope.n_valid

    @cached_property
    def edge_lenslets(self) -> NDArray[np.intp]:
        """Lenslets whose row of ``A`` is not the stationary stencil: ``model="lit"``'s edge lenslets and those of ``edge_rows``."""
        e = np.zeros(0, dtype=np.intp) if self.model == "stencil" else np.nonzero(self._lit_rows[1])[0]
        if self.edge_rows is not None:
            e = np.union1d(e, self.edge_rows.lenslets)
        return np.asarray(e, dtype=np.intp)

    @property
    def edge_slopes(self) -> NDArray[np.intp]:
        """Indices into a frame's slope vector of the edge lenslets' slopes, ``[x …, y …]``."""
        e = self.edge_lenslets
        return np.concatenate([e, e + self.n_lenslets])

    @cached_property
    def edge_operator(self) -> sp.csr_matrix:
        """The edge slopes' rows of ``A`` (``len(edge_slopes)`` × n_nodes, gain included), 1/m."""
        return self.operator[self.edge_slopes].tocsr()

    @cached_property
    def lit_fraction(self) -> NDArray[np.float64]:
        """Illuminated fraction of each valid lenslet (M,), from :attr:`Telescope.illuminated_fraction`."""
        li = self.telescope.lenslet_index
        return np.asarray(self.telescope.illuminated_fraction[li[:, 0], li[:, 1]], dtype=float)

    @cached_property
    def noise_weights(self) -> NDArray[np.float64]:
        """Relative slope-noise variance per slope (2M,), mean 1: ones, or ∝ 1/lit fraction for ``"photon"``."""
        if self.noise == "uniform":
            return np.ones(self.n_slopes)
        w = np.tile(1.0 / self.lit_fraction, 2)
        return w / w.mean()

    def slope_noise_variance(self, noise_variance: float | NDArray) -> NDArray[np.float64]:
        """Per-slope noise variances (2M,) for a mean ``σ²`` (float), or a checked per-slope vector (rad²/m²)."""
        v = np.asarray(noise_variance, dtype=float)
        if v.ndim == 0:
            return check_positive("noise_variance", float(v)) * self.noise_weights
        if v.shape != (self.n_slopes,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
            raise ValueError(
                f"noise_variance must be a float > 0 (the mean σ², rad²/m²) or {self.n_slopes} per-slope "
                f"variances > 0, got shape {v.shape}"
            )
        return v

    @property
    def exposure_offsets(self) -> NDArray[np.float64]:
        """Sub-step times (s) within one exposure, relative to the frame time."""
        if self.exposure_time == 0.0:
            return np.zeros(1)
        n = self.exposure_substeps
        return (np.arange(n) + 0.5) / n * self.exposure_time

    @cached_property
    def operator(self) -> sp.csr_matrix:
        """Sparse ``A`` (2M × n_nodes): instantaneous slopes (rad/m) from phase (rad) at the nodes."""
        A = self._model_operator()
        if self.edge_rows is None:
            return A
        M, lens = self.n_lenslets, self.edge_rows.lenslets
        keep = np.ones(2 * M)
        keep[np.concatenate([lens, lens + M])] = 0.0
        put = sp.csr_matrix(
            (np.ones(2 * lens.size), (np.concatenate([lens, lens + M]), np.arange(2 * lens.size))), shape=(2 * M, 2 * lens.size)
        )
        return (sp.diags(keep) @ A + put @ self.edge_rows.rows).tocsr()

    def _model_operator(self) -> sp.csr_matrix:
        if self.model == "lit":
            return (self.gain * self._lit_rows[0]).tocsr()
        g = self.grid
        node_id = -np.ones((g.n_side, g.n_side), dtype=np.int64)
        node_id[g.node_index[:, 0], g.node_index[:, 1]] = np.arange(g.n_nodes)
        origins = g.lenslet_origins()
        M = origins.shape[0]
        rows, cols, vals = [], [], []
        for k, stencil in enumerate((self.stencil_x, self.stencil_y)):
            py, px = np.nonzero(stencil)
            w = stencil[py, px]
            r = np.repeat(np.arange(M) + k * M, len(w))
            c = node_id[origins[:, 0:1] + py[None, :], origins[:, 1:2] + px[None, :]].ravel()
            rows.append(r)
            cols.append(c)
            vals.append(np.tile(w, M))
        rows_, cols_ = np.concatenate(rows), np.concatenate(cols)
        if np.any(cols_ < 0):  # cannot happen: every lenslet's footprint is in the grid
            raise RuntimeError("internal error: a stencil node is outside the phase grid")
        return sp.csr_matrix((np.concatenate(vals), (rows_, cols_)), shape=(2 * M, g.n_nodes))

    def slopes(self, phase: NDArray) -> NDArray[np.float64]:
        """Noise-free slopes of phase vector(s) ``(..., n_nodes)`` → ``(..., 2M)``."""
        phase = np.asarray(phase, dtype=np.float64)
        if phase.shape[-1] != self.grid.n_nodes:
            raise ValueError(f"phase must have {self.grid.n_nodes} nodes on its last axis, got {phase.shape}")
        flat = phase.reshape(-1, phase.shape[-1])
        out = (self.operator @ flat.T).T
        return out.reshape(phase.shape[:-1] + (self.n_slopes,))

    def to_dict(self) -> dict:
        return {
            "S": self.S,
            "exposure_time": self.exposure_time,
            "exposure_substeps": self.exposure_substeps,
            "model": self.model,
            "noise": self.noise,
            "gain": self.gain,
            "edge_rows": None
            if self.edge_rows is None
            else {"lenslets": self.edge_rows.lenslets.tolist(), "source": self.edge_rows.source},
        }
