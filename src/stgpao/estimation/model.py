"""Model slope cross-covariance tables of one frozen-flow layer, for the fit.

For a single von Kármán layer of unit Cn² weight, Fried parameter 1 m and
wind velocity ``v`` (``ψ(x, t) = φ(x + v t)``), the covariance of slopes
``α`` at lenslet ``u + Δ``, frame ``t + τ`` and ``β`` at ``u``, ``t`` is

    T_αβ(Δ, τ; v) = Σ_q X_αβ[q] c(|h (stride Δ + q) + τ v|),

``X_αβ`` the cross-correlation of the sensor's two slope stencils
(the sensor's stationary stencils ``stencil_x``, ``stencil_y``, gain
included), ``h`` the node spacing; exposure
averaging (:attr:`ShackHartmann.exposure_offsets`) averages it over sub-step
lag differences.  These are the tables of
:meth:`stgpao.covariance.CovarianceTables.slope_slope` for a one-layer
:class:`~stgpao.kernels.FrozenFlowKernel` (a test checks it), evaluated for
all fit lags at once on just the node offsets the stencils reach.  A real
atmosphere is ``r0^(-5/3) Σ_l w_l T(·; v_l)`` plus the noise ``σ²`` at zero
lag and zero displacement on ``xx`` and ``yy``: linear in everything but the
velocities (and ``L0``), which is what the fit exploits.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.signal import correlate2d

from ..atmosphere import von_karman_covariance
from ..wfs import ShackHartmann
from .empirical import PAIRS

__all__ = ["LayerTables", "Solution", "summarise", "direction_deg"]


@dataclass
class Solution:
    """A set of fitted layers: velocities ``vel`` (K, 2) m/s, table amplitudes ``a`` (``w_l r0^(-5/3)``, r0 in m),
    the outer scale ``L0`` (m) and the weighted table residual ``cost`` of the fit that gave them."""

    vel: NDArray[np.float64]
    a: NDArray[np.float64]
    L0: float
    cost: float


def summarise(sol: Solution) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """(r0, fractions, velocities) of a solution, layers with zero amplitude dropped."""
    a = np.maximum(sol.a, 0.0)
    total = float(a.sum())
    if total <= 0:
        raise ValueError("the fit found no turbulence in the telemetry (all layer amplitudes are zero)")
    return total ** (-3 / 5), a / total, sol.vel


def direction_deg(v: NDArray[np.float64]) -> float:
    """Direction (deg, in [0, 360)) of a wind vector ``v = (v_x, v_y)`` (m/s), in the configuration's convention."""
    return float(np.degrees(np.arctan2(v[1], v[0])) % 360.0)


#: Memory (bytes) of the tables :class:`LayerTables` keeps for velocities asked for again.
_CACHE_BYTES = 64 * 2**20


class LayerTables:
    """Single-layer model tables for one sensor model at fixed frame lags.

    Parameters
    ----------
    wfs : ShackHartmann
        The sensor model the telemetry is interpreted with.
    lags : sequence of int
        Frame lags ``τ >= 0``.
    dt : float
        Frame period (s).
    max_displacement : int, optional
        Tabulate only ``|Δi|, |Δj| <= max_displacement`` lenslets (the cost
        goes as its square); default all.
    """

    def __init__(
        self, wfs: ShackHartmann, lags: "list[int] | NDArray[np.int64]", dt: float, max_displacement: int | None = None
    ) -> None:
        self.wfs = wfs
        self.lags = np.asarray(lags, dtype=np.int64)
        self.dt = float(dt)
        g = wfs.grid
        N = wfs.telescope.n_lenslets
        #: Largest lenslet displacement |Δi|, |Δj| tabulated (default all, N − 1): tables are (2D+1, 2D+1).
        self.D = N - 1 if max_displacement is None else max(0, min(int(max_displacement), N - 1))
        self.N = self.D + 1  # the tables are those of an (D+1)-wide grid: the centre window of the full ones
        # the stationary stencils may reach beyond the lenslet's own nodes (side F' >= footprint); the
        # common shift of their origin cancels in slope–slope covariances
        self.h, self.stride, self.F = g.h, g.stride, int(wfs.stencil_x.shape[0])
        self.R = self.stride * (self.N - 1) + self.F - 1  # node offsets the tables reach
        st = {"x": wfs.stencil_x, "y": wfs.stencil_y}
        # X_ab[q + F − 1] = Σ_{p − p' = q} st_a[p] st_b[p']
        self.xcorr = {ab: correlate2d(st[ab[0]], st[ab[1]], mode="full") for ab in PAIRS}
        # (Q², 4): the four cross-correlations as columns, for one product per lag with the kernel's windows
        self._xcorr_columns = np.stack([self.xcorr[ab].ravel() for ab in PAIRS], axis=1)
        e = wfs.exposure_offsets
        pairs: dict[float, float] = {}
        for a in e:
            for b in e:
                k = round(float(a - b), 12)
                pairs[k] = pairs.get(k, 0.0) + 1.0 / len(e) ** 2
        self.exposure = list(pairs.items())
        n = np.arange(-self.R, self.R + 1) * self.h
        self._dx = n[None, :]
        self._dy = n[:, None]
        # the fit asks for the same velocities again (calibrations, replicas, the first steps of refits): keep
        # the latest tables, up to _CACHE_BYTES
        self._cache: dict[tuple[float, float, float], NDArray[np.float64]] = {}
        self._cache_entries = max(1, _CACHE_BYTES // (self.lags.size * 4 * (2 * self.N - 1) ** 2 * 8))

    def tables(self, velocity: "NDArray[np.float64] | tuple[float, float]", L0: float) -> NDArray[np.float64]:
        """``T_αβ(Δ, τ; v)`` at the lags, ``(L, 4, 2D+1, 2D+1)`` in rad²/m² for ``r0 = 1 m``, unit weight.

        Indexed ``[D + Δi, D + Δj]`` (``D = max_displacement``; with the default the full ``(2N−1)²`` tables).
        Read-only: the tables of recent velocities are kept and shared (copy before changing them).
        """
        vx, vy = float(velocity[0]), float(velocity[1])
        key = (vx, vy, float(L0))
        hit = self._cache.get(key)
        if hit is None:
            hit = self._tables(vx, vy, float(L0))
            hit.flags.writeable = False  # shared by every caller
            if len(self._cache) >= self._cache_entries:
                self._cache.pop(next(iter(self._cache)))  # the oldest
            self._cache[key] = hit
        return hit

    def _tables(self, vx: float, vy: float, L0: float) -> NDArray[np.float64]:
        N, s, F = self.N, self.stride, self.F
        W = 2 * N - 1
        Q = 2 * F - 1
        out = np.zeros((self.lags.size, W * W, 4))
        for de, w in self.exposure:
            taus = self.lags * self.dt + de
            for k, tau in enumerate(taus):
                # radii of the node lattice shifted by τ v: a square root of a broadcast sum (cheaper than hypot)
                r = np.sqrt((self._dx + tau * vx) ** 2 + (self._dy + tau * vy) ** 2)
                K = von_karman_covariance(r, 1.0, L0, tabulated=True)
                # windows K[s Δ + q] for every displacement Δ (W × W) and stencil offset q (Q × Q): a strided view
                st = K.strides
                win = np.lib.stride_tricks.as_strided(K, shape=(W, W, Q, Q), strides=(s * st[0], s * st[1], st[0], st[1]))
                out[k] += w * (win.reshape(W * W, Q * Q) @ self._xcorr_columns)
        return np.ascontiguousarray(out.reshape(self.lags.size, W, W, 4).transpose(0, 3, 1, 2))
