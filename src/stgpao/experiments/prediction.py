"""The prediction study behind ``stgpao demo`` and ``stgpao run``.

For one system it builds each requested prior's predictor (FF-GP, WAFF-GP,
mixture) and the S-GP reconstruct-and-hold baseline, and writes the DM-space
variance maps, the gain maps S-GP / model, the DM reconstructors, a JSON
summary and PNG figures.

Gain convention: ``gain = S-GP error budget / model posterior variance``,
node by node in DM space (the paper's fig. 4); ``gain_dm_exact`` uses the
exact reconstruct-and-hold error instead of the budget.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..config import build_system, estimate_prediction, model_settings, resolved_config
from ..files import COMMON_DATASETS, run_folder, save_figure, software_version, write_fits, write_hdf5, write_json
from ..resources import check_memory
from ..plotting import LABELS, map_panels
from .statistics import map_statistics

__all__ = ["run_prediction"]


def run_prediction(
    cfg: dict[str, Any],
    out: str | Path,
    progress: bool = True,
    fits: bool = False,
    overwrite: bool = False,
    force: bool = False,
    command: str = "run_prediction",
) -> dict[str, Any]:
    """Run the prediction study for a validated configuration and write its files into ``out``.

    With ``fits`` the float32 DM reconstructors are also written as
    ``reconstructor_dm_<prior>.fits`` (needs astropy, ``stgpao[fits]``).

    ``out`` is owned by this run (:func:`stgpao.files.run_folder`): a folder
    holding another run is refused unless ``overwrite``, which removes that
    run's files first; ``out/manifest.json`` is written last.  Before anything
    large is allocated the peak memory is estimated
    (:func:`stgpao.config.estimate_prediction`); a run that would not fit
    in the memory available is refused unless ``force``.

    Returns the summary dictionary (also written as ``out/summary.json``).
    """
    t0 = time.perf_counter()
    check_memory(estimate_prediction(cfg), force=force)
    with run_folder(out, cfg, overwrite=overwrite, command=command) as manifest:
        summary = _run(cfg, Path(out), progress, fits, t0, manifest["run_id"])
        manifest["summary"] = {k: summary[k] for k in ("gain_dm", "rms_dm_nm") if k in summary}
    return summary


def _run(cfg: dict[str, Any], out: Path, progress: bool, fits: bool, t0: float, run_id: str) -> dict[str, Any]:
    cfg = resolved_config(cfg)  # the preset's layers recorded: the result reproduces without the preset
    sysm = build_system(cfg)
    ms = model_settings(cfg)
    priors, lags, delay = ms["priors"], ms["lags"], ms["delay"]
    grid = sysm.wfs().grid

    var_dm: dict[str, np.ndarray] = {}
    recon: dict[str, np.ndarray] = {}
    extra: dict[str, Any] = {}
    jitter: dict[str, float] = {}
    bar = tqdm(priors, desc="stgpao", disable=not progress, unit="prior")
    for prior in bar:
        bar.set_postfix_str(prior)
        if prior == "sgp":
            hb = sysm.hold_baseline(delay=delay)
            var_dm["sgp"] = hb.budget_variance_dm
            var_dm["sgp_exact"] = hb.exact_variance_dm
            extra["sgp_temporal_dm"] = hb.temporal_variance_dm
            extra["sgp_spatial_dm"] = hb.spatial.posterior_variance_dm
            recon["sgp"] = hb.spatial.reconstructor_dm(np.float32)
            jitter["sgp"] = hb.spatial.jitter
        else:
            pred = sysm.predictor(prior, lags=lags, delay=delay)
            var_dm[prior] = pred.posterior_variance_dm
            recon[prior] = pred.reconstructor_dm(np.float32)
            jitter[prior] = pred.jitter
    bar.close()

    summary: dict[str, Any] = {}
    gains: dict[str, np.ndarray] = {}
    if "sgp" in var_dm:
        for p in priors:
            if p == "sgp":
                continue
            gains[p] = var_dm["sgp"] / var_dm[p]
            gains[p + "_exact"] = var_dm["sgp_exact"] / var_dm[p]
        summary["gain_dm"] = {p: map_statistics(g, percentiles=()) for p, g in gains.items() if not p.endswith("_exact")}
        summary["gain_dm_exact"] = {p[:-6]: map_statistics(g, percentiles=()) for p, g in gains.items() if p.endswith("_exact")}
    summary["rms_dm_nm"] = {p: float(sysm.atmosphere.to_nm(np.sqrt(np.mean(v)))) for p, v in var_dm.items()}
    summary["jitter"] = jitter
    summary["system"] = {
        "n_valid_lenslets": sysm.telescope.n_valid,
        "n_actuators": sysm.dm.n_actuators,
        "n_nodes": grid.n_nodes,
        "noise_variance_rad2_per_m2": sysm.noise_variance,
        "tau0_s": sysm.atmosphere.tau0,
        "mean_wind_speed_m_s": sysm.atmosphere.mean_wind_speed,
        "wind_speed_53_m_s": sysm.atmosphere.wind_speed_53,
        "waff_speed_m_s": sysm.waff_speed_m_s,
        "waff_speed_reading": sysm.kernel("waff").speed_reading,
    }
    summary["kernels"] = {p: sysm.kernel(p).to_dict() for p in priors}

    # ---- figures
    figs = []
    main_maps = {p: sysm.atmosphere.to_nm2(var_dm[p]) for p in priors if p in var_dm}
    fig = map_panels(grid, main_maps, f"DM-space variance of the predicted frame (delay {delay:g}, lags {list(lags)})", "nm²")
    figs.append(save_figure(fig, out / "variance_dm.png").name)
    gmaps = {f"S-GP / {LABELS[p]}": gains[p] for p in priors if p in gains}
    if gmaps:
        fig = map_panels(grid, gmaps, "DM-space variance gain over S-GP (error budget)", "gain", shared_scale=False, cmap="magma")
        figs.append(save_figure(fig, out / "gain_dm.png").name)

    elapsed = time.perf_counter() - t0
    summary.update(
        {"config": cfg, "version": software_version(), "run_id": run_id, "elapsed_s": elapsed, "figures": figs}
    )

    data = {
        "variance_dm_rad2": var_dm,
        "gain_dm": gains,
        "reconstructor_dm": recon,
        "sgp_terms_dm_rad2": extra,
        "grid": {"node_index": grid.node_index, "node_xy_m": grid.xy, "n_side": grid.n_side, "h_m": grid.h},
        "dm": {"actuator_xy_m": sysm.dm.actuator_xy},
        "lags": np.asarray(lags),
        "delay_frames": delay,
        "waff_speed_m_s": sysm.waff_speed_m_s,
        "waff_speed_reading": sysm.kernel("waff").speed_reading,
        "elapsed_s": elapsed,
    }
    if fits:
        for p, R in recon.items():
            hdr = {"prior": p, "lags": list(lags if p != "sgp" else [0]), "delay": delay if p != "sgp" else 0.0,
                   "units": "rad per (rad/m)", "layout": "rows actuators, columns [frame][x(M), y(M)]"}
            write_fits(out / f"reconstructor_dm_{p}.fits", R, hdr)
    write_hdf5(out / "results.h5", data, cfg, describe=COMMON_DATASETS)
    write_json(out / "summary.json", summary)
    return summary
