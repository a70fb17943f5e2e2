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

The rest of the spectrum, ``ρ_l P (1 − T(fx) T(fy))``, is the remainder
(variance :func:`remainder_variance`, about 0.015 rad² at h = 5 cm,
r0 = 15 cm, pixel h/2), in one of two forms:

* :class:`FrozenRemainder` (the default of ``simulate_telemetry``): per layer
  ``M`` random Fourier features (frequencies drawn from the remainder's
  spectrum over the whole plane, uniform phases), a field defined everywhere
  that translates with its layer's screen, so screens plus remainder are
  frozen flow with the continuous von Kármán covariance at every separation
  and lag (over the ensemble of features; one draw of ``M = 1024`` features
  is off by about ``V / sqrt(2M)`` at nonzero separations).  It is evaluated
  exactly at the shifted points as a matrix product (:meth:`FrozenRemainder.add`);
* :class:`NodeRemainder`: a stationary field on the node lattice, exact at the
  nodes within a frame, drawn independently for each frame (white in time:
  lagged covariances miss its correlation ``c_rest(δ + τ v)``).

Screens plus the node remainder have exactly the von Kármán covariance
within a frame (tests: structure function within 2e-4 at 1–10 nodes, slope
covariances within 1e-5 of the slope variance, which the slope-noise
estimate at S/N 100 needs); the frozen remainder has the same spectrum (its
variance agrees with the node remainder's to 1e-5, its features' covariance
at lattice offsets within the Monte Carlo error of 200,000 features).

Units: positions, translations and sizes in metres, frequencies in cycles per
metre, phase in radians, PSDs in rad² m², variances and covariances in rad².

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

__all__ = [
    "layer_translation",
    "PeriodicScreen",
    "FrozenRemainder",
    "NodeRemainder",
    "band_taper",
    "remainder_variance",
    "screen_size",
    "screen_memory_bytes",
]

#: finufft's upsampling factor (1.25: a smaller fine grid, and faster here than 2 at the same precision).
UPSAMPLING = 1.25
#: Bytes per Fourier mode a screen needs while it is drawn and evaluated: the complex
#: coefficients (16), the mode variances, normal draws and their temporaries (48),
#: finufft's upsampled complex grid (25); 1.4 GB peak measured for 11 M modes and 40 M points.
BYTES_PER_MODE = 16 + 48 + int(math.ceil(16 * UPSAMPLING**2))
#: Random Fourier features of a :class:`FrozenRemainder` (per layer).
N_FEATURES = 1024
#: Working memory (bytes) of one :meth:`FrozenRemainder.add` block (features × points and features × times).
REMAINDER_BLOCK_BYTES = 256 * 2**20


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
    """The von Kármán power the screens' band leaves out, as a field on the node lattice, one draw per frame (white in time).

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
    variance, 0.1–0.2 % of a slope's variance at h = 5 cm) is left out
    (``simulate_telemetry(..., remainder="white")``; the default,
    :class:`FrozenRemainder`, keeps it).  Aliases ``|n| ≤ n_alias`` are
    summed exactly, the rest as the integral of the Kolmogorov tail.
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


def _gauss(a: float, b: float, n: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Gauss–Legendre nodes and weights on ``[a, b]``."""
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (b - a) * x + 0.5 * (b + a), 0.5 * (b - a) * w


def remainder_variance(r0: float, L0: float, weight: float, band: float, taper: float = 0.75, n: int = 96) -> float:
    """``V = ∫ ρ P(|f|; r0, L0) (1 − T(fx) T(fy)) d²f`` (rad²): the variance the screens' band leaves out.

    ``T`` is :func:`band_taper`.  By the eightfold symmetry, ``V`` is 8 times
    the integral over ``fx ≥ fy ≥ 0``: inside the square ``|fx|, |fy| ≤ band``
    by Gauss–Legendre quadrature on the pieces where the integrand is smooth
    (``fx`` in ``[a, band]``, ``a = taper · band``, below and above
    ``fy = a``); outside it, where ``T = 0``, radially in closed form,

        ∫_{r_s}^∞ C r0^(-5/3) (r² + L0^(-2))^(-11/6) r dr = (3/5) C r0^(-5/3) (r_s² + L0^(-2))^(-5/6),

    with ``r_s = band / cos θ`` the square's edge, and then over ``θ`` in
    ``[0, π/4]`` by quadrature (``C`` = :data:`~stgpao.atmosphere.VK_PSD_CONSTANT`).
    """
    from ..atmosphere import VK_PSD_CONSTANT

    check_positive("r0", r0)
    check_positive("L0", L0)
    check_positive("band", band)
    B, a = float(band), float(taper) * float(band)
    fx, wx = _gauss(a, B, n)
    Tx = band_taper(fx, B, taper)
    # fy in [0, a]: T(fy) = 1
    s, ws = _gauss(0.0, 1.0, n)
    fy = a * s[None, :]
    inner = np.sum(wx[:, None] * a * ws[None, :] * von_karman_psd(np.hypot(fx[:, None], fy), r0, L0) * (1 - Tx[:, None]))
    # fy in [a, fx]: fy = a + (fx − a) s
    fy = a + (fx[:, None] - a) * s[None, :]
    jac = (fx - a)[:, None] * ws[None, :]
    P = von_karman_psd(np.hypot(fx[:, None], fy), r0, L0)
    inner += np.sum(wx[:, None] * jac * P * (1 - Tx[:, None] * band_taper(fy, B, taper)))
    th, wt = _gauss(0.0, 0.25 * np.pi, n)
    outer = np.sum(wt * 0.6 * VK_PSD_CONSTANT * r0 ** (-5 / 3) * ((B / np.cos(th)) ** 2 + L0**-2) ** (-5 / 6))
    return float(8 * check_positive("weight", weight) * (inner + outer))


class FrozenRemainder:
    """The power beyond the screens' band as a frozen field: random Fourier features that translate with the layer.

    The layer's screen carries ``ρ P T(fx) T(fy)`` (:func:`band_taper`); the
    remainder carries the rest of the spectrum over the whole plane,

        φ_rem(y) = sqrt(2 V / M) Σ_j cos(2π f_j·y + θ_j),

    ``V`` = :func:`remainder_variance`, ``θ_j`` uniform phases and ``M``
    frequencies ``f_j`` (cycles/m) drawn from the density
    ``ρ P(|f|) (1 − T T) / V``: proposed with ``|f|`` from the power law
    ``∝ |f|^(-11/3) |f|`` above ``taper · band`` (where ``1 − T T`` starts;
    ``|f| = taper · band · u^(-3/5)``), a uniform angle, and accepted with
    probability ``(1 − T T) · (|f|² / (|f|² + L0^(-2)))^(11/6) ≤ 1`` (the von
    Kármán PSD over its power law).  No upper cut: the tail beyond any
    frequency is in the draw.

    Over the ensemble of features and phases the covariance is
    ``V E[cos(2π f·r)] = ∫ ρ P (1 − T T) cos(2π f·r) d²f``, the remainder's
    exact continuous covariance at every separation, and the layer's phase
    ``φ_rem(x + s(t))`` is frozen flow at every scale.  One realisation's
    covariance is ``V mean_j cos(2π f_j·r)`` (:meth:`covariance`): exact at
    ``r = 0``, off by about ``V / sqrt(2 M)`` (standard deviation) elsewhere,
    2 % of ``V`` at the default ``M = 1024``, while ``V`` itself is about
    2·10⁻³ of a slope's variance (stencil model, h = 5 cm, pixel h/2): a
    5·10⁻⁵ error, below the slope noise at S/N 100.  The field is a sum of
    ``M`` cosines, Gaussian only in the limit of many features.

    Parameters
    ----------
    r0 : float
        Fried parameter of the whole atmosphere (m).
    L0 : float
        The layer's outer scale (m).
    weight : float
        The layer's Cn² fraction ``ρ``.
    band : float
        The screens' band edge ``1/(2p)`` (cycles/m).
    rng : numpy.random.Generator
        Draws the frequencies and phases.
    n_features : int
        ``M`` (default :data:`N_FEATURES`).
    taper : float
        Start of the band roll-off, a fraction of ``band`` (:func:`band_taper`).
    """

    def __init__(
        self,
        r0: float,
        L0: float,
        weight: float,
        band: float,
        rng: np.random.Generator,
        n_features: int = N_FEATURES,
        taper: float = 0.75,
    ) -> None:
        from ..checks import check_int

        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a seeded numpy.random.Generator")
        M = check_int("n_features", n_features, 1)
        self.r0, self.L0, self.weight, self.band = float(r0), float(L0), float(weight), float(band)
        self.variance = remainder_variance(self.r0, self.L0, self.weight, self.band, taper)
        f_min, k2 = taper * self.band, self.L0**-2
        found: list[NDArray[np.float64]] = []
        n_found = 0
        while n_found < M:  # rejection sampling, about half of the proposals accepted
            u = 1.0 - rng.random((3, 2 * M))  # in (0, 1]
            f = f_min * u[0] ** (-0.6)
            ang = 2 * np.pi * u[1]
            fxy = np.stack([f * np.cos(ang), f * np.sin(ang)], axis=1)
            accept = (1 - band_taper(fxy[:, 0], self.band, taper) * band_taper(fxy[:, 1], self.band, taper)) * (
                f**2 / (f**2 + k2)
            ) ** (11 / 6)
            keep = fxy[u[2] <= accept]
            found.append(keep)
            n_found += keep.shape[0]
        self.frequencies = np.concatenate(found)[:M]  # (M, 2) cycles/m
        self.phases = 2 * np.pi * rng.random(M)
        self.amplitude = math.sqrt(2 * self.variance / M)

    @property
    def n_features(self) -> int:
        return int(self.frequencies.shape[0])

    def _angles(self, xy: NDArray[np.float64], j: slice) -> NDArray[np.float64]:
        """``2π (f_j·y mod 1)`` (rad), ``(n, len(j))``: reduced to a cycle before the multiplication by 2π."""
        c = xy @ self.frequencies[j].T
        c -= np.round(c)
        c *= 2 * np.pi
        return c

    def __call__(self, xy: ArrayLike) -> NDArray[np.float64]:
        """The field (rad) at points ``xy (..., 2)`` (m), summed directly; shape ``xy.shape[:-1]``."""
        xy = np.asarray(xy, dtype=np.float64)
        pts = xy.reshape(-1, 2)
        out = np.zeros(pts.shape[0])
        step = max(1, REMAINDER_BLOCK_BYTES // (24 * self.n_features))
        for a in range(0, pts.shape[0], step):
            ang = self._angles(pts[a : a + step], slice(None))
            ang += self.phases[None, :]
            out[a : a + step] = self.amplitude * np.cos(ang).sum(axis=1)
        return out.reshape(xy.shape[:-1])

    def covariance(self, dxy: ArrayLike) -> NDArray[np.float64]:
        """This realisation's covariance ``V mean_j cos(2π f_j·r)`` (rad²) at separations ``dxy (..., 2)`` (m).

        The average over the phases ``θ_j`` with the frequencies held; its
        average over the frequencies is the remainder's continuous covariance.
        """
        dxy = np.asarray(dxy, dtype=np.float64)
        r = dxy.reshape(-1, 2)
        return (self.variance * np.cos(self._angles(r, slice(None))).mean(axis=1)).reshape(dxy.shape[:-1])

    @staticmethod
    def blocks(n_points: int, n_times: int, n_features: int = N_FEATURES) -> tuple[int, int, int]:
        """Features and times per block of :meth:`add`, and the block's peak working memory (bytes).

        ``m`` features at ``N`` points take ``20 N m`` bytes while their cos and
        sin are formed (double-precision angles and cos or sin, the single-precision
        pair) and ``8 N m`` after; ``k`` times add ``20 k m`` (the same at the
        translations) and ``4 k N`` (the product): at most
        :data:`REMAINDER_BLOCK_BYTES` (more only when a single feature and time exceed it).
        """
        N = max(int(n_points), 1)
        m = max(1, min(int(n_features), REMAINDER_BLOCK_BYTES // (2 * 20 * N)))
        k = max(1, min(int(n_times), (REMAINDER_BLOCK_BYTES - 8 * N * m) // (20 * m + 4 * N)))
        return m, k, max(20 * N * m, 8 * N * m + 20 * k * m + 4 * k * N)

    def add(self, xy: ArrayLike, shifts: ArrayLike, out: NDArray[np.float64]) -> NDArray[np.float64]:
        """Add ``φ_rem(x_n + s_k)`` to ``out[k, n]`` for points ``xy (N, 2)`` and translations ``shifts (K, 2)`` (m).

        ``cos(2π f·(x + s) + θ) = cos(α + θ) cos β − sin(α + θ) sin β`` with
        ``α = 2π f·x``, ``β = 2π f·s``: one real matrix product
        ``[cos β, −sin β] (K × 2m) @ [cos(α + θ); sin(α + θ)] (2m × N)`` per block of
        ``m`` features and a block of times (:meth:`blocks`), exact for any translation.
        The angles are formed in double precision, reduced to a cycle, and the
        product is taken in single precision (twice as fast; its rounding,
        about 1e-6 of the field's standard deviation, is far below anything
        the field is used for).
        ``out`` (``(K, N)``) is returned.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        s = np.asarray(shifts, dtype=np.float64).reshape(-1, 2)
        if out.shape != (s.shape[0], xy.shape[0]):
            raise ValueError(f"out must have shape {(s.shape[0], xy.shape[0])}, got {out.shape}")
        M = self.n_features
        m, k, _ = self.blocks(xy.shape[0], s.shape[0], M)
        for j0 in range(0, M, m):
            j = slice(j0, min(j0 + m, M))
            ang = self._angles(xy, j)
            ang += self.phases[None, j]
            points = np.empty((2 * ang.shape[1], xy.shape[0]), dtype=np.float32)
            points[: ang.shape[1]] = np.cos(ang).T
            points[ang.shape[1] :] = np.sin(ang).T
            points *= np.float32(self.amplitude)
            del ang
            for a in range(0, s.shape[0], k):
                b = self._angles(s[a : a + k], j)
                shift = np.empty((b.shape[0], 2 * b.shape[1]), dtype=np.float32)
                shift[:, : b.shape[1]] = np.cos(b)
                shift[:, b.shape[1] :] = np.sin(b)
                shift[:, b.shape[1] :] *= -1
                out[a : a + k] += shift @ points
        return out
