"""The closed-loop part of ``stgpao compare``: the controllers in the HCIPy loop, with coronagraph-free contrast.

The physical system is the one of ``stgpao validate hcipy`` (the test
telemetry's telescope, 16 × 16 Shack–Hartmann in HCIPy with 12 pupil pixels
and 6 × 6 detector pixels per lenslet, photon noise at the telemetry's S/N,
science camera in H), turbulence is an independent HCIPy realisation of the
test file's true atmosphere, and every controller sees the same turbulence
and the same photon-noise draws (:func:`stgpao.endtoend.closed_loop.run_closed_loop`,
delay ``d`` frames).  The controllers are the ones trained on the (linear
sensor) telemetry, unchanged: integrators on the closed-loop slopes, the
predictors on pseudo-open-loop slopes built with the measured interaction
matrix.

Measured after the warm-up: residual RMS over the pupil (nm), the long-
exposure Strehl ratio in H (peak of the normalised PSF), the raw PSF
contrast (PSF / perfect peak, no coronagraph) averaged over the annulus
2–10 λ/D and in the wind-driven halo (:func:`~stgpao.endtoend.closed_loop.halo_region`
along the strongest layer's wind), and the azimuthally averaged contrast
profile.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

__all__ = ["run_closed_loop_comparison", "contrast_profile"]

_PHYSICAL = {
    "pixels_per_lenslet": 12,
    "wfs_wavelength": 0.79e-6,
    "science_wavelength": 1.65e-6,
    "spot_sampling": 3.0,
    "detector_binning": 2,
}


def contrast_profile(psys, psf: np.ndarray, step: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """Azimuthal average of ``psf`` in rings of ``step`` λ/D → (ring centres in λ/D, mean contrast)."""
    lod = psys.science_wavelength / psys.D
    r = np.hypot(np.asarray(psys.focal_grid.x), np.asarray(psys.focal_grid.y)) / lod
    edges = np.arange(0.0, float(r.max()) + step, step)
    idx = np.digitize(r, edges) - 1
    sums = np.bincount(idx, weights=psf, minlength=edges.size)[: edges.size - 1]
    counts = np.bincount(idx, minlength=edges.size)[: edges.size - 1]
    keep = counts > 0
    return (0.5 * (edges[:-1] + edges[1:]))[keep], sums[keep] / counts[keep]


def run_closed_loop_comparison(
    truth_system,
    controllers: dict[str, Callable],
    n_frames: int = 400,
    n_warmup: int = 50,
    delay: int = 2,
    seed: int = 0,
    progress: bool = True,
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run each controller in the HCIPy closed loop (module notes).

    Returns
    -------
    results : dict
        ``{name: {rms_nm, strehl_h, contrast_2_10, halo_contrast}}`` plus ``settings``.
    curves : dict
        ``radius_lambda_over_d`` and ``profiles`` ``{name: contrast}`` for the figure.
    """
    import numexpr
    from threadpoolctl import threadpool_limits

    from ..endtoend import require_hcipy
    from ..endtoend.calibration import calibrate
    from ..endtoend.closed_loop import halo_region, run_closed_loop
    from ..endtoend.optics import PhysicalAO
    from ..endtoend.telemetry import record_telemetry
    from ..endtoend.turbulence import make_atmosphere, simulate_phase

    require_hcipy()
    ne = numexpr.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):  # long chains of small FFTs: extra threads only oversubscribe
            atm = truth_system.atmosphere
            psys = PhysicalAO(
                truth_system,
                _PHYSICAL["pixels_per_lenslet"],
                _PHYSICAL["wfs_wavelength"],
                _PHYSICAL["science_wavelength"],
                _PHYSICAL["spot_sampling"],
                detector_binning=_PHYSICAL["detector_binning"],
            )
            ss_atm, ss_flux, ss_noise = np.random.SeedSequence([int(seed), 2026]).spawn(3)
            cal = calibrate(psys, progress=progress)
            T = n_frames + n_warmup
            phase = simulate_phase(make_atmosphere(atm, psys.grid, ss_atm), T, atm.dt, atm.wavelength, progress)
            snr = float(truth_system.snr)
            flux = record_telemetry(psys, phase[:40], (snr,), cal.gain, np.random.default_rng(ss_flux), progress=progress).flux[
                snr
            ]
            strongest = float(atm.layers[int(np.argmax(atm.weights))].direction)
            halo = halo_region(psys, strongest)
            lod = psys.science_wavelength / psys.D
            r = np.hypot(np.asarray(psys.focal_grid.x), np.asarray(psys.focal_grid.y)) / lod
            annulus = (r >= 2.0) & (r <= 10.0)
            results: dict[str, Any] = {}
            profiles: dict[str, np.ndarray] = {}
            radius = None
            for name, ctrl in controllers.items():
                rng = np.random.default_rng(ss_noise)  # the same photon noise for every controller
                run = run_closed_loop(
                    psys, phase, ctrl, flux, cal.gain, cal.D_calibrated, rng, delay, n_warmup, progress, f"closed loop {name}"
                )
                results[name] = {
                    "rms_nm": run.mean_rms_nm,
                    "strehl_h": run.strehl,
                    "contrast_2_10": float(np.mean(run.psf[annulus])),
                    "halo_contrast": float(np.mean(run.psf[halo])),
                }
                radius, profiles[name] = contrast_profile(psys, run.psf)
            results["settings"] = {
                **_PHYSICAL,
                "frames": n_frames,
                "warmup": n_warmup,
                "delay": delay,
                "snr": snr,
                "photons_per_frame": float(flux),
                "halo_direction_deg": strongest,
                "calibration_gain": float(cal.gain),
                "seed": int(seed),
            }
    finally:
        numexpr.set_num_threads(ne)
    return results, {"radius_lambda_over_d": radius, "profiles": profiles}
