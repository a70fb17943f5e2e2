"""Sec. 5.4.1 (fig. 7): greedy choice of 5 past frames out of the last 18.

The latest frame (lag 0) is always included; each greedy step adds the lag
that most lowers the DM-space A-optimality target (S = 4, S/N 100, Δt = 2 ms,
delay 2), and records the target of every candidate.  Compared with the n
latest consecutive frames (history sweep to 18 frames): the relative error
(greedy target / latest-frame target), the equivalent number of latest
frames, and the improvement over the 5 latest frames.

The paper defines the target in DM space; as a check of that reading the
greedy and exchanged designs and the latest-n curve are also scored with the
target in phase space (``phase_space_target``).

Beyond the paper: an exchange step (swap one chosen frame for an unchosen
one while that lowers the target), and, outside quick mode, the same
selection at S/N 4 and at a 1 ms frame period (the paper's remark that
noise favours denser and a faster frame rate sparser sampling).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ..design import DesignEvaluator, greedy_selection, history_sweep, latest_frames_equivalent
from ..files import save_figure
from .paper_setup import MODELS, PAPER, make_system, waff_record

__all__ = ["compute"]


def _one(system, prior: str, n_frames: int, K: int, delay: float, bar) -> tuple[dict[str, Any], dict[str, Any]]:
    ev = DesignEvaluator(system, prior, delay=delay)
    sweep = history_sweep(ev, K)
    g = greedy_selection(ev, n_frames=n_frames, n_candidates=K, exchange=True, progress=bar.update)
    t0 = g.targets[0]
    t_latest = float(sweep.target[n_frames - 1])
    rel = g.target / t0
    rel_x = g.exchange_target / t0
    block = {
        "chosen": g.chosen,
        "chosen_sorted": sorted(g.chosen),
        "relative_error": rel,
        "relative_error_latest": t_latest / t0,
        "equivalent_latest_frames": latest_frames_equivalent(sweep, rel),
        "improvement_vs_latest_pct": 100 * (1 - g.target / t_latest),
        "target_rad": g.target,
        "target_latest_frame_rad": t0,
        "target_latest_n_rad": t_latest,
        "steps": [
            {"candidates": s["candidates"], "relative_target": (np.asarray(s["target"]) / t0).tolist(), "chosen": s["chosen"]}
            for s in g.steps
        ],
        "exchange": {
            "design": g.exchanged,
            "relative_error": rel_x,
            "equivalent_latest_frames": latest_frames_equivalent(sweep, rel_x),
            "improvement_vs_latest_pct": 100 * (1 - g.exchange_target / t_latest),
            "swaps": g.swaps,
        },
        "history_relative": sweep.relative.tolist(),
        "n_designs_evaluated": ev.n_evaluations,
    }
    arrays = {"history_relative": sweep.relative, "chosen": np.asarray(g.chosen), "exchanged": np.asarray(g.exchanged)}
    for i, s in enumerate(g.steps):
        arrays[f"step{i + 1}"] = {"candidates": np.asarray(s["candidates"]), "target_rad": np.asarray(s["target"])}
    return block, arrays


def _phase_space_check(system, prior: str, designs: dict[str, list[int]], K: int, delay: float) -> dict[str, Any]:
    """The same comparison with the target taken in phase space (piston-free, not DM-fitted).

    The latest-n curve comes from one K-frame fit (Cholesky nesting, as in
    :func:`stgpao.design.history_sweep`).
    """
    from ..design import HistorySweep

    big = system.predictor(prior, lags=K, delay=delay, phase_space=True).factorize()
    red = np.einsum("ij,ij->i", big.whitened_cross_phase, big.whitened_cross_phase)
    m = system.wfs().n_slopes
    tr0 = float(np.sum(big.prior_variance_phase))
    sweep = HistorySweep(np.arange(1, K + 1), np.sqrt(tr0 - np.cumsum(red)[m - 1 :: m]))
    del big
    t1 = float(sweep.target[0])
    out: dict[str, Any] = {"history_relative": sweep.relative.tolist()}
    for name, lags in designs.items():
        p = system.predictor(prior, lags=lags, delay=delay, phase_space=True)
        rel = float(np.sqrt(np.sum(p.posterior_variance_phase))) / t1
        out[name] = {
            "design": lags,
            "relative_error": rel,
            "equivalent_latest_frames": latest_frames_equivalent(sweep, rel),
            "improvement_vs_latest_pct": 100 * (1 - rel / float(sweep.relative[len(lags) - 1])),
        }
    return out


def compute(
    out: Path, quick: bool = False, progress: bool = True, waff_speed: str | float = "vector_mean"
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run the experiment; write its figure into ``out``; return (JSON block, HDF5 arrays).

    ``waff_speed`` is the WAFF-GP speed reading (:func:`stgpao.kernels.waff_speed`).
    """
    S, delay, n_frames, K = 4, 2.0, 5, 18
    cases = [("main", 100.0, 2e-3)] + ([] if quick else [("snr4", 4.0, 2e-3), ("dt1ms", 100.0, 1e-3)])
    per_case = 1 + sum(K - k for k in range(1, n_frames)) + 2 * (n_frames - 1) * (K - n_frames)
    bar = tqdm(total=len(cases) * len(MODELS) * per_case, desc="greedy", unit="design", disable=not progress)
    res: dict[str, Any] = {
        "setup": {
            "S": S,
            "snr": 100.0,
            "dt_s": 2e-3,
            "delay_frames": delay,
            "n_frames": n_frames,
            "n_candidates": K,
            "quick": quick,
            "target": "sqrt(trace over grid nodes of the DM-space posterior covariance), rad",
        },
        "paper": PAPER["greedy"],
    }
    arrays: dict[str, Any] = {}
    for case, snr, dt in cases:
        system = make_system(quick, S, snr, dt=dt, waff_speed=waff_speed)
        res["setup"].update(waff_record(system))
        for prior in MODELS:
            bar.set_postfix_str(f"{case} {prior}")
            block, arr = _one(system, prior, n_frames, K, delay, bar)
            if case == "main":
                res[prior] = block | {"paper": PAPER["greedy"][prior]}
                arrays[prior] = arr
                bar.set_postfix_str(f"{case} {prior} phase-space check")
                res[prior]["phase_space_target"] = _phase_space_check(
                    system, prior, {"greedy": block["chosen"], "exchange": block["exchange"]["design"]}, K, delay
                )
            else:
                res.setdefault("extra", {}).setdefault(case, {"snr": snr, "dt_s": dt})[prior] = {
                    k: block[k]
                    for k in ("chosen", "relative_error", "equivalent_latest_frames", "improvement_vs_latest_pct", "exchange")
                }
                arrays.setdefault("extra", {}).setdefault(case, {})[prior] = arr
    bar.close()
    res["claims"] = {
        m: {
            "greedy_not_worse_than_latest_n": bool(res[m]["relative_error"] <= res[m]["relative_error_latest"] + 1e-12),
            "exchange_not_worse_than_greedy": bool(res[m]["exchange"]["relative_error"] <= res[m]["relative_error"] + 1e-12),
        }
        for m in MODELS
    }
    res["figures"] = [_figure(out, res, K)]
    return res, arrays


def _figure(out: Path, res: dict[str, Any], K: int) -> str:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(8, 6.4), layout="constrained", sharex=True)
    for ax, prior, label in zip(axes, MODELS, ("FF-GP", "WAFF-GP")):
        b = res[prior]
        for i, s in enumerate(b["steps"]):
            c = np.asarray(s["candidates"])
            v = np.asarray(s["relative_target"])
            ax.plot(c, v, ".-", label=f"step {i + 1}")
            j = int(np.argmin(v))
            ax.plot(c[j], v[j], "o", mfc="none", mec="k", ms=9)
        ax.axhline(b["relative_error_latest"], color="grey", ls=":", lw=1, label=f"{len(b['chosen'])} latest frames")
        ax.set_title(
            f"{label}: chosen {b['chosen']} (paper {b['paper']['chosen']}), relative error {b['relative_error']:.3f}", fontsize=9
        )
        ax.set_ylabel("relative expected error")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=5)
    axes[-1].set_xlabel("lag of the added frame (frames back from the latest)")
    axes[-1].set_xticks(range(K))
    fig.suptitle("Greedy selection of past frames (S/N 100, 2 ms); target relative to the latest frame alone", fontsize=9)
    return save_figure(fig, out / "fig7_greedy.png", dpi=80).name
