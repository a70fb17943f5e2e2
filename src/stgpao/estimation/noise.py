"""The slope noise and r0 of a table fit: the temporal structure function at zero displacement, the zero-lag
structure function at small displacements, and the rule that labels the noise estimated or not resolved.

Method steps 7 and 8 of ``docs/telemetry-fit.md``: the noise is what is left of
``d(τ) = ½ Σ_α [E_αα(0, 0) − E_αα(0, τ)]`` at ``τ = 1, 2, 3`` frames once the chosen layers' modelled
decorrelation is taken off (:func:`noise_from_tables`); r0 scales the layer amplitudes to the zero-lag slope
structure function at small displacements (:func:`r0_scale`); the noise counts as estimated where it exceeds
twice its 1-σ (:func:`label_noise`).
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import lsq_linear

from .model import LayerTables, Solution

__all__ = [
    "NOISE_LAGS",
    "NOISE_DETECTION",
    "NOISE_MODEL_FLOOR",
    "R0_DISPLACEMENT",
    "decorrelation",
    "noise_from_tables",
    "r0_scale",
    "noise_per_slope",
    "label_noise",
]

#: Frame lags of the temporal structure function that sets the noise.
NOISE_LAGS = (1, 2, 3)
#: The noise estimate counts as resolved where it exceeds this many times its 1-σ (a 2-σ detection).
NOISE_DETECTION = 2.0
#: Part of the fitted turbulence's one-frame decorrelation (:func:`decorrelation`) added in quadrature to the
#: noise 1-σ: the noise is what is left of the zero-displacement temporal structure function at lags 1–3 once
#: the modelled turbulence's decorrelation is taken off, and that model is not known to better than this
#: (the layers' shapes at 1–3 frames, the sampling of the finest scales in a few seconds).  Calibrated on
#: simulated records: the largest ``|estimate − truth| / decorrelation`` of 11 calibration records (1.8 %),
#: rounded up (``benchmarks/acceptance_fit.py --merge``, ``docs/telemetry-fit.md``).
NOISE_MODEL_FLOOR = 0.02


def decorrelation(model: LayerTables, sol: Solution) -> float:
    """The fitted turbulence's one-frame zero-displacement slope structure function, mean of the two axes
    (``½ Σ_α [T_αα(0, 0) − T_αα(0, 1 frame)]`` of the layers of ``sol``), in table units."""
    lags = [int(t) for t in model.lags]
    i0, i1 = lags.index(0), lags.index(1)
    turb = sum(ak * model.tables(v, sol.L0) for v, ak in zip(sol.vel, sol.a))
    c = (turb.shape[-1] - 1) // 2
    return float(0.5 * sum(turb[i0, p, c, c] - turb[i1, p, c, c] for p in (0, 3)))


def noise_from_tables(
    emp_tab: NDArray[np.float64], layer_tabs: Sequence[NDArray[np.float64]], lags: NDArray[np.int64], per_layer: bool = True
) -> float:
    """σ² (table units) from the zero-displacement temporal structure function at lags 1–3 (module notes).

    ``d(τ) = ½ Σ_α [E_αα(0, 0) − E_αα(0, τ)]`` (``α = x, y``: the mean of the two axes, which depends on a
    layer's speed and hardly on its direction) at ``τ`` in ``NOISE_LAGS``, fitted by least squares as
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
        return np.array([0.5 * sum(tab[where[0], p, c, c] - tab[where[t], p, c, c] for p in (0, 3)) for t in NOISE_LAGS])

    shapes = [d(tab) for tab in layer_tabs] if per_layer else [d(sum(layer_tabs))]
    K = len(shapes)
    A = np.column_stack([np.ones(len(NOISE_LAGS)), *shapes])
    bounds = (np.r_[-np.inf, np.zeros(K)], np.full(K + 1, np.inf))
    return float(lsq_linear(A, d(emp_tab), bounds=bounds, method="bvls").x[0])  # exact active set: tiny problem


#: Largest lenslet displacement component of the zero-lag structure function that sets r0.
R0_DISPLACEMENT = 2


def r0_scale(
    emp_tab: NDArray[np.float64],
    turb: NDArray[np.float64],
    counts: NDArray[np.float64],
    lags: NDArray[np.int64],
    noise: float = 0.0,
) -> float:
    """Factor on the layer amplitudes that fits the zero-lag slope structure function at small displacements.

    ``D_αα(Δ) = E_αα(0, 0) − σ² − E_αα(0, Δ)`` for ``xx`` and ``yy`` and
    ``0 < max(|Δi|, |Δj|) <= R0_DISPLACEMENT`` (the differential slope variance of lenslet pairs, as a DIMM
    measures it, less the white noise ``noise`` = σ² in table units), fitted as ``κ D_model(Δ)`` with
    weights ``sqrt(pairs)``.  It depends on r0 and the sensor model only, not on the winds, and it is set by
    the many small-scale samples of the turbulence rather than by the few large-scale modes a few seconds of
    telemetry hold, whose sampling error dominates the table fit's overall amplitude.
    """
    W = emp_tab.shape[-1]
    c = (W - 1) // 2
    i0 = int(np.nonzero(np.asarray(lags) == 0)[0][0])
    R = min(R0_DISPLACEMENT, c)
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


def noise_per_slope(slopes: NDArray[np.float64], sigma2: float) -> NDArray[np.float64]:
    """Per-slope σ²_i: the slope's own lag-0 − lag-1 autocovariance difference minus the turbulence part shared by all."""
    ok = ~np.isnan(slopes).any(axis=1)
    pair = ok[:-1] & ok[1:]
    s = np.where(ok[:, None], slopes, 0.0)
    c0 = np.sum(s[ok] ** 2, axis=0) / ok.sum()
    c1 = np.sum(s[:-1][pair] * s[1:][pair], axis=0) / pair.sum()
    d = c0 - c1
    return np.maximum(d - (d.mean() - sigma2), 0.0)


def label_noise(estimate: float, terms: dict[str, float]) -> tuple[float, float, str]:
    """The reported noise variance, its 1-σ and its label from the estimate and the parts of its 1-σ.

    ``terms`` (rad²/m², added in quadrature): the replicas' spread, the shape systematic and the model floor
    (:data:`NOISE_MODEL_FLOOR`).  The noise is ``"estimated"`` where the estimate exceeds
    :data:`NOISE_DETECTION` times its 1-σ; otherwise it is not resolved and the larger of the estimate and its
    1-σ is reported, an upper level.
    """
    sigma = math.sqrt(sum(v * v for v in terms.values()))
    if estimate > NOISE_DETECTION * sigma:
        return float(estimate), sigma, "estimated"
    # not resolved: the white noise is below what these frames can separate from the turbulence's own
    # 1–3 frame decorrelation (typical at high S/N); report the larger of the estimate and its 1-σ level
    note = (
        f"not resolved (estimate {estimate:.3g} <= {NOISE_DETECTION:g} x its 1-sigma {sigma:.3g}); "
        f"the larger of the estimate and its 1-sigma is reported"
    )
    return float(max(estimate, sigma, 1e-12)), sigma, note
