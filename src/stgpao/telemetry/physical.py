"""Telemetry of the physical Shack–Hartmann sensor of ``stgpao validate hcipy`` (the ``"hcipy"`` engine).

The turbulence is the same exact translating screens as the ``"stgpao"``
engine (:mod:`stgpao.telemetry.screens`; one seed gives both engines the
same screens), evaluated at the HCIPy pupil pixels (and, for the truth,
exactly at stgpao's nodes; without the node-lattice remainder of the
``"stgpao"`` engine, which lives on the nodes, not on the pupil pixels).  The sensor is
HCIPy's diffractive Shack–Hartmann of :class:`stgpao.endtoend.optics.PhysicalAO`
(lenslets on stgpao's, Fresnel propagation at the WFS wavelength,
centre-of-gravity centroids): slopes are calibrated by the interaction-matrix
gain of :func:`stgpao.endtoend.calibration.calibrate` and carry Poisson photon
noise at the flux that gives the configured S/N
(:func:`stgpao.endtoend.telemetry.record_telemetry`).  Photon noise is larger on
partly lit lenslets; the file's ``truth.noise_variance`` is the measured mean.
Open loop only.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .files import SYSTEM_SECTIONS, Telemetry

__all__ = ["simulate_physical_telemetry", "PHYSICAL_SETTINGS"]

#: The physical sensor of ``stgpao validate hcipy``: pupil pixels per lenslet, detector pixels per λ/d, poke (rad).
PHYSICAL_SETTINGS: dict[str, Any] = {"pixels_per_lenslet": 8, "spot_sampling": 2.0, "poke": 0.5}


def simulate_physical_telemetry(
    cfg: dict, frames: int, seed: int = 0, progress: bool = True, max_memory_gb: float = 4.0
) -> Telemetry:
    """Open-loop telemetry of HCIPy's physical SH on exact translating screens (see the module docstring)."""
    from ..config import build_system
    from ..endtoend.calibration import calibrate
    from ..endtoend.optics import PhysicalAO
    from ..endtoend.telemetry import record_telemetry
    from .simulate import simulate_phase, truth_section

    try:
        from ..endtoend import require_hcipy

        require_hcipy()
    except ImportError as exc:
        raise ValueError(str(exc)) from None
    system = build_system(cfg)
    if system.exposure_time > 0:
        raise ValueError("engine 'hcipy' takes instantaneous frames; set wfs.exposure_time = 0")
    psys = PhysicalAO(
        system,
        PHYSICAL_SETTINGS["pixels_per_lenslet"],
        wfs_wavelength=float(cfg["wfs"]["wavelength"]),
        spot_sampling=PHYSICAL_SETTINGS["spot_sampling"],
    )
    cal = calibrate(psys, poke=PHYSICAL_SETTINGS["poke"], progress=progress)
    pixels = np.asarray(psys.grid.points, dtype=np.float64)
    nodes = system.wfs().grid.xy
    # the seeds of the "stgpao" engine: one seed gives both engines the same turbulence
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(len(system.atmosphere.layers) + 1)]
    times = np.arange(frames) * system.atmosphere.dt
    both = simulate_phase(
        system, times, rngs[:-1], points=np.concatenate([pixels, nodes]), max_memory_gb=max_memory_gb, progress=progress
    )
    phase_pixels, phase_nodes = both[:, : len(pixels)].astype(np.float32), both[:, len(pixels) :]
    del both
    snr = float(system.snr)
    rec = record_telemetry(psys, phase_pixels, (snr,), cal.gain, rngs[-1], progress=progress)
    truth = {
        "atmosphere": truth_section(system),
        "wfs": {"snr": snr, "achieved_snr": rec.achieved_snr(snr), "sensor": "hcipy", "gain": float(cal.gain),
                **PHYSICAL_SETTINGS},
        "noise_variance": float(rec.noise_variance[snr]),
    }
    return Telemetry(
        slopes=rec.noisy[snr],
        dt=system.atmosphere.dt,
        config={k: cfg[k] for k in SYSTEM_SECTIONS},
        loop="open",
        truth=truth,
        truth_dm=system.dm_least_squares().project_phase(phase_nodes),
    )
