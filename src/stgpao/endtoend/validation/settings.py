"""Run sizes and physical settings of the HCIPy validation, and its shared names."""

from __future__ import annotations

import math
from typing import Any

from ...atmosphere import rad_to_nm

__all__ = ["SNRS", "NAMES", "LABELS", "settings", "rms_nm"]

SNRS: tuple[float, ...] = (100.0, 4.0)
"""S/N of the open-loop telemetry (slope signal to noise, stgpao's definition)."""
NAMES: tuple[str, ...] = ("sgp", "waff", "ff")
"""The three predictors: S-GP + hold, wind-averaged FF-GP, FF-GP."""
LABELS = {"sgp": "S-GP + hold", "waff": "WAFF-GP", "ff": "FF-GP", "integrator": "integrator"}


def settings(quick: bool = False) -> dict[str, Any]:
    """Run sizes and physical settings (the quick run keeps the physics, fewer frames).

    Parameters
    ----------
    quick : bool
        Short telemetry and loops, one model-error variant of each kind, no detector-design table.

    Returns
    -------
    dict
        Wavelengths in m, ``dither_amplitude`` in λ_wfs/d, ``poke`` in rad, halo radii in λ/D.
    """
    return {
        "S": 4,
        "history": 5,
        "delay": 2,
        "snrs": list(SNRS),
        "pixels_per_lenslet": 12,  # pupil pixels per lenslet: the S = 4 nodes are pixel centres (exact sampling)
        "spot_sampling": 3.0,  # pupil pixels per λ/d: 12 / 3 = a 4 λ/d field
        "detector_binning": 2,  # 6 × 6 detector pixels of 0.67 λ/d per lenslet
        "wfs_model": "stencil",  # the model that matches the physical sensor (with the on-turbulence gain)
        "wfs_noise": "photon",
        "alt_wfs_model": None if quick else "lit",  # beside it: right about an ideal lenslet, not this centroid
        "dither_amplitude": 0.05,  # λ_wfs/d
        "dither_every": 20 if quick else 5,
        # measured edge rows: calibration turbulence (another realisation), every 3rd of 3 × 200 frames
        "edge_rows_frames": 0 if quick else 200,
        "edge_rows_every": 3,
        "detector_designs": []
        if quick
        else [  # besides the main design (12 pupil pixels per lenslet each)
            {"spot_sampling": 2.0, "detector_binning": 1},
            {"spot_sampling": 4.0, "detector_binning": 2},
            {"spot_sampling": 3.0, "detector_binning": 1},
        ],
        "n_design_frames": 600,
        "wfs_wavelength": 0.79e-6,
        "science_wavelength": 1.65e-6,
        "n_open_loop": 200 if quick else 2000,
        "n_closed_loop": 120 if quick else 1000,
        "n_warmup": 20 if quick else 50,
        "integrator_gains": [0.3, 0.5] if quick else [0.5, 0.6],
        "closed_loop_snrs": [100.0] if quick else list(SNRS),
        "model_error_snrs": [100.0] if quick else list(SNRS),
        "direction_errors_deg": [30.0]
        if quick
        else [-90.0, -60.0, -45.0, -30.0, -20.0, -10.0, 10.0, 20.0, 30.0, 45.0, 60.0, 90.0],
        "speed_factors": [1.2] if quick else [0.6, 0.8, 1.2, 1.5],
        "poke": 0.5,
        "halo": {"r_in": 2.0, "r_out": 7.0, "half_angle_deg": 30.0},
    }


def rms_nm(var_rad2: float, wavelength: float) -> float:
    """RMS optical path (nm) of a phase variance ``var_rad2`` (rad² at ``wavelength`` in m); negative → 0."""
    return float(rad_to_nm(math.sqrt(max(var_rad2, 0.0)), wavelength))
