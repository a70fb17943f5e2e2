"""Closed-loop step: SCAO with the validation's delay, integrator gain scan and the three predictors (POL)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..closed_loop import ClosedLoopRun, Integrator, PseudoOpenLoop, halo_region, run_closed_loop
from ..open_loop import PredictorSpec
from .measurement import OpenLoopTelemetry
from .settings import LABELS, NAMES
from .setup import ValidationSetup

__all__ = ["ClosedLoopStudy", "closed_loop_study"]


@dataclass
class ClosedLoopStudy:
    """Result of :func:`closed_loop_study`.

    Attributes
    ----------
    by_snr : dict
        Per S/N: ``integrator`` (best gain of the scan), ``sgp``, ``waff``, ``ff`` (residual RMS in nm,
        H-band Strehl, halo contrasts) and ``integrator_scan``.
    runs : dict
        Per S/N, the :class:`~stgpao.endtoend.closed_loop.ClosedLoopRun` of each controller
        (``integrator_g0.5`` etc. for the scan, ``integrator`` the best).
    halo, perpendicular : (n_focal,) bool
        Focal-plane region of the wind-driven halo (along the strongest layer's wind) and the same turned by 90°.
    """

    by_snr: dict[str, dict[str, Any]]
    runs: dict[str, dict[str, ClosedLoopRun]]
    halo: NDArray[np.bool_]
    perpendicular: NDArray[np.bool_]


def _runs_at(setup: ValidationSetup, specs: dict[str, PredictorSpec], flux: float, snr: float, progress: bool):
    """Integrator gain scan and the three predictors at one S/N; the same photon noise in every run."""
    cfg, psys, cal = setup.cfg, setup.psys, setup.cal
    cl_phase = setup.phase[: cfg["n_closed_loop"] + cfg["n_warmup"]]

    def loop(controller, label: str) -> ClosedLoopRun:
        rng = np.random.default_rng(np.random.SeedSequence([setup.seed, int(snr * 10)]))  # same noise per run
        return run_closed_loop(
            psys, cl_phase, controller, flux, cal.gain, cal.D_calibrated, rng, setup.delay, cfg["n_warmup"], progress, label
        )

    runs: dict[str, ClosedLoopRun] = {}
    scan = []
    for g in cfg["integrator_gains"]:
        r = loop(Integrator(specs["sgp"].R, g), f"integrator g={g:g} S/N {snr:g}")
        scan.append({"gain": g, "rms_nm": r.mean_rms_nm, "strehl_h": r.strehl})
        runs[f"integrator_g{g:g}"] = r
    best = min(scan, key=lambda s: s["rms_nm"])
    runs["integrator"] = runs[f"integrator_g{best['gain']:g}"]
    for name in NAMES:
        runs[name] = loop(PseudoOpenLoop(specs[name].R, specs[name].lags), f"{LABELS[name]} S/N {snr:g}")
    return runs, scan, best["gain"]


def _summary(runs: dict[str, ClosedLoopRun], halo, perp, open_loop: dict, floor_nm: float) -> dict[str, Any]:
    """Residual RMS, Strehl and halo contrast of each controller; the open-loop error plus fitting floor beside."""
    entry: dict[str, Any] = {}
    for name in ("integrator",) + NAMES:
        r = runs[name]
        entry[name] = {
            "rms_nm": r.mean_rms_nm,
            "strehl_h": r.strehl,
            "strehl_marechal_h": r.strehl_marechal,
            "halo_contrast": float(np.mean(r.psf[halo])),
            "perpendicular_contrast": float(np.mean(r.psf[perp])),
        }
    for name in NAMES:  # open-loop DM-space error (measured) + fitting floor: what the loop should give
        entry[name]["open_loop_plus_fitting_nm"] = math.hypot(open_loop[name]["measured_nm"], floor_nm)
        entry[name]["halo_contrast_gain_over_integrator"] = entry["integrator"]["halo_contrast"] / entry[name]["halo_contrast"]
    return entry


def closed_loop_study(
    setup: ValidationSetup,
    meas: OpenLoopTelemetry,
    specs_by_snr: dict[float, dict],
    open_loop: dict[str, dict],
    floor_nm: float,
    progress: bool = True,
) -> ClosedLoopStudy:
    """Closed loop at every S/N of ``cfg["closed_loop_snrs"]``.

    Parameters
    ----------
    specs_by_snr : dict
        Predictors with the flat-wavefront gain, per S/N (:attr:`OpenLoopStudy.closed_loop_specs`).
    open_loop : dict
        :attr:`OpenLoopStudy.by_snr` (measured open-loop error of each predictor).
    floor_nm : float
        DM fitting floor (nm RMS) of the atmosphere checks.
    """
    atm, cfg = setup.sysm.atmosphere, setup.cfg
    halo_dir = float(atm.layers[int(np.argmax(atm.weights))].direction)
    halo = halo_region(setup.psys, halo_dir, **cfg["halo"])
    perp = halo_region(setup.psys, halo_dir + 90.0, **cfg["halo"])
    by_snr: dict[str, dict] = {}
    all_runs: dict[str, dict[str, ClosedLoopRun]] = {}
    for snr in cfg["closed_loop_snrs"]:
        runs, scan, best_gain = _runs_at(setup, specs_by_snr[snr], meas.tel.flux[snr], snr, progress)
        entry = _summary(runs, halo, perp, open_loop[f"{snr:g}"], floor_nm)
        entry["integrator"]["gain"] = best_gain
        entry["integrator_scan"] = scan
        by_snr[f"{snr:g}"] = entry
        all_runs[f"{snr:g}"] = runs
    return ClosedLoopStudy(by_snr=by_snr, runs=all_runs, halo=halo, perpendicular=perp)
