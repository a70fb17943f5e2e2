"""Translating von Kármán phase screens, evaluated exactly at any point and time.

Each layer ``l`` is an independent periodic screen written as a finite
Fourier series over an ``Lx × Ly`` torus,

    φ0(x) = Re Σ_k c_k exp(2πi (kx x / Lx + ky y / Ly)),
    c_k = (ξ1 + i ξ2) · sqrt(ρ_l P(|f_k|) T(f_k) / (Lx Ly)),   f_k = (kx / Lx, ky / Ly),

with ``ξ`` independent standard normals, ``P`` the von Kármán PSD
(:func:`stgpao.atmosphere.von_karman_psd`, at the atmosphere's ``r0`` and the
layer's ``L0``; ``ρ_l`` the layer's Cn² fraction, so the layer has
``ρ_l r0^(-5/3)``) and ``T`` a smooth band taper (:func:`band_taper`).  The
real part of a series with independent complex coefficients has covariance
``Σ_k ρ_l P T (f_k)/(Lx Ly) cos(2π f_k·r)``, which by the Poisson summation
formula is the *periodised* covariance of the band-limited spectrum ``P T``:

* the torus covers the points the pupil sweeps over the run plus a margin of
  ``margin · L0`` on each axis (default 2: every periodic image of a point lies
  at least ``2 L0`` from the others, where ``c(2 L0) ≈ 1e-5 c(0)``), so no
  turbulence is seen twice;
* the band reaches ``1 / (2 p)`` with a screen pixel ``p = h / oversample``
  (``h`` the node spacing; default ``oversample = 2``, twice the node Nyquist
  frequency), rolled off from ``0.75 / (2p)``.

The rest of the spectrum, ``P (1 − T)``, seen at the nodes, is the
:class:`NodeRemainder`: a stationary field on the node lattice, drawn
independently for each frame.  Screens plus remainder have exactly the von
Kármán covariance at every separation within a frame (tests: structure
function within 2e-4 at 1–10 nodes, slope covariances within 1e-5 of the
slope variance, which the slope-noise estimate at S/N 100 needs).  Between
frames the remainder (variance ~0.015 rad² at h = 5 cm, r0 = 15 cm) is white
instead of frozen: lagged covariances miss its correlation ``c_rest(δ + τ v)``,
which matters only at sub-node ``|δ + τ v|``.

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

__all__ = ["layer_translation", "PeriodicScreen", "NodeRemainder", "band_taper", "screen_size", "screen_memory_bytes"]

#: finufft's upsampling factor (1.25: a smaller fine grid, and faster here than 2 at the same precision).
UPSAMPLING = 1.25
#: Bytes per Fourier mode a screen needs while it is drawn and evaluated: the complex
#: coefficients (16), the mode variances, normal draws and their temporaries (48),
#: finufft's upsampled complex grid (25); 1.4 GB peak measured for 11 M modes and 40 M points.
BYTES_PER_MODE = 16 + 48 + int(math.ceil(16 * UPSAMPLING**2))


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


def band_taper(f: ArrayLike, band: float, taper: float = 0.75) -> NDArray[np.float64]:
    """Per-axis weight of the screens' band: 1 up to ``taper · band``, a cos² roll-off to 0 at ``band``.

    The screens carry ``P · T(fx) T(fy)`` and :class:`NodeRemainder` the rest,
    ``P · (1 − T(fx) T(fy))``; a smooth split keeps both covariances short-ranged.
    """
    u = np.abs(np.asarray(f, dtype=np.float64))
    a = taper * band
    x = np.clip((u - a) / (band - a), 0.0, 1.0)
    return np.cos(0.5 * np.pi * x) ** 2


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

    @property
    def band(self) -> float:
        """Band edge ``1/(2p)`` in cycles per metre."""
        return 0.5 / self.pixel

    def mode_variance(self) -> NDArray[np.float64]:
        """``ρ P(|f_k|) T(fx) T(fy) / (Lx Ly)`` per mode (rad²), half of ``E|c_k|²`` (:func:`band_taper`)."""
        fx, fy = self.frequencies()
        T = band_taper(fx, self.band) * band_taper(fy, self.band)
        return self.weight * T * von_karman_psd(np.hypot(fx, fy), self.r0, self.L0) / (self.lengths[0] * self.lengths[1])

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


def _square_tail_integral(F: float) -> float:
    """``∫ |f|^(-11/3) d²f`` over the plane outside the square ``|fx|, |fy| ≤ F`` (cycles/m)."""
    th = (np.arange(4096) + 0.5) * (2 * np.pi / 4096)
    m = np.maximum(np.abs(np.cos(th)), np.abs(np.sin(th)))
    return float(0.6 * F ** (-5 / 3) * np.mean(m ** (5 / 3)) * 2 * np.pi)


class NodeRemainder:
    """The von Kármán power the screens' band leaves out, as a field on the node lattice, one draw per frame.

    The screens hold ``P T(fx) T(fy)`` (:func:`band_taper`, zero beyond
    ``|fx|, |fy| = band``); the rest of the spectrum, seen at nodes of
    spacing ``h``, is a stationary lattice field with the aliased spectral density

        S(g) = Σ_n Σ_l ρ_l P_l(|g + n/h|) · (1 − T T)(g + n/h),

    ``g`` in the lattice's Brillouin zone ``[−1/(2h), 1/(2h))²``.  It is drawn
    on a periodic ``n × n`` lattice (``n`` at least twice the node grid, so
    periodic images are a pupil away) from independent Fourier modes of
    variance ``S(g_k)/(n h)²``: exact at the nodes, so the sum of screens and
    remainder has exactly the von Kármán covariance at every separation
    within a frame.  Each frame gets an independent draw: the remainder's
    frozen-flow correlation between frames (``c_rest(δ + τ v)``, at most its
    variance, 0.1–0.2 % of a slope's variance at h = 5 cm) is what the
    simulation leaves out, and makes a lag-0 excess that a noise estimate
    reads as slope noise; ``simulate_telemetry`` therefore adds it only with
    ``remainder=True``.  Aliases ``|n| ≤ n_alias`` are summed exactly,
    the rest as the integral of the Kolmogorov tail.
    """

    def __init__(
        self,
        r0: float,
        L0s: ArrayLike,
        weights: ArrayLike,
        h: float,
        band: float,
        n_side: int,
        rng: np.random.Generator,
        n_alias: int = 8,
    ) -> None:
        check_positive("h", h)
        check_positive("band", band)
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a seeded numpy.random.Generator")
        self.h, self.band, self.rng = float(h), float(band), rng
        n = 2 * int(n_side)
        self.n = n + (n % 2)
        g = np.fft.fftfreq(self.n, d=self.h)  # cycles/m
        S = np.zeros((self.n, self.n))
        aliases = np.arange(-n_alias, n_alias + 1) / self.h
        fy = g[:, None] + aliases[None, :]  # (n, A)
        ty = band_taper(fy, self.band)
        for ax in aliases:
            fx = g + ax
            tx = band_taper(fx, self.band)
            f = np.hypot(fx[None, :, None], fy[:, None, :])  # (n_y, n_x, A)
            P = np.zeros(f.shape)
            for w, L0 in zip(np.atleast_1d(weights), np.atleast_1d(L0s)):
                P += w * von_karman_psd(f, r0, float(L0))
            S += np.sum(P * (1.0 - tx[None, :, None] * ty[:, None, :]), axis=2)
        # aliases beyond n_alias: the Kolmogorov tail, spread evenly over the zone (area 1/h²)
        total_w = float(np.sum(weights))
        from ..atmosphere import VK_PSD_CONSTANT

        S += total_w * VK_PSD_CONSTANT * r0 ** (-5 / 3) * _square_tail_integral((n_alias + 0.5) / self.h) * self.h**2
        self.spectrum = S  # rad² m², on the fftfreq grid [iy, ix]
        self.mode_std = np.sqrt(S) / (self.n * self.h)

    @property
    def variance(self) -> float:
        """Variance (rad²) of the remainder at a node."""
        return float(np.sum(self.mode_std**2))

    def covariance(self, my: ArrayLike, mx: ArrayLike) -> NDArray[np.float64]:
        """Covariance (rad²) of the remainder between nodes ``(my, mx)`` lattice steps apart."""
        c = np.fft.fft2(self.mode_std**2).real  # Σ_k var_k cos(2π k·m/n) = Re FFT (var is even)
        return c[np.mod(np.asarray(my), self.n), np.mod(np.asarray(mx), self.n)]

    def draw(self, index: NDArray[np.int64], out: NDArray[np.float64]) -> NDArray[np.float64]:
        """Add one independent draw per frame (row of ``out``, ``(T, len(index))``) at lattice nodes ``index`` [iy, ix].

        ``index`` is ``(n_nodes, 2)`` on the node grid (``PhaseGrid.node_index``); ``out`` is returned.
        """
        from scipy import fft

        iy, ix = np.asarray(index)[:, 0], np.asarray(index)[:, 1]
        for a in range(0, out.shape[0], 2):  # real and imaginary parts: two independent frames per FFT
            c = self.rng.standard_normal((self.n, self.n)) + 1j * self.rng.standard_normal((self.n, self.n))
            c *= self.mode_std
            field = fft.fft2(c, overwrite_x=True)[iy, ix]
            out[a] += field.real
            if a + 1 < out.shape[0]:
                out[a + 1] += field.imag
        return out
