"""The prediction study behind ``stgpao demo`` and ``stgpao run``.

For one system it builds each requested prior's predictor (FF-GP, WAFF-GP,
mixture) and the S-GP reconstruct-and-hold baseline, and writes the DM-space
variance maps, the gain maps S-GP / model, the DM reconstructors, a JSON
summary and PNG figures.

Two errors are reported for every predictor (:mod:`stgpao.expected`): the
model's **own posterior** (what the model claims; ``rms_dm_nm``,
``gain_dm``, ``variance_dm_rad2``: the paper's quantities) and the error
**expected under the configured atmosphere** (the exact error of that linear
reconstructor if the configured layers are in frozen flow;
``rms_dm_expected_nm``, ``gain_dm_expected``, ``variance_dm_expected_rad2``).
They agree for FF-GP; for WAFF-GP and the mixture the own posterior can be
optimistic, and the text output, the ranking (``rank_expected``) and the
figures go by the expected error.  Claims more than 10 % optimistic, and
predictors expected to lose to reconstruct-and-hold, are warned about
(:class:`stgpao.expected.ExpectedErrorWarning`) and listed in the summary's
``warnings``.

Gain convention: ``gain = S-GP error budget / model posterior variance``,
node by node in DM space (the paper's fig. 4); ``gain_dm_exact`` uses the
exact reconstruct-and-hold error instead of the budget, and
``gain_dm_expected`` is the exact hold error over the expected error.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ..config import build_system, estimate_prediction, model_settings, resolved_config
from ..files import COMMON_DATASETS, run_folder, save_figure, software_version, write_fits, write_hdf5, write_json
from ..resources import check_memory
from ..expected import expected_error_warnings, prior_errors, rms_nm
from ..plotting import LABELS, map_panels, rms_maps_nm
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
        manifest["summary"] = {
            k: summary[k] for k in ("gain_dm", "rms_dm_nm", "gain_dm_expected", "rms_dm_expected_nm") if k in summary
        }
    return summary


def _run(cfg: dict[str, Any], out: Path, progress: bool, fits: bool, t0: float, run_id: str) -> dict[str, Any]:
    cfg = resolved_config(cfg)  # the preset's layers recorded: the result reproduces without the preset
    sysm = build_system(cfg)
    ms = model_settings(cfg)
    priors, lags, delay = ms["priors"], ms["lags"], ms["delay"]
    grid = sysm.wfs().grid
    atm = sysm.atmosphere

    errors = prior_errors(sysm, priors, lags, delay, progress=progress)
    var_dm: dict[str, np.ndarray] = {}
    expected: dict[str, np.ndarray] = {}
    recon: dict[str, np.ndarray] = {}
    extra: dict[str, Any] = {}
    for p, e in errors.items():
        var_dm[p] = e.own_variance_dm
        expected[p] = e.expected_variance_dm
        recon[p] = np.asarray(e.reconstructor, dtype=np.float32)
        if e.hold is not None:
            var_dm["sgp_exact"] = e.hold.exact_variance_dm
            extra["sgp_temporal_dm"] = e.hold.temporal_variance_dm
            extra["sgp_spatial_dm"] = e.hold.spatial.posterior_variance_dm

    summary: dict[str, Any] = {}
    gains, gains_expected = _gain_maps(var_dm, expected, priors)
    if gains:
        summary["gain_dm"] = {p: map_statistics(g, percentiles=()) for p, g in gains.items() if not p.endswith("_exact")}
        summary["gain_dm_exact"] = {p[:-6]: map_statistics(g, percentiles=()) for p, g in gains.items() if p.endswith("_exact")}
        summary["gain_dm_expected"] = {p: map_statistics(g, percentiles=()) for p, g in gains_expected.items()}
    summary["rms_dm_nm"] = {p: rms_nm(v, atm) for p, v in var_dm.items()}
    summary["rms_dm_expected_nm"] = {p: rms_nm(v, atm) for p, v in expected.items()}
    summary["rank_expected"] = sorted(expected, key=lambda p: summary["rms_dm_expected_nm"][p])
    summary["warnings"] = expected_error_warnings(errors, atm)
    summary["jitter"] = {p: e.jitter for p, e in errors.items()}
    summary["system"] = {
        "n_valid_lenslets": sysm.telescope.n_valid,
        "n_actuators": sysm.dm.n_actuators,
        "n_nodes": grid.n_nodes,
        "noise_variance_rad2_per_m2": sysm.noise_variance,
        "tau0_s": atm.tau0,
        "mean_wind_speed_m_s": atm.mean_wind_speed,
        "wind_speed_53_m_s": atm.wind_speed_53,
        "waff_speed_m_s": sysm.waff_speed_m_s,
        "waff_speed_reading": sysm.kernel("waff").speed_reading,
    }
    summary["kernels"] = {p: sysm.kernel(p).to_dict() for p in priors}
    figs = _figures(out, grid, atm, var_dm, expected, gains, gains_expected, summary["rank_expected"], (delay, lags))

    elapsed = time.perf_counter() - t0
    summary.update({"config": cfg, "version": software_version(), "run_id": run_id, "elapsed_s": elapsed, "figures": figs})

    data = {
        "variance_dm_rad2": var_dm,
        "variance_dm_expected_rad2": expected,
        "gain_dm": gains,
        "gain_dm_expected": gains_expected,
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
            hdr = {
                "prior": p,
                "lags": list(errors[p].lags),
                "delay": delay if p != "sgp" else 0.0,
                "units": "rad per (rad/m)",
                "layout": "rows actuators, columns [frame][x(M), y(M)]",
            }
            write_fits(out / f"reconstructor_dm_{p}.fits", R, hdr)
    write_hdf5(out / "results.h5", data, cfg, describe=COMMON_DATASETS)
    write_json(out / "summary.json", summary)
    return summary


def _gain_maps(
    var_dm: dict[str, np.ndarray], expected: dict[str, np.ndarray], priors: list[str]
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Gain maps S-GP / model: over the own posterior (budget and ``*_exact``), and exact hold / expected error."""
    gains: dict[str, np.ndarray] = {}
    gains_expected: dict[str, np.ndarray] = {}
    if "sgp" not in var_dm:
        return gains, gains_expected
    for p in priors:
        if p == "sgp":
            continue
        gains[p] = var_dm["sgp"] / var_dm[p]
        gains[p + "_exact"] = var_dm["sgp_exact"] / var_dm[p]
    for p in priors:
        if p != "sgp":
            gains_expected[p] = expected["sgp"] / expected[p]
    return gains, gains_expected


def _figures(
    out: Path,
    grid: Any,
    atm: Any,
    var_dm: dict[str, np.ndarray],
    expected: dict[str, np.ndarray],
    gains: dict[str, np.ndarray],
    gains_expected: dict[str, np.ndarray],
    rank: list[str],
    timing: tuple[float, tuple[int, ...]],
) -> list[str]:
    """The PNG figures of a run (variance maps in nm RMS, panels of the expected error ranked best first)."""
    delay, lags = timing
    when = f"delay {delay:g}, lags {list(lags)}"
    figs = []
    own = {("S-GP (error budget)" if p == "sgp" else p): v for p, v in var_dm.items() if p != "sgp_exact"}
    fig = map_panels(
        grid, rms_maps_nm(own, atm), f"DM-space error of the predicted frame: the model's own posterior ({when})", "nm RMS"
    )
    figs.append(save_figure(fig, out / "variance_dm.png").name)
    ranked = {("sgp_exact" if p == "sgp" else p): expected[p] for p in rank}
    fig = map_panels(
        grid, rms_maps_nm(ranked, atm), f"DM-space error expected under the configured atmosphere, best first ({when})", "nm RMS"
    )
    figs.append(save_figure(fig, out / "variance_dm_expected.png").name)
    gmaps = {f"S-GP / {LABELS[p]}": g for p, g in gains.items() if not p.endswith("_exact")}
    if gmaps:
        fig = map_panels(
            grid,
            gmaps,
            "Variance gain over S-GP: error budget / the model's own posterior",
            "gain",
            shared_scale=False,
            cmap="magma",
        )
        figs.append(save_figure(fig, out / "gain_dm.png").name)
        gmaps = {f"S-GP / {LABELS[p]}": gains_expected[p] for p in rank if p in gains_expected}
        fig = map_panels(
            grid,
            gmaps,
            "Variance gain over S-GP expected under the configured atmosphere: exact hold error / expected error",
            "gain",
            shared_scale=False,
            cmap="magma",
        )
        figs.append(save_figure(fig, out / "gain_dm_expected.png").name)
    return figs
