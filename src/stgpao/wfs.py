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
one frame is ``[s_x of the M valid lenslets, s_y of the M valid lenslets]``.

Exposure averaging: with ``exposure_time = Δτ > 0`` a frame taken at ``t``
averages the slopes over ``[t, t + Δτ]`` with ``exposure_substeps`` equally
weighted mid-point sub-steps (frozen-flow motion inside the exposure).
"""

from __future__ import annotations

from functools import cached_property

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .geometry import Discretization, PhaseGrid, Telescope
from .checks import check_int, check_nonnegative

__all__ = ["ShackHartmann", "slope_stencils"]


def slope_stencils(grid: PhaseGrid) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The x and y slope stencils of one lenslet, each ``(F, F)`` indexed [row, column], in 1/m.

    ``slope = Σ stencil[p] · φ(origin + p)``.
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
    """

    def __init__(
        self,
        telescope: Telescope,
        S: Discretization = 4,
        exposure_time: float = 0.0,
        exposure_substeps: int = 1,
    ) -> None:
        self.telescope = telescope
        self.grid = PhaseGrid(telescope, S)
        self.S = self.grid.S
        self.exposure_time = check_nonnegative("exposure_time", exposure_time)
        self.exposure_substeps = check_int("exposure_substeps", exposure_substeps, 1)
        self.stencil_x, self.stencil_y = slope_stencils(self.grid)

    @property
    def n_lenslets(self) -> int:
        """Valid subapertures ``M``."""
        return self.telescope.n_valid

    @property
    def n_slopes(self) -> int:
        """Slopes per frame, ``2M``."""
        return 2 * self.telescope.n_valid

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
        }
