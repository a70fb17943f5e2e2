"""Choosing a bank entry from a telemetry fit: the bank's axes measured by ``stgpao fit``."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Mapping

from ..atmosphere import Atmosphere, Layer
from ..config import build_system, validate_config
from .store import Bank

__all__ = ["conditions_from_fit", "fit_system_config", "FITTED_CONFIG"]

#: The configuration ``stgpao fit`` writes beside ``fit.json``: the telemetry's telescope, sensor and DM.
FITTED_CONFIG = "fitted.toml"


def fit_system_config(fit_path: str | Path) -> dict[str, Any] | None:
    """The validated configuration of the fit whose ``fit.json`` is ``fit_path`` (its ``fitted.toml``), or ``None``.

    ``stgpao fit`` writes ``fitted.toml`` beside ``fit.json``: the telescope,
    sensor and DM of the fitted telemetry.  ``None`` when the folder holds
    none; a file that is not a configuration is refused with a message
    naming it.
    """
    from ..config import load_config

    path = Path(fit_path).with_name(FITTED_CONFIG)
    if not path.is_file():
        return None
    try:
        return load_config(path)
    except ValueError as exc:
        raise ValueError(f"the fit's configuration {str(path)!r} (beside the fit file) is not valid: {exc}") from None


def _check_fit_system(bank: Bank, fit_config: Mapping[str, Any]) -> None:
    """Refuse a fit of another telescope, sensor or DM than the bank's (:func:`stgpao.system_match.check_same_system`)."""
    from ..system_match import check_same_system

    skip = ["atmosphere.dt"] if "atmosphere.dt" in bank.grid.names else []
    fitted = build_system(validate_config(copy.deepcopy(dict(fit_config))))
    check_same_system(fitted, build_system(bank.config), "the fit", f"the bank {str(bank.path)!r}", skip=skip)


def conditions_from_fit(
    bank: Bank, fit: Mapping[str, Any], fit_config: Mapping[str, Any] | None = None
) -> tuple[dict[str, float], list[str]]:
    """The bank's axes measured by a telemetry fit (``fit.json`` of ``stgpao fit``).

    ``r0``: the fitted r0 converted to the bank's ``atmosphere.wavelength``
    (r0 ∝ λ^(6/5)); ``snr``: ``sqrt(mean slope variance / fitted noise)`` of
    the bank's system under the fitted r0 and L0 (the S/N stgpao's noise model
    defines); ``speed_scale``: the fitted 5/3-moment wind speed (which sets
    τ0) over that of the bank's configuration; ``direction_offset``: the
    direction of the fitted Cn²-weighted mean wind velocity less that of the
    configuration (degrees, in [-180, 180)); ``atmosphere.L0`` and
    ``atmosphere.dt`` from the fit.

    ``fit_config`` (the fit's ``fitted.toml``, :func:`fit_system_config`)
    is compared with the bank's system field by field: a fit of another
    telescope, sensor or DM is refused.

    Returns the conditions (the bank's axes the fit measures) and the names
    of the bank's axes it does not.
    """
    if not isinstance(fit, Mapping):
        raise ValueError(f"fit must be the fit.json record (a dict), got {type(fit).__name__}")
    if fit_config is not None:
        _check_fit_system(bank, fit_config)

    def get(key: str) -> Any:
        if key not in fit:
            raise ValueError(f"fit file has no {key!r}: give the fit.json written by `stgpao fit`")
        return fit[key]

    def num(key: str) -> float:
        v = get(key)
        if v in ("inf", "-inf"):
            return float(v)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"fit file key {key!r} must be a number, got {v!r}")
        return float(v)

    def positive(key: str) -> float:
        v = num(key)
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"fit file key {key!r} must be a finite number > 0, got {fit[key]!r}")
        return v

    layers = get("layers")
    if not isinstance(layers, list) or not layers:
        raise ValueError("fit file key 'layers' must list the fitted layers")
    try:
        fitted = tuple(
            Layer(cn2=max(float(l["cn2_fraction"]), 1e-12), speed=float(l["speed_ms"]), direction=float(l["direction_deg"]))
            for l in layers
        )
    except (KeyError, TypeError) as exc:
        raise ValueError(f"fit file 'layers' entries need cn2_fraction, speed_ms and direction_deg ({exc})") from None
    except ValueError as exc:
        raise ValueError(f"fit file 'layers': {exc}") from None
    base = build_system(bank.config).atmosphere
    r0 = positive("r0_m") * (base.wavelength / positive("wavelength_m")) ** (6 / 5)
    L0 = num("L0_m")
    fit_atm = Atmosphere(r0=r0, L0=L0, layers=fitted, wavelength=base.wavelength, dt=base.dt)
    q: dict[str, float] = {}
    for axis in bank.grid.names:
        if axis == "r0":
            q[axis] = r0
        elif axis == "snr":
            user = copy.deepcopy(bank.config)
            user["atmosphere"].update(r0=r0, L0=L0)
            user["wfs"]["snr"] = 1.0
            slope_var = build_system(validate_config(user)).noise_variance  # at S/N 1: the mean slope variance
            q[axis] = math.sqrt(slope_var / positive("noise_variance_rad2_per_m2"))
        elif axis == "speed_scale":
            if base.wind_speed_53 == 0:
                raise ValueError("the bank's configuration has no wind: speed_scale cannot be measured against it")
            q[axis] = fit_atm.wind_speed_53 / base.wind_speed_53
        elif axis == "direction_offset":

            def angle(a: Atmosphere) -> float:
                v = a.weights @ a.velocities
                return math.degrees(math.atan2(v[1], v[0]))

            q[axis] = (angle(fit_atm) - angle(base) + 180.0) % 360.0 - 180.0
        elif axis == "atmosphere.L0":
            q[axis] = L0
        elif axis == "atmosphere.dt":
            q[axis] = positive("dt_s")
    missing = [a for a in bank.grid.names if a not in q]
    return q, missing
