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

Closed loop: the DM of :class:`~stgpao.endtoend.optics.PhysicalAO` is driven
by an integrator (gain ``g``, delay ``d`` frames: ``c_t = c_{t−1} + g R s_{t−d}``
with ``R`` the regularised least-squares inverse of the *measured* interaction
matrix, as on a real bench); the sensor sees ``φ_t − H c_t``.  The photon flux
is the one that gives the configured S/N on open-loop spots (a subset of
frames); the closed-loop spots are sharper, so the measured noise variance in
``truth.noise_variance`` is that of the closed-loop frames.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from .files import SYSTEM_SECTIONS, Telemetry

__all__ = ["simulate_physical_telemetry", "PHYSICAL_SETTINGS"]

#: The physical sensor of ``stgpao validate hcipy``: pupil pixels per lenslet, detector pixels per λ/d, poke (rad).
PHYSICAL_SETTINGS: dict[str, Any] = {"pixels_per_lenslet": 8, "spot_sampling": 2.0, "poke": 0.5}


def simulate_physical_telemetry(
    cfg: dict,
    frames: int,
    seed: int = 0,
    progress: bool = True,
    max_memory_gb: float | None = None,
    loop: str = "open",
    gain: float = 0.5,
    delay: int = 2,
) -> Telemetry:
    """Open- or closed-loop telemetry of HCIPy's physical SH on exact translating screens (module docstring).

    ``gain`` and ``delay`` (frames) are the closed-loop integrator's; the caller has checked them.
    """
    from ..config import build_system
    from ..endtoend.calibration import calibrate
    from ..endtoend.optics import PhysicalAO
    from ..endtoend.telemetry import record_telemetry
    from .phase import simulate_phase, truth_section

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
    sensor = {"snr": snr, "sensor": "hcipy", "gain": float(cal.gain), **PHYSICAL_SETTINGS}
    kw: dict[str, Any] = {}
    if loop == "open":
        rec = record_telemetry(psys, phase_pixels, (snr,), cal.gain, rngs[-1], progress=progress)
        slopes, noise_variance = rec.noisy[snr], float(rec.noise_variance[snr])
        sensor["achieved_snr"] = rec.achieved_snr(snr)
    else:
        slopes, commands, noise_variance = _closed_loop(psys, cal, phase_pixels, snr, gain, delay, rngs[-1], progress)
        kw = {"dm_commands": commands, "delay_frames": float(delay)}
        sensor |= {"loop_gain": float(gain), "integrator": "measured interaction matrix"}
    truth = {"atmosphere": truth_section(system), "wfs": sensor, "noise_variance": noise_variance}
    return Telemetry(
        slopes=slopes,
        dt=system.atmosphere.dt,
        config={k: cfg[k] for k in SYSTEM_SECTIONS},
        loop=loop,
        truth=truth,
        truth_dm=system.dm_least_squares().project_phase(phase_nodes),
        **kw,
    )


def _closed_loop(
    psys,
    cal,
    phase: NDArray[np.float32],
    snr: float,
    gain: float,
    delay: int,
    rng: np.random.Generator,
    progress: bool,
    n_flux_frames: int = 200,
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """Closed-loop slopes (T, 2M), commands in force (T, n_act) and measured noise variance of the integrator loop."""
    from ..endtoend.closed_loop import Integrator, run_closed_loop
    from ..controllers.integrator import integrator_reconstructor
    from ..endtoend.telemetry import flux_for

    # the flux of the configured S/N, on the open-loop spots of a subset of frames
    psys.set_dm(None)
    sub = np.unique(np.linspace(0, phase.shape[0] - 1, min(n_flux_frames, phase.shape[0])).astype(int))
    images = [psys.sh_image(phase[k].astype(np.float64)) for k in sub]
    clean = np.array([psys.slopes(im) / cal.gain for im in images])
    # (every fifth of them for the photon-noise fixed point: 40 frames spread over the record)
    flux = flux_for(psys, images[::5], clean[::5], float(np.mean(clean**2)) / snr**2, cal.gain, rng)
    D = cal.D_calibrated
    run = run_closed_loop(
        psys,
        phase,
        Integrator(integrator_reconstructor(D), gain),
        flux,
        cal.gain,
        D,
        rng,
        delay=delay,
        n_warmup=0,
        progress=progress,
        label="SH telemetry (closed loop)",
        science=False,
        record=True,
    )
    return run.info["slopes"], run.info["commands"], float(np.mean(run.info["noise"] ** 2))
