"""Registration of the DM and gain of the sensor against stgpao's model, fitted on a measured interaction matrix.

The DM's actuators as the sensor sees them are the nominal ones (the Fried
grid, or the configuration's coordinates) moved by a similarity transform
about the pupil centre, the origin of stgpao's pupil coordinates::

    x' = m R(θ) x + (Δx, Δy),      R(θ) = [[cos θ, −sin θ], [sin θ, cos θ]]

(:func:`transform_actuators`; θ counter-clockwise, from +x towards +y, in
degrees; shifts in metres; magnification ``m`` dimensionless).  A magnified
DM image has magnified influence functions too: the registered DM's actuator
pitch is ``m`` times the nominal one, so its coupling and cutoff hold at the
magnified pitch (:func:`registered_dm`).

The model interaction matrix of a registration ``p = (Δx, Δy, θ, m)`` and
per-axis sensor gains ``(g_x, g_y)`` is::

    D(p, g) = diag(g_x on the x slopes, g_y on the y slopes) · A · H(p)

``A`` the system's linear sensor (its ``wfs_gain`` included, so ``g`` is the
gain relative to the system's sensor model) and ``H(p)`` the influence matrix
of the registered DM at the sensor model's nodes: slopes in rad/m per rad of
phase command.  :func:`fit_registration` fits ``p`` and ``g`` to a measured
matrix by least squares (:func:`scipy.optimize.least_squares`); the gains
enter linearly and are solved in closed form at every evaluation (variable
projection), so the optimiser moves the four registration parameters only.

Commands are in rad of phase at the sensor (the DM phase is ``H c``): no
factor of reflection enters here; a matrix measured per metre of DM surface
is ``4π/λ`` times smaller than this one (a surface ``z`` changes the
reflected phase by ``4π z/λ``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from .checks import check_int, check_positive
from .dm import DeformableMirror

if TYPE_CHECKING:  # pragma: no cover
    from .system import AOSystem

__all__ = [
    "CONFIG_KEYS",
    "Registration",
    "RegistrationFit",
    "transform_actuators",
    "registered_dm",
    "model_interaction_matrix",
    "fit_registration",
]

#: The ``[dm]`` configuration keys of a registration (m, m, degrees, scale) and the :class:`Registration` fields they set.
CONFIG_KEYS: dict[str, str] = {
    "shift_x": "shift_x_m",
    "shift_y": "shift_y_m",
    "rotation": "rotation_deg",
    "magnification": "magnification",
}


def _finite(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(float(v)):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def transform_actuators(
    xy: NDArray[np.float64],
    shift_x_m: float = 0.0,
    shift_y_m: float = 0.0,
    rotation_deg: float = 0.0,
    magnification: float = 1.0,
) -> NDArray[np.float64]:
    """Actuator positions moved by a registration: ``x' = m R(θ) x + shift``.

    Parameters
    ----------
    xy : ndarray (n_act, 2)
        Nominal actuator positions (x, y) in metres in the pupil plane
        (origin at the pupil centre).
    shift_x_m, shift_y_m : float
        Shift (m) along x and y, applied after rotation and magnification.
    rotation_deg : float
        Rotation (degrees) counter-clockwise (from +x towards +y) about the pupil centre.
    magnification : float
        Scale about the pupil centre (> 0; 1 is the nominal size).

    Returns
    -------
    ndarray (n_act, 2)
        The moved positions (m).
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"xy must be an (n_act, 2) array of actuator positions in metres, got shape {xy.shape}")
    reg = Registration(shift_x_m, shift_y_m, rotation_deg, magnification)
    th = math.radians(reg.rotation_deg)
    c, s = math.cos(th), math.sin(th)
    rot = reg.magnification * np.array([[c, -s], [s, c]])
    return xy @ rot.T + np.array([reg.shift_x_m, reg.shift_y_m])


@dataclass(frozen=True)
class Registration:
    """A DM registration: shift (m), rotation (degrees, counter-clockwise) and magnification about the pupil centre.

    The identity (all defaults) is stgpao's nominal DM.
    """

    shift_x_m: float = 0.0
    shift_y_m: float = 0.0
    rotation_deg: float = 0.0
    magnification: float = 1.0

    def __post_init__(self) -> None:
        for name in ("shift_x_m", "shift_y_m", "rotation_deg", "magnification"):
            object.__setattr__(self, name, _finite(f"registration {name}", getattr(self, name)))
        if not self.magnification > 0:
            raise ValueError(f"registration magnification must be > 0, got {self.magnification!r}")

    @property
    def is_identity(self) -> bool:
        """True for the nominal DM (no shift, no rotation, unit magnification)."""
        return self == Registration()

    def apply(self, xy: NDArray[np.float64]) -> NDArray[np.float64]:
        """:func:`transform_actuators` of ``xy`` (m) by this registration."""
        return transform_actuators(xy, self.shift_x_m, self.shift_y_m, self.rotation_deg, self.magnification)

    def to_dict(self) -> dict[str, float]:
        return {
            "shift_x_m": self.shift_x_m,
            "shift_y_m": self.shift_y_m,
            "rotation_deg": self.rotation_deg,
            "magnification": self.magnification,
        }

    def to_config(self) -> dict[str, float]:
        """The ``[dm]`` configuration keys of this registration (:data:`CONFIG_KEYS`)."""
        return {key: getattr(self, name) for key, name in CONFIG_KEYS.items()}

    @classmethod
    def from_config(cls, dm: dict[str, Any]) -> Registration:
        """The registration a ``[dm]`` configuration section holds (absent keys: the identity's)."""
        return cls(**{name: dm[key] for key, name in CONFIG_KEYS.items() if key in dm})


def registered_dm(dm: DeformableMirror, registration: Registration) -> DeformableMirror:
    """The DM ``dm`` seen through ``registration``: moved actuators, magnified influence functions.

    Actuator ``a`` sits at ``registration.apply(dm.actuator_xy)[a]`` (same
    order) and the actuator pitch, the length unit of the influence function
    and of its cutoff, is ``m × dm.pitch``: each influence function is the
    nominal one magnified.  The identity returns ``dm`` itself.
    """
    if not isinstance(registration, Registration):
        raise ValueError(f"registration must be a stgpao Registration, got {type(registration).__name__}")
    if registration.is_identity:
        return dm
    return DeformableMirror(
        dm.telescope,
        coupling=dm.coupling,
        cutoff=dm.cutoff,
        actuator_xy=registration.apply(dm.actuator_xy),
        pitch=registration.magnification * dm.pitch,
    )


def _system_parts(system: AOSystem) -> tuple[Any, DeformableMirror, Any]:
    """(sensor operator A, nominal DM, grid) of a system."""
    wfs = system.wfs()
    return wfs.operator, system.nominal_dm, wfs.grid


def _unit_matrix(A: Any, dm: DeformableMirror, grid: Any, registration: Registration) -> NDArray[np.float64]:
    """``A H(p)`` (2M × n_act) of the registered DM, dense."""
    H = registered_dm(dm, registration).influence_matrix(grid)
    return np.asarray((A @ H).toarray(), dtype=np.float64)


def model_interaction_matrix(
    system: AOSystem, registration: Registration | None = None, gain: tuple[float, float] = (1.0, 1.0)
) -> NDArray[np.float64]:
    """The model ``D(p, g) = diag(g) · A · H(p)`` (2M × n_act): rad/m of slope per rad of phase command.

    Parameters
    ----------
    system : AOSystem
        Its sensor ``A`` (at the system's discretization, ``wfs_gain``
        included) and its nominal DM (:attr:`AOSystem.nominal_dm`).
    registration : Registration or None
        The DM registration against the nominal DM; ``None``: the system's own
        (:attr:`AOSystem.dm_registration`).
    gain : (g_x, g_y)
        Gains of the x and y slopes relative to the sensor model.
    """
    reg = system.dm_registration if registration is None else registration
    gx, gy = (check_positive("gain_x", gain[0]), check_positive("gain_y", gain[1]))
    A, dm, grid = _system_parts(system)
    D = _unit_matrix(A, dm, grid, reg)
    half = D.shape[0] // 2
    D[:half] *= gx
    D[half:] *= gy
    return D


@dataclass
class RegistrationFit:
    """A registration and sensor gain fitted on a measured interaction matrix (:func:`fit_registration`).

    Attributes
    ----------
    shift_x_m, shift_y_m, rotation_deg, magnification : float
        The DM registration (:class:`Registration`) and their 1-σ ``*_sigma``.
    gain_x, gain_y : float
        Gains of the x and y slopes relative to the system's sensor model, and their 1-σ.
    relative_residual : float
        ``‖D_measured − D(p, g)‖_F / ‖D_measured‖_F`` at the fit.
    nfev : int
        Model matrices evaluated by the least squares (the coarse search not included).

    The 1-σ are ``sqrt(diag((JᵀJ)⁻¹) s²)``, ``J`` the Jacobian of the residual
    in all six parameters at the fit and ``s²`` the residual variance per
    matrix element (``‖r‖² / (n_elements − 6)``): the formal error for a
    white measurement error; a residual dominated by a model error (an
    influence-function shape the model lacks) makes them optimistic.
    """

    shift_x_m: float
    shift_y_m: float
    rotation_deg: float
    magnification: float
    gain_x: float
    gain_y: float
    shift_x_sigma_m: float
    shift_y_sigma_m: float
    rotation_sigma_deg: float
    magnification_sigma: float
    gain_x_sigma: float
    gain_y_sigma: float
    relative_residual: float
    nfev: int

    @property
    def registration(self) -> Registration:
        return Registration(self.shift_x_m, self.shift_y_m, self.rotation_deg, self.magnification)

    def correct_slopes(self, slopes: NDArray[np.float64]) -> NDArray[np.float64]:
        """Slopes ``(..., 2M)`` in the sensor model's units: the x block divided by ``gain_x``, the y block by ``gain_y``."""
        slopes = np.asarray(slopes, dtype=np.float64)
        half = slopes.shape[-1] // 2
        out = slopes.copy()
        out[..., :half] /= self.gain_x
        out[..., half:] /= self.gain_y
        return out

    def to_json_dict(self) -> dict[str, Any]:
        """``{"dm_misregistration": {...}, "wfs_gain": {...}}`` as ``fit.json`` records them."""
        return {
            "dm_misregistration": {
                "shift_x_m": self.shift_x_m,
                "shift_y_m": self.shift_y_m,
                "rotation_deg": self.rotation_deg,
                "magnification": self.magnification,
                "shift_x_m_sigma": self.shift_x_sigma_m,
                "shift_y_m_sigma": self.shift_y_sigma_m,
                "rotation_deg_sigma": self.rotation_sigma_deg,
                "magnification_sigma": self.magnification_sigma,
                "relative_residual": self.relative_residual,
                "nfev": self.nfev,
            },
            "wfs_gain": {"x": self.gain_x, "y": self.gain_y, "x_sigma": self.gain_x_sigma, "y_sigma": self.gain_y_sigma},
        }


def _check_measured(measured_im: Any, shape: tuple[int, int]) -> NDArray[np.float64]:
    try:
        M = np.asarray(measured_im, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"measured_im must be a numeric (2M, n_act) array, got {type(measured_im).__name__}") from None
    if M.shape != shape:
        raise ValueError(f"measured_im must be {shape} (slopes x actuators of the system), got shape {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError("measured_im must be finite (it holds NaN or inf)")
    if not np.any(M):
        raise ValueError("measured_im is all zero: no actuator moved the slopes")
    return M


class _Problem:
    """The residual of a registration against a measured matrix, gains solved in closed form.

    The optimiser's variables are in natural units: shifts in pitches, rotation in degrees,
    magnification in percent from 1.
    """

    def __init__(self, M: NDArray[np.float64], system: AOSystem) -> None:
        self.M = M
        self.A, self.dm, self.grid = _system_parts(system)
        self.pitch = float(system.telescope.pitch)
        self.half = M.shape[0] // 2
        self.nfev = 0

    def registration(self, u: NDArray[np.float64]) -> Registration:
        return Registration(u[0] * self.pitch, u[1] * self.pitch, u[2], 1.0 + 0.01 * u[3])

    def unit(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        self.nfev += 1
        return _unit_matrix(self.A, self.dm, self.grid, self.registration(u))

    def gains(self, D0: NDArray[np.float64]) -> tuple[float, float]:
        h, M = self.half, self.M
        out = []
        for rows in (slice(0, h), slice(h, None)):
            den = float(np.sum(D0[rows] ** 2))
            out.append(float(np.sum(M[rows] * D0[rows])) / den if den > 0 else 1.0)
        return out[0], out[1]

    def scaled(self, D0: NDArray[np.float64], g: tuple[float, float]) -> NDArray[np.float64]:
        D = D0.copy()
        D[: self.half] *= g[0]
        D[self.half :] *= g[1]
        return D

    def residual(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        D0 = self.unit(u)
        return (self.M - self.scaled(D0, self.gains(D0))).ravel()


def _coarse_start(prob: _Problem, steps: int, half_range: float) -> NDArray[np.float64]:
    """The best shift (pitches) of a ``steps × steps`` grid over ``±half_range`` pitches, at no rotation and unit magnification."""
    best, start = math.inf, np.zeros(4)
    for sy in np.linspace(-half_range, half_range, steps):
        for sx in np.linspace(-half_range, half_range, steps):
            u = np.array([sx, sy, 0.0, 0.0])
            cost = float(np.sum(prob.residual(u) ** 2))
            if cost < best:
                best, start = cost, u
    return start


def _sigmas(prob: _Problem, u: NDArray[np.float64], step: float = 1e-3) -> NDArray[np.float64]:
    """1-σ of (Δx, Δy in pitches, θ in deg, m in %, g_x, g_y) from the Jacobian in all six at ``u``."""
    D0 = prob.unit(u)
    g = prob.gains(D0)
    r = (prob.M - prob.scaled(D0, g)).ravel()
    cols = []
    for k in range(4):
        e = np.zeros(4)
        e[k] = step
        cols.append(-(prob.scaled(prob.unit(u + e), g) - prob.scaled(prob.unit(u - e), g)).ravel() / (2 * step))
    for rows in (slice(0, prob.half), slice(prob.half, None)):
        c = np.zeros_like(D0)
        c[rows] = -D0[rows]
        cols.append(c.ravel())
    J = np.stack(cols, axis=1)
    dof = max(r.size - J.shape[1], 1)
    s2 = float(r @ r) / dof
    cov = np.linalg.pinv(J.T @ J) * s2
    return np.sqrt(np.maximum(np.diag(cov), 0.0))


def fit_registration(
    measured_im: NDArray[np.float64],
    system: AOSystem,
    coarse_steps: int = 5,
    coarse_range: float = 0.5,
    max_nfev: int = 200,
) -> RegistrationFit:
    """Fit the DM registration and the sensor's per-axis gain to a measured interaction matrix.

    Minimises ``‖D_measured − diag(g) A H(p)‖_F`` over the registration
    ``p = (Δx, Δy, θ, m)`` against the system's nominal DM and the gains
    ``g = (g_x, g_y)`` (module notes).  The gains are solved linearly at
    every evaluation; ``p`` starts from the best shift of a coarse grid and
    is refined by :func:`scipy.optimize.least_squares` with variables in
    natural units (``x_scale``: one pitch, one degree, 1 %).

    Parameters
    ----------
    measured_im : ndarray (2M, n_act)
        The measured interaction matrix: rad/m of slope per rad of phase
        command, in the system's slope order (x block then y block) and
        actuator order.
    system : AOSystem
        The model: its sensor at its discretization and its nominal DM.
    coarse_steps : int
        Shifts tried per axis before the least squares (1: start from the
        nominal registration).
    coarse_range : float
        The coarse shifts span ``±coarse_range`` pitches (default 0.5).
    max_nfev : int
        Most model evaluations of the least squares.

    Returns
    -------
    RegistrationFit

    Raises
    ------
    ValueError
        A matrix of the wrong shape, non-finite or all zero.
    """
    shape = (system.wfs().n_slopes, system.nominal_dm.n_actuators)
    M = _check_measured(measured_im, shape)
    coarse_steps = check_int("coarse_steps", coarse_steps, 1)
    coarse_range = check_positive("coarse_range", coarse_range)
    max_nfev = check_int("max_nfev", max_nfev, 1)
    prob = _Problem(M, system)
    u0 = _coarse_start(prob, coarse_steps, coarse_range) if coarse_steps > 1 else np.zeros(4)
    prob.nfev = 0
    sol = least_squares(
        prob.residual, u0, x_scale=np.ones(4), diff_step=1e-4, max_nfev=max_nfev, xtol=1e-10, ftol=1e-12, gtol=1e-12
    )
    nfev = prob.nfev
    u = sol.x
    D0 = prob.unit(u)
    gx, gy = prob.gains(D0)
    resid = float(np.linalg.norm(M - prob.scaled(D0, (gx, gy))) / np.linalg.norm(M))
    sig = _sigmas(prob, u)
    reg = prob.registration(u)
    d = prob.pitch
    return RegistrationFit(
        shift_x_m=reg.shift_x_m,
        shift_y_m=reg.shift_y_m,
        rotation_deg=reg.rotation_deg,
        magnification=reg.magnification,
        gain_x=gx,
        gain_y=gy,
        shift_x_sigma_m=float(sig[0] * d),
        shift_y_sigma_m=float(sig[1] * d),
        rotation_sigma_deg=float(sig[2]),
        magnification_sigma=float(0.01 * sig[3]),
        gain_x_sigma=float(sig[4]),
        gain_y_sigma=float(sig[5]),
        relative_residual=resid,
        nfev=int(nfev),
    )
