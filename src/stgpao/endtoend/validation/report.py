"""Report step: the result dataclass, ``results.json``, ``summary.md`` and ``results.h5``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...files import atomic_path, software_version, write_hdf5, write_json
from ...wfs import save_edge_rows
from .closed_loop_study import ClosedLoopStudy
from .measurement import OpenLoopTelemetry
from .open_loop_study import OpenLoopStudy
from .settings import LABELS, NAMES, SNRS
from .setup import ValidationSetup

__all__ = ["ValidationResult", "DATASETS", "results_dict", "hdf5_payload", "write_results", "markdown_tables"]


@dataclass
class ValidationResult:
    """Every step's output, what the report and the figures read."""

    setup: ValidationSetup
    measurement: OpenLoopTelemetry
    telemetry: dict[str, Any]
    atmosphere_checks: dict[str, Any]
    open_loop: OpenLoopStudy
    detector_designs: list[dict]
    model_error: dict[str, Any]
    closed_loop: ClosedLoopStudy


def _calibration(r: ValidationResult) -> dict[str, Any]:
    m, interior = r.measurement, r.measurement.interior_lenslets
    return {
        **r.setup.cal.summary(),
        "turbulence_gain": m.linearity_all["gain"],
        "turbulence_residual_fraction": m.linearity_all["residual_fraction"],
        "turbulence_gain_interior_lenslets": m.linearity_interior["gain"],
        "turbulence_residual_fraction_interior_lenslets": m.linearity_interior["residual_fraction"],
        "turbulence_gain_edge_lenslets": m.linearity_edge["gain"],
        "turbulence_residual_fraction_edge_lenslets": m.linearity_edge["residual_fraction"],
        "n_interior_lenslets": int(interior.sum()),
        "n_edge_lenslets": int((~interior).sum()),
    }


def results_dict(r: ValidationResult, timings: dict[str, float]) -> dict[str, Any]:
    """The content of ``results.json`` (without ``figures``): config, every step's summary, timings (s)."""
    s = r.setup
    cfg = s.cfg
    cl = r.closed_loop.by_snr
    return {
        "stgpao_version": software_version(),
        "config": {**cfg, "system": s.sysm.to_dict(), "physical": s.psys.to_dict()},
        "calibration": _calibration(r),
        "telemetry": r.telemetry,
        "sensor_model": {
            "model": cfg["wfs_model"],
            "noise": cfg["wfs_noise"],
            "gain_on_turbulence": s.turb_gain,
            "gain_flat": 1.0,
            "dither": s.dither,
            "reference_slopes_edge_rms_over_slope_rms": _reference_offset(r),
            "edge_rows": None
            if s.edge_rows is None
            else {"lenslets": int(s.edge_rows.lenslets.size), "source": s.edge_rows.source},
            "note": "gains in units of the flat-calibrated slopes (raw / interaction-matrix gain); "
            "slopes are measured against the flat-wavefront reference centroids",
        },
        "detector_designs": r.detector_designs,
        "atmosphere_checks": r.atmosphere_checks,
        "open_loop": r.open_loop.by_snr["100"],
        "open_loop_by_snr": r.open_loop.by_snr,
        "closed_loop": {k: v for k, v in cl["100"].items() if k != "integrator_scan"},
        "closed_loop_by_snr": cl,
        "model_error": r.model_error,
        "timings_s": timings,
    }


def _reference_offset(r: ValidationResult) -> float:
    """RMS of the reference slopes over the partly lit lenslets / RMS of the calibrated turbulent slopes."""
    ref = r.setup.psys.reference_slopes / r.setup.cal.gain
    edge = ~r.measurement.interior_slopes
    return float(np.sqrt(np.mean(ref[edge] ** 2) / r.measurement.tel.slope_variance))


_SLOPES = "(T, 2M) float32: frames t = k dt, then the x slopes of the M valid lenslets and their y slopes"
_NODE_MAP = "(n_nodes,) DM-space residual variance at the S-grid nodes (Pi H c), stgpao's node order"
_PUPIL = "(n_pixels^2,) on the HCIPy pupil grid, row-major (y, x), piston-free"

#: ``(units, description)`` of every dataset of ``results.h5`` (path patterns, :func:`stgpao.files.dataset_info`).
DATASETS: dict[str, tuple[str, str]] = {
    "calibration/D_meas": (
        "(rad/m) / rad",
        "(2M, n_actuators) HCIPy push-pull interaction matrix, raw slopes per DM coefficient (phase at 500 nm)",
    ),
    "calibration/D_model": ("(rad/m) / rad", "(2M, n_actuators) stgpao's model A H of the same interaction matrix"),
    "calibration/tilt/amplitude_lambda_over_d": ("lambda_wfs/d", "(n_tilts,) tilt per lenslet applied"),
    "calibration/tilt/applied": ("rad/m", "(n_tilts,) applied tilt as a phase gradient at 500 nm"),
    "calibration/tilt/ratio_*": ("1", "(n_tilts,) mean raw slope on the tilted axis / applied tilt"),
    "calibration/tilt/?_on_?": ("rad/m", "(n_tilts,) mean raw slope of axis <first> for a tilt along <second>"),
    "calibration/linearity/bin_model": ("rad/m", "(n_bins,) mean model slope A phi in each bin"),
    "calibration/linearity/bin_ratio": ("1", "(n_bins,) mean calibrated slope / mean model slope in each bin"),
    "calibration/linearity/bin_count": ("1", "(n_bins,) slopes in each bin"),
    "calibration/reference_slopes": (
        "rad/m",
        "(2M,) raw centroids of a flat wavefront (the SH's reference), "
        "x slopes then y; every slope below is measured against them",
    ),
    "telemetry/clean": (
        "rad/m",
        "noise-free physical slopes, calibrated ((raw - reference) / interaction-matrix gain); " + _SLOPES,
    ),
    "telemetry/model": ("rad/m", "stgpao's linear-model slopes A phi of the same phase; " + _SLOPES),
    "telemetry/noisy_snr*": ("rad/m", "calibrated physical slopes with photon noise at the S/N in the name; " + _SLOPES),
    "telemetry/noise_map_snr*": ("rad^2/m^2", "(2M,) measured noise variance per slope (x slopes, then y)"),
    "open_loop_maps/*_measured": ("rad^2", _NODE_MAP + ", measured (<S/N>_<predictor>_measured)"),
    "open_loop_maps/*_predicted": ("rad^2", _NODE_MAP + ", stgpao's prediction (posterior or exact hold error)"),
    "open_loop_maps/*_linear_sensor": ("rad^2", _NODE_MAP + ", measured on linear-sensor slopes g A phi + noise"),
    "closed_loop/*/rms_nm": ("nm", "(T,) residual RMS optical path over the pupil per frame, warm-up included"),
    "closed_loop/*/psf": ("1", "(n_focal,) long-exposure H-band PSF / peak of the perfect PSF, focal grid row-major"),
    "closed_loop/*/variance_map": ("rad^2", "temporal variance of the residual phase at 500 nm; " + _PUPIL),
    "closed_loop/*/snapshot": ("rad", "residual phase at 500 nm at the last frame; " + _PUPIL),
    "psf_reference": ("1", "(n_focal,) perfect H-band PSF / its peak, focal grid row-major"),
    "focal_grid_lambda_over_d": ("lambda/D", "(2, n_focal) x and y of the focal grid at the science wavelength"),
    "halo_mask": ("1", "(n_focal,) bool: the wind-driven halo region (along the strongest layer's wind)"),
}


def hdf5_payload(r: ValidationResult) -> dict[str, Any]:
    """Arrays of ``results.h5``: calibration, telemetry (float32 slopes), open-loop maps, closed-loop runs."""
    s, tel = r.setup, r.measurement.tel
    psys, cal = s.psys, s.cal
    return {
        "calibration": {
            "D_meas": cal.D_meas,
            "D_model": cal.D_model,
            "tilt": cal.tilt,
            "reference_slopes": psys.reference_slopes,
            "linearity": dict(r.measurement.linearity_all),
        },
        "telemetry": {
            "clean": tel.clean.astype(np.float32),
            "model": tel.model.astype(np.float32),
            **{f"noisy_snr{x:g}": tel.noisy[x].astype(np.float32) for x in SNRS},
            **{f"noise_map_snr{x:g}": tel.noise_map[x] for x in SNRS},
        },
        "open_loop_maps": {k.replace("/", "_"): v for k, v in r.open_loop.maps.items()},
        "closed_loop": {
            snr: {
                name: {"rms_nm": run.rms_nm, "psf": run.psf, "variance_map": run.variance_map, "snapshot": run.snapshot}
                for name, run in runs.items()
                if not name.startswith("integrator_g")
            }
            for snr, runs in r.closed_loop.runs.items()
        },
        "psf_reference": psys.psf_reference,
        "focal_grid_lambda_over_d": np.stack([np.asarray(psys.focal_grid.x), np.asarray(psys.focal_grid.y)])
        / (psys.science_wavelength / psys.D),
        "halo_mask": r.closed_loop.halo,
    }


def write_results(out: Path, r: ValidationResult, results: dict[str, Any]) -> None:
    """Write ``results.json``, ``summary.md`` and ``results.h5`` (with the config) to ``out``."""
    write_json(out / "results.json", results)
    with atomic_path(out / "summary.md") as tmp:
        tmp.write_text(markdown_tables(results))
    write_hdf5(out / "results.h5", hdf5_payload(r), results["config"], describe=DATASETS)
    if r.setup.edge_rows is not None:  # usable as [wfs] edge_rows = "…/edge_rows.h5" with this system
        save_edge_rows(out / "edge_rows.h5", r.setup.edge_rows, results["config"])


def _calibration_table(results: dict) -> list[str]:
    c = results["calibration"]
    lines = [
        "| calibration | value |",
        "|---|---|",
        f"| small-signal gain (interaction matrix), x / y | {c['gain_x']:.3f} / {c['gain_y']:.3f} |",
        f"| cross-axis gain x←y / y←x | {c['cross_xy']:.1e} / {c['cross_yx']:.1e} |",
        f"| interaction-matrix misfit ‖D − gAH‖/‖gAH‖ | {c['interaction_misfit']:.3f} |",
        f"| turbulence gain after calibration, all / interior / edge lenslets | {c['turbulence_gain']:.3f} / "
        f"{c['turbulence_gain_interior_lenslets']:.3f} / {c['turbulence_gain_edge_lenslets']:.3f} |",
        f"| non-linear + unmodelled slope fraction, all / interior / edge | {100 * c['turbulence_residual_fraction']:.1f} % / "
        f"{100 * c['turbulence_residual_fraction_interior_lenslets']:.1f} % / "
        f"{100 * c['turbulence_residual_fraction_edge_lenslets']:.1f} % |",
    ]
    sm = results.get("sensor_model")
    if sm:
        dz = sm["dither"]
        lines += [
            f"| dither gain on turbulence (raw), x / y / flat wavefront | {dz['gain_x']:.3f} / {dz['gain_y']:.3f} / "
            f"{dz['gain_flat']:.3f} |",
            f"| reference slopes (flat wavefront), RMS over the partly lit lenslets / turbulent slope RMS | "
            f"{sm.get('reference_slopes_edge_rms_over_slope_rms', float('nan')):.2f} |",
            f"| model gain on turbulence (flat-calibrated units) | {sm['gain_on_turbulence']:.3f} |",
        ]
    return lines + [""]


def _open_loop_table(results: dict) -> list[str]:
    lines = [
        "| open loop | S/N | measured (nm) | predicted (nm) | ratio (var) | ratio to true atmosphere | "
        "flat gain, ratio | no reference slopes, ratio | lit model, ratio | measured edge rows, ratio | "
        "edge model error as noise, ratio | linear sensor ratio | interior nodes ratio | halves |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for snr, res in results["open_loop_by_snr"].items():
        for m in NAMES:
            r = res[m]
            lines.append(
                f"| {LABELS[m]} | {snr} | {r['measured_nm']:.1f} | {r['predicted_nm']:.1f} | {r['ratio']:.2f} | "
                f"{r['ratio_to_true_atmosphere']:.2f} | {r.get('flat_gain_ratio_to_true_atmosphere', float('nan')):.2f} | "
                f"{r.get('no_reference_ratio_to_true_atmosphere', float('nan')):.2f} | "
                f"{r.get('alt_model_ratio_to_true_atmosphere', float('nan')):.2f} | "
                f"{r.get('edge_rows_ratio_to_true_atmosphere', float('nan')):.2f} | "
                f"{r.get('edge_model_error_noise_ratio_to_true_atmosphere', float('nan')):.2f} | "
                f"{r.get('linear_sensor_ratio_to_true_atmosphere', r['linear_sensor_ratio']):.2f} | "
                f"{r['ratio_interior_nodes']:.2f} | {r['ratio_first_half']:.2f} / {r['ratio_second_half']:.2f} |"
            )
    return lines + [""]


def _design_table(results: dict) -> list[str]:
    if not results.get("detector_designs"):
        return []
    lines = [
        "| detector: px / lenslet | pixel (λ/d) | field (λ/d) | flat gain | dither gain | turbulence / flat | "
        "S/N | S-GP hold | WAFF-GP | FF-GP | flat gain: S-GP / WAFF / FF |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in results["detector_designs"]:
        for snr, r in row["by_snr"].items():
            lines.append(
                f"| {row['detector_pixels_per_lenslet']} | {row['detector_pixel_lambda_over_d']:.2f} | "
                f"{row['field_lambda_over_d']:.1f} | {row['flat_gain']:.3f} | {row['dither_gain']:.3f} | "
                f"{row['turbulence_over_flat']:.3f} | {snr} | {r['sgp']['ratio']:.2f} | {r['waff']['ratio']:.2f} | "
                f"{r['ff']['ratio']:.2f} | {r['sgp']['flat_gain_ratio']:.2f} / {r['waff']['flat_gain_ratio']:.2f} / "
                f"{r['ff']['flat_gain_ratio']:.2f} |"
            )
    return lines + [""]


def _closed_loop_table(results: dict) -> list[str]:
    lines = [
        "| closed loop | S/N | residual RMS (nm) | open-loop + fitting (nm) | Strehl H (LE) | Maréchal H | "
        "halo contrast | halo / perpendicular | halo gain vs integrator |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for snr, e in results["closed_loop_by_snr"].items():
        for m in ("integrator",) + NAMES:
            r = e[m]
            lab = LABELS[m] + (f" (best g = {r['gain']:g})" if m == "integrator" else "")
            olf = r.get("open_loop_plus_fitting_nm")
            lines.append(
                f"| {lab} | {snr} | {r['rms_nm']:.1f} | {'' if olf is None else f'{olf:.1f}'} | {r['strehl_h']:.3f} | "
                f"{r['strehl_marechal_h']:.3f} | {r['halo_contrast']:.2e} | "
                f"{r['halo_contrast'] / r['perpendicular_contrast']:.2f} | "
                f"{r.get('halo_contrast_gain_over_integrator', 1.0):.2f} |"
            )
    return lines + [""]


def _model_error_table(results: dict) -> list[str]:
    lines: list[str] = []
    for snr, me in results["model_error"].items():
        lines += [
            f"| model error, S/N {snr} | measured (nm) | stgpao expected (nm) | model's own posterior (nm) |",
            "|---|---|---|---|",
            f"| FF-GP, true wind | {me['ff_nm']:.1f} | | |",
            f"| WAFF-GP | {me['waff_nm']:.1f} | | |",
            f"| S-GP + hold | {me['sgp_nm']:.1f} | | |",
        ]
        for v in me["variants"]:
            lab = (
                f"FF-GP, direction {v['direction_error_deg']:+g}°"
                if v["kind"] == "direction"
                else f"FF-GP, speed ×{v['speed_factor']:g}"
            )
            lines.append(f"| {lab} | {v['measured_nm']:.1f} | {v['expected_nm']:.1f} | {v['own_posterior_nm']:.1f} |")
        lines.append("")
    return lines


def markdown_tables(results: dict) -> str:
    """The headline tables of a results dictionary as Markdown (for ``summary.md`` and the docs)."""
    lines = (
        _calibration_table(results)
        + _open_loop_table(results)
        + _design_table(results)
        + _closed_loop_table(results)
        + _model_error_table(results)
    )
    return "\n".join(lines) + "\n"
