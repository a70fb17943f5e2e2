"""The result types of the telemetry fit: :class:`FittedLayer` (one velocity group) and :class:`FitResult`."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..atmosphere import Atmosphere, Layer
from ..files import software_version
from ..registration import RegistrationFit

__all__ = ["FittedLayer", "FitResult"]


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
        Outer scale (m); the sigma is NaN when ``L0`` was held.
    L0_fixed : bool
        ``True`` when ``L0`` was held (given in ``fix``, or not resolved by the held-out criterion), ``False``
        when it was fitted; ``L0_note`` says which and why.
    noise_variance_rad2_per_m2, noise_sigma_rad2_per_m2 : float
        White slope-noise variance (rad²/m²) and its 1-σ: the jackknife or bootstrap spread and, in
        quadrature, how far the estimate moves between two models of the turbulence's decorrelation (the
        chosen layers each with its own amplitude, or their sum with one) and the model floor
        (``noise_sigma_terms``).
    noise_note : str
        ``"estimated"`` (the estimate exceeds twice its 1-σ) or ``"not resolved (...)"``: then the reported
        variance is an upper level, the larger of the estimate and its 1-σ.
    noise_estimate_rad2_per_m2 : float
        The noise estimate itself (may be at or below 0 where it is not resolved).
    noise_sigma_terms : dict
        The parts of the noise 1-σ (rad²/m², added in quadrature): ``replicas`` (the jackknife or bootstrap
        spread), ``shape`` (two models of the turbulence's decorrelation) and ``model_floor``
        (:data:`stgpao.estimation.noise.NOISE_MODEL_FLOOR` times ``noise_decorrelation_rad2_per_m2``).
    noise_decorrelation_rad2_per_m2 : float
        The fitted turbulence's one-frame slope structure function at zero displacement (mean of the axes,
        rad²/m²): what the noise is read against.
    uncertainty_inflation : float
        The factor on the replicas' spread in every 1-σ (:data:`stgpao.estimation.uncertainty.INFLATION`).
    registration : RegistrationFit or None
        The DM registration and sensor gain fitted on the file's interaction matrix, if it holds one.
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
    L0_fixed: bool = True
    L0_note: str = "held"
    noise_estimate_rad2_per_m2: float = math.nan
    noise_decorrelation_rad2_per_m2: float = math.nan
    noise_sigma_terms: dict[str, float] = field(default_factory=dict)
    uncertainty_inflation: float = 1.0
    registration: RegistrationFit | None = None  # fitted on the file's interaction matrix (fit_telemetry)
    version: str = field(default_factory=software_version)

    @property
    def noise_variance(self) -> float:
        """White slope-noise variance σ² in rad²/m²."""
        return self.noise_variance_rad2_per_m2

    def L0_text(self) -> str:
        """``"L0 20 m (held, not fitted)"`` or ``"L0 34.1 ± 9.2 m (fitted)"``."""
        if self.L0_fixed:
            return f"L0 {self.L0_m:g} m (held, not fitted)"
        return f"L0 {self.L0_m:.3g} ± {self.L0_sigma_m:.2g} m (fitted)"

    def noise_text(self) -> str:
        """The noise with its 1-σ and whether it was resolved."""
        if self.noise_note == "estimated":
            return f"noise {self.noise_variance:.4g} ± {self.noise_sigma_rad2_per_m2:.2g} rad^2/m^2 (estimated)"
        return (
            f"noise <= {self.noise_variance:.4g} rad^2/m^2 (not resolved: upper level; estimate "
            f"{self.noise_estimate_rad2_per_m2:.3g}, 1-sigma {self.noise_sigma_rad2_per_m2:.2g})"
        )

    def __repr__(self) -> str:
        """A short summary: frames, r0, L0 (fitted or held), the noise (estimated or not resolved), the layers."""
        return "\n".join(
            [
                f"FitResult({self.frames_used} frames, {self.dropouts} dropouts, dt {self.dt * 1e3:g} ms, "
                f"{len(self.layers)} layers, uncertainty {self.uncertainty})"
            ]
            + ["  " + line for line in self.summary_lines()]
        )

    def summary_lines(self) -> list[str]:
        """What ``stgpao fit`` prints: r0, L0 (fitted or held), the noise (estimated or not resolved), the layers."""
        lines = [
            f"r0 {self.r0_m:.4f} ± {self.r0_sigma_m:.4f} m at {self.wavelength_m * 1e9:g} nm, {self.L0_text()}, "
            f"{self.noise_text()}"
        ]
        lines.append(
            f"{len(self.layers)} layers (velocity groups; 1-sigma from the {self.uncertainty}"
            + (f" x {self.uncertainty_inflation:g}" if self.uncertainty_inflation != 1 else "")
            + "):"
        )
        for l in self.layers:
            lines.append(
                f"  cn2 {l.cn2_fraction:.3f} ± {l.cn2_fraction_sigma:.3f}  speed {l.speed_ms:6.2f} ± "
                f"{l.speed_sigma_ms:.2f} m/s  direction {l.direction_deg:6.1f} ± {l.direction_sigma_deg:.1f} deg"
            )
        return lines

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
            "L0_fixed": bool(self.L0_fixed),
            "L0_note": self.L0_note,
            "noise_variance_rad2_per_m2": self.noise_variance_rad2_per_m2,
            "frames_used": self.frames_used,
            "dropouts": self.dropouts,
            "criterion": self.criterion,
            "elapsed_s": self.elapsed_s,
            "version": self.version,
            "L0_sigma_m": self.L0_sigma_m,
            "noise_variance_sigma_rad2_per_m2": self.noise_sigma_rad2_per_m2,
            "noise_note": self.noise_note,
            "noise_estimate_rad2_per_m2": self.noise_estimate_rad2_per_m2,
            "noise_decorrelation_rad2_per_m2": self.noise_decorrelation_rad2_per_m2,
            "noise_sigma_terms_rad2_per_m2": dict(self.noise_sigma_terms),
            "uncertainty": self.uncertainty,
            "uncertainty_inflation": self.uncertainty_inflation,
            "wavelength_m": self.wavelength_m,
            "dt_s": self.dt,
            "lags_frames": [int(t) for t in self.lags],
            "selection": self.selection,
            **({"noise_per_slope_rad2_per_m2": self.noise_per_slope} if self.noise_per_slope is not None else {}),
            **(self.registration.to_json_dict() if self.registration is not None else {}),  # dm_misregistration, wfs_gain
        }
