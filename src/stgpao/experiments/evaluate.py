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

Beside the model's own prediction (``predicted_rad2``) every prior gets the
error expected under the configuration's atmosphere (``expected_rad2``: the
exact error of its reconstructor if the configured layers are in frozen
flow, :mod:`stgpao.expected`); for a fitted configuration this is the error
the fit expects, and the measured error should match it, not the claim.

Real telemetry has no ``truth_dm``.  On every file, with or without truth,
the figure a team can measure on its own data is reported,
``measured_reconstructed_rad2``: for each evaluated frame the slope
prediction error ``e = s(k + d) − D ĉ`` (``D`` the interaction matrix) is
reconstructed to DM coefficients by the Tikhonov least-squares reconstructor
of ``D`` (:func:`stgpao.telemetry.simulate.integrator_reconstructor`, the
reconstruction of the fit's held-out criterion: it needs no turbulence model,
so the score does not favour any prior), and the frame and node average of
its squared piston-free DM surface is reported.  It contains the propagated
noise of frame ``k + d`` and the reconstruction of slope content the DM
does not represent, so it lies above the DM-space residual; it ranks
predictors by what the DM would be asked to correct.  The slope-space
error ``mean |s(k + d) − D ĉ|²`` per slope minus the configuration's noise
variance (``slope_prediction_error_rad2_per_m2``, DM fitting error included)
is kept beside it on files without truth.

When the file has a ``truth`` group, the same priors are also built from the
true atmosphere and noise and reported under ``"truth"``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..atmosphere import rad_to_nm
from ..dm import DMLeastSquares
from ..expected import prior_errors
from ..files import check_output_folder, save_figure, write_json
from ..endtoend.open_loop import PredictorSpec, dm_residual_variance
from ..lags import evaluable_frames, stack_history  # evaluable_frames: also importable from here
from ..plotting import residual_bars
from ..system import AOSystem
from ..telemetry import interaction_matrix
from ..telemetry.simulate import integrator_reconstructor

__all__ = ["predictor_specs", "evaluable_frames", "evaluate_predictors", "run_evaluate"]

#: Frames per block of the reconstructed-residual sums.
_BLOCK = 500


def predictor_specs(system: AOSystem, priors: list[str], lags: tuple[int, ...], delay: float) -> dict[str, PredictorSpec]:
    """Reconstructors and their DM-space error maps for ``priors`` on ``system``.

    ``predicted_map`` is the model's own error (posterior variance; the exact hold error for S-GP),
    ``truth_map`` the error expected under the system's atmosphere (:func:`stgpao.expected.prior_errors`).
    """
    out: dict[str, PredictorSpec] = {}
    for prior, e in prior_errors(system, priors, lags, delay).items():
        own = e.hold.exact_variance_dm if e.hold is not None else e.own_variance_dm
        out[prior] = PredictorSpec(prior, e.reconstructor, e.lags, own, e.expected_variance_dm)
    return out


def reconstructed_residuals(
    spec: PredictorSpec,
    slopes: NDArray[np.float64],
    frames: NDArray[np.int64],
    delay: int,
    D: NDArray[np.float64],
    R_ls: NDArray[np.float64],
    fit: DMLeastSquares,
) -> tuple[float, float]:
    """``(measured_reconstructed_rad2, slope error per slope rad²/m²)`` of ``spec`` on ``frames`` (module notes).

    ``D`` is the interaction matrix (2M × n_act), ``R_ls`` the least-squares reconstructor of the error
    (n_act × 2M) and ``fit`` the DM's fitting operator.  The first number is the frame and node mean of the
    squared piston-free DM surface of ``R_ls e`` with ``e = s(k + d) − D ĉ``; the second ``mean |e|²`` per
    slope (noise included).
    """
    surf = slope = 0.0
    for a in range(0, frames.size, _BLOCK):
        f = frames[a : a + _BLOCK]
        e = slopes[f + delay] - (stack_history(slopes, spec.lags, f) @ spec.R.T) @ D.T
        slope += float(np.sum(e**2))
        surf += float(np.sum(fit.surface(e @ R_ls.T) ** 2))
    return surf / (frames.size * fit.n), slope / (frames.size * slopes.shape[1])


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
    """Measured, predicted (own) and expected residuals of each prior on ``slopes[start:stop]`` (module notes)."""
    if not float(delay).is_integer():
        raise ValueError(f"evaluating on telemetry needs a whole number of delay frames, got model.delay = {delay!r}")
    d = int(delay)
    ok = ~np.isnan(slopes).any(axis=1)
    specs = predictor_specs(system, priors, lags, float(d))
    fit = system.dm_least_squares()
    lam = system.atmosphere.wavelength
    D = interaction_matrix(system)
    R_ls = integrator_reconstructor(D)

    def nm(v: float) -> float:
        return float(rad_to_nm(math.sqrt(max(v, 0.0)), lam))

    out: dict[str, dict[str, float]] = {}
    it = specs.items()
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(list(it), desc="stgpao evaluate", unit="prior")
    for name, spec in it:
        frames = evaluable_frames(ok, spec.lags, d, start, stop)
        if frames.size == 0:
            raise ValueError(
                f"no frame of {start}..{stop - 1} has the {max(spec.lags) + 1 + d} valid frames prior {name!r} needs"
            )
        predicted, expected = float(np.mean(spec.predicted_map)), float(np.mean(spec.truth_map))
        rec, per_slope = reconstructed_residuals(spec, slopes, frames, d, D, R_ls, fit)
        row: dict[str, float] = {}
        if truth_dm is not None:
            vmap, _ = dm_residual_variance(spec, slopes, truth_dm, fit, frames, d)
            measured = float(np.mean(vmap))
            row.update(measured_rad2=measured, measured_nm=nm(measured))
        row.update(
            measured_reconstructed_rad2=rec,
            measured_reconstructed_nm=nm(rec),
            predicted_rad2=predicted,
            predicted_nm=nm(predicted),
            expected_rad2=expected,
            expected_nm=nm(expected),
        )
        if truth_dm is None:
            row["slope_prediction_error_rad2_per_m2"] = per_slope - system.noise_variance
        row["frames"] = int(frames.size)
        out[name] = row
    return out


def residual_figure(path: Path, table: dict[str, dict[str, float]], truth: bool) -> str:
    """Bars of the measured error against the model's own and the expected error per predictor; the file name."""
    what = "measured (against the true DM)" if truth else "measured (least-squares reconstruction, noise included)"
    key = "measured_nm" if truth else "measured_reconstructed_nm"
    bars = {
        p: {
            what: v[key],
            "model's own posterior": v["predicted_nm"],
            "expected under the configured atmosphere": v["expected_nm"],
        }
        for p, v in table.items()
    }
    fig = residual_bars(bars, "Residual of the predicted frame on the telemetry, DM space")
    return save_figure(fig, path).name


_NOTE_COMMON = (
    "predicted = the model's own (posterior or exact hold) variance; expected = the error of the same "
    "reconstructor expected under the configuration's atmosphere; measured_reconstructed = frame and node "
    "average of the squared piston-free DM surface of the least-squares reconstruction of the slope "
    "prediction error (noise of the predicted frame included)"
)
_NOTE_TRUTH = (
    "measured = frame and node average of the DM-space residual against the true DM coefficients of the "
    "predicted frame; " + _NOTE_COMMON
)
_NOTE_NO_TRUTH = (
    "no true DM coefficients in the file: measured_reconstructed and the slope-space prediction error "
    "(minus the config's noise variance, DM fitting error included) are measured; " + _NOTE_COMMON
)


def run_evaluate(
    path: str | Path,
    config: str | Path,
    out: str | Path,
    frames: slice | None = None,
    progress: bool = True,
    overwrite: bool = False,
    command: str = "stgpao evaluate",
    wfs: str | None = None,
    allow_model_mismatch: bool = False,
) -> dict[str, Any]:
    """``stgpao evaluate``: write ``evaluate.json`` into ``out`` and return its content.

    ``out`` is owned by this run (:func:`stgpao.files.run_folder`) and touched
    only once the evaluation has succeeded.  The telemetry file's system and
    the configuration's must agree field by field
    (:func:`stgpao.system_match.check_same_system`: telescope, subaperture
    map, sensor, DM and frame period); ``allow_model_mismatch`` accepts a
    deliberately different sensor model or discretization
    (:data:`stgpao.system_match.MODEL_FIELDS`, a model-error study) and records
    the differing fields in ``settings.model_mismatch``.  Closed-loop
    pseudo-open-loop slopes are formed with the file's interaction matrix, or
    the file's own system, never the configuration's DM.
    """
    from ..config import load_config, model_settings, build_system
    from ..telemetry import pseudo_open_loop_slopes, read_telemetry

    from ..system_match import MODEL_FIELDS, check_same_system

    check_output_folder(out)  # before the work, not after it
    tel = read_telemetry(path, wfs=wfs)  # wfs: the sensor of an AOT file that holds several
    cfg = load_config(config)
    system = build_system(cfg)
    file_system = tel.system()
    mismatch = check_same_system(
        file_system,
        system,
        f"the telemetry {str(path)!r}",
        f"config {str(config)!r}",
        allow=MODEL_FIELDS if allow_model_mismatch else (),
        skip=("atmosphere.dt",),
    )
    if system.wfs().n_slopes != tel.n_slopes:
        raise ValueError(f"config {str(config)!r} has {system.wfs().n_slopes} slopes per frame but the telemetry {tel.n_slopes}")
    if not math.isclose(system.atmosphere.dt, tel.dt, rel_tol=1e-9):
        raise ValueError(f"config {str(config)!r} has atmosphere.dt = {system.atmosphere.dt!r} s but the telemetry {tel.dt!r} s")
    if tel.truth_dm is not None and tel.truth_dm.shape[1] != system.dm.n_actuators:
        raise ValueError(
            f"config {str(config)!r} has {system.dm.n_actuators} actuators but the telemetry's truth {tel.truth_dm.shape[1]}"
        )
    ms = model_settings(cfg)
    sl = slice(None) if frames is None else frames
    start, stop, step = sl.indices(tel.n_frames)
    if step != 1 or stop <= start:
        raise ValueError(f"frames {frames!r} select no contiguous frames of the {tel.n_frames} in the telemetry")
    slopes = pseudo_open_loop_slopes(tel, file_system)  # the file's DM (or its measured matrix), not the config's
    res: dict[str, Any] = {}
    res.update(evaluate_predictors(system, slopes, tel.truth_dm, ms["priors"], ms["lags"], ms["delay"], start, stop, progress))
    record: dict[str, Any] = dict(res)
    record_cfg = dict(res)
    if tel.truth is not None:
        ts = tel.truth_system()
        record["truth"] = evaluate_predictors(
            ts, slopes, tel.truth_dm, ms["priors"], ms["lags"], ms["delay"], start, stop, progress
        )
    record["settings"] = {
        "telemetry": str(path),
        "config": str(config),
        "frames": [start, stop],
        "lags": list(ms["lags"]),
        "delay": ms["delay"],
        "loop": tel.loop,
        "noise_variance_config_rad2_per_m2": system.noise_variance,
        "truth_dm": tel.truth_dm is not None,
        "model_mismatch": mismatch,
        "note": _NOTE_TRUTH if tel.truth_dm is not None else _NOTE_NO_TRUTH,
    }
    from ..files import run_folder, software_version

    record["version"] = software_version()
    with run_folder(out, record["settings"], overwrite=overwrite, command=command):
        record["figures"] = [residual_figure(Path(out) / "evaluate_residuals.png", record_cfg, tel.truth_dm is not None)]
        write_json(Path(out) / "evaluate.json", record)
    record["config_priors"] = record_cfg
    return record
