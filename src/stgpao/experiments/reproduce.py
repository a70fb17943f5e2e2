"""``stgpao reproduce EXPERIMENT --out DIR [--quick]``: the paper's sections 5.2–5.4.

Experiments: ``variance`` (sec. 5.2, figs. 3–4), ``discretization``
(sec. 5.3, fig. 5), ``history`` (sec. 5.4, fig. 6), ``greedy`` (sec. 5.4.1,
fig. 7) and ``all``.  Each writes ``DIR/results.json`` (one block per
experiment, the paper's values beside ours, plus a ``headline`` table and
``meta``), ``DIR/results.h5`` (the arrays, with the configuration and the
stgpao version; written before the JSON), PNG figures in the paper's layout,
and last ``DIR/manifest.json`` (run id, times, every file with its SHA-256).
"""

from __future__ import annotations

import resource
import sys
from pathlib import Path
from typing import Any

from threadpoolctl import threadpool_limits

from ..files import COMMON_DATASETS, run_folder, software_version, write_hdf5, write_json
from ..kernels import check_waff_speed
from . import discretization, greedy, history, variance
from .paper_setup import PAPER, PAPER_WAFF_SPEED, QUICK_TELESCOPE, Timer

__all__ = ["run", "EXPERIMENTS"]

_NODES = "(n_nodes,) at the S-grid nodes"

#: ``(units, description)`` of the datasets of ``results.h5`` (path patterns; the experiment is the first level).
DATASETS: dict[str, tuple[str, str]] = {
    "variance/*/gain_dm*/*": (
        "1",
        _NODES + ", S-GP (budget, scalar-temporal budget or exact hold error, as named) "
        "/ the prior's DM-space posterior variance",
    ),
    "variance/*/variance_dm_rad2/*": (
        "rad^2",
        _NODES + ", DM-space variance of the predicted frame per prior (sgp: the error budget)",
    ),
    "variance/*/variance_phase_rad2/*": ("rad^2", _NODES + ", piston-free phase-space variance per prior"),
    "variance/*/sgp_terms_rad2/*": ("rad^2", _NODES + ", S-GP + hold terms (spatial, temporal, exact; _dm or _phase)"),
    "variance/*/true_error_dm_rad2/*": ("rad^2", _NODES + ", DM-space error under the true (FF) atmosphere"),
    "discretization/error_map_mc_rad2/*": (
        "rad^2",
        "(n_nodes,) Monte Carlo DM-space error map on the S = 8 nodes, per prior and model discretization",
    ),
    "discretization/error_map_analytic_rad2/*": (
        "rad^2",
        "(n_nodes,) analytic DM-space error map on the S = 8 nodes, per prior and model discretization",
    ),
    "discretization/rms_per_draw_nm/*": ("nm", "(n_draws,) RMS DM-space error over the nodes of each draw"),
    "history/*/relative": ("1", "(n_frames,) expected error using the n latest frames / using the latest one"),
    "history/*/target_rad": ("rad", "(n_frames,) sqrt of the DM-space A-optimality target with the n latest frames"),
    "greedy/*history_relative": ("1", "(n_frames,) expected error using the n latest frames / the latest one"),
    "greedy/*chosen": ("frames", "(K,) lags chosen by the greedy design, in the order chosen"),
    "greedy/*exchanged": ("frames", "(K,) lags of the design after the exchange refinement"),
    "greedy/*/candidates": ("frames", "(n_candidates,) lags tried at this greedy step"),
    "greedy/*/target_rad": ("rad", "(n_candidates,) sqrt of the A-optimality target with each candidate added"),
    **COMMON_DATASETS,
}

EXPERIMENTS = {
    "variance": variance.compute,
    "discretization": discretization.compute,
    "history": history.compute,
    "greedy": greedy.compute,
}


def _peak_rss_mb() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024 / 1024 if sys.platform == "darwin" else r / 1024


def headline(results: dict[str, Any]) -> dict[str, Any]:
    """Compact paper-vs-ours table from the experiment blocks present in ``results``."""
    h: dict[str, Any] = {}
    if "variance" in results:
        v = results["variance"]
        for name in ("gain_dm", "gain_dm_scalar_temporal", "gain_dm_exact"):
            for m in ("ff", "waff"):
                for k in ("snr100", "snr4"):
                    s = v[name][m][k]
                    h[f"variance.{name}.{m}.{k}"] = {
                        "ours_median": round(s["median"], 3),
                        "ours_p05_p95": [round(s["p05"], 3), round(s["p95"], 3)],
                        "paper": PAPER["variance"]["gain_dm"][m][k],
                    }
    if "discretization" in results:
        d = results["discretization"]
        for m in ("ff", "waff"):
            h[f"discretization.rms_nm.{m}"] = {k: round(x, 2) for k, x in d["rms_nm"][m].items()}
    if "history" in results:
        r = results["history"]["relative"]
        for m in ("ff", "waff"):
            for k in ("snr100", "snr4"):
                h[f"history.relative.{m}.{k}"] = {"p5": round(r[m][k][4], 3), "p16": round(r[m][k][-1], 3)}
    if "greedy" in results:
        g = results["greedy"]
        for m in ("ff", "waff"):
            b = g[m]
            h[f"greedy.{m}"] = {
                "ours": {
                    "chosen": b["chosen"],
                    "relative_error": round(b["relative_error"], 3),
                    "equivalent_latest_frames": round(b["equivalent_latest_frames"], 1),
                    "improvement_vs_latest_pct": round(b["improvement_vs_latest_pct"], 1),
                    "exchange": b["exchange"]["design"],
                },
                "paper": PAPER["greedy"][m],
            }
    return h


def run(
    experiment: str,
    out: Path,
    quick: bool = False,
    progress: bool = True,
    waff_speed: str | float = PAPER_WAFF_SPEED,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Run one experiment (or ``"all"``) and write ``out/results.json``, ``out/results.h5`` and figures.

    Parameters
    ----------
    experiment : str
        ``"variance"``, ``"discretization"``, ``"history"``, ``"greedy"`` or ``"all"``.
    out : pathlib.Path
        Output folder (created if missing).
    quick : bool
        Reduced size (8×8 lenslets at the paper's 0.2 m pitch, coarser model
        grid in ``variance``, fewer draws; seconds) for the tests.
    progress : bool
        Show tqdm progress bars.
    waff_speed : "vector_mean", "mean_speed", "moment_53", "optimal" or float
        The WAFF-GP speed ``|v_avg|`` (see :func:`stgpao.kernels.waff_speed`):
        the magnitude of the Cn²-weighted mean wind velocity (default, the
        paper's, :data:`~.paper_setup.PAPER_WAFF_SPEED`, whatever the
        package default for ``run``), another reading, or a number in m/s.
    overwrite : bool
        Replace an earlier run in ``out`` (its files are removed first); without
        it a folder holding another run is refused (:func:`stgpao.files.run_folder`).

    Returns
    -------
    dict
        The content of ``results.json``: one block per experiment, ``headline``, ``meta``.
    """
    accepted = list(EXPERIMENTS) + ["all"]
    if not isinstance(experiment, str) or experiment not in accepted:
        raise ValueError(f"experiment must be one of {accepted!r}, got {experiment!r}")
    try:
        waff_speed = check_waff_speed(waff_speed)
    except ValueError as exc:
        raise ValueError(f"waff_speed: {exc}") from None
    out = Path(out)
    names = list(EXPERIMENTS) if experiment == "all" else [experiment]
    record = {"experiment": experiment, "quick": quick, "waff_speed": waff_speed}
    with run_folder(out, record, overwrite=overwrite, command=f"reproduce {experiment}") as manifest:
        results = _run(names, experiment, out, quick, progress, waff_speed)
        manifest["headline"] = results["headline"]
    return results


def _run(names: list[str], experiment: str, out: Path, quick: bool, progress: bool, waff_speed: str | float) -> dict[str, Any]:
    timer = Timer()
    results: dict[str, Any] = {}
    arrays: dict[str, Any] = {}
    elapsed: dict[str, float] = {}
    # quick mode: small matrices, for which BLAS threading costs more than it gives
    with threadpool_limits(1 if quick else None):
        for name in names:
            t = Timer()
            results[name], arrays[name] = EXPERIMENTS[name](out, quick=quick, progress=progress, waff_speed=waff_speed)
            elapsed[name] = t.elapsed
    config = {
        "experiment": experiment,
        "quick": quick,
        "system": "paper (tables 1-2)" if not quick else {"telescope": QUICK_TELESCOPE, "atmosphere": "paper"},
        "waff_speed": waff_speed,
        "setups": {n: results[n].get("setup", {}) for n in names},
    }
    results["headline"] = headline(results)
    results["meta"] = {
        "version": software_version(),
        "config": config,
        "elapsed_s": elapsed | {"total": timer.elapsed},
        "peak_rss_mb": _peak_rss_mb(),
    }
    # the arrays first: a complete-looking results.json never stands without its results.h5
    write_hdf5(out / "results.h5", arrays, config, describe=DATASETS)
    write_json(out / "results.json", results)
    return results
