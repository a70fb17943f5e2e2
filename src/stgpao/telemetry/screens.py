"""Translating von Kármán phase screens, evaluated exactly at any point and time.

Each layer ``l`` is an independent periodic screen written as a finite
Fourier series over an ``Lx × Ly`` torus,

    φ0(x) = Re Σ_k c_k exp(2πi (kx x / Lx + ky y / Ly)),
    c_k = (ξ1 + i ξ2) · sqrt(ρ_l P(|f_k|) / (Lx Ly)),   f_k = (kx / Lx, ky / Ly),

with ``ξ`` independent standard normals and ``P`` the von Kármán PSD
(:func:`stgpao.atmosphere.von_karman_psd`, at the atmosphere's ``r0`` and the
layer's ``L0``; ``ρ_l`` the layer's Cn² fraction, so the layer has
``ρ_l r0^(-5/3)``).  The real part of a series with independent complex
coefficients has covariance ``Σ_k ρ_l P(f_k)/(Lx Ly) cos(2π f_k·r)``, which by
the Poisson summation formula is the *periodised* von Kármán covariance
``Σ_n ρ_l c(r + n∘L)`` less the power outside the band ``|kx| ≤ Kx/2,
|ky| ≤ Ky/2``.  Two choices make it the continuous covariance the models use:

* the torus covers the points the pupil sweeps over the run plus a margin of
  ``margin · L0`` on each axis (default 2: every periodic image of a point lies
  at least ``2 L0`` from the others, where ``c(2 L0) ≈ 1e-5 c(0)``);
* the band reaches ``1 / (2 p)`` with a screen pixel ``p = h / oversample``
  (``h`` the node spacing; default ``oversample = 2``, twice the node Nyquist
  frequency).  What is lost is the von Kármán power beyond ``1/(2p)``:
  ``tests/test_telemetry_screens.py`` measures the resulting structure-function
  error at 1–10 node separations.

The layer's phase at time ``t`` is ``φ_l(x, t) = φ0_l(x + s_l(t))`` with the
translation ``s_l(t) = v_l t`` (the package's frozen-flow convention,
``ψ(x, t) = φ(x + v t)``: the pattern moves toward ``−v``).  The series is
evaluated *exactly* at the shifted points by a type-2 non-uniform FFT
(``finufft``, relative precision ``eps``): no interpolation smooths the
screen, and sub-pixel motion is exact.

A layer with ``direction_rate`` ``ω`` turns: its velocity is
``speed · (cos θ(t), sin θ(t))`` with ``θ(t) = θ0 + ω t`` and its translation
the integral of that velocity.  A turning screen is no longer exact frozen
flow (the lagged covariance depends on ``t``); the kernels use ``θ0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..atmosphere import Layer, von_karman_psd
from ..checks import check_positive

__all__ = ["layer_translation", "PeriodicScreen", "screen_size", "screen_memory_bytes"]

#: finufft's upsampling factor (1.25: a smaller fine grid, and faster here than 2 at the same precision).
UPSAMPLING = 1.25
#: Bytes per Fourier mode a screen needs while it is drawn and evaluated: the complex
#: coefficients (16), the mode variances and normal draws (24), finufft's upsampled complex grid (25).
BYTES_PER_MODE = 16 + 24 + int(math.ceil(16 * UPSAMPLING**2))


def layer_translation(layer: Layer, times: ArrayLike) -> NDArray[np.float64]:
    """Translation ``s(t)`` (m), shape ``(n, 2)``, of a layer's screen at ``times`` (s).

    ``s(t) = ∫_0^t v(t') dt'``: ``v t`` for a constant wind; for a direction
    turning at ``direction_rate`` ω (deg/s), ``(speed/ω) (sin θ(t) − sin θ0,
    cos θ0 − cos θ(t))`` with ``θ(t) = θ0 + ω t`` (ω in rad/s).
    """
    t = np.atleast_1d(np.asarray(times, dtype=np.float64))
    th0 = math.radians(layer.direction)
    w = math.radians(layer.direction_rate)
    if w == 0.0:
        return t[:, None] * layer.velocity[None, :]
    th = th0 + w * t
    return layer.speed / w * np.stack([np.sin(th) - math.sin(th0), math.cos(th0) - np.cos(th)], axis=1)


def screen_size(points_min: ArrayLike, points_max: ArrayLike, L0: float, margin: float = 2.0) -> NDArray[np.float64]:
    """Torus side lengths ``(Lx, Ly)`` (m) that hold a box of points plus ``margin · L0`` per axis."""
    span = np.asarray(points_max, dtype=float) - np.asarray(points_min, dtype=float)
    return span + margin * check_positive("L0", L0)


def _modes(length: float, pixel: float) -> int:
    n = int(math.ceil(length / pixel))
    return n + (n % 2)  # even: finufft's modes -K/2 .. K/2-1


def screen_memory_bytes(size: ArrayLike, pixel: float) -> int:
    """Approximate peak memory (bytes) of one :class:`PeriodicScreen` of ``size`` (m) at ``pixel`` (m)."""
    Lx, Ly = np.asarray(size, dtype=float)
    return BYTES_PER_MODE * _modes(Lx, pixel) * _modes(Ly, pixel)


@dataclass
class PeriodicScreen:
    """One layer's periodic von Kármán screen as a finite Fourier series.

    Parameters
    ----------
    r0 : float
        Fried parameter of the whole atmosphere (m, at the phase wavelength).
    L0 : float
        The layer's outer scale (m).
    weight : float
        The layer's Cn² fraction ``ρ_l`` (its PSD is ``ρ_l P(f; r0, L0)``).
    size : (float, float)
        Requested torus sides ``(Lx, Ly)`` in metres (rounded up to whole pixels).
    pixel : float
        Screen pixel ``p`` (m): modes up to ``1/(2p)`` cycles per metre per axis.
    rng : numpy.random.Generator
    eps : float
        Relative precision of the non-uniform FFT.
    """

    r0: float
    L0: float
    weight: float
    size: tuple[float, float]
    pixel: float
    rng: np.random.Generator
    eps: float = 1e-8

    def __post_init__(self) -> None:
        check_positive("r0", self.r0)
        check_positive("L0", self.L0)
        check_positive("weight", self.weight)
        check_positive("pixel", self.pixel)
        if not isinstance(self.rng, np.random.Generator):
            raise ValueError("rng must be a seeded numpy.random.Generator")
        self.n_modes = (_modes(float(self.size[0]), self.pixel), _modes(float(self.size[1]), self.pixel))
        self.lengths = (self.n_modes[0] * self.pixel, self.n_modes[1] * self.pixel)
        std = np.sqrt(self.mode_variance())
        c = self.rng.standard_normal(self.n_modes) * std
        c = c + 1j * (self.rng.standard_normal(self.n_modes) * std)
        self.coefficients = c

    def frequencies(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Mode frequencies ``fx (Kx, 1)`` and ``fy (1, Ky)`` in cycles per metre (finufft order)."""
        Kx, Ky = self.n_modes
        fx = (np.arange(Kx) - Kx // 2) / self.lengths[0]
        fy = (np.arange(Ky) - Ky // 2) / self.lengths[1]
        return fx[:, None], fy[None, :]

    def mode_variance(self) -> NDArray[np.float64]:
        """``ρ P(|f_k|) / (Lx Ly)`` per mode (rad²): half of ``E|c_k|²``."""
        fx, fy = self.frequencies()
        return self.weight * von_karman_psd(np.hypot(fx, fy), self.r0, self.L0) / (self.lengths[0] * self.lengths[1])

    def _series(self, coef: NDArray[np.complex128], xy: NDArray[np.float64]) -> NDArray[np.float64]:
        import finufft

        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        # the phase of mode k at x is 2π k x / L; finufft folds angles outside [-π, π) itself,
        # so bring them near 0 (relative to the torus) first: the precision holds for |angle| < a few π
        ax = xy[:, 0] * (1.0 / self.lengths[0])
        ay = xy[:, 1] * (1.0 / self.lengths[1])
        ax -= np.round(ax)
        ay -= np.round(ay)
        ax *= 2 * np.pi
        ay *= 2 * np.pi
        return finufft.nufft2d2(ax, ay, coef, eps=self.eps, isign=1, upsampfac=UPSAMPLING).real

    def __call__(self, xy: ArrayLike) -> NDArray[np.float64]:
        """Phase (rad) at points ``xy (..., 2)`` (m), exact up to ``eps``; shape ``xy.shape[:-1]``."""
        xy = np.asarray(xy, dtype=np.float64)
        return self._series(self.coefficients, xy).reshape(xy.shape[:-1])

    def covariance(self, dxy: ArrayLike) -> NDArray[np.float64]:
        """The screen ensemble's exact covariance ``Σ_k ρ P(f_k)/(Lx Ly) cos(2π f_k·r)`` at separations ``dxy (..., 2)``.

        This is what the construction delivers (periodised and band-limited),
        to compare with the continuous :func:`~stgpao.atmosphere.von_karman_covariance`.
        """
        dxy = np.asarray(dxy, dtype=np.float64)
        return self._series(self.mode_variance().astype(np.complex128), dxy).reshape(dxy.shape[:-1])
