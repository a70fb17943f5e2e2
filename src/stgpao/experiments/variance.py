"""Sec. 5.2 (figs. 3–4): posterior variance of the predicted frame, FF-GP / WAFF-GP / S-GP.

For S/N 100 and 4, delay 2 frames and p = 5 latest frames, with the
reconstruction model at 8×8 pixels per lenslet (quick mode: 4×4 on an 8×8
lenslet system), this computes

* the piston-free posterior variance maps of the predicted frame in phase
  space and in DM space (least-squares fit onto the influence functions) for
  FF-GP and WAFF-GP;
* the S-GP reconstruct-and-hold baseline: its spatial posterior plus the
  temporal variance of ``φ(t+τ) − φ(t)`` (the paper's error budget), and the
  exact error of that estimator (cross term included);
* the DM-space gain maps S-GP / FF-GP and S-GP / WAFF-GP and their ranges.

The S-GP temporal term (paper eq. temporal_variance) is ambiguous in DM
space.  Our reading (``gain_dm``): the DM-filtered, piston-free variance of
``φ(t+τ) − φ(t)``, the consistent DM-space counterpart of the phase-space
term.  The other reading (``gain_dm_scalar_temporal``): the scalar
phase-space ``2k(0) − 2k(τ)`` added unfiltered to the DM-space spatial
posterior.  Both, and the exact hold error (``gain_dm_exact``), are reported.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..files import save_figure
from .paper_setup import MODELS, PAPER, SNRS, make_system, waff_record
from .statistics import map_statistics

__all__ = ["compute"]


def _maps_for(system, delay: float, lags: int) -> dict[str, Any]:
    hb = system.hold_baseline(delay=delay)
    k = system.true_kernel
    tau = delay * system.atmosphere.dt
    scalar_temporal = float(2 * k(0.0, 0.0, 0.0) - 2 * k(0.0, 0.0, tau))
    out: dict[str, Any] = {"phase": {}, "dm": {}, "sgp": {}, "scalar_temporal_rad2": scalar_temporal}
    preds = {}
    for prior in MODELS:
        p = preds[prior] = system.predictor(prior, lags=lags, delay=delay)
        out["dm"][prior] = p.posterior_variance_dm
        if p.phase_space:
            out["phase"][prior] = p.posterior_variance_phase
        out.setdefault("jitter", {})[prior] = p.jitter
    # true errors under the FF (true) atmosphere of the WAFF-GP reconstructor and of
    # reconstruct-and-hold written in the same p-frame data layout (beyond the paper)
    truth, fit = preds["ff"], preds["ff"].dm_ls
    out["true_error_dm"] = {"waff": fit.surface_variance(truth.error_covariance_dm(preds["waff"].reconstructor_dm()))}
    R_hold = np.zeros((fit.n_actuators, truth.n_data))
    R_hold[:, : system.wfs().n_slopes] = hb.spatial.reconstructor_dm()
    out["true_error_dm"]["sgp_hold"] = fit.surface_variance(truth.error_covariance_dm(R_hold))
    out["dm"]["sgp"] = hb.budget_variance_dm
    out["sgp"]["spatial_dm"] = hb.spatial.posterior_variance_dm
    out["sgp"]["temporal_dm"] = hb.temporal_variance_dm
    out["sgp"]["exact_dm"] = hb.exact_variance_dm
    out["sgp"]["scalar_budget_dm"] = hb.spatial.posterior_variance_dm + scalar_temporal
    if hb.spatial.phase_space:
        out["phase"]["sgp"] = hb.budget_variance_phase
        out["sgp"]["spatial_phase"] = hb.spatial.posterior_variance_phase
        out["sgp"]["temporal_phase"] = hb.temporal_variance_phase
        out["sgp"]["exact_phase"] = hb.exact_variance_phase
    return out


def _study_gains(system: Any, m: dict[str, Any]) -> dict[str, Any]:
    """Median gains of each model over S-GP (budget, scalar temporal term, exact hold) at a coarser ``S``."""
    out: dict[str, Any] = {
        prior: {
            "median": float(np.median(m["dm"]["sgp"] / m["dm"][prior])),
            "median_scalar_temporal": float(np.median(m["sgp"]["scalar_budget_dm"] / m["dm"][prior])),
            "median_exact": float(np.median(m["sgp"]["exact_dm"] / m["dm"][prior])),
        }
        for prior in MODELS
    }
    out["sgp_spatial_dm_median_nm2"] = float(np.median(system.atmosphere.to_nm2(m["sgp"]["spatial_dm"])))
    return out


def compute(
    out: Path, quick: bool = False, progress: bool = True, waff_speed: str | float = "vector_mean"
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run the experiment; write its figures into ``out``; return (JSON block, HDF5 arrays).

    ``waff_speed`` is the WAFF-GP speed reading (:func:`stgpao.kernels.waff_speed`).
    """
    S = 4 if quick else 8
    delay, lags = 2.0, 5
    S_study = [] if quick else [4, 6]
    res: dict[str, Any] = {
        "setup": {
            "S": S,
            "delay_frames": delay,
            "p": lags,
            "quick": quick,
            "gain_definition": "S-GP error budget / model posterior variance, node by node in DM space",
            "temporal_term_reading": "DM-filtered piston-free Var(phi(t+tau) - phi(t))",
        },
        "gain_dm": {m: {} for m in MODELS},
        "gain_dm_scalar_temporal": {m: {} for m in MODELS},
        "gain_dm_exact": {m: {} for m in MODELS},
        "gain_phase": {m: {} for m in MODELS},
        "rms_dm_nm": {},
        "rms_phase_nm": {},
        "paper": PAPER["variance"],
    }
    arrays: dict[str, Any] = {}
    all_maps: dict[str, Any] = {}
    steps = [(S, key) for key in SNRS] + [(s, key) for s in S_study for key in SNRS]
    bar = tqdm(steps, desc="variance", unit="model set", disable=not progress)
    grid = None
    for S_, key in bar:
        bar.set_postfix_str(f"S={S_} {key}")
        system = make_system(quick, S_, SNRS[key], waff_speed=waff_speed)
        res["setup"].update(waff_record(system))
        m = _maps_for(system, delay, lags)
        if S_ != S:
            res.setdefault("gain_dm_vs_S", {}).setdefault(f"S{S_}", {})[key] = _study_gains(system, m)
            continue
        grid = system.wfs().grid
        all_maps[key] = m
        for prior in MODELS:
            v = m["dm"][prior]
            g = {
                "gain_dm": m["dm"]["sgp"] / v,
                "gain_dm_scalar_temporal": m["sgp"]["scalar_budget_dm"] / v,
                "gain_dm_exact": m["sgp"]["exact_dm"] / v,
            }
            for name, gm in g.items():
                res[name][prior][key] = map_statistics(gm) | {"paper": PAPER["variance"]["gain_dm"][prior][key]}
                arrays.setdefault(key, {}).setdefault(name, {})[prior] = gm
            if prior in m["phase"] and "sgp" in m["phase"]:
                res["gain_phase"][prior][key] = map_statistics(m["phase"]["sgp"] / m["phase"][prior])
        te = m["true_error_dm"]
        res.setdefault("gain_dm_true_error", {"waff": {}})["waff"][key] = map_statistics(te["sgp_hold"] / te["waff"])
        res.setdefault("hold_exact_consistency_max_rel", {})[key] = float(
            np.max(np.abs(te["sgp_hold"] / m["sgp"]["exact_dm"] - 1))
        )
        res["rms_dm_nm"][key] = {n: float(np.sqrt(np.mean(system.atmosphere.to_nm2(v)))) for n, v in m["dm"].items()}
        res["rms_dm_nm"][key]["waff_true_error"] = float(np.sqrt(np.mean(system.atmosphere.to_nm2(te["waff"]))))
        res["rms_dm_nm"][key]["sgp_exact"] = float(np.sqrt(np.mean(system.atmosphere.to_nm2(m["sgp"]["exact_dm"]))))
        res["rms_dm_nm"][key]["sgp_scalar_temporal"] = float(
            np.sqrt(np.mean(system.atmosphere.to_nm2(m["sgp"]["scalar_budget_dm"])))
        )
        res["rms_phase_nm"][key] = {n: float(np.sqrt(np.mean(system.atmosphere.to_nm2(v)))) for n, v in m["phase"].items()}
        res.setdefault("sgp_terms_median_nm2", {})[key] = {
            "spatial_dm": float(np.median(system.atmosphere.to_nm2(m["sgp"]["spatial_dm"]))),
            "temporal_dm": float(np.median(system.atmosphere.to_nm2(m["sgp"]["temporal_dm"]))),
            "temporal_scalar": float(system.atmosphere.to_nm2(m["scalar_temporal_rad2"])),
            "temporal_phase": float(np.median(system.atmosphere.to_nm2(m["sgp"].get("temporal_phase", np.nan)))),
        }
        res.setdefault("jitter", {})[key] = m["jitter"]
        arrays[key] = arrays.get(key, {}) | {
            "variance_dm_rad2": m["dm"],
            "variance_phase_rad2": m["phase"],
            "sgp_terms_rad2": m["sgp"],
            "true_error_dm_rad2": m["true_error_dm"],
            "scalar_temporal_rad2": m["scalar_temporal_rad2"],
        }
        arrays["grid"] = {"node_index": grid.node_index, "n_side": grid.n_side, "h_m": grid.h}
        arrays["nm_per_rad"] = float(system.atmosphere.to_nm(1.0))
    bar.close()
    res["figures"] = _figures(out, grid, all_maps, arrays, float(arrays["nm_per_rad"]))
    res["claims"] = {
        key: {
            "ff_below_waff_dm": bool(np.all(all_maps[key]["dm"]["ff"] <= all_maps[key]["dm"]["waff"])),
            "waff_below_sgp_dm": bool(np.all(all_maps[key]["dm"]["waff"] <= all_maps[key]["dm"]["sgp"])),
        }
        for key in all_maps
    }
    return res, arrays


def _figures(out: Path, grid, all_maps: dict[str, Any], arrays: dict[str, Any], f: float) -> list[str]:
    import matplotlib.pyplot as plt

    from ..plotting import LABELS

    names = []
    ext = grid.extent()
    titles = {"snr100": "(a) S/N = 100", "snr4": "(b) S/N = 4"}
    # fig. 3: per noise level, rows phase / DM, columns FF, WAFF, S-GP (nm²)
    fig, axes = plt.subplots(4, 3, figsize=(9.5, 12.5), layout="constrained")
    for r0, key in enumerate(all_maps):
        m = all_maps[key]
        for r, space in enumerate(("phase", "dm")):
            row = axes[2 * r0 + r]
            maps = m[space]
            if not maps:
                for ax in row:
                    ax.axis("off")
                continue
            vals = np.concatenate([maps[p] for p in maps]) * f * f
            vmin, vmax = float(vals.min()), float(vals.max())
            for ax, prior in zip(row, ("ff", "waff", "sgp")):
                if prior not in maps:
                    ax.axis("off")
                    continue
                im = ax.imshow(
                    grid.to_image(maps[prior] * f * f),
                    origin="lower",
                    extent=ext,
                    vmin=vmin,
                    vmax=vmax,
                    cmap="viridis",
                    interpolation="nearest",
                )
                ax.set_title(f"{titles[key]} {space.upper() if space == 'dm' else 'phase'}: {LABELS[prior]}", fontsize=8)
                ax.set_xticks([])
                ax.set_yticks([])
            fig.colorbar(im, ax=row.tolist(), shrink=0.8, label="variance [nm²]")
    fig.suptitle(
        "Piston-free posterior variance of the predicted frame (delay 2, p = 5);\n"
        "S-GP: spatial posterior + temporal variance (DM-filtered in DM space)",
        fontsize=9,
    )
    names.append(save_figure(fig, out / "fig3_variance.png", dpi=55).name)
    # fig. 4: gain maps
    fig, axes = plt.subplots(2, 2, figsize=(7.5, 7), layout="constrained")
    for r, key in enumerate(all_maps):
        for c, prior in enumerate(("ff", "waff")):
            ax = axes[r, c]
            g = arrays[key]["gain_dm"][prior]
            im = ax.imshow(grid.to_image(g), origin="lower", extent=ext, cmap="magma", interpolation="nearest")
            ax.set_title(
                f"{titles[key]}: S-GP / {LABELS[prior]}\nmedian {np.median(g):.2f}, "
                f"5–95 % {np.percentile(g, 5):.2f}–{np.percentile(g, 95):.2f}",
                fontsize=8,
            )
            ax.set_xticks([])
            ax.set_yticks([])
            fig.colorbar(im, ax=ax, shrink=0.8, label="gain")
    fig.suptitle("DM-space variance gain over S-GP", fontsize=9)
    names.append(save_figure(fig, out / "fig4_gain_dm.png", dpi=65).name)
    return names
