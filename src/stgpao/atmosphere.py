"""Von Kármán turbulence statistics and layered frozen-flow atmospheres.

Units: metres, seconds, phase in radians at the wavelength ``r0`` is quoted
at (500 nm unless stated otherwise).  Wind direction is the direction of the
velocity vector ``v = speed * (cos θ, sin θ)`` with θ in degrees from the +x
axis; frozen flow means ``ψ(x, t) = φ(x + v t)`` (the pattern moves toward −v,
the same convention as HCIPy's ``InfiniteAtmosphericLayer(velocity=v)``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import gamma, kv

from .checks import check_finite, check_outer_scale, check_positive, check_range

__all__ = [
    "VK_COVARIANCE_CONSTANT",
    "VK_PSD_CONSTANT",
    "von_karman_covariance",
    "von_karman_psd",
    "structure_function",
    "Layer",
    "Atmosphere",
    "paper_atmosphere",
    "rad_to_nm",
    "rad2_to_nm2",
]

#: Γ(11/6) / (2^(5/6) π^(8/3)) · (24/5 Γ(6/5))^(5/6)  (docs/method.md; the paper prints √2 for 2^(5/6))
VK_COVARIANCE_CONSTANT: float = float(gamma(11 / 6) / (2 ** (5 / 6) * math.pi ** (8 / 3)) * (24 / 5 * gamma(6 / 5)) ** (5 / 6))
#: (24/5 Γ(6/5))^(5/6) Γ(11/6)² / (2 π^(11/3)) ≈ 0.0229, PSD in cycles per metre
VK_PSD_CONSTANT: float = float((24 / 5 * gamma(6 / 5)) ** (5 / 6) * gamma(11 / 6) ** 2 / (2 * math.pi ** (11 / 3)))
_XK_AT_ZERO: float = float(2 ** (-1 / 6) * gamma(5 / 6))  # lim x→0 x^(5/6) K_(5/6)(x)

#: Kolmogorov's structure-function constant, ``D(r) = 6.8839 (r / r0)^(5/3)``: the small-``r/L0`` limit of
#: :func:`structure_function`, ``2 C (2π)^(5/3) · π / (2 sin(5π/6)) · 2^(−5/6) / Γ(11/6)``.
KOLMOGOROV_CONSTANT: float = float(
    2
    * VK_COVARIANCE_CONSTANT
    * (2 * math.pi) ** (5 / 3)
    * math.pi
    / (2 * math.sin(5 * math.pi / 6))
    * 2 ** (-5 / 6)
    / gamma(11 / 6)
)

#: Accepted ranges (bounds of physical sense that keep every covariance finite):
#: r0 in metres, the wavelength in metres, the frame period in seconds, wind speeds in m/s.
R0_RANGE: tuple[float, float] = (1e-4, 1e3)
WAVELENGTH_RANGE: tuple[float, float] = (1e-9, 1e-3)
DT_RANGE: tuple[float, float] = (1e-7, 100.0)
MAX_WIND_SPEED: float = 1000.0
#: Largest turning rate of a layer's wind direction accepted, deg/s (:class:`Layer`).
MAX_DIRECTION_RATE: float = 360.0


#: Beyond ``x = 2πr/L0 = 700`` the shape ``x^(5/6) K_(5/6)(x) < 1e-300``: zero, not tabulated.
_X_NEGLIGIBLE = 700.0
#: Below ``x = 0.3`` the tabulated structure function takes the Bessel series (:func:`_xk_deficit`).
_X_SERIES = 0.3


class _Piecewise:
    """``g`` on ``[lo, hi]`` as polynomials of degree ``degree`` on equal intervals of about ``width``, each the
    interpolant at its Chebyshev points; evaluated by Horner's scheme (outside ``[lo, hi]``: the end polynomials)."""

    def __init__(self, g, lo: float, hi: float, width: float, degree: int = 8) -> None:
        m = max(1, int(np.ceil((hi - lo) / width)))
        self.lo, self.w = lo, (hi - lo) / m
        k = np.arange(degree + 1)
        t = np.cos(np.pi * (k + 0.5) / (degree + 1))
        z = lo + (np.arange(m)[:, None] + 0.5 + 0.5 * t[None, :]) * self.w
        V = np.vander(t, degree + 1, increasing=True)
        # (degree + 1, m): row k holds the t^k coefficient of every interval (monomials in t ∈ [−1, 1]); one
        # contiguous row per Horner step keeps the gathers in cache
        self.coef = np.ascontiguousarray(np.linalg.solve(V, g(z).T))

    def __call__(self, z: NDArray[np.float64]) -> NDArray[np.float64]:
        u = z - self.lo
        u /= self.w
        i = u.astype(np.intp)
        np.clip(i, 0, self.coef.shape[1] - 1, out=i)
        t = u - i
        t *= 2.0
        t -= 1.0
        d = self.coef.shape[0] - 1
        y = np.take(self.coef[d], i)
        for k in range(d - 1, -1, -1):
            y *= t
            y += np.take(self.coef[k], i, out=u)
        return y


def _xk(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return x ** (5 / 6) * kv(5 / 6, x)


#: Below ``x = _X_ROOT`` the tabulated shape is a polynomial in ``s = x^(1/3)``, above it one in ``x``.
_X_ROOT = 0.1


class _VonKarmanShape:
    """``f(x) = x^(5/6) K_(5/6)(x)`` on ``[0, x_max]`` as piecewise polynomials (two :class:`_Piecewise`).

    ``f = P(x²) + x^(5/3) Q(x²)`` with ``P, Q`` entire: an entire function of ``s = x^(1/3)``
    (``x² = s⁶``, ``x^(5/3) = s⁵``) but not of ``x`` at 0.  Below :data:`_X_ROOT` it is tabulated in ``s``
    (degree 8 on intervals of 0.02), above in ``x`` (degree 6 on intervals of 0.01, where it is smooth),
    which spares the cube root of most points.  Both
    reproduce ``scipy.special.kv`` to ~2e-15 absolute (tested), several times faster than calling it on
    every lattice point.
    """

    def __init__(self, x_max: float) -> None:
        self.root = _Piecewise(lambda s: _xk(s**3), 0.0, _X_ROOT ** (1 / 3), 0.02, 8)
        self.linear = _Piecewise(_xk, _X_ROOT, max(x_max, 2 * _X_ROOT), 0.01, 6)

    def __call__(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        y = self.linear(x)
        small = x < _X_ROOT
        if small.any():
            xs = x[small]
            ys = self.root(np.cbrt(xs))
            ys[xs < 1e-10] = _XK_AT_ZERO
            y[small] = ys
        return y


_SHAPES: dict[float, _VonKarmanShape] = {}


def _xk_tabulated(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``x^(5/6) K_(5/6)(x)`` through a cached :class:`_VonKarmanShape`; 0 from ``x = _X_NEGLIGIBLE`` on."""
    x_max = float(x.max()) if x.size else 0.0
    if x_max < _X_NEGLIGIBLE:
        return _shape_for(x_max)(x)
    out = np.zeros(x.shape)
    near = x < _X_NEGLIGIBLE  # e.g. a huge delay: nothing to tabulate, the covariance is 0
    xn = x[near]
    out[near] = _shape_for(float(xn.max()) if xn.size else 0.0)(xn)
    return out


def _shape_for(x_max: float) -> _VonKarmanShape:
    """The cached :class:`_VonKarmanShape` that covers ``[0, x_max]`` (upper ends ``s³`` with ``s`` in quarter
    steps: few shapes)."""
    s_max = max(1.0, np.ceil(float(np.cbrt(x_max)) * 4.0 + 1e-9) / 4.0)
    if s_max not in _SHAPES:
        _SHAPES[s_max] = _VonKarmanShape(s_max**3)
    return _SHAPES[s_max]


def von_karman_covariance(r: ArrayLike, r0: float, L0: float, tabulated: bool = False) -> NDArray[np.float64]:
    """Von Kármán phase covariance ``c(r)``.

    Parameters
    ----------
    r : array_like
        Separation(s) in metres (any shape, ``r >= 0``).
    r0 : float
        Fried parameter in metres, at the wavelength the phase is expressed at.
    L0 : float
        Outer scale in metres.
    tabulated : bool
        Evaluate ``x^(5/6) K_(5/6)(x)`` from a cached piecewise-polynomial
        table (~2e-15 absolute in the shape against ``scipy.special.kv``, about ten times
        faster; how the covariance tables evaluate frozen-flow layers on
        their lattices) instead of calling ``kv`` at every point.

    Returns
    -------
    ndarray
        Covariance in rad², same shape as ``r``; exact at ``r = 0`` (analytic
        limit ``x^(5/6) K_(5/6)(x) → 2^(-1/6) Γ(5/6)``).  Kolmogorov turbulence
        (``L0 = inf``) has no finite covariance: use :func:`structure_function`.
    """
    check_positive("r0", r0)
    if check_outer_scale("L0", L0) == math.inf:
        raise ValueError(
            "L0 = inf (Kolmogorov) has no finite phase covariance; use structure_function, or the "
            "piston-free quantities (slopes, DM space) that stgpao builds from it"
        )
    r = np.asarray(r, dtype=np.float64)
    if tabulated:
        out = _xk_tabulated((2 * np.pi / L0) * np.abs(r))
    else:
        x = 2 * math.pi * np.abs(r) / L0
        out = np.empty_like(x)
        small = x < 1e-10
        xs = x[~small]
        out[~small] = xs ** (5 / 6) * kv(5 / 6, xs)
        out[small] = _XK_AT_ZERO
    return VK_COVARIANCE_CONSTANT * (L0 / r0) ** (5 / 3) * out


def von_karman_psd(f: ArrayLike, r0: float, L0: float) -> NDArray[np.float64]:
    """Von Kármán phase power spectral density.

    Parameters
    ----------
    f : array_like
        Spatial frequency modulus in cycles per metre.
    r0 : float
        Fried parameter in metres.
    L0 : float
        Outer scale in metres.

    Returns
    -------
    ndarray
        PSD in rad² m², normalised so that its 2-D integral over ``f`` is
        ``von_karman_covariance(0, r0, L0)`` (Wiener–Khinchin).
    """
    check_positive("r0", r0)
    check_positive("L0", L0)
    f = np.asarray(f, dtype=np.float64)
    return VK_PSD_CONSTANT * r0 ** (-5 / 3) * (f**2 + L0**-2) ** (-11 / 6)


def _xk_deficit(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """``2^(-1/6) Γ(5/6) − x^(5/6) K_(5/6)(x)`` without cancellation at small ``x``.

    Uses ``K_ν = π (I_−ν − I_ν) / (2 sin νπ)`` and the power series of
    ``I_±ν`` for ``x < 2``; the direct difference above.
    """
    nu = 5 / 6
    out = np.empty_like(x)
    big = x >= 2.0
    out[big] = _XK_AT_ZERO - x[big] ** nu * kv(nu, x[big])
    xs = x[~big]
    q = (xs / 2) ** 2  # < 1: the terms fall faster than 1/(k!)², 20 of them reach 1e-30
    s_plus = np.zeros_like(xs)
    s_minus = np.zeros_like(xs)
    term_p = np.full_like(xs, 1.0 / gamma(nu + 1))  # k = 0 term of Σ q^k / (k! Γ(k+ν+1))
    term_m = q / gamma(2 - nu)  # k = 1 term of Σ_{k>=1} q^k / (k! Γ(k−ν+1))
    for k in range(20):
        s_plus += term_p
        s_minus += term_m
        term_p = term_p * (q / ((k + 1) * (k + 1 + nu)))
        term_m = term_m * (q / ((k + 2) * (k + 2 - nu)))
    out[~big] = math.pi / (2 * math.sin(nu * math.pi)) * (xs ** (2 * nu) * 2 ** (-nu) * s_plus - 2**nu * s_minus)
    return out


def structure_function(r: ArrayLike, r0: float, L0: float, tabulated: bool = False) -> NDArray[np.float64]:
    """Phase structure function ``D(r) = 2 (c(0) − c(r))`` in rad².

    Evaluated without cancellation (series of the Bessel functions at small
    ``r/L0``), so it is accurate even for ``L0 / r`` of 10⁹.  For ``r ≪ L0``
    it tends to Kolmogorov's ``6.88 (r / r0)^(5/3)``, which ``L0 = inf``
    gives exactly (:data:`KOLMOGOROV_CONSTANT`).  With ``tabulated`` the
    series is kept below ``2πr/L0 = 0.3`` and ``x^(5/6) K_(5/6)(x)`` comes
    from the table of :func:`von_karman_covariance` above it (where the
    difference from its value at 0 is not small).
    """
    check_positive("r0", r0)
    L0 = check_outer_scale("L0", L0)
    r = np.abs(np.asarray(r, dtype=np.float64))
    if L0 == math.inf:
        return KOLMOGOROV_CONSTANT * (r / r0) ** (5 / 3)
    x = 2 * math.pi * r / L0
    if not tabulated:
        return 2.0 * VK_COVARIANCE_CONSTANT * (L0 / r0) ** (5 / 3) * _xk_deficit(np.atleast_1d(x)).reshape(x.shape)
    deficit = np.empty(x.shape)
    small = x < _X_SERIES
    deficit[small] = _xk_deficit(x[small])
    deficit[~small] = _XK_AT_ZERO - _xk_tabulated((2 * np.pi / L0) * r[~small])
    return 2.0 * VK_COVARIANCE_CONSTANT * (L0 / r0) ** (5 / 3) * deficit


def rad_to_nm(phase_rad: ArrayLike, wavelength: float) -> NDArray[np.float64]:
    """Convert phase in radians at ``wavelength`` (m) to optical path in nm."""
    return np.asarray(phase_rad, dtype=np.float64) * wavelength / (2 * math.pi) * 1e9


def rad2_to_nm2(variance_rad2: ArrayLike, wavelength: float) -> NDArray[np.float64]:
    """Convert a phase variance in rad² at ``wavelength`` (m) to an optical-path variance in nm²."""
    return np.asarray(variance_rad2, dtype=np.float64) * (wavelength / (2 * math.pi) * 1e9) ** 2


@dataclass(frozen=True, repr=False)
class Layer:
    """One frozen-flow turbulent layer.

    Parameters
    ----------
    cn2 : float
        Relative strength (fraction of the integrated Cn², ``ρ_l``), > 0.
    speed : float
        Wind speed in m/s, >= 0.
    direction : float
        Direction of the wind velocity vector in degrees from the +x axis.
    L0 : float or None
        Outer scale of this layer in metres (``math.inf``: Kolmogorov); ``None`` takes the atmosphere's.
    direction_rate : float
        Rate of change of the wind direction in degrees per second (default 0).
        Only simulated telemetry turns the screen (:mod:`stgpao.telemetry`); a
        turning layer is no longer exact frozen flow, and the kernels use the
        initial ``direction``.
    """

    cn2: float
    speed: float
    direction: float
    L0: float | None = None
    direction_rate: float = 0.0

    def __post_init__(self) -> None:
        # store plain floats: numeric strings are refused here, numpy scalars converted
        object.__setattr__(self, "cn2", check_positive("layer cn2", self.cn2))
        object.__setattr__(
            self, "speed", check_range("layer speed", self.speed, 0.0, MAX_WIND_SPEED, "m/s", "no atmospheric wind is faster")
        )
        object.__setattr__(self, "direction", check_finite("layer direction", self.direction))
        check_range(
            "layer direction_rate",
            self.direction_rate,
            -MAX_DIRECTION_RATE,
            MAX_DIRECTION_RATE,
            "deg/s",
            "a full turn of the wind per second at most",
        )
        if self.speed < 0:
            raise ValueError(f"layer speed must be >= 0 m/s, got {self.speed!r}")
        if self.L0 is not None:
            object.__setattr__(self, "L0", check_outer_scale("layer L0", self.L0))

    def __repr__(self) -> str:
        extra = (f", L0={self.L0!r}" if self.L0 is not None else "") + (
            f", direction_rate={self.direction_rate!r}" if self.direction_rate else ""
        )
        return f"Layer(cn2={self.cn2!r}, speed={self.speed!r}, direction={self.direction!r}{extra})"

    @property
    def velocity(self) -> NDArray[np.float64]:
        """Wind velocity vector (vx, vy) in m/s."""
        th = math.radians(self.direction)
        return np.array([self.speed * math.cos(th), self.speed * math.sin(th)])


@dataclass(frozen=True, repr=False)
class Atmosphere:
    """A layered von Kármán atmosphere in frozen flow.

    Parameters
    ----------
    r0 : float
        Fried parameter in metres at ``wavelength``.
    L0 : float
        Default outer scale in metres; ``math.inf`` gives Kolmogorov turbulence
        (every covariance stgpao builds is piston-free, hence finite).
    layers : sequence of Layer
        The layers; their ``cn2`` are normalised to sum to one.
    wavelength : float
        Wavelength (m) at which ``r0`` is quoted and the phase is expressed.
    dt : float
        Frame period (time between WFS frames) in seconds.
    """

    r0: float
    L0: float
    layers: tuple[Layer, ...] = field(default_factory=tuple)
    wavelength: float = 500e-9
    dt: float = 2e-3

    def __post_init__(self) -> None:
        # store plain floats; bound the extremes that would overflow (r0^(-5/3)) or exhaust memory
        object.__setattr__(self, "r0", check_range("r0", self.r0, *R0_RANGE, "m", "the Fried parameter"))
        object.__setattr__(self, "L0", check_outer_scale("L0", self.L0))
        object.__setattr__(self, "wavelength", check_range("wavelength", self.wavelength, *WAVELENGTH_RANGE, "m"))
        object.__setattr__(self, "dt", check_range("dt", self.dt, *DT_RANGE, "s", "the frame period"))
        layers = tuple(self.layers)
        if len(layers) == 0:
            raise ValueError("layers must hold at least one Layer, got none")
        for lay in layers:
            if not isinstance(lay, Layer):
                raise ValueError(f"layers must be Layer objects, got {type(lay).__name__}")
        object.__setattr__(self, "layers", layers)

    def __repr__(self) -> str:
        """A short summary: r0, L0, the frame period, the coherence time and the layers (at most 8 listed)."""
        lines = [
            f"Atmosphere: {len(self.layers)} layers, r0 = {self.r0:.3g} m at {self.wavelength * 1e9:.0f} nm, "
            f"L0 = {self.L0:.3g} m, dt = {self.dt * 1e3:.3g} ms",
            f"  tau0 = {self.tau0 * 1e3:.3g} ms (5/3-moment speed {self.wind_speed_53:.3g} m/s), "
            f"mean speed {self.mean_wind_speed:.3g} m/s",
            "  layer  Cn² fraction  speed (m/s)  direction (deg)  L0 (m)",
        ]
        for i, (lay, w, L0) in enumerate(zip(self.layers[:8], self.weights, self.outer_scales)):
            turn = f"  turning {lay.direction_rate:+.3g} deg/s" if lay.direction_rate else ""
            lines.append(f"  {i:5d}  {w:12.3f}  {lay.speed:11.2f}  {lay.direction:15.1f}  {L0:6.3g}{turn}")
        if len(self.layers) > 8:
            lines.append(f"  ... and {len(self.layers) - 8} more layers")
        return "\n".join(lines)

    @property
    def weights(self) -> NDArray[np.float64]:
        """Normalised Cn² fractions ``ρ_l`` (sum to one)."""
        w = np.array([lay.cn2 for lay in self.layers], dtype=np.float64)
        w = w / w.max()  # first relative to the strongest: no overflow in the sum for cn2 near 1e308
        return w / w.sum()

    @property
    def velocities(self) -> NDArray[np.float64]:
        """Wind velocities, shape (n_layers, 2), m/s."""
        return np.array([lay.velocity for lay in self.layers])

    @property
    def outer_scales(self) -> NDArray[np.float64]:
        """Outer scale per layer in metres."""
        return np.array([self.L0 if lay.L0 is None else lay.L0 for lay in self.layers])

    @property
    def mean_wind_speed(self) -> float:
        """Cn²-weighted linear mean of the wind speeds ``Σ ρ_l |v_l|`` in m/s.

        Not the WAFF-GP speed, which by default is the magnitude of the
        Cn²-weighted mean velocity vector (see :func:`stgpao.kernels.waff_speed`).
        """
        return float(np.sum(self.weights * np.array([lay.speed for lay in self.layers])))

    @property
    def wind_speed_53(self) -> float:
        """The 5/3-moment wind speed ``(Σ ρ_l |v_l|^(5/3))^(3/5)`` in m/s, which sets the coherence time."""
        return float(np.sum(self.weights * np.array([lay.speed for lay in self.layers]) ** (5 / 3)) ** (3 / 5))

    @property
    def tau0(self) -> float:
        """Coherence time ``τ0 = 6.88^(-3/5) r0 / v̄`` (≈ 0.314 r0 / v̄) in seconds, at the r0 wavelength.

        ``v̄`` is the standard 5/3-moment speed :attr:`wind_speed_53` (Roddier
        1981).  The paper writes the same formula with its ``|v_avg|``.
        """
        v = self.wind_speed_53
        if v == 0:
            return math.inf
        return 6.88 ** (-3 / 5) * self.r0 / v

    def r0_at(self, wavelength: float) -> float:
        """Fried parameter at another wavelength (``r0 ∝ λ^(6/5)``), metres."""
        check_positive("wavelength", wavelength)
        return self.r0 * (wavelength / self.wavelength) ** (6 / 5)

    def to_nm(self, phase_rad: ArrayLike) -> NDArray[np.float64]:
        """Phase in radians at this atmosphere's wavelength → nm of optical path."""
        return rad_to_nm(phase_rad, self.wavelength)

    def to_nm2(self, variance_rad2: ArrayLike) -> NDArray[np.float64]:
        """Phase variance in rad² at this atmosphere's wavelength → nm² of optical path."""
        return rad2_to_nm2(variance_rad2, self.wavelength)

    def to_dict(self) -> dict:
        """Plain-dictionary form (for configuration files and HDF5 attributes)."""
        return {
            "r0": self.r0,
            "L0": self.L0,
            "wavelength": self.wavelength,
            "dt": self.dt,
            "layers": [
                {
                    "cn2": l.cn2,
                    "speed": l.speed,
                    "direction": l.direction,
                    **({"L0": l.L0} if l.L0 else {}),
                    **({"direction_rate": l.direction_rate} if l.direction_rate else {}),
                }
                for l in self.layers
            ],
        }


#: The paper's table 2: (direction in degrees, speed in m/s, Cn² fraction).
PAPER_LAYERS: tuple[tuple[float, float, float], ...] = (
    (80.2, 8.5, 0.672),
    (90.0, 6.55, 0.051),
    (95.7, 6.6, 0.028),
    (101.4, 6.7, 0.106),
    (177.6, 22.0, 0.08),
    (183.3, 9.5, 0.052),
    (189.1, 5.6, 0.01),
)


def paper_atmosphere(dt: float = 2e-3) -> Atmosphere:
    """The paper's seven-layer atmosphere (tables 1–2).

    ``r0 = 0.15 m at 500 nm`` as table 2 states; this is the paper's
    "r0 = 16.8 cm" quoted at 550 nm (0.15 · 1.1^(6/5) = 0.168).  ``L0 = 20 m``,
    Δt = 2 ms.  The Cn² fractions (sum 0.999) are normalised to one.
    """
    layers: Sequence[Layer] = [Layer(cn2=c, speed=s, direction=d) for d, s, c in PAPER_LAYERS]
    return Atmosphere(r0=0.15, L0=20.0, layers=tuple(layers), wavelength=500e-9, dt=dt)
