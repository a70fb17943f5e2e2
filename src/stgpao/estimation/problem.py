"""The table problem of the telemetry fit and its calibration.

:class:`TableProblem` is the weighted variable-projection least squares on one set of measured tables (method
steps 2–3 of ``docs/telemetry-fit.md``): for given velocities the layer amplitudes and the per-(lag, pair)
constants are a non-negative linear least-squares problem; :func:`refine_velocities` adjusts the velocities
(and ``L0``) with :func:`scipy.optimize.least_squares`, :func:`refine_slow` the slow layers' velocities only.
:class:`Calibration` sets r0 and the noise of a solution from the same tables (:mod:`.noise`).
:class:`TableData` holds what every stage of the fit shares: the model tables, the measured tables and their
pair counts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares, nnls

from .criterion import DM_DELAY, DM_LAGS
from .model import LayerTables, Solution
from .noise import noise_from_tables, r0_scale

__all__ = [
    "HIGHPASS_LENSLETS",
    "MAX_SPEED",
    "GREEDY_NFEV",
    "FINAL_NFEV",
    "SLOW_REFIT_PITCHES",
    "HighPass",
    "TableProblem",
    "TableData",
    "Calibration",
    "refine_velocities",
    "slow_layers",
    "refine_slow",
    "cropper",
]

#: Width (lenslets) of the Gaussian whose smoothing is subtracted from measured and model tables alike: the
#: smooth large-scale part of a few seconds of tables is dominated by the sampling error of the few
#: large-scale modes they hold; the winds are in the sharp peaks. ``None``: no high-pass.
HIGHPASS_LENSLETS: float | None = 3.0


class HighPass:
    """The linear high-pass applied to measured and model tables alike (``HIGHPASS_LENSLETS``).

    Each table (lag, pair) minus its normalised Gaussian smoothing over the entries with enough pairs;
    the zero-lag, zero-displacement ``xx`` and ``yy`` entries (where the white noise is) are first replaced
    by the mean of their four neighbours, so no noise enters the filtered tables.
    """

    def __init__(self, ok: NDArray[np.bool_], i0: int | None, sigma: float | None) -> None:
        from scipy.ndimage import gaussian_filter

        self.ok, self.i0, self.sigma = ok.astype(float), i0, sigma
        self._g = lambda a: gaussian_filter(a, sigma, axes=(-2, -1), mode="constant", truncate=3.0)
        if sigma is not None:
            self.norm = np.maximum(self._g(self.ok), 1e-12)

    def __call__(self, tab: NDArray[np.float64]) -> NDArray[np.float64]:
        if self.sigma is None:
            return tab
        t = tab.copy()
        W = t.shape[-1]
        c = (W - 1) // 2
        if self.i0 is not None and W >= 3:
            for p in (0, 3):
                t[self.i0, p, c, c] = 0.25 * (
                    t[self.i0, p, c - 1, c] + t[self.i0, p, c + 1, c] + t[self.i0, p, c, c - 1] + t[self.i0, p, c, c + 1]
                )
        m = self.ok[:, None]
        return t - self._g(t * m) / self.norm[:, None]


class TableProblem:
    """Weighted variable-projection least squares on one set of measured tables (high-passed, :class:`HighPass`)."""

    def __init__(self, model: LayerTables, measured: NDArray[np.float64], counts: NDArray[np.float64], min_pairs: float) -> None:
        self.model = model
        L, _, W, _ = measured.shape
        N = (W + 1) // 2
        ok = counts >= min_pairs
        use = np.broadcast_to(ok[:, None], measured.shape).copy()
        i0 = int(np.nonzero(model.lags == 0)[0][0]) if np.any(model.lags == 0) else None
        if i0 is not None:  # the noise lives only here: leave it to the noise estimate
            use[i0, 0, N - 1, N - 1] = False
            use[i0, 3, N - 1, N - 1] = False
        self.use = use
        self.filt = HighPass(ok, i0, HIGHPASS_LENSLETS)
        w = np.sqrt(np.broadcast_to(counts[:, None], measured.shape))[use]
        self.w = w
        self.y = self.filt(measured)[use] * w
        # block id (lag, pair) of each residual, for the constants
        blk = np.broadcast_to(np.arange(L * 4).reshape(L, 4)[:, :, None, None], measured.shape)[use]
        self.blk = blk
        self.nblk = L * 4
        self.w2sum = np.bincount(blk, weights=w * w, minlength=self.nblk)
        self._cache: dict[tuple[float, ...], NDArray[np.float64]] = {}

    def column(self, v: NDArray[np.float64], L0: float) -> NDArray[np.float64]:
        """Weighted model column of one layer (unit amplitude) on the residual entries."""
        return self._columns(v, L0)[0]

    def _columns(self, v: NDArray[np.float64], L0: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        key = (round(float(v[0]), 12), round(float(v[1]), 12), round(float(L0), 12))
        if key not in self._cache:
            if len(self._cache) > 256:
                self._cache.clear()
            col = self.filt(self.model.tables(v, L0))[self.use] * self.w
            self._cache[key] = (col, self._project(col[:, None])[:, 0])
        return self._cache[key]

    def _project(self, A: NDArray[np.float64]) -> NDArray[np.float64]:
        """Remove the weighted constant of each (lag, pair) block from the columns of ``A`` (weights already applied)."""
        coef = np.stack([np.bincount(self.blk, weights=A[:, j] * self.w, minlength=self.nblk) for j in range(A.shape[1])], 1)
        coef /= np.maximum(self.w2sum, 1e-300)[:, None]
        return A - coef[self.blk] * self.w[:, None]

    @cached_property
    def y_projected(self) -> NDArray[np.float64]:
        return self._project(self.y[:, None])[:, 0]

    def solve(self, vel: NDArray[np.float64], L0: float) -> tuple[NDArray[np.float64], NDArray[np.float64], None]:
        """Amplitudes ``a_l >= 0`` and the residual vector for velocities ``vel`` (K, 2), constants projected out."""
        yp = self.y_projected
        if len(vel) == 0:
            return np.zeros(0), yp.copy(), None
        Ap = np.stack([self._columns(v, L0)[1] for v in vel], axis=1)
        # NNLS through the thin QR: min |Ap a − yp| = min |R a − Qᵀ yp| (plus a constant)
        Q, R = np.linalg.qr(Ap)
        a, _ = nnls(R, Q.T @ yp, maxiter=50 * Ap.shape[1] + 50)
        return a, yp - Ap @ a, None

    def cost(self, vel: NDArray[np.float64], L0: float) -> float:
        return float(np.sum(self.solve(vel, L0)[1] ** 2))

    def residual_maps(
        self, vel: NDArray[np.float64], a: NDArray[np.float64], L0: float, measured: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """High-passed measured minus model tables on the whole grid (what the fit sees)."""
        turb = np.zeros(measured.shape)
        for v, ak in zip(vel, a):
            turb += ak * self.model.tables(v, L0)
        r = self.filt(measured) - self.filt(turb)
        diff = r[self.use] * self.w
        coef = np.bincount(self.blk, weights=diff * self.w, minlength=self.nblk) / np.maximum(self.w2sum, 1e-300)
        return r - coef.reshape(measured.shape[0], 4)[:, :, None, None]

    def full_model(
        self, vel: NDArray[np.float64], a: NDArray[np.float64], L0: float, measured: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        """Model tables on the whole grid: layers plus the fitted per-block constants (noise not included)."""
        turb = np.zeros(measured.shape)
        for v, ak in zip(vel, a):
            turb += ak * self.model.tables(v, L0)
        diff = (measured - turb)[self.use] * self.w
        coef = np.bincount(self.blk, weights=diff * self.w, minlength=self.nblk) / np.maximum(self.w2sum, 1e-300)
        return turb + coef.reshape(measured.shape[0], 4)[:, :, None, None]


#: Largest wind speed considered (m/s).
MAX_SPEED = 60.0


def refine_velocities(
    prob: TableProblem, vel: NDArray[np.float64], L0: float, fit_L0: bool, max_nfev: int
) -> tuple[NDArray[np.float64], float]:
    """Nonlinear least squares on the velocities (each component within ±MAX_SPEED) and log L0."""
    K = len(vel)
    if K == 0:
        return vel, L0

    def unpack(x):
        v = x[: 2 * K].reshape(K, 2)
        return v, (math.exp(x[2 * K]) if fit_L0 else L0)

    def fun(x):
        v, l0 = unpack(x)
        return prob.solve(v, l0)[1]

    x0 = np.concatenate([np.clip(vel.ravel(), -0.999 * MAX_SPEED, 0.999 * MAX_SPEED), [math.log(L0)] if fit_L0 else []])
    lo = np.concatenate([np.full(2 * K, -MAX_SPEED), [math.log(1.0)] if fit_L0 else []])
    hi = np.concatenate([np.full(2 * K, MAX_SPEED), [math.log(1000.0)] if fit_L0 else []])
    x0 = np.clip(x0, lo + 1e-9, hi - 1e-9)
    res = least_squares(
        fun,
        x0,
        method="trf",
        bounds=(lo, hi),
        x_scale=np.concatenate([np.full(2 * K, 1.0), [0.3] if fit_L0 else []]),
        diff_step=1e-4,
        max_nfev=max_nfev,
        xtol=1e-4,
        ftol=1e-7,
    )
    return unpack(res.x)


#: Function evaluations of a refit while layers are added (the final fit gets more).
GREEDY_NFEV = 8
#: Iterations of the final table refit of the chosen layers.
FINAL_NFEV = 25
#: With the DM-space criterion, layers that move less than this many pitches over the predictor's horizon
#: (its past frames and delay) are slow: their velocities are refined on all the fitted frames.
SLOW_REFIT_PITCHES = 0.2


def slow_layers(
    vel: NDArray[np.float64],
    pitch: float,
    dt: float,
    frames: int = len(DM_LAGS) + DM_DELAY - 1,
    pitches: float = SLOW_REFIT_PITCHES,
) -> NDArray[np.bool_]:
    """Which layers of ``vel`` (K, 2) m/s move less than ``pitches`` pitches over ``frames`` frames of ``dt`` s
    (default: :data:`SLOW_REFIT_PITCHES` over the DM-space predictor's past frames and delay)."""
    return np.hypot(vel[:, 0], vel[:, 1]) * (frames * dt) < pitches * pitch


def refine_slow(prob: TableProblem, sol: Solution, pitch: float, dt: float) -> Solution:
    """The slow layers' velocities (:func:`slow_layers`) refined on ``prob``'s tables; the rest of ``sol`` kept.

    With ``layers="auto"`` the velocities come from the first half of the frames, where K was chosen on the
    held-out DM-space error.  A slow layer's velocity is read from the long lags of the tables, where it has
    moved by a pitch or so; the predictor barely sees it (it moves by less than a fifth of a pitch over the
    predictor's horizon: 3.3 m/s on the paper's system at 500 Hz), and twice the frames show twice its
    path (on 15 records of slow layers at 1.2–1.8 m/s the RMS error fell from 0.068 to 0.043 m/s and from
    2.5° to 1.8°).  The other layers' velocities and every amplitude stay as they are; a refined layer
    that would no longer be slow keeps its velocity.
    """
    slow = slow_layers(sol.vel, pitch, dt)
    if not slow.any():
        return sol

    def velocities(x: NDArray[np.float64]) -> NDArray[np.float64]:
        v = sol.vel.copy()
        v[slow] = x.reshape(-1, 2)
        return v

    x0 = np.clip(sol.vel[slow].ravel(), -0.999 * MAX_SPEED, 0.999 * MAX_SPEED)
    res = least_squares(
        lambda x: prob.solve(velocities(x), sol.L0)[1],
        x0,
        method="trf",
        bounds=(-MAX_SPEED, MAX_SPEED),
        diff_step=1e-4,
        max_nfev=FINAL_NFEV,
        xtol=1e-4,
        ftol=1e-7,
    )
    v = velocities(res.x)
    still = slow_layers(v, pitch, dt)
    v[slow & ~still] = sol.vel[slow & ~still]
    return Solution(v, sol.a, sol.L0, sol.cost)


def cropper(N: int, D: int):
    """Cut tables ``(..., 2N−1, 2N−1)`` to their centre ``(..., 2D+1, 2D+1)``."""
    c = N - 1
    return lambda t: t[..., c - D : c + D + 1, c - D : c + D + 1]


class Calibration:
    """r0 and noise of a table fit, as the fit sets them: the layer amplitudes scaled by :func:`r0_scale` and the
    noise variance (rad²/m², mean over all slopes) from :func:`noise_from_tables`, both on the given tables.
    ``chosen``: the layers are the fit's final set (the per-layer noise fit of :func:`noise_from_tables`)."""

    def __init__(
        self,
        model: LayerTables,
        measured: NDArray[np.float64],
        counts: NDArray[np.float64],
        lags: NDArray[np.int64],
        noise_scale: float,
        chosen: bool = False,
    ) -> None:
        self.model, self.measured, self.counts, self.lags, self.noise_scale = model, measured, counts, lags, noise_scale
        self.chosen = chosen

    def __call__(self, sol: "Solution") -> tuple["Solution", float]:
        layer_tabs = [ak * self.model.tables(v, sol.L0) for v, ak in zip(sol.vel, sol.a)]
        turb = sum(layer_tabs)
        nv = self.noise_scale * noise_from_tables(self.measured, layer_tabs, self.lags, per_layer=self.chosen)
        kappa = r0_scale(self.measured, turb, self.counts, self.lags, nv / self.noise_scale)
        return Solution(sol.vel, sol.a * kappa, sol.L0, sol.cost), nv


@dataclass
class TableData:
    """The tables a fit works on: the single-layer model, the measured tables and pair counts of all the fitted
    frames (cropped to the model's displacements), and how they were made.

    Attributes
    ----------
    model : LayerTables
    measured, counts : ndarray
        ``(L, 4, 2D+1, 2D+1)`` tables (rad²/m²) and ``(L, 2D+1, 2D+1)`` pair counts at ``lags``.
    lags : ndarray of int
        The frame lags.
    crop : callable
        Cuts full tables ``(..., 2N−1, 2N−1)`` to the model's ``(..., 2D+1, 2D+1)`` (:func:`cropper`).
    use : ndarray of bool
        The valid lenslets the tables use (those with the sensor's stationary stencil).
    noise_scale : float
        Converts the noise of those lenslets to the mean over all slopes.
    min_pairs : float
        Entries with fewer pairs are left out of the table problem.
    """

    model: LayerTables
    measured: NDArray[np.float64]
    counts: NDArray[np.float64]
    lags: NDArray[np.int64]
    crop: Callable[[NDArray[np.float64]], NDArray[np.float64]]
    use: NDArray[np.bool_]
    noise_scale: float
    min_pairs: float

    def problem(self) -> "TableProblem":
        """The table problem on all the fitted frames."""
        return TableProblem(self.model, self.measured, self.counts, self.min_pairs)

    def calibration(self, chosen: bool = False) -> "Calibration":
        """The :class:`Calibration` on all the fitted frames."""
        return Calibration(self.model, self.measured, self.counts, self.lags, self.noise_scale, chosen=chosen)
