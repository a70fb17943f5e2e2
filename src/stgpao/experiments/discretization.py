"""Sec. 5.3 (fig. 5): effect of the WFS-model discretization S, by Monte Carlo.

Truth and data live at S = 8 (the finest model): the stacked noisy slopes
``W`` of p = 5 frames and the true DM coefficients ``c*`` of the frame
predicted 2 frames ahead are drawn *jointly and exactly* from their Gaussian
law (:func:`stgpao.sampling.sample_data_and_target`: ``W = L ξ₁``,
``c* = Zᵀξ₁ + chol(C_post) ξ₂`` with the S = 8 FF-GP factorisation), seeded
by :func:`numpy.random.default_rng`.  Every model (FF-GP and WAFF-GP, each at
S = 1, "2+1", 4, 6, 8) builds its DM reconstructor on its own grid and is
applied to the same slope vectors (the lenslets are the same).  The error of
the DM-fitted prediction is ``e = c* − R_S W`` (actuator coefficients), its
surface ``Π H e`` on the S = 8 nodes gives the RMS per draw (nm) and the error
map.  The analytic error covariance ``C_post + (R_S − R_opt)(C_WW + C_n)(R_S −
R_opt)ᵀ`` (:meth:`Predictor.error_covariance_dm`) is reported beside the
Monte Carlo numbers.  The noise variance is defined once, at S = 8 and the
given S/N (100), and is the same for every model.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..files import save_figure
from ..sampling import sample_data_and_target
from .paper_setup import MODELS, PAPER, make_system, s_key, waff_record

__all__ = ["compute", "DISCRETIZATIONS"]

DISCRETIZATIONS = (1, "2+1", 4, 6, 8)


def compute(
    out: Path, quick: bool = False, progress: bool = True, seed: int = 20240607, waff_speed: str | float = "vector_mean"
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run the experiment; write its figure into ``out``; return (JSON block, HDF5 arrays).

    ``waff_speed`` is the WAFF-GP speed reading (:func:`stgpao.kernels.waff_speed`).
    """
    n_draws = 200 if quick else 2000
    snr, delay, lags = 100.0, 2.0, 5
    system = make_system(quick, 8, snr, noise_S=8, waff_speed=waff_speed)
    fit8 = system.dm_least_squares(8)
    Q = (fit8.Ht @ fit8.H).toarray() - np.outer(fit8.col_sums, fit8.col_sums) / fit8.n
    n_nodes = fit8.n
    steps = [("truth", None)] + [(m, S) for m in MODELS for S in DISCRETIZATIONS]
    bar = tqdm(total=len(steps) + 1, desc="discretization", unit="model", disable=not progress)
    bar.set_postfix_str("truth S=8")
    truth = system.predictor("ff", lags=lags, delay=delay, S=8, phase_space=False).factorize()
    rng = np.random.default_rng(seed)
    W, c = sample_data_and_target(truth, n_draws, rng)
    bar.update()
    res: dict[str, Any] = {
        "setup": {
            "truth": "FF-GP (the atmosphere) at S = 8",
            "snr": snr,
            "noise_defined_at_S": 8,
            "delay_frames": delay,
            "p": lags,
            "n_draws": n_draws,
            "seed": seed,
            "quick": quick,
            **waff_record(system),
            "rms": "RMS over the S=8 nodes of the piston-free DM surface of c* - R_S W, per draw (nm)",
        },
        "rms_nm": {m: {} for m in MODELS},
        "rms_nm_std": {m: {} for m in MODELS},
        "rms_nm_analytic": {m: {} for m in MODELS},
        "mc_vs_analytic_rel_diff": {m: {} for m in MODELS},
        "paper": PAPER["discretization"],
    }
    prior_ms = float(np.sum(truth.prior_covariance_dm * Q) / n_nodes)
    res["rms_nm_prior"] = float(np.sqrt(system.atmosphere.to_nm2(prior_ms)))
    res["rms_nm_optimal"] = float(np.sqrt(system.atmosphere.to_nm2(np.sum(truth.posterior_covariance_dm * Q) / n_nodes)))
    arrays: dict[str, Any] = {"error_map_mc_rad2": {}, "error_map_analytic_rad2": {}, "rms_per_draw_nm": {}}
    for prior in MODELS:
        for S in DISCRETIZATIONS:
            bar.set_postfix_str(f"{prior} S={S}")
            p = system.predictor(prior, lags=lags, delay=delay, S=S, phase_space=False)
            R = p.reconstructor_dm()
            E = c - W @ R.T  # (n_draws, n_act)
            ms = np.sum((E @ Q) * E, axis=1) / n_nodes  # per-draw mean square over nodes, rad²
            rms = np.sqrt(system.atmosphere.to_nm2(ms))
            Ce = truth.error_covariance_dm(R)
            ana_map = fit8.surface_variance(Ce)
            mc_map = np.zeros(n_nodes)
            for d0 in range(0, n_draws, 256):
                s = fit8.surface(E[d0 : d0 + 256])
                mc_map += np.sum(s * s, axis=0)
            mc_map /= n_draws
            k = s_key(S)
            res["rms_nm"][prior][k] = float(np.mean(rms))
            res["rms_nm_std"][prior][k] = float(np.std(rms, ddof=1))
            res["rms_nm_analytic"][prior][k] = float(np.sqrt(system.atmosphere.to_nm2(np.mean(ana_map))))
            res["mc_vs_analytic_rel_diff"][prior][k] = float(np.mean(mc_map) / np.mean(ana_map) - 1)
            arrays["error_map_mc_rad2"].setdefault(prior, {})[k] = mc_map
            arrays["error_map_analytic_rad2"].setdefault(prior, {})[k] = ana_map
            arrays["rms_per_draw_nm"].setdefault(prior, {})[k] = rms
            res.setdefault("jitter", {}).setdefault(prior, {})[k] = p.jitter
            del p, R, E
            bar.update()
    bar.close()
    # standard error of the MC mean-square, to judge the MC/analytic agreement
    res["mc_standard_error_rel"] = float(1 / np.sqrt(n_draws))
    grid = system.wfs(8).grid
    arrays["grid"] = {"node_index": grid.node_index, "n_side": grid.n_side, "h_m": grid.h}
    res["figures"] = [_figure(out, system, grid, res, arrays)]
    return res, arrays


def _figure(out: Path, system, grid, res: dict[str, Any], arrays: dict[str, Any]) -> str:
    import matplotlib.pyplot as plt

    f = float(system.atmosphere.to_nm(1.0))
    ext = grid.extent()
    nS = len(DISCRETIZATIONS)
    fig, axes = plt.subplots(
        2, nS + 1, figsize=(2.4 * (nS + 1), 5.2), layout="constrained", gridspec_kw={"width_ratios": [1] * nS + [1.5]}
    )
    for r, (prior, label) in enumerate((("ff", "(a) FF-GP"), ("waff", "(b) WAFF-GP"))):
        maps = arrays["error_map_mc_rad2"][prior]
        vmax = max(float(np.sqrt(v.max())) for v in maps.values()) * f
        for c, S in enumerate(DISCRETIZATIONS):
            ax = axes[r, c]
            im = ax.imshow(
                grid.to_image(np.sqrt(maps[s_key(S)]) * f),
                origin="lower",
                extent=ext,
                vmin=0,
                vmax=vmax,
                cmap="inferno",
                interpolation="nearest",
            )
            ax.set_title(f"{label}\nS = {S}", fontsize=8)
            ax.set_xticks([])
            ax.set_yticks([])
        fig.colorbar(im, ax=axes[r, :nS].tolist(), shrink=0.8, label="RMS error [nm]")
        ax = axes[r, nS]
        keys = [s_key(S) for S in DISCRETIZATIONS]
        mean = [res["rms_nm"][prior][k] for k in keys]
        std = [res["rms_nm_std"][prior][k] for k in keys]
        ana = [res["rms_nm_analytic"][prior][k] for k in keys]
        x = np.arange(nS)
        ax.errorbar(x, mean, yerr=std, fmt="o", capsize=3, label="MC mean ± std")
        ax.plot(x, ana, "k_", ms=14, label="analytic")
        ax.set_xticks(x, [str(S) for S in DISCRETIZATIONS])
        ax.set_xlabel("model S")
        ax.set_ylabel("RMS error [nm]")
        ax.legend(fontsize=7)
    fig.suptitle("DM-fitted prediction error, truth and data at S = 8 (MC error maps)", fontsize=9)
    return save_figure(fig, out / "fig5_discretization.png", dpi=60).name
