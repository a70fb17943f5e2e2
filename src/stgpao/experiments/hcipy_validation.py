"""End-to-end validation on a physical simulation with HCIPy (``stgpao validate hcipy``).

The paper's system (3.2 m, 14 % obstruction, 16×16 SH at 0.79 µm, 17×17 DM
at κ = 0.4, seven frozen-flow layers, r0 = 0.15 m at 500 nm, L0 = 20 m,
Δt = 2 ms) is simulated with HCIPy (:mod:`stgpao.endtoend`), and stgpao's
predictors (S = 4, p = 5, delay 2) are run on its telemetry:

1. **calibration** of the diffractive SH sensor against stgpao's linear
   model (gain, sign, axes, linearity on tilts and on turbulence), and the
   optical gain *on the turbulence* from a small tilt dither, which becomes
   the sensor model's ``gain``;
2. **open loop**: S-GP + hold, WAFF-GP and FF-GP on photon-noise telemetry
   at S/N 100 and 4; the measured DM-space residual of the predicted frame
   against stgpao's predicted variance (posterior, or exact hold error) and
   against its expected error under the true atmosphere; the same with the
   flat-wavefront gain only and with the other slope model (``lit``); the
   same predictors on *linear-sensor* telemetry (``g A φ`` of the same HCIPy
   phase, sampled exactly at the nodes, plus white noise) separate
   atmosphere effects from sensor effects; and a table over detector designs
   (pixels per lenslet, pixel scale, field) on shorter telemetry;
3. **closed loop**: SCAO with a 2-frame delay; integrator (gain scan) and
   the three predictors on pseudo-open-loop slopes; residual RMS, H-band
   Strehl and the long-exposure contrast in the wind-driven halo;
4. **model error**: FF-GP with a wrong wind direction or speed on the same
   telemetry, against WAFF-GP.

Units: phase in rad at 500 nm internally; ``*_nm`` values are RMS optical
path in nm (``sqrt(variance) · 500 nm / 2π``).  ``ratio`` is the variance
ratio measured / predicted (``rms_ratio`` its square root).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..files import save_figure, software_version, write_hdf5, write_json

__all__ = ["run", "settings"]

SNRS: tuple[float, ...] = (100.0, 4.0)
NAMES = ("sgp", "waff", "ff")
LABELS = {"sgp": "S-GP + hold", "waff": "WAFF-GP", "ff": "FF-GP", "integrator": "integrator"}


def settings(quick: bool = False) -> dict[str, Any]:
    """Run sizes and physical settings (the quick run keeps the physics, fewer frames)."""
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
        "detector_designs": [] if quick else [  # besides the main design (12 pupil pixels per lenslet each)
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
        "direction_errors_deg": [30.0] if quick else [-90.0, -60.0, -45.0, -30.0, -20.0, -10.0, 10.0, 20.0, 30.0, 45.0, 60.0, 90.0],
        "speed_factors": [1.2] if quick else [0.6, 0.8, 1.2, 1.5],
        "poke": 0.5,
        "halo": {"r_in": 2.0, "r_out": 7.0, "half_angle_deg": 30.0},
    }


def _nm(var_rad2: float, wavelength: float) -> float:
    return math.sqrt(max(var_rad2, 0.0)) * wavelength / (2 * math.pi) * 1e9


def _interior_nodes(sysm) -> np.ndarray:
    xy = sysm.wfs().grid.xy
    r = np.hypot(xy[:, 0], xy[:, 1]) / (sysm.telescope.diameter / 2)
    return (r < 0.8) & (r > sysm.telescope.obstruction + 0.15)


def run(out: Path, quick: bool = False, progress: bool = True, seed: int = 0) -> dict:
    """Run the HCIPy validation and write ``results.json``, ``results.h5`` and PNG figures to ``out``.

    Parameters
    ----------
    out : Path
        Output folder (created).
    quick : bool
        Small run (~200 open-loop frames, short loops) for tests.
    progress : bool
        Show tqdm progress bars.
    seed : int
        Seed of every random draw (HCIPy layers, photon noise, white noise).

    Returns
    -------
    dict
        The content of ``results.json``.

    Raises
    ------
    ImportError
        If HCIPy is not installed (``pip install "stgpao[hcipy]"``).
    """
    from threadpoolctl import threadpool_limits

    from ..endtoend import require_hcipy

    require_hcipy()
    # The simulation is a long chain of small FFTs and matrix products: extra BLAS or
    # numexpr threads only oversubscribe a shared machine (the MFT ran 8x slower).
    import numexpr

    ne_threads = numexpr.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            return _run(Path(out), quick, progress, seed)
    finally:
        numexpr.set_num_threads(ne_threads)


def _run(out: Path, quick: bool, progress: bool, seed: int) -> dict:
    from ..endtoend.calibration import calibrate, dither_gain, linearity
    from ..endtoend.closed_loop import Integrator, PseudoOpenLoop, halo_region, run_closed_loop
    from ..endtoend.open_loop import (
        dm_residual_variance, mismatched_ff, paper_predictors, perturbed_atmosphere, truth_predictor,
    )
    from ..endtoend.optics import PhysicalAO
    from ..endtoend.telemetry import record_telemetry
    from ..endtoend.turbulence import make_atmosphere, simulate_phase
    from ..system import paper_system

    t_start = time.time()
    out.mkdir(parents=True, exist_ok=True)
    cfg = settings(quick)
    cfg["seed"] = int(seed)
    ss_atm, ss_tel, ss_lin = np.random.SeedSequence(seed).spawn(3)  # closed-loop noise: SeedSequence([seed, 10 S/N])
    timings: dict[str, float] = {}
    steps = tqdm(total=6, desc="HCIPy validation", disable=not progress)

    def tick(name: str, t0: float) -> float:
        timings[name] = time.time() - t0
        steps.update(1)
        return time.time()

    t0 = time.time()
    model_kw = dict(wfs_model=cfg["wfs_model"], wfs_noise=cfg["wfs_noise"])
    sysm = paper_system(S=cfg["S"], snr=100.0, **model_kw)  # unit gain: the flat-calibrated sensor model
    atm = sysm.atmosphere
    lam0 = atm.wavelength
    psys = PhysicalAO(sysm, cfg["pixels_per_lenslet"], cfg["wfs_wavelength"], cfg["science_wavelength"],
                      cfg["spot_sampling"], detector_binning=cfg["detector_binning"])
    fit = sysm.dm_least_squares()
    p, d = cfg["history"], cfg["delay"]

    # ------------------------------------------------------------ 1. calibration
    cal = calibrate(psys, poke=cfg["poke"], progress=progress)
    t0 = tick("calibration", t0)

    # ---------------------------------------------------------------- turbulence
    n_ol = cfg["n_open_loop"]
    T_ol = n_ol + (p - 1) + d
    T_cl = cfg["n_closed_loop"] + cfg["n_warmup"]
    hc_atm = make_atmosphere(atm, psys.grid, ss_atm)
    phase = simulate_phase(hc_atm, max(T_ol, T_cl), atm.dt, lam0, progress)
    dither = dither_gain(psys, phase[:T_ol], cfg["dither_amplitude"], cfg["dither_every"], progress)
    # the model gain, in the units of the flat-calibrated slopes (raw / interaction-matrix gain)
    turb_gain = dither["gain"] / cal.gain
    sys_turb = paper_system(S=cfg["S"], snr=100.0, wfs_gain=turb_gain, **model_kw)
    sys_alt = None if cfg["alt_wfs_model"] is None else paper_system(
        S=cfg["S"], snr=100.0, wfs_model=cfg["alt_wfs_model"], wfs_noise=cfg["wfs_noise"], wfs_gain=turb_gain)
    t0 = tick("turbulence", t0)

    # ------------------------------------------------------------- telemetry
    tel = record_telemetry(psys, phase[:T_ol], SNRS, cal.gain, np.random.default_rng(ss_tel), progress=progress)
    lin_all = linearity(tel.clean, tel.model)
    li = sysm.telescope.lenslet_index
    interior_l = sysm.telescope.illuminated_fraction[li[:, 0], li[:, 1]] > 0.999
    rows_int = np.concatenate([interior_l, interior_l])
    lin_int = linearity(tel.clean[:, rows_int], tel.model[:, rows_int])
    lin_edge = linearity(tel.clean[:, ~rows_int], tel.model[:, ~rows_int])
    model_slope_var = sysm.tables("ff").slope_variance()
    telemetry_summary: dict[str, Any] = {
        "frames": T_ol,
        "slope_variance_measured": tel.slope_variance,
        "slope_variance_model": model_slope_var,
        "slope_sd_lambda_over_d": float(psys.tilt_in_lambda_over_d(math.sqrt(tel.slope_variance * cal.gain**2))),
        "by_snr": {},
    }
    full_lenslet_fraction = 1.0 / sysm.telescope.illuminated_fraction[li[:, 0], li[:, 1]].sum()
    for snr in SNRS:
        nm_ = tel.noise_map[snr]
        telemetry_summary["by_snr"][f"{snr:g}"] = {
            "photons_per_frame": tel.flux[snr],
            "photons_per_full_lenslet": tel.flux[snr] * full_lenslet_fraction,
            "noise_variance": tel.noise_variance[snr],
            "achieved_snr": tel.achieved_snr(snr),
            "noise_variance_interior_over_edge": float(
                np.mean(nm_[rows_int]) / np.mean(nm_[~rows_int])
            ),
        }

    truth = fit.project_phase(tel.phase_nodes)  # DM coefficients of the true phase, every frame
    frames = np.arange(p - 1, T_ol - d)
    # atmosphere checks in DM space (noise-free truth)
    hold100 = sysm.hold_baseline(delay=d)
    prior_meas = float(np.mean(fit.surface(truth) ** 2))
    temporal_meas = float(np.mean(fit.surface(truth[frames + d] - truth[frames]) ** 2))
    atmosphere_checks = {
        "dm_prior_variance_measured": prior_meas,
        "dm_prior_variance_model": float(np.mean(hold100.truth.prior_variance_dm)),
        "dm_temporal_variance_measured": temporal_meas,
        "dm_temporal_variance_model": float(np.mean(hold100.temporal_variance_dm)),
    }
    sel = frames[:: max(1, len(frames) // 100)]
    floor = [float(psys.pupil_rms(phase[k].astype(np.float64) - psys.dm_phase(truth[k]))) for k in sel]
    psys.set_dm(None)
    atmosphere_checks["dm_fitting_floor_nm"] = _nm(float(np.mean(np.square(floor))), lam0)
    atmosphere_checks["structure_function"] = _structure_check(sysm, tel.phase_nodes[::10])
    atmosphere_checks["prior_ratio"] = prior_meas / atmosphere_checks["dm_prior_variance_model"]
    atmosphere_checks["temporal_ratio"] = temporal_meas / atmosphere_checks["dm_temporal_variance_model"]

    # ------------------------------------------------------------- 2. open loop
    interior_nodes = _interior_nodes(sysm)
    lin_rng = np.random.default_rng(ss_lin)
    open_loop: dict[str, dict] = {}
    specs_by_snr: dict[float, dict] = {}
    maps: dict[str, Any] = {}
    # diagnostic (needs the true phase): the edge lenslets' slope variance the sensor model leaves unexplained,
    # per slope, noise-free; added as white noise on the edge slopes it sizes the edge-lenslet departure
    edge_slopes = ~rows_int
    model_error_var = np.mean((tel.clean - sys_turb.wfs().slopes(tel.phase_nodes)) ** 2, axis=0) * edge_slopes
    for snr in SNRS:
        nv = tel.noise_variance[snr]  # measured mean noise variance; the photon model spreads it over the slopes
        specs = paper_predictors(sys_turb, nv, p, float(d))  # the sensor model with the on-turbulence gain
        specs_flat = paper_predictors(sysm, nv, p, float(d))  # the same with the flat-wavefront gain only
        specs_alt = {} if sys_alt is None else paper_predictors(sys_alt, nv, p, float(d))  # the other slope model
        specs_by_snr[snr] = specs_flat  # closed loop: pseudo-open-loop slopes carry the calibrated (flat) gain
        w = sys_turb.wfs().noise_weights
        specs_edge = paper_predictors(sys_turb, nv * w + model_error_var, p, float(d))
        lin_slopes = turb_gain * tel.model + np.sqrt(nv * w) * lin_rng.standard_normal(tel.model.shape)
        res: dict[str, dict] = {}
        for name, spec in specs.items():
            vmap, per = dm_residual_variance(spec, tel.noisy[snr], truth, fit, frames, d)
            lmap, _ = dm_residual_variance(spec, lin_slopes, truth, fit, frames, d)
            fmap, _ = dm_residual_variance(specs_flat[name], tel.noisy[snr], truth, fit, frames, d)
            smap = None if not specs_alt else dm_residual_variance(specs_alt[name], tel.noisy[snr], truth, fit, frames, d)[0]
            emap, _ = dm_residual_variance(specs_edge[name], tel.noisy[snr], truth, fit, frames, d)
            meas, pred, tru = float(vmap.mean()), float(spec.predicted_map.mean()), float(spec.truth_map.mean())
            half = len(per) // 2
            res[name] = {
                "measured_nm": _nm(meas, lam0),
                "predicted_nm": _nm(pred, lam0),
                "ratio": meas / pred,
                "rms_ratio": math.sqrt(meas / pred),
                "expected_under_true_atmosphere_nm": _nm(tru, lam0),
                "ratio_to_true_atmosphere": meas / tru,
                "ratio_first_half": float(np.mean(per[:half])) / pred,
                "ratio_second_half": float(np.mean(per[half:])) / pred,
                "ratio_interior_nodes": float(vmap[interior_nodes].mean() / spec.predicted_map[interior_nodes].mean()),
                "linear_sensor_measured_nm": _nm(float(lmap.mean()), lam0),
                "linear_sensor_ratio": float(lmap.mean()) / pred,
                "linear_sensor_ratio_to_true_atmosphere": float(lmap.mean()) / tru,
                "flat_gain_ratio": float(fmap.mean()) / float(specs_flat[name].predicted_map.mean()),
                "flat_gain_ratio_to_true_atmosphere": float(fmap.mean()) / float(specs_flat[name].truth_map.mean()),
                "edge_model_error_noise_ratio_to_true_atmosphere": float(emap.mean()) / float(
                    specs_edge[name].truth_map.mean()),
                "alt_model_ratio_to_true_atmosphere": (
                    float("nan") if smap is None else float(smap.mean()) / float(specs_alt[name].truth_map.mean())),
                "measured_rad2": meas,
                "predicted_rad2": pred,
            }
            maps[f"snr{snr:g}/{name}/measured"] = vmap
            maps[f"snr{snr:g}/{name}/predicted"] = spec.predicted_map
            maps[f"snr{snr:g}/{name}/linear_sensor"] = lmap
        for name in ("waff", "ff"):
            res[name]["gain_over_sgp_measured"] = res["sgp"]["measured_rad2"] / res[name]["measured_rad2"]
            res[name]["gain_over_sgp_predicted"] = res["sgp"]["predicted_rad2"] / res[name]["predicted_rad2"]
        open_loop[f"{snr:g}"] = res
    # detector designs: the same turbulence through other spot samplings and detector pixels (open loop)
    designs = [_design_row(psys.to_dict(), dither, cal.gain, open_loop)]
    T_d = min(cfg["n_design_frames"] + (p - 1) + d, T_ol)
    for k, dd in enumerate(cfg["detector_designs"]):
        designs.append(_detector_design(sysm, cfg, dd, phase[:T_d], truth[:T_d], np.random.default_rng([seed, 77, k]),
                                        progress))
    t0 = tick("open loop", t0)

    # ---------------------------------------------------------- 4. model error
    model_error: dict[str, Any] = {}
    for snr in cfg["model_error_snrs"]:
        nv = tel.noise_variance[snr]
        ref = open_loop[f"{snr:g}"]
        truth_pred = truth_predictor(sys_turb, nv, p, float(d))
        rows = []
        variants = [("direction", float(e), 1.0) for e in cfg["direction_errors_deg"]]
        variants += [("speed", 0.0, float(f)) for f in cfg["speed_factors"]]
        for kind, rot, fac in tqdm(variants, desc=f"model error S/N {snr:g}", disable=not progress, leave=False):
            spec = mismatched_ff(sys_turb, perturbed_atmosphere(atm, rot, fac), nv, p, float(d), truth=truth_pred)
            vmap, _ = dm_residual_variance(spec, tel.noisy[snr], truth, fit, frames, d)
            rows.append({
                "kind": kind,
                "direction_error_deg": rot,
                "speed_factor": fac,
                "measured_nm": _nm(float(vmap.mean()), lam0),
                "expected_nm": _nm(float(spec.truth_map.mean()), lam0),
                "own_posterior_nm": _nm(float(spec.predicted_map.mean()), lam0),
            })
        waff_nm = ref["waff"]["measured_nm"]
        worse = [r for r in rows if r["measured_nm"] > waff_nm]
        model_error[f"{snr:g}"] = {
            "variants": rows,
            "ff_nm": ref["ff"]["measured_nm"],
            "waff_nm": waff_nm,
            "sgp_nm": ref["sgp"]["measured_nm"],
            "waff_safer_for": [
                (f"{r['direction_error_deg']:+g} deg" if r["kind"] == "direction" else f"speed x{r['speed_factor']:g}")
                for r in worse
            ],
            "direction_crossover_deg": _crossover(rows, "direction", waff_nm, ref["ff"]["measured_nm"]),
            "speed_waff_safer_factors": [r["speed_factor"] for r in worse if r["kind"] == "speed"],
            "direction_crossover_expected_deg": _crossover(
                rows, "direction", ref["waff"]["expected_under_true_atmosphere_nm"],
                ref["ff"]["expected_under_true_atmosphere_nm"], key="expected_nm",
            ),
        }
    t0 = tick("model error", t0)

    # ---------------------------------------------------------- 3. closed loop
    halo_dir = float(atm.layers[int(np.argmax(atm.weights))].direction)
    halo = halo_region(psys, halo_dir, **cfg["halo"])
    perp = halo_region(psys, halo_dir + 90.0, **cfg["halo"])
    cl_results: dict[str, Any] = {}
    cl_runs: dict[str, Any] = {}
    cl_phase = phase[:T_cl]
    D_cal = cal.D_calibrated
    for snr in cfg["closed_loop_snrs"]:
        specs = specs_by_snr[snr]
        flux = tel.flux[snr]
        runs: dict[str, Any] = {}

        def loop(controller, label):
            rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(snr * 10)]))  # same noise per run
            return run_closed_loop(psys, cl_phase, controller, flux, cal.gain, D_cal, rng, d, cfg["n_warmup"],
                                   progress, label)

        scan = []
        for g in cfg["integrator_gains"]:
            r = loop(Integrator(specs["sgp"].R, g), f"integrator g={g:g} S/N {snr:g}")
            scan.append({"gain": g, "rms_nm": r.mean_rms_nm, "strehl_h": r.strehl})
            runs[f"integrator_g{g:g}"] = r
        best = min(scan, key=lambda s: s["rms_nm"])
        runs["integrator"] = runs[f"integrator_g{best['gain']:g}"]
        for name in NAMES:
            runs[name] = loop(PseudoOpenLoop(specs[name].R, specs[name].lags), f"{LABELS[name]} S/N {snr:g}")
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
        entry["integrator"]["gain"] = best["gain"]
        floor_nm = atmosphere_checks["dm_fitting_floor_nm"]
        for name in NAMES:  # open-loop DM-space error (measured) + fitting floor: what the loop should give
            entry[name]["open_loop_plus_fitting_nm"] = math.hypot(open_loop[f"{snr:g}"][name]["measured_nm"], floor_nm)
        for name in NAMES:
            entry[name]["halo_contrast_gain_over_integrator"] = (
                entry["integrator"]["halo_contrast"] / entry[name]["halo_contrast"]
            )
        entry["integrator_scan"] = scan
        cl_results[f"{snr:g}"] = entry
        cl_runs[f"{snr:g}"] = runs
    t0 = tick("closed loop", t0)

    # ---------------------------------------------------------------- outputs
    results: dict[str, Any] = {
        "stgpao_version": software_version(),
        "config": {**cfg, "system": sysm.to_dict(), "physical": psys.to_dict()},
        "calibration": {
            **cal.summary(),
            "turbulence_gain": lin_all["gain"],
            "turbulence_residual_fraction": lin_all["residual_fraction"],
            "turbulence_gain_interior_lenslets": lin_int["gain"],
            "turbulence_residual_fraction_interior_lenslets": lin_int["residual_fraction"],
            "turbulence_gain_edge_lenslets": lin_edge["gain"],
            "turbulence_residual_fraction_edge_lenslets": lin_edge["residual_fraction"],
            "n_interior_lenslets": int(interior_l.sum()),
            "n_edge_lenslets": int((~interior_l).sum()),
        },
        "telemetry": telemetry_summary,
        "sensor_model": {"model": cfg["wfs_model"], "noise": cfg["wfs_noise"], "gain_on_turbulence": turb_gain,
                         "gain_flat": 1.0, "dither": dither,
                         "note": "gains in units of the flat-calibrated slopes (raw / interaction-matrix gain)"},
        "detector_designs": designs,
        "atmosphere_checks": atmosphere_checks,
        "open_loop": open_loop["100"],
        "open_loop_by_snr": open_loop,
        "closed_loop": {k: v for k, v in cl_results["100"].items() if k != "integrator_scan"},
        "closed_loop_by_snr": cl_results,
        "model_error": model_error,
        "timings_s": timings,
    }
    figs = _figures(out, psys, cal, lin_all, open_loop, model_error, cl_results, cl_runs, halo, maps, sysm)
    results["figures"] = figs
    timings["total"] = time.time() - t_start
    write_json(out / "results.json", results)
    _write_text(out / "summary.md", markdown_tables(results))
    h5: dict[str, Any] = {
        "calibration": {"D_meas": cal.D_meas, "D_model": cal.D_model, "tilt": cal.tilt,
                        "linearity": {k: v for k, v in lin_all.items()}},
        "telemetry": {
            "clean": tel.clean.astype(np.float32),
            "model": tel.model.astype(np.float32),
            **{f"noisy_snr{s:g}": tel.noisy[s].astype(np.float32) for s in SNRS},
            **{f"noise_map_snr{s:g}": tel.noise_map[s] for s in SNRS},
        },
        "open_loop_maps": {k.replace("/", "_"): v for k, v in maps.items()},
        "closed_loop": {
            s: {
                name: {"rms_nm": r.rms_nm, "psf": r.psf, "variance_map": r.variance_map, "snapshot": r.snapshot}
                for name, r in runs.items()
                if not name.startswith("integrator_g")
            }
            for s, runs in cl_runs.items()
        },
        "psf_reference": psys.psf_reference,
        "focal_grid_lambda_over_d": np.stack(
            [np.asarray(psys.focal_grid.x), np.asarray(psys.focal_grid.y)]
        ) / (psys.science_wavelength / psys.D),
        "halo_mask": halo,
    }
    write_hdf5(out / "results.h5", h5, results["config"])
    steps.update(1)
    steps.close()
    return results


def _design_row(physical: dict, dither: dict, flat_gain: float, open_loop: dict) -> dict:
    """One row of the detector-design table: design, gains, open-loop ratios (flat and on-turbulence gain)."""
    row = {k: physical[k] for k in ("detector_pixels_per_lenslet", "detector_pixel_lambda_over_d", "field_lambda_over_d",
                                     "spot_sampling", "detector_binning")}
    row.update({"flat_gain": flat_gain, "dither_gain": dither["gain"], "dither_gain_flat": dither["gain_flat"],
                "turbulence_over_flat": dither["gain"] / flat_gain, "by_snr": {}})
    for snr, res in open_loop.items():
        row["by_snr"][snr] = {
            n: {"ratio": res[n]["ratio_to_true_atmosphere"], "flat_gain_ratio": res[n]["flat_gain_ratio_to_true_atmosphere"]}
            for n in NAMES
        }
    return row


def _detector_design(sysm, cfg: dict, design: dict, phase, truth, rng: np.random.Generator, progress: bool) -> dict:
    """Open-loop ratios of the three predictors for one detector design (shorter telemetry, same turbulence)."""
    from ..endtoend.calibration import dither_gain
    from ..endtoend.open_loop import dm_residual_variance, paper_predictors
    from ..endtoend.optics import PhysicalAO
    from ..endtoend.telemetry import record_telemetry
    from ..system import paper_system

    psys = PhysicalAO(sysm, cfg["pixels_per_lenslet"], cfg["wfs_wavelength"], cfg["science_wavelength"],
                      design["spot_sampling"], detector_binning=design["detector_binning"])
    p, d = cfg["history"], cfg["delay"]
    dither = dither_gain(psys, phase, cfg["dither_amplitude"], cfg["dither_every"], progress)
    flat = dither["gain_flat"]  # the flat-wavefront tilt gain calibrates this design's slopes
    tel = record_telemetry(psys, phase, SNRS, flat, rng, progress=progress)
    model_kw = dict(wfs_model=cfg["wfs_model"], wfs_noise=cfg["wfs_noise"])
    sys_turb = paper_system(S=cfg["S"], snr=100.0, wfs_gain=dither["gain"] / flat, **model_kw)
    frames = np.arange(p - 1, phase.shape[0] - d)
    fit = sysm.dm_least_squares()
    open_loop: dict[str, dict] = {}
    for snr in SNRS:
        nv = tel.noise_variance[snr]
        res: dict[str, dict] = {}
        for key, system in (("turb", sys_turb), ("flat", sysm)):
            for name, spec in paper_predictors(system, nv, p, float(d)).items():
                vmap, _ = dm_residual_variance(spec, tel.noisy[snr], truth, fit, frames, d)
                r = res.setdefault(name, {})
                r["ratio_to_true_atmosphere" if key == "turb" else "flat_gain_ratio_to_true_atmosphere"] = (
                    float(vmap.mean()) / float(spec.truth_map.mean()))
        open_loop[f"{snr:g}"] = res
    row = _design_row(psys.to_dict(), dither, flat, open_loop)
    row["n_frames"] = int(len(frames))
    return row


def _write_text(path: Path, text: str) -> None:
    from ..files import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(text)


def markdown_tables(results: dict) -> str:
    """The headline tables of a results dictionary as Markdown (for ``summary.md`` and the docs)."""
    lines: list[str] = []
    c = results["calibration"]
    lines += [
        "| calibration | value |", "|---|---|",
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
            f"| model gain on turbulence (flat-calibrated units) | {sm['gain_on_turbulence']:.3f} |",
        ]
    lines.append("")
    lines += ["| open loop | S/N | measured (nm) | predicted (nm) | ratio (var) | ratio to true atmosphere | "
              "flat gain, ratio | lit model, ratio | edge model error as noise, ratio | linear sensor ratio | "
              "interior nodes ratio | halves |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for snr, res in results["open_loop_by_snr"].items():
        for m in NAMES:
            r = res[m]
            lines.append(
                f"| {LABELS[m]} | {snr} | {r['measured_nm']:.1f} | {r['predicted_nm']:.1f} | {r['ratio']:.2f} | "
                f"{r['ratio_to_true_atmosphere']:.2f} | {r.get('flat_gain_ratio_to_true_atmosphere', float('nan')):.2f} | "
                f"{r.get('alt_model_ratio_to_true_atmosphere', float('nan')):.2f} | "
                f"{r.get('edge_model_error_noise_ratio_to_true_atmosphere', float('nan')):.2f} | "
                f"{r.get('linear_sensor_ratio_to_true_atmosphere', r['linear_sensor_ratio']):.2f} | "
                f"{r['ratio_interior_nodes']:.2f} | {r['ratio_first_half']:.2f} / {r['ratio_second_half']:.2f} |"
            )
    lines.append("")
    if results.get("detector_designs"):
        lines += ["| detector: px / lenslet | pixel (λ/d) | field (λ/d) | flat gain | dither gain | turbulence / flat | "
                  "S/N | S-GP hold | WAFF-GP | FF-GP | flat gain: S-GP / WAFF / FF |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        for row in results["detector_designs"]:
            for snr, r in row["by_snr"].items():
                lines.append(
                    f"| {row['detector_pixels_per_lenslet']} | {row['detector_pixel_lambda_over_d']:.2f} | "
                    f"{row['field_lambda_over_d']:.1f} | {row['flat_gain']:.3f} | {row['dither_gain']:.3f} | "
                    f"{row['turbulence_over_flat']:.3f} | {snr} | {r['sgp']['ratio']:.2f} | {r['waff']['ratio']:.2f} | "
                    f"{r['ff']['ratio']:.2f} | {r['sgp']['flat_gain_ratio']:.2f} / {r['waff']['flat_gain_ratio']:.2f} / "
                    f"{r['ff']['flat_gain_ratio']:.2f} |"
                )
        lines.append("")
    lines += ["| closed loop | S/N | residual RMS (nm) | open-loop + fitting (nm) | Strehl H (LE) | Maréchal H | "
              "halo contrast | halo / perpendicular | halo gain vs integrator |",
              "|---|---|---|---|---|---|---|---|---|"]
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
    lines.append("")
    for snr, me in results["model_error"].items():
        lines += [f"| model error, S/N {snr} | measured (nm) | stgpao expected (nm) | model's own posterior (nm) |",
                  "|---|---|---|---|",
                  f"| FF-GP, true wind | {me['ff_nm']:.1f} | | |",
                  f"| WAFF-GP | {me['waff_nm']:.1f} | | |",
                  f"| S-GP + hold | {me['sgp_nm']:.1f} | | |"]
        for v in me["variants"]:
            lab = (f"FF-GP, direction {v['direction_error_deg']:+g}°" if v["kind"] == "direction"
                   else f"FF-GP, speed ×{v['speed_factor']:g}")
            lines.append(f"| {lab} | {v['measured_nm']:.1f} | {v['expected_nm']:.1f} | {v['own_posterior_nm']:.1f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def _structure_check(sysm, phase_nodes: np.ndarray) -> dict[str, list[float]]:
    """Measured phase structure function at node separations along x and y against von Kármán."""
    from ..atmosphere import structure_function

    grid = sysm.wfs().grid
    img = grid.to_image(phase_nodes)
    lags = [1, 2, 4, 8]
    meas = []
    for L in lags:
        dx = (img[:, :, L:] - img[:, :, :-L]) ** 2
        dy = (img[:, L:, :] - img[:, :-L, :]) ** 2
        meas.append(float(0.5 * (np.nanmean(dx) + np.nanmean(dy))))
    sep = [L * grid.h for L in lags]
    model = [float(structure_function(r, sysm.atmosphere.r0, sysm.atmosphere.L0)) for r in sep]
    return {"separation_m": sep, "measured_rad2": meas, "model_rad2": model,
            "ratio": [m / v for m, v in zip(meas, model)]}


def _crossover(rows: list[dict], kind: str, level: float, at_zero: float, key: str = "measured_nm") -> float | None:
    """Smallest |error| (deg) where the FF-GP curve (symmetrised, linear in |error|) reaches ``level``."""
    pts = sorted(
        [(0.0, at_zero)] + [(abs(r["direction_error_deg"]), r[key]) for r in rows if r["kind"] == kind]
    )
    xs = sorted({x for x, _ in pts})
    ys = [float(np.mean([y for x2, y in pts if x2 == x])) for x in xs]
    for (x0, y0), (x1, y1) in zip(zip(xs, ys), zip(xs[1:], ys[1:])):
        if y0 <= level < y1 or (y0 < level <= y1):
            return float(x0 + (level - y0) * (x1 - x0) / (y1 - y0))
    return None


# ------------------------------------------------------------------ figures
def _figures(out, psys, cal, lin, open_loop, model_error, cl, cl_runs, halo, maps, sysm) -> list[str]:
    import matplotlib.pyplot as plt

    names: list[str] = []
    lam0 = psys.wavelength0

    # calibration
    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    t = cal.tilt
    ax[0].plot(t["amplitude_lambda_over_d"], t["ratio_x"] / cal.gain, "o-", label="x tilt → x slope")
    ax[0].plot(t["amplitude_lambda_over_d"], t["ratio_y"] / cal.gain, "s--", label="y tilt → y slope")
    sd = psys.tilt_in_lambda_over_d(lin["model_sd"])
    ax[0].axvspan(-float(sd), float(sd), color="0.9", label="±1σ turbulent slope")
    ax[0].set(xlabel="tilt per lenslet (λ_wfs/d)", ylabel="measured / (gain × model)",
              title=f"tilt response (gain {cal.gain:.3f})")
    ax[0].legend(fontsize=8)
    if len(lin["bin_model"]):
        ax[1].plot(psys.tilt_in_lambda_over_d(lin["bin_model"]), lin["bin_ratio"], "o-")
    ax[1].axhline(1.0, color="k", lw=0.8)
    ax[1].set(xlabel="model slope (λ_wfs/d)", ylabel="calibrated / model",
              title=f"turbulence: gain {lin['gain']:.3f}, residual {100 * lin['residual_fraction']:.1f} %")
    m = cal.D_model.ravel()
    sel = np.abs(m) > 1e-3 * np.abs(m).max()
    ax[2].plot(m[sel], cal.D_meas.ravel()[sel], ".", ms=1.5)
    lim = np.abs(m).max()
    ax[2].plot([-lim, lim], [-cal.gain * lim, cal.gain * lim], "r-", lw=0.8, label=f"g = {cal.gain:.3f}")
    ax[2].set(xlabel="model D = A H (rad/m per rad)", ylabel="HCIPy D (raw)", title=f"interaction matrix, misfit {cal.misfit:.3f}")
    ax[2].legend(fontsize=8)
    names.append(_save(fig, out, "hcipy_calibration.png"))

    # open loop
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    for a, snr in zip(ax[:2], open_loop):
        res = open_loop[snr]
        x = np.arange(len(NAMES))
        a.bar(x - 0.27, [res[n]["measured_nm"] for n in NAMES], 0.27, label="measured (HCIPy SH)")
        a.bar(x, [res[n]["linear_sensor_measured_nm"] for n in NAMES], 0.27, label="measured (linear sensor)")
        a.bar(x + 0.27, [res[n]["predicted_nm"] for n in NAMES], 0.27, label="stgpao predicted")
        a.set_xticks(x, [LABELS[n] for n in NAMES])
        a.set(ylabel="DM-space residual RMS (nm)", title=f"open loop, S/N {snr}")
        a.legend(fontsize=8)
    grid = sysm.wfs().grid
    ratio = maps["snr100/ff/measured"] / maps["snr100/ff/predicted"]
    im = ax[2].imshow(grid.to_image(ratio), origin="lower", extent=grid.extent(), cmap="magma", vmin=0.5, vmax=3)
    ax[2].set(title="FF-GP measured/predicted, S/N 100", xlabel="x (m)", ylabel="y (m)")
    fig.colorbar(im, ax=ax[2])
    names.append(_save(fig, out, "hcipy_open_loop.png"))

    # model error
    if model_error:
        fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
        for snr, me in model_error.items():
            rows = me["variants"]
            dr = sorted([r for r in rows if r["kind"] == "direction"], key=lambda r: r["direction_error_deg"])
            xs = [r["direction_error_deg"] for r in dr]
            idx0 = int(np.searchsorted(xs, 0.0))
            xs.insert(idx0, 0.0)
            ys = [r["measured_nm"] for r in dr]
            ys.insert(idx0, me["ff_nm"])
            (line,) = ax[0].plot(xs, ys, "o-", label=f"FF-GP, S/N {snr}")
            ax[0].axhline(me["waff_nm"], color=line.get_color(), ls="--", label=f"WAFF-GP, S/N {snr}")
            ax[0].axhline(me["sgp_nm"], color=line.get_color(), ls=":", label=f"S-GP, S/N {snr}")
            sr = sorted([r for r in rows if r["kind"] == "speed"], key=lambda r: r["speed_factor"])
            fs = [r["speed_factor"] for r in sr] + [1.0]
            ysp = [r["measured_nm"] for r in sr] + [me["ff_nm"]]
            o = np.argsort(fs)
            ax[1].plot(np.array(fs)[o], np.array(ysp)[o], "o-", color=line.get_color(), label=f"FF-GP, S/N {snr}")
            ax[1].axhline(me["waff_nm"], color=line.get_color(), ls="--")
        ax[0].set(xlabel="wind direction error (deg)", ylabel="measured DM-space residual (nm)",
                  title="FF-GP with a wrong wind direction")
        ax[1].set(xlabel="assumed / true wind speed", ylabel="measured DM-space residual (nm)",
                  title="FF-GP with a wrong wind speed")
        ax[0].legend(fontsize=7)
        ax[1].legend(fontsize=7)
        names.append(_save(fig, out, "hcipy_model_error.png"))

    # closed loop: PSFs, residual maps, gain scan
    fg = psys.focal_grid
    lod = psys.science_wavelength / psys.D
    n = int(round(math.sqrt(fg.size)))
    ext = [fg.x.min() / lod, fg.x.max() / lod, fg.y.min() / lod, fg.y.max() / lod]
    for snr, runs in cl_runs.items():
        order = ("integrator",) + NAMES
        fig, ax = plt.subplots(1, 5, figsize=(15, 3.4), constrained_layout=True)
        panels = [("perfect", psys.psf_reference)] + [(k, runs[k].psf) for k in order]
        for a, (k, img) in zip(ax, panels):
            im = a.imshow(np.log10(np.maximum(img.reshape(n, n), 1e-6)), origin="lower", extent=ext,
                          vmin=-5, vmax=0, cmap="inferno")
            if k != "perfect":
                e = cl[snr][k]
                lab = LABELS[k] + (f" g={e['gain']:g}" if k == "integrator" else "")
                a.set_title(f"{lab}\nSR_H {e['strehl_h']:.3f}, halo {e['halo_contrast']:.1e}", fontsize=9)
                a.contour(halo.reshape(n, n).astype(float), [0.5], extent=ext, colors="c", linewidths=0.6)
            else:
                a.set_title("perfect PSF (H)", fontsize=9)
            a.set_xlabel("λ/D")
        fig.colorbar(im, ax=list(ax), label="log10 I / I_peak", shrink=0.9)
        names.append(_save(fig, out, f"hcipy_psf_snr{snr}.png", dpi=65))

        fig, ax = plt.subplots(2, 4, figsize=(11, 5.2), constrained_layout=True)
        ext_p = [-psys.D / 2, psys.D / 2, -psys.D / 2, psys.D / 2]
        to_nm = lam0 / (2 * math.pi) * 1e9
        vmax = np.nanmax([np.sqrt(np.nanmax(runs[k].variance_map)) for k in order]) * to_nm
        for j, k in enumerate(order):
            r = runs[k]
            im0 = ax[0, j].imshow(psys.image(r.snapshot) * to_nm, origin="lower", extent=ext_p, cmap="RdBu_r",
                                  vmin=-3 * cl[snr][k]["rms_nm"], vmax=3 * cl[snr][k]["rms_nm"])
            ax[0, j].set_title(f"{LABELS[k]}: last frame", fontsize=9)
            fig.colorbar(im0, ax=ax[0, j], label="nm")
            im1 = ax[1, j].imshow(np.sqrt(psys.image(r.variance_map)) * to_nm, origin="lower", extent=ext_p,
                                  cmap="viridis", vmin=0, vmax=vmax)
            ax[1, j].set_title(f"RMS map, mean {cl[snr][k]['rms_nm']:.0f} nm", fontsize=9)
            fig.colorbar(im1, ax=ax[1, j], label="nm")
        names.append(_save(fig, out, f"hcipy_residual_maps_snr{snr}.png", dpi=70))

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for snr, e in cl.items():
        scan = e["integrator_scan"]
        (line,) = ax.plot([s["gain"] for s in scan], [s["rms_nm"] for s in scan], "o-", label=f"integrator, S/N {snr}")
        for k, ls in zip(NAMES, (":", "-.", "--")):
            ax.axhline(e[k]["rms_nm"], color=line.get_color(), ls=ls, lw=1, label=f"{LABELS[k]}, S/N {snr}")
    ax.set(xlabel="integrator gain", ylabel="closed-loop residual RMS (nm)", title="closed loop, 2-frame delay")
    ax.legend(fontsize=7)
    names.append(_save(fig, out, "hcipy_closed_loop.png"))
    return names


def _save(fig, out: Path, name: str, dpi: int = 80) -> str:
    save_figure(fig, out / name, dpi=dpi)
    return name
