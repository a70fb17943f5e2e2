"""Shared set-up of the paper-reproduction experiments (sections 5.2–5.4).

* :func:`make_system`: the paper's system (tables 1–2: 3.2 m, 14 %
  obstruction, 16×16 lenslets, 17×17 DM at κ = 0.4, seven layers, Δt = 2 ms),
  or in ``quick`` mode a reduced one with the same pitch (0.2 m), atmosphere
  and DM: 1.6 m, 8×8 lenslets.
* :data:`PAPER`: the paper's numbers, stored beside ours in every result.
* :data:`SNRS`, :data:`MODELS`: the paper's noise levels and predictive priors.
* :func:`s_key` and :class:`Timer` for result records.

Units go through :meth:`stgpao.atmosphere.Atmosphere.to_nm2`, map statistics
through :func:`stgpao.experiments.statistics.map_statistics`.
"""

from __future__ import annotations

import time
from typing import Any

from ..atmosphere import paper_atmosphere
from ..geometry import Discretization, Telescope, paper_telescope
from ..system import AOSystem

__all__ = ["PAPER", "SNRS", "MODELS", "QUICK_TELESCOPE", "PAPER_WAFF_SPEED", "make_system", "waff_record", "s_key", "Timer"]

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
        "ff": {
            "chosen": [0, 5, 13, 9, 2],
            "relative_error": 0.725,
            "equivalent_latest_frames": [11, 12],
            "improvement_vs_latest_pct": 10.0,
        },
        "waff": {
            "chosen": [0, 13, 6, 17, 3],
            "relative_error": None,
            "equivalent_latest_frames": [13, 14],
            "improvement_vs_latest_pct": 15.0,
        },
    },
}

#: Noise levels of the paper (slope S/N), by result key.
SNRS: dict[str, float] = {"snr100": 100.0, "snr4": 4.0}

#: The paper's predictive priors (FF-GP, WAFF-GP), compared with S-GP.
MODELS: tuple[str, ...] = ("ff", "waff")

#: Reduced telescope of quick mode: the paper's 0.2 m pitch, 8×8 lenslets.
QUICK_TELESCOPE = dict(diameter=1.6, obstruction=0.14, n_lenslets=8)


#: The paper's sensor model: the S-stencils of sec. 5.3, equal noise on every slope, unit gain.
PAPER_SENSOR: dict[str, Any] = {"wfs_model": "stencil", "wfs_noise": "uniform", "wfs_gain": 1.0}

#: The paper's WAFF-GP speed reading: |v_avg|, the magnitude of the Cn²-weighted mean velocity
#: (:func:`stgpao.kernels.waff_speed`), whatever the package default for users.
PAPER_WAFF_SPEED: str = "vector_mean"


def make_system(quick: bool, S: Discretization, snr: float, dt: float = 2e-3, **kwargs) -> AOSystem:
    """The paper's AO system (or the reduced quick one) at discretization ``S``, slope S/N ``snr``, frame period ``dt`` (s).

    The sensor is the paper's: the stencil slope model, uniform noise and unit
    gain (:mod:`stgpao.wfs`), and so is the WAFF-GP speed reading
    (:data:`PAPER_WAFF_SPEED`, unless ``waff_speed`` is given), pinned here so
    the reproduction does not follow a change of the package defaults.
    """
    tel = Telescope(**QUICK_TELESCOPE) if quick else paper_telescope()
    for key, value in {**PAPER_SENSOR, "waff_speed": PAPER_WAFF_SPEED}.items():
        kwargs.setdefault(key, value)
    return AOSystem(telescope=tel, atmosphere=paper_atmosphere(dt=dt), S=S, snr=snr, **kwargs)


def waff_record(system: AOSystem) -> dict[str, Any]:
    """The WAFF-GP speed a system uses, for result records: ``waff_speed_m_s`` and ``waff_speed_reading``."""
    return {"waff_speed_m_s": system.waff_speed_m_s, "waff_speed_reading": system.kernel("waff").speed_reading}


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
