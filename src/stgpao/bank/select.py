"""Choosing a bank entry from a telemetry fit: the bank's axes measured by ``stgpao fit``."""

from __future__ import annotations

import copy
import math
from typing import Any, Mapping

from ..atmosphere import Atmosphere, Layer
from ..config import build_system, validate_config
from .store import Bank

__all__ = ["conditions_from_fit"]


def conditions_from_fit(bank: Bank, fit: Mapping[str, Any]) -> tuple[dict[str, float], list[str]]:
    """The bank's axes measured by a telemetry fit (``fit.json`` of ``stgpao fit``).

    ``r0``: the fitted r0 converted to the bank's ``atmosphere.wavelength``
    (r0 ∝ λ^(6/5)); ``snr``: ``sqrt(mean slope variance / fitted noise)`` of
    the bank's system under the fitted r0 and L0 (the S/N stgpao's noise model
    defines); ``speed_scale``: the fitted 5/3-moment wind speed (which sets
    τ0) over that of the bank's configuration; ``direction_offset``: the
    direction of the fitted Cn²-weighted mean wind velocity less that of the
    configuration (degrees, in [-180, 180)); ``atmosphere.L0`` and
    ``atmosphere.dt`` from the fit.

    Returns the conditions (the bank's axes the fit measures) and the names
    of the bank's axes it does not.
    """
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

    layers = get("layers")
    if not isinstance(layers, list) or not layers:
        raise ValueError("fit file key 'layers' must list the fitted layers")
    try:
        fitted = tuple(Layer(cn2=max(float(l["cn2_fraction"]), 1e-12), speed=float(l["speed_ms"]), direction=float(l["direction_deg"]))
                       for l in layers)
    except (KeyError, TypeError) as exc:
        raise ValueError(f"fit file 'layers' entries need cn2_fraction, speed_ms and direction_deg ({exc})") from None
    base = build_system(bank.config).atmosphere
    r0 = num("r0_m") * (base.wavelength / num("wavelength_m")) ** (6 / 5)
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
            q[axis] = math.sqrt(slope_var / num("noise_variance_rad2_per_m2"))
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
            q[axis] = num("dt_s")
    missing = [a for a in bank.grid.names if a not in q]
    return q, missing
