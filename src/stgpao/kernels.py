"""Spatiotemporal covariance kernels of turbulence (paper sec. 3).

A kernel is ``k(δ, τ)`` with ``δ = x1 − x2`` (metres, 2-vector) and
``τ = t1 − t2`` (seconds), in rad².  Kernels compose: ``k1 + k2`` is the
covariance of the sum of independent processes, ``a * k`` scales it, so an
FF + WAFF mixture prior is ``FrozenFlowKernel(...) + WindAveragedKernel(...)``.

Besides point evaluation every kernel gives its values on a regular
displacement lattice (:meth:`Kernel.lattice`), which is how the covariance
matrices are built (docs/method.md, "Stationarity").  The covariance tables
ask a kernel for :meth:`Kernel.lattice_table`: the same lattice, evaluated by
the kernel's own fast method where it has one (the frozen-flow kernel and
its subclasses tabulate the von Kármán shape); sums and scaled kernels pass
the call to their parts, so a prior composed of them stays fast.
"""

from __future__ import annotations

import math
import warnings
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .atmosphere import Atmosphere, structure_function, von_karman_covariance
from .checks import check_finite, check_int, check_nonnegative, check_outer_scale, check_positive

__all__ = [
    "Kernel",
    "SpatialKernel",
    "FrozenFlowKernel",
    "WindAveragedKernel",
    "WAFF_SPEED_READINGS",
    "WAFF_SPEED_CLOSED_FORM",
    "waff_speed",
    "check_waff_speed",
    "SumKernel",
    "ScaledKernel",
]


def _lattice_offsets(h: float, half: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    v = np.arange(-half, half + 1) * h
    return np.meshgrid(v, v, indexing="xy")  # dx varies along columns, dy along rows


def _vk_relative(r: ArrayLike, r0: float, L0: float) -> NDArray[np.float64]:
    """``c(r) − c(0) = −D(r)/2`` (rad²) without cancellation against ``c(0) ∝ (L0/r0)^(5/3)``; finite at L0 = inf."""
    return -0.5 * structure_function(r, r0, L0)


def _vk_tabulated(r: ArrayLike, r0: float, L0: float) -> NDArray[np.float64]:
    """:func:`stgpao.atmosphere.von_karman_covariance` from its tabulated shape."""
    return von_karman_covariance(r, r0, L0, tabulated=True)


def _vk_relative_tabulated(r: ArrayLike, r0: float, L0: float) -> NDArray[np.float64]:
    """:func:`_vk_relative` from the tabulated structure function."""
    return -0.5 * structure_function(r, r0, L0, tabulated=True)


def _radial_lattice(radial, h: float, half: int) -> NDArray[np.float64]:
    """Evaluate an isotropic function of |δ| on the lattice, once per distinct radius."""
    i = np.arange(-half, half + 1)
    r2 = i[None, :] ** 2 + i[:, None] ** 2
    uniq, inv = np.unique(r2, return_inverse=True)
    vals = radial(np.sqrt(uniq.astype(np.float64)) * h)
    return vals[inv].reshape(r2.shape)


def _layer_indices(atm: Atmosphere, layers: Sequence[int] | None) -> list[int]:
    idx = list(range(len(atm.layers))) if layers is None else [int(i) for i in layers]
    if not idx or any(i < 0 or i >= len(atm.layers) for i in idx):
        raise ValueError(f"layers must be indices in 0..{len(atm.layers) - 1}, got {layers!r}")
    return idx


#: Named readings of the WAFF-GP speed ``|v_avg|`` (besides a number in m/s).
WAFF_SPEED_READINGS: tuple[str, ...] = ("vector_mean", "mean_speed", "moment_53", "optimal")

#: The readings :func:`waff_speed` computes from the layers alone (``"optimal"`` needs a whole
#: system: :meth:`stgpao.system.AOSystem.optimal_waff_speed`).
WAFF_SPEED_CLOSED_FORM: tuple[str, ...] = ("vector_mean", "mean_speed", "moment_53")

#: Below this fraction of the mean speed the vector-mean speed draws a warning.
_LOW_VECTOR_MEAN = 0.05


def check_waff_speed(speed: str | float) -> str | float:
    """Return ``speed`` if it is a WAFF-GP speed reading or a finite number >= 0 (m/s)."""
    if isinstance(speed, str):
        if speed in WAFF_SPEED_READINGS:
            return speed
    elif not isinstance(speed, bool) and isinstance(speed, (int, float, np.floating, np.integer)):
        v = float(speed)
        if math.isfinite(v) and v >= 0:
            return v
    raise ValueError(f"speed must be one of {list(WAFF_SPEED_READINGS)!r} or a finite number >= 0 (m/s), got {speed!r}")


def waff_speed(
    atm: Atmosphere, layers: Sequence[int] | None = None, speed: str | float = "vector_mean", warn: bool = True
) -> tuple[float, str]:
    """The WAFF-GP speed ``|v_avg|`` (m/s) of an atmosphere's layers, and its reading.

    Parameters
    ----------
    atm : Atmosphere
    layers : sequence of int, optional
        Layer indices (default: all), weighted by their Cn² fractions ``w_l``.
    speed : "vector_mean", "mean_speed", "moment_53" or float
        * ``"vector_mean"`` (the paper's): ``|Σ w_l v_l| / Σ w_l``, the
          magnitude of the Cn²-weighted mean wind velocity vector.  The paper
          randomizes the direction ``θ = v_avg / |v_avg|`` of this vector, so
          this is its ``|v_avg|`` (7.05 m/s for the paper's seven layers).
        * ``"mean_speed"``: ``Σ w_l |v_l| / Σ w_l``, the Cn²-weighted mean of the
          speeds (9.26 m/s for the paper's layers).
        * ``"moment_53"``: ``(Σ w_l |v_l|^(5/3) / Σ w_l)^(3/5)``, the 5/3-moment
          speed that sets the coherence time ``τ0 ≈ 0.314 r0 / v`` (what a τ0
          from a site monitor gives; 9.74 m/s for the paper's layers).
        * a finite number >= 0: that speed in m/s, reading ``"given"``.

        ``"optimal"`` (the speed of least expected error) depends on the
        sensor, the noise and the design, not on the layers alone: it is
        resolved by :meth:`stgpao.system.AOSystem.optimal_waff_speed` and
        refused here.
    warn : bool
        Warn when the vector mean is below 5 % of the mean speed (only for
        ``"vector_mean"``).

    Returns
    -------
    (float, str)
        The speed in m/s and the reading (``"vector_mean"``, ``"mean_speed"``,
        ``"moment_53"`` or ``"given"``).

    Notes
    -----
    Opposite winds of equal weight give a vector mean of 0: WAFF-GP then
    reduces to a static prior, without temporal decorrelation from the wind.
    When the vector mean is below 5 % of the mean speed a ``UserWarning``
    says so; another reading describes such an atmosphere better.
    """
    speed = check_waff_speed(speed)
    idx = _layer_indices(atm, layers)
    if not isinstance(speed, str):
        return float(speed), "given"
    if speed not in WAFF_SPEED_CLOSED_FORM:
        raise ValueError(
            f"speed {speed!r} depends on the sensor, noise and design, not on the layers alone: "
            f"give it to an AOSystem (waff_speed={speed!r}), or use one of {list(WAFF_SPEED_CLOSED_FORM)!r} here"
        )
    w = atm.weights[idx]
    speeds = np.array([atm.layers[i].speed for i in idx])
    mean_speed = float(np.sum(w * speeds) / np.sum(w))
    if speed == "mean_speed":
        return mean_speed, "mean_speed"
    if speed == "moment_53":
        return float((np.sum(w * speeds ** (5 / 3)) / np.sum(w)) ** (3 / 5)), "moment_53"
    vector_mean = float(np.hypot(*(w @ atm.velocities[idx])) / np.sum(w))
    if warn and vector_mean < _LOW_VECTOR_MEAN * mean_speed:
        warnings.warn(
            f"the Cn²-weighted mean wind velocity is {vector_mean:.3g} m/s, below 5 % of the mean speed "
            f"({mean_speed:.3g} m/s): WAFF-GP at this speed is nearly static; consider "
            "speed='moment_53', 'mean_speed' or 'optimal'",
            UserWarning,
            stacklevel=3,
        )
    return vector_mean, "vector_mean"


class Kernel:
    """Base class of stationary spatiotemporal kernels."""

    #: True if the kernel does not depend on τ.
    static: bool = False

    def __call__(self, dx: ArrayLike, dy: ArrayLike, tau: ArrayLike = 0.0) -> NDArray[np.float64]:
        """Covariance ``k((dx, dy), τ)`` in rad² for broadcastable arrays (m, m, s)."""
        raise NotImplementedError

    def lattice(self, h: float, half: int, tau: float) -> NDArray[np.float64]:
        """Kernel on the lattice ``δ = h · (ix, iy)``, ``|ix|, |iy| <= half``, at lag ``tau``.

        Returns an array ``(2 half + 1, 2 half + 1)`` indexed ``[half + iy, half + ix]``.
        """
        dx, dy = _lattice_offsets(h, half)
        return self(dx, dy, tau)

    @property
    def variance(self) -> float:
        """Point variance ``k(0, 0)`` in rad²."""
        return float(self(0.0, 0.0, 0.0))

    def relative(self, dx: ArrayLike, dy: ArrayLike, tau: ArrayLike = 0.0) -> NDArray[np.float64]:
        """``k((dx, dy), τ) − k(0, 0)`` in rad²: the kernel less its point variance.

        Piston-free quantities (slopes, DM-space covariances, the piston-free
        phase) do not change when a constant is added to the kernel, so they
        can be built from this form, which stgpao's kernels evaluate from the
        structure function (``−Σ ρ_l D_l/2``) without cancellation against
        ``c(0) ∝ (L0/r0)^(5/3)``, and which stays finite for ``L0 = inf``
        (Kolmogorov).  This generic version subtracts :attr:`variance`.
        """
        return self(dx, dy, tau) - self.variance

    def relative_lattice(self, h: float, half: int, tau: float) -> NDArray[np.float64]:
        """:meth:`relative` on the lattice of :meth:`lattice` (same layout)."""
        return self.lattice(h, half, tau) - self.variance

    def lattice_table(self, h: float, half: int, tau: float, relative: bool = False) -> NDArray[np.float64]:
        """:meth:`lattice` (or, with ``relative``, :meth:`relative_lattice`) as the covariance tables evaluate it.

        Parameters
        ----------
        h : float
            Lattice spacing (m).
        half : int
            Half extent: displacements ``h · (ix, iy)`` with ``|ix|, |iy| <= half``.
        tau : float
            Time lag ``t1 − t2`` (s).
        relative : bool
            The kernel less its point variance ``k(0, 0)``.

        Returns
        -------
        ndarray
            ``(2 half + 1, 2 half + 1)`` in rad², indexed ``[half + iy, half + ix]``.

        Notes
        -----
        This generic version is the exact lattice.  A kernel with a faster
        evaluation of the same values (agreeing to ~1e-13 relative) overrides
        it; a subclass that changes :meth:`__call__` must override this too.
        """
        return self.relative_lattice(h, half, tau) if relative else self.lattice(h, half, tau)

    def spatial(self) -> "Kernel":
        """The kernel at zero lag as a static (purely spatial) kernel."""
        return _FrozenAtZeroLag(self)

    def __add__(self, other: "Kernel") -> "Kernel":
        if not isinstance(other, Kernel):
            return NotImplemented
        return SumKernel([self, other])

    def __mul__(self, scale: float) -> "Kernel":
        if isinstance(scale, Kernel):
            raise ValueError(
                "a kernel can be multiplied by a number (a scale > 0) or added to another kernel (+), "
                f"not multiplied by a kernel ({type(self).__name__} * {type(scale).__name__})"
            )
        return ScaledKernel(self, scale)

    __rmul__ = __mul__

    def to_dict(self) -> dict:
        """Description for configuration records."""
        raise NotImplementedError


class _FrozenAtZeroLag(Kernel):
    static = True

    def __init__(self, base: Kernel) -> None:
        self.base = base

    def __repr__(self) -> str:
        return "at zero lag (frozen in time): " + repr(self.base)

    def __call__(self, dx, dy, tau=0.0):
        return self.base(dx, dy, 0.0)

    def lattice(self, h, half, tau):
        return self.base.lattice(h, half, 0.0)

    def relative(self, dx, dy, tau=0.0):
        return self.base.relative(dx, dy, 0.0)

    def relative_lattice(self, h, half, tau):
        return self.base.relative_lattice(h, half, 0.0)

    def lattice_table(self, h, half, tau, relative=False):
        return self.base.lattice_table(h, half, 0.0, relative)

    def to_dict(self):
        return {"type": "spatial_part", "of": self.base.to_dict()}


class SpatialKernel(Kernel):
    """Purely spatial von Kármán kernel (the S-GP prior): ``k(δ, τ) = w c(|δ|)``.

    Parameters
    ----------
    r0 : float
        Fried parameter in metres.
    L0 : float
        Outer scale in metres.
    weight : float
        Scale (Cn² fraction), > 0.
    """

    static = True

    def __init__(self, r0: float, L0: float, weight: float = 1.0) -> None:
        self.r0 = check_positive("r0", r0)
        self.L0 = check_outer_scale("L0", L0)
        self.weight = check_positive("weight", weight)

    def __repr__(self) -> str:
        return f"SpatialKernel: von Kármán, r0 = {self.r0:.3g} m, L0 = {self.L0:.3g} m, weight {self.weight:.3g} (no time dependence)"

    @classmethod
    def from_atmosphere(cls, atm: Atmosphere) -> "SpatialKernel":
        """Spatial covariance of the whole atmosphere (one outer scale, ``atm.L0``)."""
        return cls(atm.r0, atm.L0)

    def __call__(self, dx, dy, tau=0.0):
        r = np.hypot(np.asarray(dx, float), np.asarray(dy, float))
        return self.weight * von_karman_covariance(r, self.r0, self.L0)

    def lattice(self, h, half, tau):
        return _radial_lattice(lambda r: self.weight * von_karman_covariance(r, self.r0, self.L0), h, half)

    def relative(self, dx, dy, tau=0.0):
        r = np.hypot(np.asarray(dx, float), np.asarray(dy, float))
        return self.weight * _vk_relative(r, self.r0, self.L0)

    def relative_lattice(self, h, half, tau):
        return _radial_lattice(lambda r: self.weight * _vk_relative(r, self.r0, self.L0), h, half)

    def to_dict(self):
        return {"type": "spatial", "r0": self.r0, "L0": self.L0, "weight": self.weight}


class FrozenFlowKernel(Kernel):
    """Multi-layer frozen-flow kernel (FF-GP): ``k(δ, τ) = Σ_l ρ_l c_l(|δ + τ v_l|)``.

    Parameters
    ----------
    r0 : float
        Fried parameter of the whole atmosphere (m).
    L0 : sequence of float
        Outer scale per layer (m).
    weights : sequence of float
        ``ρ_l`` per layer (Cn² fractions; not renormalised, so a subset of
        layers carries its share of the turbulence).
    velocities : array (n_layers, 2)
        Wind velocity per layer in m/s.
    """

    def __init__(self, r0: float, L0: Sequence[float], weights: Sequence[float], velocities: ArrayLike) -> None:
        self.r0 = check_positive("r0", r0)
        self.L0s = np.array([check_outer_scale("L0", v) for v in np.atleast_1d(L0)], dtype=float)
        self.weights = np.array([check_positive("layer weight", w) for w in np.atleast_1d(weights)], dtype=float)
        vel = np.asarray(velocities, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(vel)):
            raise ValueError(f"wind velocities must be finite numbers, got {vel.tolist()!r}")
        n = len(self.weights)
        if self.L0s.size == 1 and n > 1:
            self.L0s = np.full(n, self.L0s[0])
        if not (len(self.L0s) == n == vel.shape[0]):
            raise ValueError(
                f"L0, weights and velocities must have one entry per layer, got {len(self.L0s)}, {n}, {vel.shape[0]}"
            )
        self.velocities = vel

    def __repr__(self) -> str:
        """The layers (at most 8 listed): weight, wind speed and direction, outer scale."""
        lines = [f"FrozenFlowKernel: von Kármán, r0 = {self.r0:.3g} m, {len(self.weights)} frozen-flow layers"]
        for w, L0, v in list(zip(self.weights, self.L0s, self.velocities))[:8]:
            speed, direction = float(np.hypot(*v)), float(np.degrees(np.arctan2(v[1], v[0]))) % 360
            lines.append(f"  weight {w:.3f}, wind {speed:.3g} m/s toward {direction:.1f} deg, L0 = {L0:.3g} m")
        if len(self.weights) > 8:
            lines.append(f"  ... and {len(self.weights) - 8} more layers")
        return "\n".join(lines)

    @classmethod
    def from_atmosphere(cls, atm: Atmosphere, layers: Sequence[int] | None = None) -> "FrozenFlowKernel":
        """FF-GP of an atmosphere, optionally of a subset of its layers (by index)."""
        idx = _layer_indices(atm, layers)
        return cls(atm.r0, atm.outer_scales[idx], atm.weights[idx], atm.velocities[idx])

    def _layer_sum(self, radial, dx, dy, tau) -> NDArray[np.float64]:
        """``Σ_l w_l radial(|δ + τ v_l|, r0, L0_l)`` for a radial von Kármán form."""
        dx, dy, tau = np.broadcast_arrays(np.asarray(dx, float), np.asarray(dy, float), np.asarray(tau, float))
        out = np.zeros(dx.shape)
        for w, L0, v in zip(self.weights, self.L0s, self.velocities):
            out += w * radial(np.hypot(dx + tau * v[0], dy + tau * v[1]), self.r0, L0)
        return out

    def _layer_lattice(self, radial, h, half, tau) -> NDArray[np.float64]:
        if tau == 0.0 and np.all(self.L0s == self.L0s[0]):
            w = float(self.weights.sum())
            return _radial_lattice(lambda r: w * radial(r, self.r0, self.L0s[0]), h, half)
        dx, dy = _lattice_offsets(h, half)
        return self._layer_sum(radial, dx, dy, tau)

    def __call__(self, dx, dy, tau=0.0):
        return self._layer_sum(von_karman_covariance, dx, dy, tau)

    def lattice(self, h, half, tau):
        return self._layer_lattice(von_karman_covariance, h, half, tau)

    def relative(self, dx, dy, tau=0.0):
        return self._layer_sum(_vk_relative, dx, dy, tau)

    def relative_lattice(self, h, half, tau):
        return self._layer_lattice(_vk_relative, h, half, tau)

    def lattice_table(self, h, half, tau, relative=False):
        """The lattice with the von Kármán shape tabulated (:func:`stgpao.atmosphere.von_karman_covariance`).

        At zero lag with one outer scale the kernel is radially symmetric and
        the exact :meth:`lattice` (one evaluation per distinct radius) is
        used.  Same layer sum in the same order as :meth:`lattice`; the two
        agree to ~1e-14 relative.
        """
        if tau == 0.0 and np.all(self.L0s == self.L0s[0]):
            return super().lattice_table(h, half, tau, relative)
        dx, dy = _lattice_offsets(h, half)
        return self._layer_sum(_vk_relative_tabulated if relative else _vk_tabulated, dx, dy, tau)

    def to_dict(self):
        return {
            "type": "frozen_flow",
            "r0": self.r0,
            "L0": self.L0s.tolist(),
            "weights": self.weights.tolist(),
            "velocities": self.velocities.tolist(),
        }


class WindAveragedKernel(Kernel):
    """Wind-averaged frozen-flow kernel (WAFF-GP, paper eq. wind-avg_covariance).

    ``k(δ, τ) = w · mean over θ ∈ S¹ (and speeds s) of c(|δ + τ s θ|)``.  The
    direction average is the trapezoid rule with ``n_angles`` equally spaced
    angles (the integrand is periodic, so it converges fast); it only depends
    on ``|δ|``, which is exploited on lattices.  With ``speed_spread = ε > 0``
    the speed is also averaged uniformly over ``[s − ε, s + ε]`` by
    Gauss–Legendre with ``n_speeds`` nodes.

    Parameters
    ----------
    r0 : float
        Fried parameter (m).
    L0 : float
        Outer scale (m).
    speed : float
        ``|v_avg|`` in m/s (>= 0).
    weight : float
        Scale (Cn² fraction carried by this part), > 0.
    n_angles : int
        Direction quadrature points (>= 1).
    speed_spread : float
        Half-width ``ε`` (m/s) of the uniform speed distribution (0: fixed speed).
    n_speeds : int
        Gauss–Legendre nodes over the speed interval.
    """

    def __init__(
        self,
        r0: float,
        L0: float,
        speed: float,
        weight: float = 1.0,
        n_angles: int = 32,
        speed_spread: float = 0.0,
        n_speeds: int = 5,
    ) -> None:
        self.r0 = check_positive("r0", r0)
        self.L0 = check_outer_scale("L0", L0)
        self.speed = check_nonnegative("speed", check_finite("wind speed", speed))
        self.weight = check_positive("weight", weight)
        self.n_angles = check_int("n_angles", n_angles, 1)
        self.speed_spread = check_nonnegative("speed_spread", speed_spread)
        if self.speed_spread > self.speed:
            raise ValueError(f"speed_spread must be <= speed ({self.speed}), got {speed_spread!r}")
        self.n_speeds = check_int("n_speeds", n_speeds, 1)
        #: How ``speed`` was obtained: "given", or a reading of :func:`waff_speed`.
        self.speed_reading: str = "given"

    def __repr__(self) -> str:
        spread = f" ± {self.speed_spread:g} m/s ({self.n_speeds} speeds)" if self.speed_spread else ""
        return (
            f"WindAveragedKernel: von Kármán, r0 = {self.r0:.3g} m, L0 = {self.L0:.3g} m, weight {self.weight:.3g}, "
            f"speed {self.speed:.3g} m/s{spread} ({self.speed_reading}) averaged over {self.n_angles} directions"
        )

    @classmethod
    def from_atmosphere(
        cls,
        atm: Atmosphere,
        layers: Sequence[int] | None = None,
        speed: str | float = "vector_mean",
        **kwargs,
    ) -> "WindAveragedKernel":
        """WAFF-GP of an atmosphere (or of a subset of its layers) at the speed ``|v_avg|``.

        Parameters
        ----------
        atm : Atmosphere
        layers : sequence of int, optional
            Layer indices averaged into this kernel (default: all); its
            weight is their summed Cn² fraction.
        speed : "vector_mean", "mean_speed", "moment_53" or float
            How ``|v_avg|`` is read (see :func:`waff_speed`): the magnitude
            of the Cn²-weighted mean wind velocity (default here, the paper's
            reading), the Cn²-weighted mean of the speeds, their 5/3 moment,
            or a number in m/s (>= 0) used as is.  The reading is kept as
            ``speed_reading`` and recorded by :meth:`to_dict`.  The
            ``"optimal"`` reading needs a system
            (:meth:`stgpao.system.AOSystem.optimal_waff_speed`).
        **kwargs
            ``n_angles``, ``speed_spread``, ``n_speeds`` of the constructor.

        Notes
        -----
        The mean velocity vector can be much shorter than the typical speed:
        two layers of equal weight with opposite winds give ``|v_avg| = 0``,
        where WAFF-GP is a static prior with no temporal decorrelation from
        the wind (every past frame counts as the present one).  A
        ``UserWarning`` is issued when the vector mean is below 5 % of the
        mean speed; another reading (``"moment_53"``, ``"mean_speed"``), or a
        number with a ``speed_spread``, suits such atmospheres better.
        """
        v, reading = waff_speed(atm, layers, speed)
        idx = _layer_indices(atm, layers)
        k = cls(atm.r0, atm.L0, v, weight=float(np.sum(atm.weights[idx])), **kwargs)
        k.speed_reading = reading
        return k

    def _speed_nodes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        if self.speed_spread == 0.0 or self.n_speeds == 1:
            return np.array([self.speed]), np.array([1.0])
        x, w = np.polynomial.legendre.leggauss(self.n_speeds)
        return self.speed + self.speed_spread * x, w / 2

    def radial(self, rho: ArrayLike, tau: float, relative: bool = False) -> NDArray[np.float64]:
        """The kernel as a function of ``|δ|`` (m) at lag ``tau`` (s); with ``relative``, less ``k(0, 0)``."""
        rho = np.asarray(rho, dtype=float)
        c = _vk_relative if relative else von_karman_covariance
        if tau == 0.0:
            return self.weight * c(rho, self.r0, self.L0)
        theta = 2 * math.pi * np.arange(self.n_angles) / self.n_angles
        cos = np.cos(theta)
        out = np.zeros(rho.shape)
        speeds, sw = self._speed_nodes()
        for s, ws in zip(speeds, sw):
            u = tau * s
            for cth in cos:
                r = np.sqrt(np.maximum(rho**2 + u**2 + 2 * rho * u * cth, 0.0))
                out += ws * c(r, self.r0, self.L0)
        return self.weight * out / self.n_angles

    def _evaluate(self, dx, dy, tau, relative: bool) -> NDArray[np.float64]:
        dx, dy, tau = np.broadcast_arrays(np.asarray(dx, float), np.asarray(dy, float), np.asarray(tau, float))
        rho = np.hypot(dx, dy)
        out = np.empty(rho.shape)
        for t in np.unique(tau):
            sel = tau == t
            out[sel] = self.radial(rho[sel], float(t), relative=relative)
        return out

    def __call__(self, dx, dy, tau=0.0):
        return self._evaluate(dx, dy, tau, relative=False)

    def lattice(self, h, half, tau):
        return _radial_lattice(lambda r: self.radial(r, float(tau)), h, half)

    def relative(self, dx, dy, tau=0.0):
        return self._evaluate(dx, dy, tau, relative=True)

    def relative_lattice(self, h, half, tau):
        return _radial_lattice(lambda r: self.radial(r, float(tau), relative=True), h, half)

    def to_dict(self):
        return {
            "type": "wind_averaged",
            "r0": self.r0,
            "L0": self.L0,
            "speed": self.speed,
            "speed_reading": self.speed_reading,
            "weight": self.weight,
            "n_angles": self.n_angles,
            "speed_spread": self.speed_spread,
            "n_speeds": self.n_speeds,
        }


class SumKernel(Kernel):
    """Sum of independent kernels."""

    def __init__(self, parts: Sequence[Kernel]) -> None:
        flat: list[Kernel] = []
        for p in parts:
            if not isinstance(p, Kernel):
                raise ValueError(f"kernel parts must be Kernel objects, got {type(p).__name__}")
            flat.extend(p.parts if isinstance(p, SumKernel) else [p])
        if not flat:
            raise ValueError("a SumKernel needs at least one part")
        self.parts = flat
        self.static = all(p.static for p in flat)

    def __repr__(self) -> str:
        parts = "\n".join("  + " + repr(p).replace("\n", "\n    ") for p in self.parts)
        return f"SumKernel of {len(self.parts)} independent parts:\n{parts}"

    def __call__(self, dx, dy, tau=0.0):
        return sum(p(dx, dy, tau) for p in self.parts)

    def lattice(self, h, half, tau):
        return sum(p.lattice(h, half, tau) for p in self.parts)

    def relative(self, dx, dy, tau=0.0):
        return sum(p.relative(dx, dy, tau) for p in self.parts)

    def relative_lattice(self, h, half, tau):
        return sum(p.relative_lattice(h, half, tau) for p in self.parts)

    def lattice_table(self, h, half, tau, relative=False):
        return sum(p.lattice_table(h, half, tau, relative) for p in self.parts)

    def to_dict(self):
        return {"type": "sum", "parts": [p.to_dict() for p in self.parts]}


class ScaledKernel(Kernel):
    """A kernel multiplied by a positive constant."""

    def __init__(self, base: Kernel, scale: float) -> None:
        if not isinstance(base, Kernel):
            raise ValueError(f"base must be a Kernel, got {type(base).__name__}")
        self.base = base
        self.scale = check_positive("scale", scale)
        self.static = base.static

    def __repr__(self) -> str:
        return f"ScaledKernel: {self.scale:.3g} × " + repr(self.base)

    def __call__(self, dx, dy, tau=0.0):
        return self.scale * self.base(dx, dy, tau)

    def lattice(self, h, half, tau):
        return self.scale * self.base.lattice(h, half, tau)

    def relative(self, dx, dy, tau=0.0):
        return self.scale * self.base.relative(dx, dy, tau)

    def relative_lattice(self, h, half, tau):
        return self.scale * self.base.relative_lattice(h, half, tau)

    def lattice_table(self, h, half, tau, relative=False):
        return self.scale * self.base.lattice_table(h, half, tau, relative)

    def to_dict(self):
        return {"type": "scaled", "scale": self.scale, "base": self.base.to_dict()}
