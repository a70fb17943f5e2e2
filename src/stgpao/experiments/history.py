"""Sec. 5.4 (fig. 6): utility of the data history.

The DM-space A-optimality target ``sqrt(tr)`` (paper: square root of the
trace of the posterior covariance projected to DM space, over the grid
nodes) of the prediction from the 1..16 latest frames, for FF-GP and WAFF-GP
at S/N 100 and 4, relative to the latest frame alone.  S = 4 as in the paper
("all the following experiments are calculated by using S = 4"), delay 2.
All 16 lengths come from one factorisation of the 16-frame data covariance
(:func:`stgpao.design.history_sweep`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..design import DesignEvaluator, history_sweep
from ..files import save_figure
from .paper_setup import MODELS, PAPER, SNRS, make_system, waff_record

__all__ = ["compute"]


def compute(
    out: Path, quick: bool = False, progress: bool = True, max_frames: int = 16, waff_speed: str | float = "vector_mean"
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run the experiment; write its figure into ``out``; return (JSON block, HDF5 arrays).

    ``waff_speed`` is the WAFF-GP speed reading (:func:`stgpao.kernels.waff_speed`).
    """
    S, delay = 4, 2.0
    res: dict[str, Any] = {
        "setup": {
            "S": S,
            "delay_frames": delay,
            "max_frames": max_frames,
            "quick": quick,
            "target": "sqrt(trace over grid nodes of the DM-space posterior covariance), rad",
        },
        "relative": {m: {} for m in MODELS},
        "target_rad": {m: {} for m in MODELS},
        "paper": PAPER["history"],
    }
    arrays: dict[str, Any] = {}
    jobs = [(m, k) for k in SNRS for m in MODELS]
    bar = tqdm(jobs, desc="history", unit="sweep", disable=not progress)
    for prior, key in bar:
        bar.set_postfix_str(f"{prior} {key}")
        system = make_system(quick, S, SNRS[key], waff_speed=waff_speed)
        res["setup"].update(waff_record(system))
        ev = DesignEvaluator(system, prior, delay=delay)
        sw = history_sweep(ev, max_frames)
        res["relative"][prior][key] = sw.relative.tolist()
        res["target_rad"][prior][key] = sw.target.tolist()
        arrays.setdefault(prior, {})[key] = {"relative": sw.relative, "target_rad": sw.target}
    bar.close()
    rel = res["relative"]
    res["claims"] = {
        "more_history_never_worse": bool(all(np.all(np.diff(rel[m][k]) <= 1e-12) for m in MODELS for k in SNRS)),
        "ff_gains_more_than_waff": {k: bool(rel["ff"][k][-1] < rel["waff"][k][-1]) for k in SNRS},
        "last_step_gain_pct": {m: {k: float(100 * (1 - rel[m][k][-1] / rel[m][k][-2])) for k in SNRS} for m in MODELS},
    }
    res["figures"] = [_figure(out, res, max_frames)]
    return res, arrays


def _figure(out: Path, res: dict[str, Any], max_frames: int) -> str:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), layout="constrained", sharey=True)
    n = np.arange(1, max_frames + 1)
    for ax, (key, title) in zip(axes, (("snr100", "S/N = 100"), ("snr4", "S/N = 4"))):
        for prior, style in (("ff", "o-"), ("waff", "s--")):
            ax.plot(n, res["relative"][prior][key], style, ms=4, label={"ff": "FF-GP", "waff": "WAFF-GP"}[prior])
        ax.set_title(title)
        ax.set_xlabel("number of latest frames used")
        ax.grid(alpha=0.3)
        ax.legend()
    axes[0].set_ylabel("relative expected error (vs. latest frame)")
    fig.suptitle("Utility of history: DM-space A-optimality target, delay 2 frames", fontsize=9)
    return save_figure(fig, out / "fig6_history.png", dpi=80).name
