"""Fit turbulence layers, r0, L0 and the slope noise to WFS telemetry.

Method (see ``docs/telemetry-fit.md``):

1. Empirical slope cross-covariance tables ``E_αβ(Δ, τ)`` at a set of frame
   lags (:mod:`stgpao.estimation.empirical`), kept per time block.
2. The model ``M = r0^(-5/3) Σ_l w_l T(·; v_l) + b_αβ(τ)``: single-layer
   tables :class:`~stgpao.estimation.model.LayerTables` of the system's own
   sensor model, plus one constant per lag and slope pair ``b_αβ(τ)``.  The
   constants absorb the sampling error of the few large-scale (tip/tilt-like)
   modes that a few seconds of telemetry hold, so ``r0`` and the winds come
   from the shape of the tables.  The zero-lag, zero-displacement entries of
   ``xx`` and ``yy`` (the only ones the white noise reaches) are left out.
3. Variable projection: for given velocities the layer amplitudes
   ``a_l = w_l r0^(-5/3) >= 0`` and the constants are a non-negative linear
   least-squares problem; :func:`scipy.optimize.least_squares` adjusts the
   velocities (and ``L0`` unless fixed) on the residual weighted by
   ``sqrt(pairs)``.  Measured and model tables are high-passed alike first
   (each minus its Gaussian smoothing over ``HIGHPASS_LENSLETS``): their smooth
   part is dominated by the sampling error of the few large-scale modes of a
   few seconds of telemetry, the winds are in the sharp peaks.
4. Layers are added one at a time (matching pursuit): the starting velocity
   of a new layer is read off the peak of the ``xx + yy`` residual map at
   one of the lags (``v = −Δ_peak d / τ``, the pattern moving toward ``−v``),
   the candidate that lowers the residual most is kept, then all layers are
   refitted.  Each fitted layer is also tried split into two along its
   direction (a merged slower + faster group).
5. ``layers="auto"``: the greedy sequence is fitted on the first half of the
   frames; for each ``K`` the FF-GP built from that fit (p = 5, delay 2, the
   telemetry's DM) predicts the slopes of each frame of the second half (its
   conditional mean), scored by the least-squares reconstruction of the
   prediction error on the DM (:class:`~.criterion._DMScore`: what the fit is for,
   measured where the DM acts, and proper: the truth minimises its expected
   value; in slope space the slope content the DM does not represent hides
   the differences).  ``K`` is the smallest within 0.1 % of the smallest error,
   and its layers (velocities, Cn² fractions) are the ones kept, less any
   under ``MIN_AUTO_SHARE`` of the Cn².  Without the
   system (:func:`fit_slopes` called with ``system=None``) the criterion is
   the slope-space prediction error, and the chosen K is refitted on all
   frames and refined on it (:func:`_refine_prediction`).
   Then weak fast layers, which the table residual hides under the slow
   layers' sampling error, are searched by the DM-space prediction error of
   the fitted frames and kept where the held-out error falls by more than
   1 % (:func:`~.criterion._fast_layer_search`); before and after each, a
   group whose removal lowers the held-out error by more than 1 % is dropped.
   Last, the velocities of the slow layers (less than a fifth of a pitch over
   the predictor's horizon: the long lags set them, the predictor barely sees
   them) are refined on the tables of all the fitted frames
   (:func:`_refine_slow`).
   r0 comes from the zero-lag slope structure function at small
   displacements (:func:`_r0_scale`, the differential slope variance of
   lenslet pairs as a DIMM reads it), which many small-scale samples fix,
   instead of the table amplitude, which the large-scale sampling error
   sways by ±20 % in 2 s.
6. Noise: the temporal structure function at zero displacement, mean of
   the two axes, ``d(τ) = ½ Σ_α [E_αα(0, 0) − E_αα(0, τ)] = σ² + D_turb(τ)``
   for ``τ = 1, 2, 3`` frames, fitted as ``σ² + Σ_l β_l D_l(τ)`` with the
   chosen layers' shapes and a free amplitude ``β_l >= 0`` per layer
   (:func:`_noise`).  Per-slope variances on request.
7. Uncertainties (:mod:`stgpao.estimation.uncertainty`): block jackknife over
   the time blocks (a lower bound) or a parametric bootstrap (replicas
   simulated from the fit), each refit warm-started from the fit; 1-σ.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares, lsq_linear, nnls

from ..atmosphere import Atmosphere, Layer
from ..registration import RegistrationFit, fit_registration
from ..checks import check_choice, check_int
from ..files import software_version
from ..wfs import ShackHartmann
from .criterion import (
    _HELDOUT_DELAY,
    _HELDOUT_PAST,
    _DM_DELAY,
    _DM_LAGS,
    _FAST_GAIN,
    _FAST_ROUNDS,
    MIN_AUTO_SHARE,
    _DMScore,
    _fast_layer_search,
    _heldout_error,
    _prediction_errors,
)
from .empirical import EmpiricalTables, empirical_tables
from .model import LayerTables, _Solution, _summarise, direction_deg
from .uncertainty import UNCERTAINTY_METHODS, Replica, bootstrap, jackknife, layer_sigmas, spread

__all__ = ["FittedLayer", "FitResult", "fit_telemetry", "fit_slopes", "default_lags"]

_FIXABLE = ("L0",)


def default_lags(n_frames: int, pitch: float, dt: float, slowest: float = 1.0) -> list[int]:
    """Frame lags for the fit: 0–3 (noise, fast layers), then geometric up to the lag where ``slowest`` m/s moves two pitches.

    The longest lag is capped at a quarter of ``n_frames``.
    """
    top = max(4, min(int(round(2 * pitch / (slowest * dt))), n_frames // 4))
    lags = {0, 1, 2, 3}
    x = 3.0
    while x < top:
        x *= 1.5
        lags.add(min(int(round(x)), top))
    return sorted(lags)


@dataclass
class FittedLayer:
    """One fitted frozen-flow layer (a velocity group: altitude is not observable in single-conjugate AO).

    Directions follow :class:`~stgpao.atmosphere.Layer`: degrees of the
    velocity vector from the +x axis, in [0, 360).
    """

    cn2_fraction: float
    speed_ms: float
    direction_deg: float
    cn2_fraction_sigma: float = math.nan
    speed_sigma_ms: float = math.nan
    direction_sigma_deg: float = math.nan

    @property
    def velocity(self) -> NDArray[np.float64]:
        th = math.radians(self.direction_deg)
        return np.array([self.speed_ms * math.cos(th), self.speed_ms * math.sin(th)])

    def to_dict(self) -> dict[str, float]:
        return {
            "cn2_fraction": self.cn2_fraction,
            "cn2_fraction_sigma": self.cn2_fraction_sigma,
            "speed_ms": self.speed_ms,
            "speed_sigma_ms": self.speed_sigma_ms,
            "direction_deg": self.direction_deg,
            "direction_sigma_deg": self.direction_sigma_deg,
        }


@dataclass
class FitResult:
    """Estimated turbulence and noise of a telemetry record.

    Attributes
    ----------
    layers : list of FittedLayer
        Sorted by decreasing Cn² fraction.
    r0_m, r0_sigma_m : float
        Fried parameter (m) at ``wavelength_m`` and its 1-σ.
    L0_m, L0_sigma_m : float
        Outer scale (m); the sigma is NaN when ``L0`` was fixed.
    noise_variance_rad2_per_m2, noise_sigma_rad2_per_m2 : float
        White slope-noise variance (rad²/m²) and its 1-σ: the jackknife or bootstrap spread and, in
        quadrature, how far the estimate moves between two models of the turbulence's decorrelation (the
        chosen layers each with its own amplitude, or their sum with one).
    noise_per_slope : ndarray or None
        Per-slope noise variances (rad²/m²) when requested.
    frames_used, dropouts : int
    criterion : str
        How the number of layers was chosen.
    elapsed_s : float
    dt, wavelength_m : float
    config : dict
        The telemetry's system sections (telescope, wfs, dm).
    lags : ndarray of int
        The fitted frame lags.
    measured, model, counts : ndarray
        Measured and model tables ``(L, 4, 2N−1, 2N−1)`` (rad²/m², model
        including noise and constants) and pair counts ``(L, 2N−1, 2N−1)``.
    selection : list of dict
        Per candidate ``K``: held-out residual, and the layers of that fit; then one record per round of
        the fast-layer search (velocity, Cn² share, held-out error before and after, whether it was kept).
    """

    layers: list[FittedLayer]
    r0_m: float
    r0_sigma_m: float
    L0_m: float
    L0_sigma_m: float
    noise_variance_rad2_per_m2: float
    noise_sigma_rad2_per_m2: float
    frames_used: int
    dropouts: int
    criterion: str
    elapsed_s: float
    dt: float
    wavelength_m: float
    config: dict[str, Any]
    lags: NDArray[np.int64]
    measured: NDArray[np.float64]
    model: NDArray[np.float64]
    counts: NDArray[np.float64]
    selection: list[dict[str, Any]] = field(default_factory=list)
    noise_per_slope: NDArray[np.float64] | None = None
    noise_note: str = "estimated"
    uncertainty: str = "jackknife"
    registration: RegistrationFit | None = None  # fitted on the file's interaction matrix (fit_telemetry)
    version: str = field(default_factory=software_version)

    @property
    def noise_variance(self) -> float:
        """White slope-noise variance σ² in rad²/m²."""
        return self.noise_variance_rad2_per_m2

    def atmosphere(self) -> Atmosphere:
        """The fitted atmosphere (layers as velocity groups) at the telemetry's frame period."""
        layers = tuple(Layer(cn2=max(l.cn2_fraction, 1e-12), speed=l.speed_ms, direction=l.direction_deg) for l in self.layers)
        return Atmosphere(r0=self.r0_m, L0=self.L0_m, layers=layers, wavelength=self.wavelength_m, dt=self.dt)

    def atmosphere_section(self) -> dict[str, Any]:
        """The ``[atmosphere]`` config section of the fit (preset ``"none"``, explicit layers)."""
        return {
            "preset": "none",
            "r0": float(self.r0_m),
            "wavelength": float(self.wavelength_m),
            "L0": float(self.L0_m),
            "dt": float(self.dt),
            "layers": [
                {"cn2": float(max(l.cn2_fraction, 1e-12)), "speed": float(l.speed_ms), "direction": float(l.direction_deg)}
                for l in self.layers
            ],
        }

    def snr(self) -> float:
        """The slope S/N that gives the fitted noise under the fitted atmosphere (stgpao's definition; at most 1e5)."""
        from ..config import build_system, validate_config

        cfg = validate_config({**{k: dict(v) for k, v in self.config.items()}, "atmosphere": self.atmosphere_section()})
        system = build_system(cfg)
        var = system.tables("ff", system.noise_S).slope_variance()
        return float(min(math.sqrt(var / max(self.noise_variance, 1e-300)), 1e5))

    def to_config(self) -> dict[str, dict[str, Any]]:
        """A full, validated configuration: the telemetry's telescope/wfs/dm, the fitted atmosphere, S/N from the noise."""
        from ..config import validate_config

        user = {k: dict(v) for k, v in self.config.items()}
        user.setdefault("wfs", {})
        user["wfs"]["snr"] = self.snr()
        user["atmosphere"] = self.atmosphere_section()
        return validate_config(user)

    def to_json_dict(self) -> dict[str, Any]:
        """The ``fit.json`` record."""
        return {
            "layers": [l.to_dict() for l in self.layers],
            "r0_m": self.r0_m,
            "r0_sigma_m": self.r0_sigma_m,
            "L0_m": self.L0_m,
            "noise_variance_rad2_per_m2": self.noise_variance_rad2_per_m2,
            "frames_used": self.frames_used,
            "dropouts": self.dropouts,
            "criterion": self.criterion,
            "elapsed_s": self.elapsed_s,
            "version": self.version,
            "L0_sigma_m": self.L0_sigma_m,
            "noise_variance_sigma_rad2_per_m2": self.noise_sigma_rad2_per_m2,
            "noise_note": self.noise_note,
            "uncertainty": self.uncertainty,
            "wavelength_m": self.wavelength_m,
            "dt_s": self.dt,
            "lags_frames": [int(t) for t in self.lags],
            "selection": self.selection,
            **({"noise_per_slope_rad2_per_m2": self.noise_per_slope} if self.noise_per_slope is not None else {}),
            **(self.registration.to_json_dict() if self.registration is not None else {}),  # dm_misregistration, wfs_gain
        }


# --------------------------------------------------------------------------- the least-squares problem
#: Width (lenslets) of the Gaussian whose smoothing is subtracted from measured and model tables alike: the
#: smooth large-scale part of a few seconds of tables is dominated by the sampling error of the few
#: large-scale modes they hold; the winds are in the sharp peaks. ``None``: no high-pass.
HIGHPASS_LENSLETS: float | None = 3.0


class _HighPass:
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
                t[self.i0, p, c, c] = 0.25 * (t[self.i0, p, c - 1, c] + t[self.i0, p, c + 1, c]
                                              + t[self.i0, p, c, c - 1] + t[self.i0, p, c, c + 1])
        m = self.ok[:, None]
        return t - self._g(t * m) / self.norm[:, None]


class _Problem:
    """Weighted variable-projection least squares on one set of measured tables (high-passed, :class:`_HighPass`)."""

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
        self.filt = _HighPass(ok, i0, HIGHPASS_LENSLETS)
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

    def residual_maps(self, vel: NDArray[np.float64], a: NDArray[np.float64], L0: float,
                      measured: NDArray[np.float64]) -> NDArray[np.float64]:
        """High-passed measured minus model tables on the whole grid (what the fit sees)."""
        turb = np.zeros(measured.shape)
        for v, ak in zip(vel, a):
            turb += ak * self.model.tables(v, L0)
        r = self.filt(measured) - self.filt(turb)
        diff = r[self.use] * self.w
        coef = np.bincount(self.blk, weights=diff * self.w, minlength=self.nblk) / np.maximum(self.w2sum, 1e-300)
        return r - coef.reshape(measured.shape[0], 4)[:, :, None, None]

    def full_model(self, vel: NDArray[np.float64], a: NDArray[np.float64], L0: float, measured: NDArray[np.float64]) -> NDArray[np.float64]:
        """Model tables on the whole grid: layers plus the fitted per-block constants (noise not included)."""
        turb = np.zeros(measured.shape)
        for v, ak in zip(vel, a):
            turb += ak * self.model.tables(v, L0)
        diff = (measured - turb)[self.use] * self.w
        coef = np.bincount(self.blk, weights=diff * self.w, minlength=self.nblk) / np.maximum(self.w2sum, 1e-300)
        return turb + coef.reshape(measured.shape[0], 4)[:, :, None, None]


#: Largest wind speed considered (m/s).
MAX_SPEED = 60.0


def _refine(prob: _Problem, vel: NDArray[np.float64], L0: float, fit_L0: bool, max_nfev: int) -> tuple[NDArray[np.float64], float]:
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
    res = least_squares(fun, x0, method="trf", bounds=(lo, hi),
                        x_scale=np.concatenate([np.full(2 * K, 1.0), [0.3] if fit_L0 else []]),
                        diff_step=1e-4, max_nfev=max_nfev, xtol=1e-4, ftol=1e-7)
    return unpack(res.x)


def _candidates(prob: _Problem, measured: NDArray[np.float64], vel: NDArray[np.float64], a: NDArray[np.float64],
                L0: float, counts: NDArray[np.float64], pitch: float, dt: float, per_lag: int = 3) -> list[NDArray[np.float64]]:
    """Starting velocities for a new layer: the highest local maxima of the xx + yy residual map at each lag >= 1.

    Several peaks per lag, so that a layer the residual of the slow ones hides at the centre is proposed too.
    """
    from scipy.ndimage import maximum_filter

    resid = prob.residual_maps(vel, a, L0, measured)
    L, _, W, _ = measured.shape
    N = (W + 1) // 2
    out = []
    for k, tau in enumerate(prob.model.lags):
        if tau == 0:
            continue
        ok = counts[k] >= max(counts[k].max() * 0.25, 1)
        m = np.where(ok, resid[k, 0] + resid[k, 3], -np.inf)
        peaks = np.argwhere((m == maximum_filter(m, size=3, mode="constant", cval=-np.inf)) & np.isfinite(m) & (m > 0))
        peaks = sorted(peaks.tolist(), key=lambda q: -m[q[0], q[1]])[:per_lag]
        for iy, ix in peaks:
            dy = dx = 0.0
            if 0 < iy < W - 1 and np.isfinite(m[iy - 1, ix]) and np.isfinite(m[iy + 1, ix]):
                den = m[iy - 1, ix] - 2 * m[iy, ix] + m[iy + 1, ix]
                dy = 0.5 * (m[iy - 1, ix] - m[iy + 1, ix]) / den if den < 0 else 0.0
            if 0 < ix < W - 1 and np.isfinite(m[iy, ix - 1]) and np.isfinite(m[iy, ix + 1]):
                den = m[iy, ix - 1] - 2 * m[iy, ix] + m[iy, ix + 1]
                dx = 0.5 * (m[iy, ix - 1] - m[iy, ix + 1]) / den if den < 0 else 0.0
            shift = np.array([ix - (N - 1) + np.clip(dx, -0.5, 0.5), iy - (N - 1) + np.clip(dy, -0.5, 0.5)])
            v = -shift * pitch / (tau * dt)
            if np.hypot(*v) < MAX_SPEED:
                out.append(v)
    if not out:
        out.append(np.zeros(2))
    # peaks of different lags often give the same velocity: keep one of those within _CANDIDATE_MERGE m/s
    kept: list[NDArray[np.float64]] = []
    for v in out:
        if all(np.hypot(*(v - u)) > _CANDIDATE_MERGE for u in kept):
            kept.append(v)
    return kept


#: Candidate velocities closer than this (m/s) are one candidate.
_CANDIDATE_MERGE = 0.1


#: Speed factors of the two halves of a split layer (same direction): a velocity group that has merged a
#: slower and a faster layer is split into one slower and one faster than it.
_SPLIT_FACTORS = ((0.55, 1.3), (0.8, 1.6), (0.3, 1.1))


def _split_trials(vel: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    """Trial velocity sets with one fitted layer replaced by two along its direction (``_SPLIT_FACTORS``)."""
    out = []
    for j in range(len(vel)):
        rest = np.delete(vel, j, axis=0)
        for lo, hi in _SPLIT_FACTORS:
            out.append(np.vstack([rest, lo * vel[j], hi * vel[j]]))
    return out


def _greedy_step(prob: _Problem, measured, counts, vel, a, L0: float, fit_L0: bool, pitch: float, dt: float,
                 max_nfev: int) -> _Solution:
    """Add one layer at the best residual-peak candidate, then refit all layers."""
    best = None
    trials = [np.vstack([vel, c]) for c in _candidates(prob, measured, vel, a, L0, counts, pitch, dt)]
    trials += _split_trials(vel)
    for trial in trials:
        cst = prob.cost(trial, L0)
        if best is None or cst < best[0]:
            best = (cst, trial)
    assert best is not None
    vel, L0 = _refine(prob, best[1], L0, fit_L0, max_nfev)
    a, r, _ = prob.solve(vel, L0)
    return _Solution(vel.copy(), a.copy(), L0, float(np.sum(r**2)))


def _greedy(prob: _Problem, measured, counts, k_max: int, L0: float, fit_L0: bool, pitch: float, dt: float,
            max_nfev: int, progress=None) -> list[_Solution]:
    vel, a = np.zeros((0, 2)), np.zeros(0)
    sols = []
    for _ in range(k_max):
        sol = _greedy_step(prob, measured, counts, vel, a, L0, fit_L0, pitch, dt, max_nfev)
        vel, a, L0 = sol.vel, sol.a, sol.L0
        sols.append(sol)
        if progress is not None:
            progress.update(1)
    return sols


#: Function evaluations of a refit while layers are added (the final fit gets more).
_GREEDY_NFEV = 8
#: Iterations of the final table refit of the chosen layers.
_FINAL_NFEV = 25
#: Held-out errors closer than this (relative) to the best count as equal; the smallest such K wins.
_HELDOUT_TOLERANCE = 1e-3
#: Layers slower than this many pitches per predictor horizon keep their table velocity in the refinement.
_SLOW_PITCHES = 0.05
#: Iterations of the prediction-error refinement of the velocities (each costs 2K + 1 predictor builds).
_PREDICTION_NFEV = 5
#: With the DM-space criterion, layers that move less than this many pitches over the predictor's horizon
#: (its past frames and delay) are slow: their velocities are refined on all the fitted frames.
_SLOW_REFIT_PITCHES = 0.2


def _slow_layers(vel: NDArray[np.float64], pitch: float, dt: float, frames: int = len(_DM_LAGS) + _DM_DELAY - 1,
                 pitches: float = _SLOW_REFIT_PITCHES) -> NDArray[np.bool_]:
    """Which layers of ``vel`` (K, 2) m/s move less than ``pitches`` pitches over ``frames`` frames of ``dt`` s
    (default: :data:`_SLOW_REFIT_PITCHES` over the DM-space predictor's past frames and delay)."""
    return np.hypot(vel[:, 0], vel[:, 1]) * (frames * dt) < pitches * pitch


def _refine_slow(prob: _Problem, sol: _Solution, pitch: float, dt: float) -> _Solution:
    """The slow layers' velocities (:func:`_slow_layers`) refined on ``prob``'s tables; the rest of ``sol`` kept.

    With ``layers="auto"`` the velocities come from the first half of the frames, where K was chosen on the
    held-out DM-space error.  A slow layer's velocity is read from the long lags of the tables, where it has
    moved by a pitch or so; the predictor barely sees it (it moves by less than a fifth of a pitch over the
    predictor's horizon: 3.3 m/s on the paper's system at 500 Hz), and twice the frames show twice its
    path (on 15 records of slow layers at 1.2–1.8 m/s the RMS error fell from 0.068 to 0.043 m/s and from
    2.5° to 1.8°).  The other layers' velocities and every amplitude stay as they are; a refined layer
    that would no longer be slow keeps its velocity.
    """
    slow = _slow_layers(sol.vel, pitch, dt)
    if not slow.any():
        return sol

    def velocities(x: NDArray[np.float64]) -> NDArray[np.float64]:
        v = sol.vel.copy()
        v[slow] = x.reshape(-1, 2)
        return v

    x0 = np.clip(sol.vel[slow].ravel(), -0.999 * MAX_SPEED, 0.999 * MAX_SPEED)
    res = least_squares(lambda x: prob.solve(velocities(x), sol.L0)[1], x0, method="trf",
                        bounds=(-MAX_SPEED, MAX_SPEED), diff_step=1e-4, max_nfev=_FINAL_NFEV, xtol=1e-4, ftol=1e-7)
    v = velocities(res.x)
    still = _slow_layers(v, pitch, dt)
    v[slow & ~still] = sol.vel[slow & ~still]
    return _Solution(v, sol.a, sol.L0, sol.cost)


def _refine_prediction(prob: _Problem, wfs: ShackHartmann, sol: _Solution, noise_variance: float,
                       slopes: NDArray[np.float64], dt: float) -> _Solution:
    """Refine the velocities on the slope-prediction error of the fitted frames (amplitudes from the tables).

    The table fit's velocities are biased where the sampling error of a few seconds of tables is correlated
    (weak or merged layers, low S/N); the mean squared error of the FF-GP prediction of frame ``t + 2`` from
    ``t, t − 1`` over the same frames measures what the fit is for.  For each trial velocity set the layer
    amplitudes (Cn², r0) stay those of the table fit (non-negative least squares at those velocities).
    The velocities are adjusted on the first half of the frames and kept only where they also lower the
    prediction error of the second half, and keep every layer.
    """
    half = slopes.shape[0] // 2
    # layers that move less than _SLOW_PITCHES of a pitch over the predictor's horizon keep the table velocity:
    # the prediction barely sees their motion, the long lags of the tables do
    free = ~_slow_layers(sol.vel, wfs.telescope.pitch, dt, _HELDOUT_DELAY + _HELDOUT_PAST - 1, _SLOW_PITCHES)
    if not free.any():
        return sol

    def full_vel(x):
        v = sol.vel.copy()
        v[free] = x.reshape(-1, 2)
        return v

    def fun(x, part=slice(0, half), start=0):
        v = full_vel(x)
        a, _, _ = prob.solve(v, sol.L0)
        if not np.any(a > 0):
            return np.full(slopes.shape[1], 1e6)
        err = _prediction_errors(wfs, _Solution(v, a, sol.L0, 0.0), noise_variance, slopes[part], start, dt)
        return err.ravel() / math.sqrt(max(err.size, 1))

    x0 = np.clip(sol.vel[free].ravel(), -0.999 * MAX_SPEED, 0.999 * MAX_SPEED)
    res = least_squares(fun, x0, method="trf", bounds=(-MAX_SPEED, MAX_SPEED), x_scale=1.0, diff_step=1e-3,
                        max_nfev=_PREDICTION_NFEV, xtol=1e-3, ftol=1e-6)
    v = full_vel(res.x)
    a, r, _ = prob.solve(v, sol.L0)
    check = slice(max(half - _HELDOUT_PAST - _HELDOUT_DELAY, 0), None)
    before = float(np.sum(fun(x0, check, _HELDOUT_PAST + _HELDOUT_DELAY) ** 2))
    after = float(np.sum(fun(res.x, check, _HELDOUT_PAST + _HELDOUT_DELAY) ** 2))
    if not after < before or not np.all(a > 0):
        # no held-out gain, or it merged layers the tables and the choice of K keep apart: keep the table fit
        return sol
    return _Solution(v, a, sol.L0, float(np.sum(r**2)))


# --------------------------------------------------------------------------- noise
#: Frame lags of the temporal structure function that sets the noise.
_NOISE_LAGS = (1, 2, 3)
#: The noise estimate counts as resolved where it exceeds this many times its 1-σ (a 2-σ detection).
_NOISE_DETECTION = 2.0


def _noise(emp_tab: NDArray[np.float64], layer_tabs: Sequence[NDArray[np.float64]], lags: NDArray[np.int64],
           per_layer: bool = True) -> float:
    """σ² (table units) from the zero-displacement temporal structure function at lags 1–3 (module notes).

    ``d(τ) = ½ Σ_α [E_αα(0, 0) − E_αα(0, τ)]`` (``α = x, y``: the mean of the two axes, which depends on a
    layer's speed and hardly on its direction) at ``τ`` in ``_NOISE_LAGS``, fitted by least squares as
    ``σ² + Σ_l β_l D_l(τ)`` with ``D_l`` the same of fitted layer ``l`` (``layer_tabs``) and ``β_l >= 0``
    (σ² unbounded, so an unresolved noise keeps its spread over replicas).  ``per_layer`` (the chosen
    layers): each layer's amplitude is free, so an error in the fitted Cn² split does not bend the
    turbulence's shape; otherwise (layer sets still being chosen) one ``β`` for their sum, which a layer
    missing from the set biases less.  At or below 0 where the noise is not resolved (the caller decides).
    """
    W = emp_tab.shape[-1]
    c = (W - 1) // 2
    where = {int(t): k for k, t in enumerate(lags)}

    def d(tab: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array([0.5 * sum(tab[where[0], p, c, c] - tab[where[t], p, c, c] for p in (0, 3))
                         for t in _NOISE_LAGS])

    shapes = [d(tab) for tab in layer_tabs] if per_layer else [d(sum(layer_tabs))]
    K = len(shapes)
    A = np.column_stack([np.ones(len(_NOISE_LAGS)), *shapes])
    bounds = (np.r_[-np.inf, np.zeros(K)], np.full(K + 1, np.inf))
    return float(lsq_linear(A, d(emp_tab), bounds=bounds, method="bvls").x[0])  # exact active set: tiny problem


#: Largest lenslet displacement component of the zero-lag structure function that sets r0.
_R0_DISPLACEMENT = 2


def _r0_scale(emp_tab: NDArray[np.float64], turb: NDArray[np.float64], counts: NDArray[np.float64],
              lags: NDArray[np.int64], noise: float = 0.0) -> float:
    """Factor on the layer amplitudes that fits the zero-lag slope structure function at small displacements.

    ``D_αα(Δ) = E_αα(0, 0) − σ² − E_αα(0, Δ)`` for ``xx`` and ``yy`` and
    ``0 < max(|Δi|, |Δj|) <= _R0_DISPLACEMENT`` (the differential slope variance of lenslet pairs, as a DIMM
    measures it, less the white noise ``noise`` = σ² in table units), fitted as ``κ D_model(Δ)`` with
    weights ``sqrt(pairs)``.  It depends on r0 and the sensor model only, not on the winds, and it is set by
    the many small-scale samples of the turbulence rather than by the few large-scale modes a few seconds of
    telemetry hold, whose sampling error dominates the table fit's overall amplitude.
    """
    W = emp_tab.shape[-1]
    c = (W - 1) // 2
    i0 = int(np.nonzero(np.asarray(lags) == 0)[0][0])
    R = min(_R0_DISPLACEMENT, c)
    win = slice(c - R, c + R + 1)
    num = den = 0.0
    for p in (0, 3):
        e = emp_tab[i0, p, c, c] - max(float(noise), 0.0) - emp_tab[i0, p, win, win]
        m = turb[i0, p, c, c] - turb[i0, p, win, win]
        w = counts[i0, win, win]
        e[R, R] = m[R, R] = 0.0
        num += float(np.sum(w * e * m))
        den += float(np.sum(w * m * m))
    return num / den if den > 0 and num > 0 else 1.0


def _noise_per_slope(slopes: NDArray[np.float64], sigma2: float) -> NDArray[np.float64]:
    """Per-slope σ²_i: the slope's own lag-0 − lag-1 autocovariance difference minus the turbulence part shared by all."""
    ok = ~np.isnan(slopes).any(axis=1)
    pair = ok[:-1] & ok[1:]
    s = np.where(ok[:, None], slopes, 0.0)
    c0 = np.sum(s[ok] ** 2, axis=0) / ok.sum()
    c1 = np.sum(s[:-1][pair] * s[1:][pair], axis=0) / pair.sum()
    d = c0 - c1
    return np.maximum(d - (d.mean() - sigma2), 0.0)


# --------------------------------------------------------------------------- the fit
def _cropper(N: int, D: int):
    """Cut tables ``(..., 2N−1, 2N−1)`` to their centre ``(..., 2D+1, 2D+1)``."""
    c = N - 1
    return lambda t: t[..., c - D : c + D + 1, c - D : c + D + 1]


class _Calibration:
    """r0 and noise of a table fit, as the fit sets them: the layer amplitudes scaled by :func:`_r0_scale` and the
    noise variance (rad²/m², mean over all slopes) from :func:`_noise`, both on the given tables.
    ``chosen``: the layers are the fit's final set (the per-layer noise fit of :func:`_noise`)."""

    def __init__(self, model: LayerTables, measured: NDArray[np.float64], counts: NDArray[np.float64],
                 lags: NDArray[np.int64], noise_scale: float, chosen: bool = False) -> None:
        self.model, self.measured, self.counts, self.lags, self.noise_scale = model, measured, counts, lags, noise_scale
        self.chosen = chosen

    def __call__(self, sol: "_Solution") -> tuple["_Solution", float]:
        layer_tabs = [ak * self.model.tables(v, sol.L0) for v, ak in zip(sol.vel, sol.a)]
        turb = sum(layer_tabs)
        nv = self.noise_scale * _noise(self.measured, layer_tabs, self.lags, per_layer=self.chosen)
        kappa = _r0_scale(self.measured, turb, self.counts, self.lags, nv / self.noise_scale)
        return _Solution(sol.vel, sol.a * kappa, sol.L0, sol.cost), nv


def _heldout_candidates(model, slopes, wfs, lag_list, dt: float, use, crop, split: int, k_max: int, L0: float,
                        fit_L0: bool, noise_scale: float, selection: list, bar,
                        dm_score: "_DMScore | None" = None) -> tuple[list, list[float], "_Problem", "_Calibration"]:
    """Fits of K = 1, 2, ... layers on frames ``0..split-1`` and their held-out FF-GP prediction errors; also the
    training problem and its :class:`_Calibration`.

    Appends one record per K to ``selection``; stops two steps past the best.
    """
    pitch = wfs.telescope.pitch
    half_emp = empirical_tables(slopes[:split], wfs.telescope, lag_list, dt, blocks=1, use=use)
    train_meas, train_counts = crop(half_emp.tables()), crop(half_emp.counts())
    train = _Problem(model, train_meas, train_counts, 0.25 * float(train_counts.max()))
    calibrate = _Calibration(model, train_meas, train_counts, half_emp.lags, noise_scale)
    scores: list[float] = []
    sols: list[_Solution] = []
    vel0, a0, L0k = np.zeros((0, 2)), np.zeros(0), L0
    for K in range(1, k_max + 1):
        sol = _greedy_step(train, train_meas, train_counts, vel0, a0, L0k, fit_L0, pitch, dt, _GREEDY_NFEV)
        vel0, a0, L0k = sol.vel, sol.a, sol.L0
        sols.append(sol)
        sol, nv = calibrate(sol)
        if dm_score is not None:
            scores.append(dm_score.error(sol, nv, split, slopes.shape[0]))
        else:
            scores.append(_heldout_error(wfs, sol, nv, slopes, split, dt))
        r0k, fr, _ = _summarise(sol)
        selection.append({
            "K": K, ("heldout_dm_prediction_error_rad2" if dm_score is not None else "heldout_prediction_error_rad2_per_m2"): scores[-1],
            "train_table_residual": sol.cost, "r0_m": r0k,
            "layers": [{"cn2_fraction": float(f), "speed_ms": float(np.hypot(*v)), "direction_deg": direction_deg(v)}
                       for f, v in zip(fr, sol.vel)],
        })
        if bar is not None:
            bar.update(2)
        if K >= 3 and scores[-1] > min(scores) and scores[-2] > min(scores):
            break  # two steps past the best: stop
    return sols, scores, train, calibrate


def _fitted_layers(frac, vel, sigmas: list[tuple[float, float, float]]) -> list["FittedLayer"]:
    """The fitted layers, strongest first, with their 1-σ (:func:`~stgpao.estimation.uncertainty.layer_sigmas`)."""
    out_layers = [
        FittedLayer(cn2_fraction=float(frac[l]), speed_ms=float(np.hypot(*vel[l])), direction_deg=direction_deg(vel[l]),
                    cn2_fraction_sigma=sigmas[l][0], speed_sigma_ms=sigmas[l][1], direction_sigma_deg=sigmas[l][2])
        for l in range(len(frac))
    ]
    out_layers.sort(key=lambda x: -x.cn2_fraction)
    return out_layers


def _model_tables_with_noise(full, best, measured, lags, noise: float) -> NDArray[np.float64]:
    """The fitted model tables, with the white noise on the zero-lag, zero-displacement xx and yy entries."""
    c = (measured.shape[-1] - 1) // 2
    model_tab = full.full_model(best.vel, best.a, best.L0, measured)
    i0 = int(np.nonzero(np.asarray(lags) == 0)[0][0])
    model_tab[i0, 0, c, c] += noise
    model_tab[i0, 3, c, c] += noise
    return model_tab


def _fit_settings(fix, layers, max_layers, blocks, lags, T: int, pitch: float, dt: float):
    """Checked fit settings: ``(fix, fit_L0, L0, k_max, blocks, lags)``; a clear ``ValueError`` otherwise."""
    fix = dict({"L0": 20.0} if fix is None else fix)
    for k in fix:
        if k not in _FIXABLE:
            raise ValueError(f"fix accepts only {list(_FIXABLE)} (e.g. fix={{'L0': 20.0}}), got {k!r}")
    if "L0" in fix and not (isinstance(fix["L0"], (int, float)) and math.isfinite(fix["L0"]) and fix["L0"] > 0):
        raise ValueError(f"fix['L0'] must be an outer scale > 0 in metres, got {fix['L0']!r}")
    fit_L0 = "L0" not in fix
    L0 = float(fix.get("L0", 20.0))
    if isinstance(layers, str):
        if layers != "auto":
            raise ValueError(f"layers must be 'auto' or a number of layers >= 1, got {layers!r}")
        k_max = int(max_layers)
    else:
        if isinstance(layers, bool) or int(layers) != layers or layers < 1:
            raise ValueError(f"layers must be 'auto' or a number of layers >= 1, got {layers!r}")
        k_max = int(layers)
    blocks = int(blocks)
    if blocks < 2:
        raise ValueError(f"blocks (independent time blocks for the uncertainties) must be >= 2, got {blocks}")
    if lags is None:
        if T < 64:
            raise ValueError(f"the fit needs at least 64 frames of telemetry (lags up to 16 frames), got {T}")
        lag_list = default_lags(T, pitch, dt)
    else:
        lag_list = sorted({int(l) for l in lags})
        if any(l < 0 for l in lag_list):
            raise ValueError(f"lags must be frame lags >= 0, got {list(lags)!r}")
        if not {0, 1, 2, 3} <= set(lag_list):
            raise ValueError("lags must include 0, 1, 2 and 3 (the noise estimate needs them)")
        if T < 4 * max(lag_list):
            raise ValueError(f"the longest lag ({max(lag_list)} frames) needs at least {4 * max(lag_list)} frames of telemetry, got {T}")
    if T < blocks * 8:
        raise ValueError(f"{T} frames are too few for {blocks} time blocks")
    return fix, fit_L0, L0, k_max, blocks, lag_list


def _prune(prob: _Problem, vel: NDArray[np.float64], L0: float) -> _Solution:
    """The amplitudes for ``vel``, with the layers under ``MIN_AUTO_SHARE`` of the Cn² dropped (the rest re-solved)."""
    a, r, _ = prob.solve(vel, L0)
    share = np.maximum(a, 0) / max(float(np.maximum(a, 0).sum()), 1e-300)
    if np.any(share < MIN_AUTO_SHARE) and np.any(share >= MIN_AUTO_SHARE):
        vel = vel[share >= MIN_AUTO_SHARE]
        a, r, _ = prob.solve(vel, L0)
    return _Solution(vel, a, L0, float(np.sum(r**2)))


def _choose_layers(model, measured, counts, min_pairs, slopes, wfs, lag_list, dt, use, crop, layers, k_max, L0, fit_L0,
                   noise_scale, pitch, system, selection, bar):
    """The layers of the fit: K chosen on held-out frames (``layers == "auto"``) or K fixed; returns the solution,
    the full-data problem, the criterion text and the frames the velocities and Cn² fractions were fitted on.
    ``selection`` gains one record per candidate K."""
    T = slopes.shape[0]
    if layers == "auto":
        split = T // 2
        dm_score = _DMScore(system, slopes) if system is not None else None
        sols, scores, train, calibrate = _heldout_candidates(model, slopes, wfs, lag_list, dt, use, crop, split, k_max, L0, fit_L0,
                                                  noise_scale, selection, bar, dm_score)
        # the smallest K within 0.1 % of the best held-out error (smaller differences are not resolved)
        K = int(np.nonzero(np.asarray(scores) <= min(scores) * (1 + _HELDOUT_TOLERANCE))[0][0]) + 1
        if dm_score is not None:
            what = (f"held-out DM-space prediction: layers fitted on frames 0..{split - 1}, K (of 1..{len(scores)}) "
                    f"minimising the mean squared DM surface of the least-squares reconstruction of the error of the FF-GP "
                    f"slope prediction of frame t+{_DM_DELAY} from frames t..t-{len(_DM_LAGS) - 1}")
        else:
            what = (f"held-out slope prediction: layers fitted on frames 0..{split - 1}, K (of 1..{len(scores)}) minimising "
                    f"the mean squared error of the FF-GP prediction of frame t+{_HELDOUT_DELAY} from frames "
                    f"t..t-{_HELDOUT_PAST - 1}")
        criterion = (f"{what} over frames {split}..{T - 1}; the smallest K within {100 * _HELDOUT_TOLERANCE:g} % of the best "
                     f"(K = {K}), less layers under {100 * MIN_AUTO_SHARE:g} % of the Cn²")
        if dm_score is not None:
            criterion += (f"; then up to {_FAST_ROUNDS} weak fast layers, each kept where it lowers that held-out error "
                          f"by more than {100 * _FAST_GAIN:g} % (fast-layer search), before and after each less any "
                          f"group whose removal lowers it by as much; the velocities of layers that move less than "
                          f"{_SLOW_REFIT_PITCHES:g} pitch over the predictor's horizon refined on all frames")
        full = _Problem(model, measured, counts, min_pairs)
        start = sols[K - 1]
        if dm_score is not None:
            # the layers the held-out DM-space error validated: velocities, L0 and Cn² fractions of the fit on the
            # first half (a refit to all frames moved the paper's merged groups and cost the predictor up to 8 %),
            # less any group under MIN_AUTO_SHARE of the Cn² (a by-product of the greedy search more often than
            # turbulence; a spurious fast one costs the predictor); r0 and the noise from all frames below
            best = _fast_layer_search(calibrate, _prune(train, start.vel, start.L0), dm_score, split, T, selection)
            best = _refine_slow(full, best, pitch, dt)
            velocity_frames = slice(0, split)
        else:
            vel, L0f = _refine(full, start.vel, start.L0, fit_L0, _FINAL_NFEV)
            best = _prune(full, vel, L0f)
            velocity_frames = slice(None)
        if bar is not None:
            bar.update(2 * (k_max - len(scores)))
    else:
        full = _Problem(model, measured, counts, min_pairs)
        sols = _greedy(full, measured, counts, k_max, L0, fit_L0, pitch, dt, _GREEDY_NFEV, bar)
        vel, L0f = _refine(full, sols[-1].vel, sols[-1].L0, fit_L0, _FINAL_NFEV)
        a, r, _ = full.solve(vel, L0f)
        best = _Solution(vel, a, L0f, float(np.sum(r**2)))
        criterion = f"fixed: K = {k_max} layers as requested"
        velocity_frames = slice(None)
    return best, full, criterion, velocity_frames


def _uncertainty_replicas(uncertainty, replicas, seed, model, emp, crop, best, fit_L0, noise_scale, config, valid, use,
                          r0, frac, vel, sigma2, dt, wavelength, velocity_frames, bar) -> tuple[list[Replica], str]:
    """The jackknife blocks or the bootstrap replicas of the fit (:mod:`stgpao.estimation.uncertainty`)."""
    if uncertainty == "jackknife":
        return jackknife(model, emp, crop, best, fit_L0, noise_scale, bar), "jackknife"
    # the replicas' truth: the fit (its noise floored at 0 where it is not resolved)
    provisional = FitResult(
        layers=[FittedLayer(float(f), float(np.hypot(*v)), direction_deg(v)) for f, v in zip(frac, vel)], r0_m=float(r0),
        r0_sigma_m=math.nan, L0_m=float(best.L0), L0_sigma_m=math.nan, noise_variance_rad2_per_m2=max(sigma2, 1e-12),
        noise_sigma_rad2_per_m2=math.nan, frames_used=emp.frames_used, dropouts=emp.dropouts, criterion="",
        elapsed_s=0.0, dt=float(dt), wavelength_m=float(wavelength), config={k: dict(v) for k, v in config.items()},
        lags=emp.lags, measured=np.zeros(0), model=np.zeros(0), counts=np.zeros(0),
    )
    return bootstrap(model, crop, best, fit_L0, noise_scale, provisional.to_config(), valid, emp.lags, use, replicas,
                     seed, velocity_frames, bar), "bootstrap"


def fit_slopes(
    slopes: NDArray[np.float64],
    wfs: ShackHartmann,
    dt: float,
    layers: "int | str" = "auto",
    fix: dict[str, float] | None = None,
    lags: Sequence[int] | None = None,
    blocks: int = 5,
    max_layers: int = 6,
    wavelength: float = 500e-9,
    per_slope_noise: bool = False,
    config: dict[str, Any] | None = None,
    progress: bool = True,
    max_displacement: int | None = 15,
    refine_prediction: bool = True,
    system=None,
    uncertainty: str = "jackknife",
    replicas: int = 10,
    seed: int = 0,
) -> FitResult:
    """Fit open-loop (or pseudo-open-loop) slopes; see :func:`fit_telemetry` for the parameters.

    ``system`` (an :class:`~stgpao.system.AOSystem` with the telemetry's sensor and DM): when given, ``"auto"``
    chooses K on the held-out DM-space prediction error (:class:`~.criterion._DMScore`) and the velocities stay those of
    the table fit; without it, on the slope-space prediction error, refined by :func:`_refine_prediction`
    when ``refine_prediction``.
    """
    t0 = time.perf_counter()
    slopes = np.asarray(slopes, dtype=np.float64)
    if slopes.ndim != 2 or slopes.shape[1] != wfs.n_slopes:
        raise ValueError(f"slopes must be (T, {wfs.n_slopes}) for this sensor, got shape {slopes.shape}")
    ok = ~np.isnan(slopes).any(axis=1)
    if not ok.any():
        raise ValueError("the telemetry holds no valid frame: every frame is a dropout (NaN)")
    T = slopes.shape[0]
    pitch = wfs.telescope.pitch
    fix, fit_L0, L0, k_max, blocks, lag_list = _fit_settings(fix, layers, max_layers, blocks, lags, T, pitch, dt)
    check_choice("uncertainty", uncertainty, UNCERTAINTY_METHODS)
    if uncertainty == "bootstrap":
        replicas = check_int("replicas", replicas, 2)
        seed = check_int("seed", seed, 0)
        if not config:
            raise ValueError("uncertainty='bootstrap' simulates replicas of the telemetry: it needs config (the "
                             "telemetry's telescope, wfs and dm sections)")
    # only lenslets with the sensor's stationary stencil enter the tables (edge lenslets of the lit model
    # have their own); the noise weights of those lenslets convert their σ² to the mean over all slopes
    use = np.ones(wfs.n_lenslets, dtype=bool)
    use[np.asarray(getattr(wfs, "edge_lenslets", np.zeros(0, dtype=np.intp)), dtype=np.intp)] = False
    if not use.any():
        raise ValueError("the sensor has no lenslet with the stationary stencil to fit the tables on")
    weights = np.asarray(getattr(wfs, "noise_weights", np.ones(wfs.n_slopes)), dtype=float)
    noise_scale = 1.0 / float(np.mean(np.concatenate([weights[: wfs.n_lenslets][use], weights[wfs.n_lenslets :][use]])))
    emp: EmpiricalTables = empirical_tables(slopes, wfs.telescope, lag_list, dt, blocks=blocks, use=use)
    if emp.frames_used < 2 * max(lag_list):
        raise ValueError(f"only {emp.frames_used} valid frames (after {emp.dropouts} dropouts); the lags need {2 * max(lag_list)}")
    model = LayerTables(wfs, emp.lags, dt, max_displacement=max_displacement)
    crop = _cropper(wfs.telescope.n_lenslets, model.D)
    min_pairs = 0.25 * float(emp.counts().max())
    measured = crop(emp.tables())
    counts = crop(emp.counts())
    from tqdm.auto import tqdm

    n_unc = blocks if uncertainty == "jackknife" else replicas
    bar = tqdm(total=(k_max if layers != "auto" else 2 * k_max) + n_unc, desc="stgpao fit", unit="step") if progress else None
    selection: list[dict[str, Any]] = []
    best, full, criterion, velocity_frames = _choose_layers(
        model, measured, counts, min_pairs, slopes, wfs, lag_list, dt, use, crop, layers, k_max, L0, fit_L0, noise_scale,
        pitch, system, selection, bar)
    # drop layers the NNLS switched off
    keep = best.a > 0
    if not keep.any():
        raise ValueError("the fit found no turbulence in the telemetry (all layer amplitudes are zero)")
    best = _Solution(best.vel[keep], best.a[keep], best.L0, best.cost)
    calibrate = _Calibration(model, measured, counts, emp.lags, noise_scale)
    if refine_prediction and system is None:
        best = _refine_prediction(full, wfs, best, calibrate(best)[1], slopes, dt)
        keep = best.a > 0
        best = _Solution(best.vel[keep], best.a[keep], best.L0, best.cost)
    # the noise of the chosen layers, and r0 from the zero-lag structure function at small displacements (the
    # Cn² fractions stay the table fit's)
    best, sigma2 = _Calibration(model, measured, counts, emp.lags, noise_scale, chosen=True)(best)
    # how far the noise moves with the turbulence's modelled shape: the chosen layers' shapes each with its own
    # amplitude, or their sum with one (a systematic error the replicas, drawn from the fit, cannot show)
    shape_error = abs(sigma2 - calibrate(best)[1])
    r0, frac, vel = _summarise(best)
    reps, method = _uncertainty_replicas(uncertainty, replicas, seed, model, emp, crop, best, fit_L0, noise_scale,
                                         config, ok, use, r0, frac, vel, sigma2, dt, wavelength, velocity_frames, bar)
    if bar is not None:
        bar.close()
    out_layers = _fitted_layers(frac, vel, layer_sigmas(frac, vel, reps, method))
    noise_sigma = math.hypot(spread([r.noise_variance for r in reps], method), shape_error)
    noise_note = "estimated"
    if sigma2 <= _NOISE_DETECTION * noise_sigma:
        # not resolved: the white noise is below what these frames can separate from the turbulence's own
        # 1–3 frame decorrelation (typical at high S/N); report the larger of the estimate and its 1-σ level
        noise_note = (f"not resolved (estimate {sigma2:.3g} <= {_NOISE_DETECTION:g} x its 1-sigma {noise_sigma:.3g}); "
                      f"the larger of the estimate and its 1-sigma is reported")
        sigma2 = max(sigma2, noise_sigma, 1e-12)
    model_tab = _model_tables_with_noise(full, best, measured, emp.lags, sigma2 / noise_scale)
    return FitResult(
        layers=out_layers,
        r0_m=float(r0),
        r0_sigma_m=spread([r.r0_m for r in reps], method),
        L0_m=float(best.L0),
        L0_sigma_m=spread([r.L0_m for r in reps], method) if fit_L0 else math.nan,
        noise_variance_rad2_per_m2=sigma2,
        noise_sigma_rad2_per_m2=noise_sigma,
        noise_note=noise_note,
        frames_used=emp.frames_used,
        dropouts=emp.dropouts,
        criterion=criterion,
        elapsed_s=time.perf_counter() - t0,
        dt=float(dt),
        wavelength_m=float(wavelength),
        config={k: dict(v) for k, v in (config or {}).items()},
        lags=emp.lags,
        measured=measured,
        model=model_tab,
        counts=counts,
        selection=selection,
        noise_per_slope=_noise_per_slope(slopes, sigma2) if per_slope_noise else None,
        uncertainty=method,
    )


def fit_telemetry(
    tel,
    layers: "int | str" = "auto",
    fix: dict[str, float] | None = None,
    frames: "slice | None" = None,
    lags: Sequence[int] | None = None,
    blocks: int = 5,
    max_layers: int = 6,
    wavelength: float = 500e-9,
    per_slope_noise: bool = False,
    progress: bool = True,
    max_displacement: int | None = 15,
    uncertainty: str = "jackknife",
    replicas: int = 10,
    seed: int = 0,
) -> FitResult:
    """Estimate r0, L0, the slope noise and frozen-flow layers from WFS telemetry.

    Parameters
    ----------
    tel : stgpao.telemetry.Telemetry
        Open- or closed-loop telemetry; closed loop is fitted on
        pseudo-open-loop slopes (:func:`stgpao.telemetry.pseudo_open_loop_slopes`).
        The ``truth`` group, if any, is never read.  When the file holds a
        measured interaction matrix, the DM registration and the per-axis
        sensor gain are fitted on it first
        (:func:`stgpao.registration.fit_registration`; ``FitResult.registration``,
        ``fit.json`` keys ``dm_misregistration`` and ``wfs_gain``): the fitted
        registration enters the result's configuration (``[dm]`` keys) and the
        pseudo-open-loop slopes, formed with the file's matrix, are divided by
        the gains before the turbulence is fitted (the fitted r0 and noise are
        those of the sensor model's units).
    layers : "auto" or int
        Number of layers ``K``, or ``"auto"``: chosen among ``1..max_layers``
        by the held-out DM-space prediction error of the FF-GP built from
        each (module notes).
    fix : dict
        Parameters held fixed; default ``{"L0": 20.0}`` (m).  ``{}`` fits ``L0`` too.
    frames : slice, optional
        The frames to use (e.g. ``slice(0, 1000)``); default all.
    lags : sequence of int, optional
        Frame lags of the tables (must include 0–3); default
        :func:`default_lags` (up to the lag where 1 m/s moves two pitches,
        at most a quarter of the frames).
    blocks : int
        Time blocks for the jackknife uncertainties (>= 2).
    max_layers : int
        Largest ``K`` tried by ``"auto"``.
    wavelength : float
        Wavelength (m) the slopes' phase is expressed at, where ``r0`` is quoted.
    per_slope_noise : bool
        Also estimate a noise variance per slope.
    progress : bool
        tqdm progress bar.
    max_displacement : int or None
        Fit the tables out to this lenslet displacement (default 15; ``None``:
        all). Larger displacements hold few pairs and little of the wind; the
        cost of the model tables goes as its square.
    uncertainty : "jackknife" or "bootstrap"
        How the 1-σ are found (:mod:`stgpao.estimation.uncertainty`): the
        block jackknife (default; fast, a lower bound: the blocks share the
        slow layers' large-scale modes) or a parametric bootstrap of
        ``replicas`` telemetry records simulated from the fit (the whole
        sampling error; one simulation and one table fit per replica).
    replicas, seed : int
        Bootstrap replicas (>= 2) and the seed of their simulations.

    Returns
    -------
    FitResult
        The estimates do not depend on ``uncertainty``; ``FitResult.uncertainty`` records the method.
    """
    from ..telemetry import Telemetry, pseudo_open_loop_slopes, system_from_telemetry
    from ..telemetry.pseudo_open_loop import file_interaction_matrix

    if not isinstance(tel, Telemetry):
        raise ValueError(f"tel must be a stgpao.telemetry.Telemetry, got {type(tel).__name__}")
    system = system_from_telemetry(tel)
    registration = None
    measured = file_interaction_matrix(tel)
    if measured is not None:  # the DM registration and the sensor gain first (stgpao.registration)
        registration = fit_registration(measured, system)
        dm = {**tel.config["dm"], **registration.registration.to_config()}
        tel = dataclasses.replace(tel, config={**tel.config, "dm": dm})
        system = system_from_telemetry(tel)
    slopes = pseudo_open_loop_slopes(tel, system)
    if registration is not None:  # slopes in the model's units: the slope variance alone cannot tell r0 from a gain
        slopes = registration.correct_slopes(slopes)
    if frames is not None:
        if not isinstance(frames, slice):
            raise ValueError(f"frames must be a slice of frame indices, got {frames!r}")
        slopes = slopes[frames]
        if slopes.shape[0] == 0:
            raise ValueError(f"frames {frames!r} select no frame of the {tel.n_frames} in the telemetry")
    result = fit_slopes(
        slopes, system.wfs(), tel.dt, layers=layers, fix=fix, lags=lags, blocks=blocks, max_layers=max_layers,
        wavelength=wavelength, per_slope_noise=per_slope_noise, config=tel.config, progress=progress,
        max_displacement=max_displacement, system=system, uncertainty=uncertainty, replicas=replicas, seed=seed,
    )
    result.registration = registration
    return result
