"""Shared set-up of the paper-reproduction experiments (sections 5.2–5.4).

* :func:`make_system`: the paper's system (tables 1–2: 3.2 m, 14 %
  obstruction, 16×16 lenslets, 17×17 DM at κ = 0.4, seven layers, Δt = 2 ms),
  or in ``quick`` mode a reduced one with the same pitch (0.2 m), atmosphere
  and DM: 1.6 m, 8×8 lenslets.
* :data:`PAPER`: the paper's numbers, stored beside ours in every result.
* small helpers for units, statistics and timing.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..atmosphere import paper_atmosphere
from ..geometry import Discretization, Telescope, paper_telescope
from ..system import AOSystem

__all__ = ["PAPER", "QUICK_TELESCOPE", "make_system", "waff_record", "nm2", "stats", "s_key", "Timer"]

#: The paper's reported values (sec. 5.2–5.4), stored beside ours.
PAPER: dict[str, Any] = {
    "variance": {
        "S": 8,
        "gain_dm": {
            "ff": {"snr100": [3.0, 3.5], "snr4": [2.0, 2.25]},
            "waff": {"snr100": [2.0, 2.4], "snr4": [1.4, 1.8]},
        },
        "ordering": "FF-GP < WAFF-GP < S-GP (posterior variance) at both noise levels",
    },
    "discretization": {
        "claim": "error small for larger S; S = 4 very close to S = 8; S = 1 worst (aliasing)",
        "rms_nm": None,
    },
    "history": {
        "claim": "more frames always help; FF-GP gains more than WAFF-GP; levelling out near 16 frames",
        "relative": None,
    },
    "greedy": {
        "ff": {"chosen": [0, 5, 13, 9, 2], "relative_error": 0.725, "equivalent_latest_frames": [11, 12],
               "improvement_vs_latest_pct": 10.0},
        "waff": {"chosen": [0, 13, 6, 17, 3], "relative_error": None, "equivalent_latest_frames": [13, 14],
                 "improvement_vs_latest_pct": 15.0},
    },
}

#: Reduced telescope of quick mode: the paper's 0.2 m pitch, 8×8 lenslets.
QUICK_TELESCOPE = dict(diameter=1.6, obstruction=0.14, n_lenslets=8)


#: The paper's sensor model: the S-stencils of sec. 5.3, equal noise on every slope, unit gain.
PAPER_SENSOR: dict[str, Any] = {"wfs_model": "stencil", "wfs_noise": "uniform", "wfs_gain": 1.0}


def make_system(quick: bool, S: Discretization, snr: float, dt: float = 2e-3, **kwargs) -> AOSystem:
    """The paper's AO system (or the reduced quick one) at discretization ``S``, slope S/N ``snr``, frame period ``dt`` (s).

    The sensor is the paper's: the stencil slope model, uniform noise and unit
    gain (:mod:`stgpao.wfs`), pinned here so the reproduction does not follow
    a change of the package defaults.
    """
    tel = Telescope(**QUICK_TELESCOPE) if quick else paper_telescope()
    for key, value in PAPER_SENSOR.items():
        kwargs.setdefault(key, value)
    return AOSystem(telescope=tel, atmosphere=paper_atmosphere(dt=dt), S=S, snr=snr, **kwargs)


def waff_record(system: AOSystem) -> dict[str, Any]:
    """The WAFF-GP speed a system uses, for result records: ``waff_speed_m_s`` and ``waff_speed_reading``."""
    return {"waff_speed_m_s": system.waff_speed_m_s, "waff_speed_reading": system.kernel("waff").speed_reading}


def nm2(system: AOSystem, var_rad2: NDArray[np.float64] | float) -> NDArray[np.float64]:
    """Variance in rad² (at the atmosphere's wavelength) → nm²."""
    f = float(system.atmosphere.to_nm(1.0))
    return np.asarray(var_rad2, dtype=float) * f * f


def stats(v: NDArray[np.float64]) -> dict[str, float]:
    """min / max / median and 5th / 95th percentiles of a map."""
    v = np.asarray(v, dtype=float)
    return {
        "min": float(np.min(v)),
        "max": float(np.max(v)),
        "median": float(np.median(v)),
        "p05": float(np.percentile(v, 5)),
        "p95": float(np.percentile(v, 95)),
    }


def s_key(S: Discretization) -> str:
    """Result key of a discretization: ``"S1"``, ``"S2+1"``, ``"S4"``…"""
    return f"S{S}"


class Timer:
    """Wall-clock timer (s)."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0
