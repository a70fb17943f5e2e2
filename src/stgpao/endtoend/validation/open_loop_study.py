"""Open-loop study: each predictor's measured DM-space residual against stgpao's predictions, per S/N.

For every S/N of :data:`~.settings.SNRS` the three predictors are built six ways on the same
telemetry: with the on-turbulence gain (the headline), with the flat-wavefront gain only, with the
other slope model, with the edge lenslets' unexplained slope variance as extra noise, with the
partly lit lenslets' rows measured on calibration turbulence, and run on *linear-sensor* slopes
(``g A φ`` of the same phase plus white noise).  The headline predictors also run on the slopes
without the reference-slope subtraction (the flat-wavefront centroids added back).  Beside them, the table over
detector designs repeats the comparison on shorter telemetry through other spot samplings and pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from ...system import paper_system
from ..calibration import dither_gain
from ..open_loop import PredictorSpec, dm_residual_variance, paper_predictors
from ..optics import PhysicalAO
from ..telemetry import record_telemetry
from .measurement import OpenLoopTelemetry
from .settings import NAMES, SNRS, rms_nm
from .setup import ValidationSetup

__all__ = ["OpenLoopStudy", "open_loop_study", "detector_designs"]


@dataclass
class OpenLoopStudy:
    """Result of :func:`open_loop_study`.

    Attributes
    ----------
    by_snr : dict
        ``{"100": {"sgp": {...}, "waff": ..., "ff": ...}, "4": ...}``: nm RMS values and variance ratios.
    maps : dict
        ``"snr100/ff/measured"`` etc.: DM-space residual variance maps at the nodes (rad²).
    closed_loop_specs : dict
        Per S/N, the predictors with the flat-wavefront gain (pseudo-open-loop slopes carry the calibrated gain).
    """

    by_snr: dict[str, dict]
    maps: dict[str, NDArray[np.float64]]
    closed_loop_specs: dict[float, dict[str, PredictorSpec]]


def _edge_model_error_variance(setup: ValidationSetup, meas: OpenLoopTelemetry) -> NDArray[np.float64]:
    """Per slope, the noise-free slope variance the sensor model leaves unexplained on the edge lenslets (0 inside).

    A diagnostic that needs the true phase: added as white noise on the edge slopes it sizes the edge-lenslet
    departure of the physical sensor from the model.
    """
    tel = meas.tel
    return np.mean((tel.clean - setup.sys_turb.wfs().slopes(tel.phase_nodes)) ** 2, axis=0) * ~meas.interior_slopes


def _interior_nodes(setup: ValidationSetup) -> NDArray[np.bool_]:
    """Nodes between 0.15 D/2 outside the obstruction and 0.8 D/2 (no pupil-edge effects)."""
    sysm = setup.sysm
    xy = sysm.wfs().grid.xy
    r = np.hypot(xy[:, 0], xy[:, 1]) / (sysm.telescope.diameter / 2)
    return (r < 0.8) & (r > sysm.telescope.obstruction + 0.15)


def _entry(setup: ValidationSetup, vmap, per, spec: PredictorSpec, interior: NDArray[np.bool_]) -> dict[str, float]:
    """The headline numbers of one predictor: measured and predicted RMS, their ratios."""
    lam0 = setup.wavelength
    meas, pred, tru = float(vmap.mean()), float(spec.predicted_map.mean()), float(spec.truth_map.mean())
    half = len(per) // 2
    return {
        "measured_nm": rms_nm(meas, lam0),
        "predicted_nm": rms_nm(pred, lam0),
        "ratio": meas / pred,
        "rms_ratio": math.sqrt(meas / pred),
        "expected_under_true_atmosphere_nm": rms_nm(tru, lam0),
        "ratio_to_true_atmosphere": meas / tru,
        "ratio_first_half": float(np.mean(per[:half])) / pred,
        "ratio_second_half": float(np.mean(per[half:])) / pred,
        "ratio_interior_nodes": float(vmap[interior].mean() / spec.predicted_map[interior].mean()),
    }


def _one_snr(
    setup: ValidationSetup,
    meas: OpenLoopTelemetry,
    snr: float,
    lin_rng: np.random.Generator,
    model_error_var: NDArray[np.float64],
    interior: NDArray[np.bool_],
    maps: dict,
):
    """The three predictors at one S/N, five ways (see the module docstring); fills ``maps``."""
    tel, truth, frames, dm_ls = meas.tel, meas.truth, meas.frames, setup.dm_ls
    p, d = setup.history, float(setup.delay)
    nv = tel.noise_variance[snr]  # measured mean noise variance; the photon model spreads it over the slopes
    specs = paper_predictors(setup.sys_turb, nv, p, d)  # the sensor model with the on-turbulence gain
    specs_flat = paper_predictors(setup.sysm, nv, p, d)  # the same with the flat-wavefront gain only
    specs_alt = {} if setup.sys_alt is None else paper_predictors(setup.sys_alt, nv, p, d)  # the other slope model
    w = setup.sys_turb.wfs().noise_weights
    specs_edge = paper_predictors(setup.sys_turb, nv * w + model_error_var, p, d)
    lin_slopes = setup.turb_gain * tel.model + np.sqrt(nv * w) * lin_rng.standard_normal(tel.model.shape)
    specs_rows = {} if setup.sys_rows is None else paper_predictors(setup.sys_rows, nv, p, d)  # measured edge rows
    no_reference = tel.noisy[snr] + setup.psys.reference_slopes / setup.cal.gain  # the offsets left in

    def residual(spec: PredictorSpec, slopes: NDArray) -> tuple[NDArray, NDArray]:
        return dm_residual_variance(spec, slopes, truth, dm_ls, frames, setup.delay)

    def ratio_to_true(spec: PredictorSpec, vmap: NDArray) -> float:
        return float(vmap.mean()) / float(spec.truth_map.mean())

    res: dict[str, dict] = {}
    for name, spec in specs.items():
        vmap, per = residual(spec, tel.noisy[snr])
        lmap, _ = residual(spec, lin_slopes)
        fmap, _ = residual(specs_flat[name], tel.noisy[snr])
        smap = None if not specs_alt else residual(specs_alt[name], tel.noisy[snr])[0]
        emap, _ = residual(specs_edge[name], tel.noisy[snr])
        nmap, _ = residual(spec, no_reference)
        rmap = None if not specs_rows else residual(specs_rows[name], tel.noisy[snr])[0]
        pred = float(spec.predicted_map.mean())
        r = _entry(setup, vmap, per, spec, interior)
        r.update(
            {
                "linear_sensor_measured_nm": rms_nm(float(lmap.mean()), setup.wavelength),
                "linear_sensor_ratio": float(lmap.mean()) / pred,
                "linear_sensor_ratio_to_true_atmosphere": ratio_to_true(spec, lmap),
                "flat_gain_ratio": float(fmap.mean()) / float(specs_flat[name].predicted_map.mean()),
                "flat_gain_ratio_to_true_atmosphere": ratio_to_true(specs_flat[name], fmap),
                "edge_model_error_noise_ratio_to_true_atmosphere": ratio_to_true(specs_edge[name], emap),
                "alt_model_ratio_to_true_atmosphere": (float("nan") if smap is None else ratio_to_true(specs_alt[name], smap)),
                "no_reference_ratio_to_true_atmosphere": ratio_to_true(spec, nmap),
                "edge_rows_ratio_to_true_atmosphere": (float("nan") if rmap is None else ratio_to_true(specs_rows[name], rmap)),
                "measured_rad2": float(vmap.mean()),
                "predicted_rad2": pred,
            }
        )
        res[name] = r
        maps[f"snr{snr:g}/{name}/measured"] = vmap
        maps[f"snr{snr:g}/{name}/predicted"] = spec.predicted_map
        maps[f"snr{snr:g}/{name}/linear_sensor"] = lmap
    for name in ("waff", "ff"):
        res[name]["gain_over_sgp_measured"] = res["sgp"]["measured_rad2"] / res[name]["measured_rad2"]
        res[name]["gain_over_sgp_predicted"] = res["sgp"]["predicted_rad2"] / res[name]["predicted_rad2"]
    return res, specs_flat


def open_loop_study(setup: ValidationSetup, meas: OpenLoopTelemetry) -> OpenLoopStudy:
    """Measured against predicted DM-space residuals of the three predictors at every S/N."""
    lin_rng = np.random.default_rng(setup.lin_seed)
    model_error_var = _edge_model_error_variance(setup, meas)
    interior = _interior_nodes(setup)
    by_snr: dict[str, dict] = {}
    maps: dict[str, NDArray[np.float64]] = {}
    specs_by_snr: dict[float, dict[str, PredictorSpec]] = {}
    for snr in SNRS:
        by_snr[f"{snr:g}"], specs_by_snr[snr] = _one_snr(setup, meas, snr, lin_rng, model_error_var, interior, maps)
    return OpenLoopStudy(by_snr=by_snr, maps=maps, closed_loop_specs=specs_by_snr)


def design_row(physical: dict, dither: dict, flat_gain: float, open_loop: dict) -> dict:
    """One row of the detector-design table: design, gains, open-loop ratios (flat and on-turbulence gain)."""
    row = {
        k: physical[k]
        for k in (
            "detector_pixels_per_lenslet",
            "detector_pixel_lambda_over_d",
            "field_lambda_over_d",
            "spot_sampling",
            "detector_binning",
        )
    }
    row.update(
        {
            "flat_gain": flat_gain,
            "dither_gain": dither["gain"],
            "dither_gain_flat": dither["gain_flat"],
            "turbulence_over_flat": dither["gain"] / flat_gain,
            "by_snr": {},
        }
    )
    for snr, res in open_loop.items():
        row["by_snr"][snr] = {
            n: {"ratio": res[n]["ratio_to_true_atmosphere"], "flat_gain_ratio": res[n]["flat_gain_ratio_to_true_atmosphere"]}
            for n in NAMES
        }
    return row


def detector_designs(setup: ValidationSetup, meas: OpenLoopTelemetry, study: OpenLoopStudy, progress: bool = True) -> list[dict]:
    """The main design's row, then one row per design of ``cfg["detector_designs"]`` (shorter telemetry)."""
    cfg = setup.cfg
    rows = [design_row(setup.psys.to_dict(), setup.dither, setup.cal.gain, study.by_snr)]
    T_d = min(cfg["n_design_frames"] + (setup.history - 1) + setup.delay, setup.n_open_loop_frames)
    for k, design in enumerate(tqdm(cfg["detector_designs"], desc="detector designs", disable=not progress)):
        rng = np.random.default_rng([setup.seed, 77, k])
        rows.append(_detector_design(setup, design, setup.phase[:T_d], meas.truth[:T_d], rng, progress))
    return rows


def _detector_design(setup: ValidationSetup, design: dict, phase, truth, rng: np.random.Generator, progress: bool) -> dict:
    """Open-loop ratios of the three predictors for one detector design (shorter telemetry, same turbulence)."""
    cfg, sysm = setup.cfg, setup.sysm
    psys = PhysicalAO(
        sysm,
        cfg["pixels_per_lenslet"],
        cfg["wfs_wavelength"],
        cfg["science_wavelength"],
        design["spot_sampling"],
        detector_binning=design["detector_binning"],
    )
    p, d = setup.history, setup.delay
    dither = dither_gain(psys, phase, cfg["dither_amplitude"], cfg["dither_every"], progress)
    flat = dither["gain_flat"]  # the flat-wavefront tilt gain calibrates this design's slopes
    tel = record_telemetry(psys, phase, SNRS, flat, rng, progress=progress)
    sys_turb = paper_system(
        S=cfg["S"],
        snr=100.0,
        wfs_gain=dither["gain"] / flat,
        wfs_model=cfg["wfs_model"],
        wfs_noise=cfg["wfs_noise"],
        waff_speed="vector_mean",
    )  # the paper's |v_avg|
    frames = np.arange(p - 1, phase.shape[0] - d)
    open_loop: dict[str, dict] = {}
    for snr in SNRS:
        nv = tel.noise_variance[snr]
        res: dict[str, Any] = {}
        for key, system in (("turb", sys_turb), ("flat", sysm)):
            for name, spec in paper_predictors(system, nv, p, float(d)).items():
                vmap, _ = dm_residual_variance(spec, tel.noisy[snr], truth, setup.dm_ls, frames, d)
                r = res.setdefault(name, {})
                r["ratio_to_true_atmosphere" if key == "turb" else "flat_gain_ratio_to_true_atmosphere"] = float(
                    vmap.mean()
                ) / float(spec.truth_map.mean())
        open_loop[f"{snr:g}"] = res
    row = design_row(psys.to_dict(), dither, flat, open_loop)
    row["n_frames"] = int(len(frames))
    return row
