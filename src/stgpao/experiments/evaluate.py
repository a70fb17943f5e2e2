"""``stgpao evaluate``: the predictors of a configuration applied to WFS telemetry.

For each prior of the configuration (its lags and delay; ``"sgp"`` is the
S-GP reconstruct-and-hold baseline) the DM reconstructor ``R_DM`` is applied
to the stacked past (pseudo-open-loop) slopes of every frame ``k`` whose
window is complete, and compared with the true DM coefficients of the
predicted frame, ``truth_dm[k + d]``.  The measured DM-space residual
variance is the frame and node average of ``(Π H (c* − ĉ))²``, the quantity
the model predicts as the node average of its posterior variance (the exact
hold error for S-GP): the conventions of :mod:`stgpao.endtoend.open_loop`,
whose :func:`~stgpao.endtoend.open_loop.dm_residual_variance` does the sums.

When the file has a ``truth`` group, the same priors are also built from the
true atmosphere and noise and reported under ``"truth"``.  Real telemetry has
no ``truth_dm``: then only the slope-space prediction error can be measured
honestly, ``mean |s(k + d) − D ĉ|²`` per slope (``D`` the interaction
matrix) minus the configuration's noise variance; it includes the DM fitting
error and is reported as such, not as a DM-space variance.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..atmosphere import rad_to_nm
from ..files import write_json
from ..endtoend.open_loop import PredictorSpec, dm_residual_variance
from ..lags import evaluable_frames, stack_history  # evaluable_frames: also importable from here
from ..system import AOSystem

__all__ = ["predictor_specs", "evaluable_frames", "evaluate_predictors", "run_evaluate"]


def predictor_specs(system: AOSystem, priors: list[str], lags: tuple[int, ...], delay: float) -> dict[str, PredictorSpec]:
    """Reconstructors and their model-predicted DM-space error maps for ``priors`` on ``system``."""
    out: dict[str, PredictorSpec] = {}
    for prior in priors:
        if prior == "sgp":
            hold = system.hold_baseline(delay=delay)
            out[prior] = PredictorSpec(prior, hold.spatial.reconstructor_dm(), (0,), hold.exact_variance_dm, hold.exact_variance_dm)
        else:
            pr = system.predictor(prior, lags=lags, delay=delay)
            out[prior] = PredictorSpec(prior, pr.reconstructor_dm(), pr.lags, pr.posterior_variance_dm, pr.posterior_variance_dm)
    return out


def evaluate_predictors(
    system: AOSystem,
    slopes: NDArray[np.float64],
    truth_dm: NDArray[np.float64] | None,
    priors: list[str],
    lags: tuple[int, ...],
    delay: float,
    start: int,
    stop: int,
    progress: bool = True,
) -> dict[str, dict[str, float]]:
    """Measured and predicted residuals of each prior on ``slopes[start:stop]`` (see the module notes)."""
    if not float(delay).is_integer():
        raise ValueError(f"evaluating on telemetry needs a whole number of delay frames, got model.delay = {delay!r}")
    d = int(delay)
    ok = ~np.isnan(slopes).any(axis=1)
    specs = predictor_specs(system, priors, lags, float(d))
    fit = system.dm_least_squares()
    lam = system.atmosphere.wavelength
    out: dict[str, dict[str, float]] = {}
    D = None
    it = specs.items()
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(list(it), desc="stgpao evaluate", unit="prior")
    for name, spec in it:
        frames = evaluable_frames(ok, spec.lags, d, start, stop)
        if frames.size == 0:
            raise ValueError(f"no frame of {start}..{stop - 1} has the {max(spec.lags) + 1 + d} valid frames prior {name!r} needs")
        predicted = float(np.mean(spec.predicted_map))
        if truth_dm is not None:
            vmap, _ = dm_residual_variance(spec, slopes, truth_dm, fit, frames, d)
            measured = float(np.mean(vmap))
            out[name] = {
                "measured_rad2": measured,
                "predicted_rad2": predicted,
                "measured_nm": float(rad_to_nm(math.sqrt(measured), lam)),
                "predicted_nm": float(rad_to_nm(math.sqrt(predicted), lam)),
                "frames": int(frames.size),
            }
        else:
            if D is None:
                from ..telemetry import interaction_matrix

                D = interaction_matrix(system)
            err = 0.0
            for a in range(0, frames.size, 500):
                f = frames[a : a + 500]
                c_hat = stack_history(slopes, spec.lags, f) @ spec.R.T
                err += float(np.sum((slopes[f + d] - c_hat @ D.T) ** 2))
            per_slope = err / (frames.size * slopes.shape[1]) - system.noise_variance
            out[name] = {
                "measured_rad2": math.nan,
                "predicted_rad2": predicted,
                "measured_nm": math.nan,
                "slope_prediction_error_rad2_per_m2": per_slope,
                "frames": int(frames.size),
            }
    return out


def run_evaluate(path: str | Path, config: str | Path, out: str | Path, frames: slice | None = None,
                 progress: bool = True, overwrite: bool = False, command: str = "stgpao evaluate") -> dict[str, Any]:
    """``stgpao evaluate``: write ``evaluate.json`` into ``out`` and return its content.

    ``out`` is owned by this run (:func:`stgpao.files.run_folder`) and touched
    only once the evaluation has succeeded.
    """
    from ..config import load_config, model_settings, build_system
    from ..telemetry import pseudo_open_loop_slopes, read_telemetry, system_from_telemetry

    tel = read_telemetry(path)
    cfg = load_config(config)
    system = build_system(cfg)
    if system.wfs().n_slopes != tel.n_slopes:
        raise ValueError(f"config {str(config)!r} has {system.wfs().n_slopes} slopes per frame but the telemetry {tel.n_slopes}")
    if not math.isclose(system.atmosphere.dt, tel.dt, rel_tol=1e-9):
        raise ValueError(f"config {str(config)!r} has atmosphere.dt = {system.atmosphere.dt!r} s but the telemetry {tel.dt!r} s")
    if tel.truth_dm is not None and tel.truth_dm.shape[1] != system.dm.n_actuators:
        raise ValueError(f"config {str(config)!r} has {system.dm.n_actuators} actuators but the telemetry's truth {tel.truth_dm.shape[1]}")
    ms = model_settings(cfg)
    sl = slice(None) if frames is None else frames
    start, stop, step = sl.indices(tel.n_frames)
    if step != 1 or stop <= start:
        raise ValueError(f"frames {frames!r} select no contiguous frames of the {tel.n_frames} in the telemetry")
    slopes = pseudo_open_loop_slopes(tel, system)
    res: dict[str, Any] = {}
    res.update(evaluate_predictors(system, slopes, tel.truth_dm, ms["priors"], ms["lags"], ms["delay"], start, stop, progress))
    record: dict[str, Any] = dict(res)
    record_cfg = dict(res)
    if tel.truth is not None:
        ts = system_from_telemetry(tel, atmosphere=tel.truth["atmosphere"], snr=float(tel.truth["wfs"]["snr"]))
        record["truth"] = evaluate_predictors(ts, slopes, tel.truth_dm, ms["priors"], ms["lags"], ms["delay"], start, stop, progress)
    record["settings"] = {
        "telemetry": str(path), "config": str(config), "frames": [start, stop], "lags": list(ms["lags"]), "delay": ms["delay"],
        "loop": tel.loop, "noise_variance_config_rad2_per_m2": system.noise_variance,
        "truth_dm": tel.truth_dm is not None,
        "note": ("measured = frame and node average of the DM-space residual against the true DM coefficients of the "
                 "predicted frame; predicted = the model's own (posterior or exact hold) variance") if tel.truth_dm is not None
        else ("no true DM coefficients in the file: only the slope-space prediction error (minus the config's noise "
              "variance, DM fitting error included) is measured"),
    }
    from ..files import software_version

    from ..files import run_folder

    record["version"] = software_version()
    with run_folder(out, record["settings"], overwrite=overwrite, command=command):
        write_json(Path(out) / "evaluate.json", record)
    record["config_priors"] = record_cfg
    return record
