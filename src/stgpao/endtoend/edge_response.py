"""Measured slope responses of the partly lit lenslets (``wfs.edge = "measured"``).

On the physical sensor the centroid of a partly lit lenslet is neither the
stencil's average gradient over the lenslet square nor the lit area's: the
lit part diffracts into a broader spot that the detector field cuts, and the
lit neighbour's light reaches its pixels.  With the stencil model the 52
partly lit lenslets of the paper's system leave 14 % of their slope variance
unexplained (1.3 % on the fully lit ones), almost all of it in the slope
*normal* to the pupil rim; a linear function of the phase at the nodes
around each lenslet explains all but 1.3 % of it (docs/VALIDATION.md).  So
the error is a wrong linear response, not noise.

:func:`measure_edge_rows` estimates that response the way a sensor is
characterised with its optical model: the least-squares regression of the
sensor's noise-free slopes on the node phase, on *calibration* turbulence
(screens independent of any telemetry it is later used on, at the same
seeing), over the nodes within ``radius`` pitches of the lenslet centre.
The result is an :class:`~stgpao.wfs.EdgeRows` that replaces those lenslets'
rows of the sensor operator; the fully lit lenslets keep the stencil and the
scalar gain, so the covariance tables stay stationary and only the edge rows
are gathered (:mod:`stgpao.covariance`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from ..checks import check_nonnegative, check_positive
from ..wfs import EdgeRows, ShackHartmann

__all__ = ["measure_edge_rows", "partly_lit_lenslets"]


def partly_lit_lenslets(wfs: ShackHartmann, threshold: float = 0.999) -> NDArray[np.intp]:
    """Valid lenslets whose lit fraction is below ``threshold`` (the pupil-edge lenslets)."""
    return np.nonzero(wfs.lit_fraction < threshold)[0].astype(np.intp)


def measure_edge_rows(
    wfs: ShackHartmann,
    slopes: NDArray[np.float64],
    phase_nodes: NDArray[np.float64],
    lenslets: NDArray[np.intp] | None = None,
    radius: float = 0.75,
    ridge: float = 1e-3,
) -> EdgeRows:
    """Least-squares slope response of ``lenslets`` to the node phase on calibration turbulence.

    Parameters
    ----------
    wfs : ShackHartmann
        The sensor model whose operator the rows will join (its grid and
        lenslets; its own rows, ``wfs.operator``, are the ridge's prior).
    slopes : (T, 2M)
        Noise-free calibrated slopes of the physical sensor (rad/m).
    phase_nodes : (T, n_nodes)
        The calibration phase at the model's nodes (rad), same frames.
    lenslets : (n_e,) int, optional
        Lenslets to measure; default the partly lit ones (:func:`partly_lit_lenslets`).
    radius : float
        Half-width, in lenslet pitches, of the square of nodes around the
        lenslet centre that a row may use (0.75: the lenslet and half a pitch
        of its neighbours).
    ridge : float
        Tikhonov weight toward ``wfs``'s own row, relative to the mean
        diagonal of the normal matrix (regularises a short calibration).

    Returns
    -------
    EdgeRows
        Piston-free rows (each sums to zero), slope (rad/m) per node phase (rad).
    """
    slopes = np.asarray(slopes, dtype=float)
    phase_nodes = np.asarray(phase_nodes, dtype=float)
    M, n = wfs.n_lenslets, wfs.grid.n_nodes
    if slopes.ndim != 2 or slopes.shape[1] != 2 * M:
        raise ValueError(f"slopes must be (frames, {2 * M}), got {slopes.shape}")
    if phase_nodes.shape != (slopes.shape[0], n):
        raise ValueError(f"phase_nodes must be ({slopes.shape[0]}, {n}) (frames, nodes), got {phase_nodes.shape}")
    check_positive("radius", radius)
    check_nonnegative("ridge", ridge)
    lens = partly_lit_lenslets(wfs) if lenslets is None else np.asarray(lenslets, dtype=np.intp)
    tel, xy = wfs.telescope, wfs.grid.xy
    li = tel.lenslet_index
    d, D = tel.pitch, tel.diameter
    centres = np.stack([-D / 2 + (li[:, 1] + 0.5) * d, -D / 2 + (li[:, 0] + 0.5) * d], axis=1)
    A0 = wfs.operator.tocsr()
    y_all = slopes - slopes.mean(axis=0)
    ph = phase_nodes - phase_nodes.mean(axis=0)
    rows, cols, vals = [], [], []
    for k, e in enumerate(lens):
        near = np.nonzero(np.all(np.abs(xy - centres[e]) <= radius * d + 1e-9, axis=1))[0]
        X = ph[:, near] - ph[:, near].mean(axis=1, keepdims=True)  # local piston removed
        G = X.T @ X
        scale = float(np.trace(G)) / len(near)
        lam = ridge * scale
        # X is blind to the constant vector (local piston removed): fix that direction, it is removed below
        G = G + lam * np.eye(len(near)) + scale / len(near)
        for ax in (0, 1):
            s = e + ax * M
            prior = A0[s].toarray().ravel()[near]
            b = np.linalg.solve(G, X.T @ y_all[:, s] + lam * prior)
            b -= b.mean()  # Σ b (x − x̄) = Σ (b − b̄) x: blind to piston
            rows.append(np.full(len(near), k + ax * lens.size))
            cols.append(near)
            vals.append(b)
    R = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(2 * lens.size, n))
    return EdgeRows(lens, R, source=f"regression on {slopes.shape[0]} calibration frames, radius {radius:g} d")
