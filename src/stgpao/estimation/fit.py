"""Fit turbulence layers, r0, L0 and the slope noise to WFS telemetry.

Method (see ``docs/telemetry-fit.md``):

1. Empirical slope cross-covariance tables ``E_αβ(Δ, τ)`` at a set of frame
   lags (:mod:`stgpao.estimation.empirical`), kept per time block.
2. The model ``M = r0^(-5/3) Σ_l w_l T(·; v_l) + b_αβ(τ)``: single-layer
   tables :class:`~stgpao.estimation.model.LayerTables` of the system's own
   sensor model, plus one constant per lag and slope pair ``b_αβ(τ)``.  The
   constants absorb the sampling error of the few large-scale (tip/tilt-like)
   modes that a few seconds of telemetry hold, so ``r0`` and the winds come
   from the shape of the tables.  The zero-lag, zero-displacement entries of
   ``xx`` and ``yy`` (the only ones the white noise reaches) are left out.
3. Variable projection: for given velocities the layer amplitudes
   ``a_l = w_l r0^(-5/3) >= 0`` and the constants are a non-negative linear
   least-squares problem; :func:`scipy.optimize.least_squares` adjusts the
   velocities (and ``L0`` unless fixed) on the residual weighted by
   ``sqrt(pairs)``.  Measured and model tables are high-passed alike first
   (each minus its Gaussian smoothing over ``HIGHPASS_LENSLETS``): their smooth
   part is dominated by the sampling error of the few large-scale modes of a
   few seconds of telemetry, the winds are in the sharp peaks.
4. Layers are added one at a time (matching pursuit): the starting velocity
   of a new layer is read off the peak of the ``xx + yy`` residual map at
   one of the lags (``v = −Δ_peak d / τ``, the pattern moving toward ``−v``),
   the candidate that lowers the residual most is kept, then all layers are
   refitted.  Each fitted layer is also tried split into two along its
   direction (a merged slower + faster group).
5. ``layers="auto"``: the greedy sequence is fitted on the first half of the
   frames; for each ``K`` the FF-GP built from that fit (p = 5, delay 2, the
   telemetry's DM) predicts the slopes of each frame of the second half (its
   conditional mean), scored by the least-squares reconstruction of the
   prediction error on the DM (:class:`~.criterion.DMScore`: what the fit is for,
   measured where the DM acts, and proper: the truth minimises its expected
   value; in slope space the slope content the DM does not represent hides
   the differences).  ``K`` is the smallest within 0.1 % of the smallest error,
   and its layers (velocities, Cn² fractions) are the ones kept, less any
   under ``MIN_AUTO_SHARE`` of the Cn².  Without the
   system (:func:`fit_slopes` called with ``system=None``) the criterion is
   the slope-space prediction error, and the chosen K is refitted on all
   frames and refined on it (:func:`~.layers.refine_prediction`).
   Then weak fast layers, which the table residual hides under the slow
   layers' sampling error, are searched by the DM-space prediction error of
   the fitted frames and kept where the held-out error falls by more than
   1 % (:func:`~.criterion.fast_layer_search`); before and after each, a
   group whose removal lowers the held-out error by more than 1 % is dropped.
   Last, the velocities of the slow layers (less than a fifth of a pitch over
   the predictor's horizon: the long lags set them, the predictor barely sees
   them) are refined on the tables of all the fitted frames
   (:func:`~.problem.refine_slow`).
   r0 comes from the zero-lag slope structure function at small
   displacements (:func:`~.noise.r0_scale`, the differential slope variance of
   lenslet pairs as a DIMM reads it), which many small-scale samples fix,
   instead of the table amplitude, which the large-scale sampling error
   sways by ±20 % in 2 s.
6. Noise: the temporal structure function at zero displacement, mean of
   the two axes, ``d(τ) = ½ Σ_α [E_αα(0, 0) − E_αα(0, τ)] = σ² + D_turb(τ)``
   for ``τ = 1, 2, 3`` frames, fitted as ``σ² + Σ_l β_l D_l(τ)`` with the
   chosen layers' shapes and a free amplitude ``β_l >= 0`` per layer
   (:func:`~.noise.noise_from_tables`).  Per-slope variances on request.
7. Uncertainties (:mod:`stgpao.estimation.uncertainty`): block jackknife over
   the time blocks (its spread times a calibrated inflation) or a parametric
   bootstrap (replicas simulated from the fit), each refit warm-started from
   the fit; 1-σ.  The noise counts as estimated where it exceeds twice its
   1-σ, which includes a floor in proportion to the turbulence's one-frame
   decorrelation it is read against (:func:`~.noise.label_noise`).

The jobs live in their own modules: :mod:`.settings` (the options and their
checks), :mod:`.problem` (the table problem and its calibration),
:mod:`.noise` (noise and r0), :mod:`.layers` (choosing the layers),
:mod:`.uncertainty`, :mod:`.result` (the result types); this module runs them.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..checks import check_choice
from ..registration import fit_registration
from ..wfs import ShackHartmann
from .empirical import EmpiricalTables, empirical_tables
from .layers import LayerChoice, choose_layers, refine_prediction
from .model import LayerTables, Solution, direction_deg, summarise
from .noise import NOISE_MODEL_FLOOR, decorrelation, label_noise, noise_per_slope
from .problem import HIGHPASS_LENSLETS, MAX_SPEED, TableData, cropper
from .result import FitResult, FittedLayer
from .settings import FitOptions, FitPlan, check_settings, default_lags
from .uncertainty import INFLATION, UNCERTAINTY_METHODS, Replica, bootstrap, jackknife, layer_sigmas, sigma, spread

# HIGHPASS_LENSLETS and MAX_SPEED (now in .problem) stay importable from here, where they were defined
__all__ = [
    "FittedLayer",
    "FitResult",
    "FitOptions",
    "fit_telemetry",
    "fit_slopes",
    "default_lags",
    "HIGHPASS_LENSLETS",
    "MAX_SPEED",
]


def _fitted_layers(frac, vel, sigmas: list[tuple[float, float, float]]) -> list["FittedLayer"]:
    """The fitted layers, strongest first, with their 1-σ (:func:`~stgpao.estimation.uncertainty.layer_sigmas`)."""
    out_layers = [
        FittedLayer(
            cn2_fraction=float(frac[l]),
            speed_ms=float(np.hypot(*vel[l])),
            direction_deg=direction_deg(vel[l]),
            cn2_fraction_sigma=sigmas[l][0],
            speed_sigma_ms=sigmas[l][1],
            direction_sigma_deg=sigmas[l][2],
        )
        for l in range(len(frac))
    ]
    out_layers.sort(key=lambda x: -x.cn2_fraction)
    return out_layers


def _checked_slopes(slopes: NDArray[np.float64], wfs: ShackHartmann) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The slopes as float64 ``(T, n_slopes)`` and the valid (dropout-free) frames; a ``ValueError`` otherwise."""
    slopes = np.asarray(slopes, dtype=np.float64)
    if slopes.ndim != 2 or slopes.shape[1] != wfs.n_slopes:
        raise ValueError(f"slopes must be (T, {wfs.n_slopes}) for this sensor, got shape {slopes.shape}")
    ok = np.asarray(~np.isnan(slopes).any(axis=1), dtype=bool)
    if not ok.any():
        raise ValueError("the telemetry holds no valid frame: every frame is a dropout (NaN)")
    return slopes, ok


def _table_data(
    slopes: NDArray[np.float64], wfs: ShackHartmann, dt: float, plan: FitPlan, max_displacement: int | None
) -> tuple[TableData, EmpiricalTables]:
    """The empirical tables of all the fitted frames (per time block) and the :class:`~.problem.TableData`."""
    # only lenslets with the sensor's stationary stencil enter the tables (edge lenslets of the lit model
    # have their own); the noise weights of those lenslets convert their σ² to the mean over all slopes
    use = np.ones(wfs.n_lenslets, dtype=bool)
    use[np.asarray(getattr(wfs, "edge_lenslets", np.zeros(0, dtype=np.intp)), dtype=np.intp)] = False
    if not use.any():
        raise ValueError("the sensor has no lenslet with the stationary stencil to fit the tables on")
    weights = np.asarray(getattr(wfs, "noise_weights", np.ones(wfs.n_slopes)), dtype=float)
    noise_scale = 1.0 / float(np.mean(np.concatenate([weights[: wfs.n_lenslets][use], weights[wfs.n_lenslets :][use]])))
    emp = empirical_tables(slopes, wfs.telescope, plan.lags, dt, blocks=plan.blocks, use=use)
    if emp.frames_used < 2 * max(plan.lags):
        raise ValueError(
            f"only {emp.frames_used} valid frames (after {emp.dropouts} dropouts); the lags need {2 * max(plan.lags)}"
        )
    model = LayerTables(wfs, emp.lags, dt, max_displacement=max_displacement)
    crop = cropper(wfs.telescope.n_lenslets, model.D)
    data = TableData(
        model=model,
        measured=crop(emp.tables()),
        counts=crop(emp.counts()),
        lags=emp.lags,
        crop=crop,
        use=use,
        noise_scale=noise_scale,
        min_pairs=0.25 * float(emp.counts().max()),
    )
    return data, emp


def _switched_on(sol: Solution) -> Solution:
    """``sol`` less the layers the NNLS switched off; a ``ValueError`` if none is left."""
    keep = sol.a > 0
    if not keep.any():
        raise ValueError("the fit found no turbulence in the telemetry (all layer amplitudes are zero)")
    return Solution(sol.vel[keep], sol.a[keep], sol.L0, sol.cost)


def _provisional_config(
    sol: Solution, noise_variance: float, emp: EmpiricalTables, dt: float, wavelength: float, config: dict[str, Any]
) -> dict[str, dict[str, Any]]:
    """The validated configuration of the fit so far (its noise floored at 0 where it is not resolved): the
    bootstrap replicas' truth."""
    r0, frac, vel = summarise(sol)
    provisional = FitResult(
        layers=[FittedLayer(float(f), float(np.hypot(*v)), direction_deg(v)) for f, v in zip(frac, vel)],
        r0_m=float(r0),
        r0_sigma_m=math.nan,
        L0_m=float(sol.L0),
        L0_sigma_m=math.nan,
        noise_variance_rad2_per_m2=max(noise_variance, 1e-12),
        noise_sigma_rad2_per_m2=math.nan,
        frames_used=emp.frames_used,
        dropouts=emp.dropouts,
        criterion="",
        elapsed_s=0.0,
        dt=float(dt),
        wavelength_m=float(wavelength),
        config={k: dict(v) for k, v in config.items()},
        lags=emp.lags,
        measured=np.zeros(0),
        model=np.zeros(0),
        counts=np.zeros(0),
    )
    return provisional.to_config()


def _replicas(
    method: str,
    options: FitOptions,
    data: TableData,
    emp: EmpiricalTables,
    best: Solution,
    choice: LayerChoice,
    bootstrap_config: dict[str, dict[str, Any]] | None,
    valid: NDArray[np.bool_],
    bar,
) -> list[Replica]:
    """The jackknife blocks or the bootstrap replicas of the fit (:mod:`stgpao.estimation.uncertainty`)."""
    if method == "jackknife":
        return jackknife(data.model, emp, data.crop, best, choice.fit_L0, data.noise_scale, bar)
    assert bootstrap_config is not None
    return bootstrap(
        data, best, choice.fit_L0, bootstrap_config, valid, options.replicas, options.seed, choice.velocity_frames, bar
    )


def _model_tables_with_noise(choice: LayerChoice, best: Solution, data: TableData, noise: float) -> NDArray[np.float64]:
    """The fitted model tables, with the white noise on the zero-lag, zero-displacement xx and yy entries."""
    c = (data.measured.shape[-1] - 1) // 2
    model_tab = choice.problem.full_model(best.vel, best.a, best.L0, data.measured)
    i0 = int(np.nonzero(np.asarray(data.lags) == 0)[0][0])
    model_tab[i0, 0, c, c] += noise
    model_tab[i0, 3, c, c] += noise
    return model_tab


def _checked_method(uncertainty: str, options: FitOptions, config: dict[str, Any] | None) -> FitOptions:
    """The uncertainty method checked (and, for the bootstrap, its replicas, seed and the configuration it needs)."""
    check_choice("uncertainty", uncertainty, UNCERTAINTY_METHODS)
    if uncertainty != "bootstrap":
        return options
    replicas, seed = options.checked_replicas()
    if not config:
        raise ValueError(
            "uncertainty='bootstrap' simulates replicas of the telemetry: it needs config (the "
            "telemetry's telescope, wfs and dm sections)"
        )
    return FitOptions.from_keywords("fit_slopes", options, replicas=replicas, seed=seed)


def fit_slopes(
    slopes: NDArray[np.float64],
    wfs: ShackHartmann,
    dt: float,
    layers: "int | str" = "auto",
    fix: dict[str, float] | None = None,
    *,
    system=None,
    config: dict[str, Any] | None = None,
    uncertainty: str = "jackknife",
    progress: bool = True,
    **settings: Any,
) -> FitResult:
    """Fit open-loop (or pseudo-open-loop) slopes; see :func:`fit_telemetry` for the parameters.

    ``system`` (an :class:`~stgpao.system.AOSystem` with the telemetry's sensor and DM): when given, ``"auto"``
    chooses K on the held-out DM-space prediction error (:class:`~.criterion.DMScore`), decides whether ``L0`` is
    resolved, and the velocities stay those of the table fit; without it, on the slope-space prediction error,
    refined by :func:`~.layers.refine_prediction` when ``refine_prediction``.  ``config``: the telemetry's
    telescope, wfs and dm sections (recorded in the result; the bootstrap simulates from them).
    ``settings``: the fields of :class:`~.settings.FitOptions` (``lags``, ``blocks``, ``max_layers``,
    ``wavelength``, ``per_slope_noise``, ``max_displacement``, ``refine_prediction``, ``replicas``, ``seed``).
    """
    t0 = time.perf_counter()
    opts = FitOptions.from_keywords("fit_slopes", **settings)
    slopes, valid = _checked_slopes(slopes, wfs)
    plan = check_settings(fix, layers, opts, slopes.shape[0], wfs.telescope.pitch, dt)
    opts = _checked_method(uncertainty, opts, config)
    data, emp = _table_data(slopes, wfs, dt, plan, opts.max_displacement)
    from tqdm.auto import tqdm

    n_unc = plan.blocks if uncertainty == "jackknife" else opts.replicas
    bar = tqdm(total=(2 * plan.k_max if plan.auto else plan.k_max) + n_unc, desc="stgpao fit", unit="step") if progress else None
    selection: list[dict[str, Any]] = []
    choice = choose_layers(data, plan, slopes, wfs, dt, system, selection, bar)
    best = _switched_on(choice.best)
    calibrate = data.calibration()
    if opts.refine_prediction and system is None:
        best = _switched_on(refine_prediction(choice.problem, wfs, best, calibrate(best)[1], slopes, dt))
    # the noise of the chosen layers, and r0 from the zero-lag structure function at small displacements (the
    # Cn² fractions stay the table fit's)
    best, sigma2 = data.calibration(chosen=True)(best)
    # how far the noise moves with the turbulence's modelled shape: the chosen layers' shapes each with its own
    # amplitude, or their sum with one (a systematic error the replicas, drawn from the fit, cannot show)
    shape_error = abs(sigma2 - calibrate(best)[1])
    r0, frac, vel = summarise(best)
    boot_cfg = _provisional_config(best, sigma2, emp, dt, opts.wavelength, config or {}) if uncertainty == "bootstrap" else None
    reps = _replicas(uncertainty, opts, data, emp, best, choice, boot_cfg, valid, bar)
    if bar is not None:
        bar.close()
    method = uncertainty
    d1 = data.noise_scale * decorrelation(data.model, best)
    # the noise's replica part is the raw spread: its calibration is the model floor (noise.NOISE_MODEL_FLOOR)
    terms = {
        "replicas": spread([r.noise_variance for r in reps], method),
        "shape": shape_error,
        "model_floor": NOISE_MODEL_FLOOR * d1,
    }
    noise_value, noise_sigma, noise_note = label_noise(sigma2, terms)
    return FitResult(
        layers=_fitted_layers(frac, vel, layer_sigmas(frac, vel, reps, method)),
        r0_m=float(r0),
        r0_sigma_m=sigma([r.r0_m for r in reps], method),
        L0_m=float(best.L0),
        L0_sigma_m=sigma([r.L0_m for r in reps], method) if choice.fit_L0 else math.nan,
        L0_fixed=not choice.fit_L0,
        L0_note=choice.L0_note,
        noise_variance_rad2_per_m2=noise_value,
        noise_sigma_rad2_per_m2=noise_sigma,
        noise_note=noise_note,
        noise_estimate_rad2_per_m2=float(sigma2),
        noise_decorrelation_rad2_per_m2=float(d1),
        noise_sigma_terms=terms,
        uncertainty_inflation=INFLATION[method],
        frames_used=emp.frames_used,
        dropouts=emp.dropouts,
        criterion=choice.criterion,
        elapsed_s=time.perf_counter() - t0,
        dt=float(dt),
        wavelength_m=float(opts.wavelength),
        config={k: dict(v) for k, v in (config or {}).items()},
        lags=emp.lags,
        measured=data.measured,
        model=_model_tables_with_noise(choice, best, data, noise_value / data.noise_scale),
        counts=data.counts,
        selection=selection,
        noise_per_slope=noise_per_slope(slopes, noise_value) if opts.per_slope_noise else None,
        uncertainty=method,
    )


def _registered_slopes(tel):
    """The telemetry with its fitted DM registration, its system, and its pseudo-open-loop slopes in the model's units.

    When the file holds a measured interaction matrix, the DM registration and the sensor gain are fitted on it
    first (:mod:`stgpao.registration`), the registration enters the telemetry's ``[dm]`` configuration, and the
    slopes are divided by the gains (the slope variance alone cannot tell r0 from a gain).  Otherwise the
    registration is ``None`` and the slopes are the file's pseudo-open-loop slopes.
    """
    from ..telemetry import Telemetry, pseudo_open_loop_slopes, system_from_telemetry
    from ..telemetry.pseudo_open_loop import file_interaction_matrix

    if not isinstance(tel, Telemetry):
        raise ValueError(f"tel must be a stgpao.telemetry.Telemetry, got {type(tel).__name__}")
    system = system_from_telemetry(tel)
    registration = None
    measured = file_interaction_matrix(tel)
    if measured is not None:
        registration = fit_registration(measured, system)
        dm = {**tel.config["dm"], **registration.registration.to_config()}
        tel = dataclasses.replace(tel, config={**tel.config, "dm": dm})
        system = system_from_telemetry(tel)
    slopes = pseudo_open_loop_slopes(tel, system)
    if registration is not None:
        slopes = registration.correct_slopes(slopes)
    return tel, system, slopes, registration


def fit_telemetry(
    tel,
    layers: "int | str" = "auto",
    fix: dict[str, float] | None = None,
    frames: "slice | None" = None,
    *,
    uncertainty: str = "jackknife",
    progress: bool = True,
    options: FitOptions | None = None,
    **settings: Any,
) -> FitResult:
    """Estimate r0, L0, the slope noise and frozen-flow layers from WFS telemetry.

    Parameters
    ----------
    tel : stgpao.telemetry.Telemetry
        Open- or closed-loop telemetry; closed loop is fitted on
        pseudo-open-loop slopes (:func:`stgpao.telemetry.pseudo_open_loop_slopes`).
        The ``truth`` group, if any, is never read.  When the file holds a
        measured interaction matrix, the DM registration and the per-axis
        sensor gain are fitted on it first
        (:func:`stgpao.registration.fit_registration`; ``FitResult.registration``,
        ``fit.json`` keys ``dm_misregistration`` and ``wfs_gain``): the fitted
        registration enters the result's configuration (``[dm]`` keys) and the
        pseudo-open-loop slopes, formed with the file's matrix, are divided by
        the gains before the turbulence is fitted (the fitted r0 and noise are
        those of the sensor model's units).
    layers : "auto" or int
        Number of layers ``K``, or ``"auto"``: chosen among ``1..max_layers``
        by the held-out DM-space prediction error of the FF-GP built from
        each (module notes).
    fix : dict or None
        Parameters held fixed, e.g. ``{"L0": 20.0}`` (m); ``{}`` fits ``L0``.  Default ``None``: ``L0`` is
        fitted where the telemetry resolves it — where a fitted ``L0`` lowers the held-out DM-space
        prediction error by more than 1 % (``layers="auto"``) — and held at 20 m otherwise;
        ``FitResult.L0_fixed`` and ``L0_note`` say which.
    frames : slice, optional
        The frames to use (e.g. ``slice(0, 1000)``); default all.
    uncertainty : "jackknife" or "bootstrap"
        How the 1-σ are found (:mod:`stgpao.estimation.uncertainty`): the
        block jackknife (default; fast; its spread times the calibrated
        :data:`~stgpao.estimation.uncertainty.INFLATION`, since the blocks share
        the slow layers' large-scale modes) or a parametric bootstrap of
        ``replicas`` telemetry records simulated from the fit (the whole
        sampling error; one simulation and one table fit per replica).
    progress : bool
        tqdm progress bar.
    options : FitOptions, optional
        The further settings below as one object; keywords replace its fields.

    Other Parameters
    ----------------
    lags : sequence of int, optional
        Frame lags of the tables (must include 0–3); default
        :func:`default_lags` (up to the lag where 1 m/s moves two pitches,
        at most a quarter of the frames).
    blocks : int
        Time blocks for the jackknife uncertainties (>= 2; default 5).
    max_layers : int
        Largest ``K`` tried by ``"auto"`` (default 6).
    wavelength : float
        Wavelength (m) the slopes' phase is expressed at, where ``r0`` is quoted (default 500 nm).
    per_slope_noise : bool
        Also estimate a noise variance per slope.
    max_displacement : int or None
        Fit the tables out to this lenslet displacement (default 15; ``None``:
        all). Larger displacements hold few pairs and little of the wind; the
        cost of the model tables goes as its square.
    replicas : int
        Bootstrap replicas (>= 2; default 10).
    seed : int
        The seed of the bootstrap's simulations (default 0).

    Returns
    -------
    FitResult
        The estimates do not depend on ``uncertainty``; ``FitResult.uncertainty`` records the method.
    """
    tel, system, slopes, registration = _registered_slopes(tel)
    if frames is not None:
        if not isinstance(frames, slice):
            raise ValueError(f"frames must be a slice of frame indices, got {frames!r}")
        slopes = slopes[frames]
        if slopes.shape[0] == 0:
            raise ValueError(f"frames {frames!r} select no frame of the {tel.n_frames} in the telemetry")
    opts = FitOptions.from_keywords("fit_telemetry", options, **settings)
    result = fit_slopes(
        slopes,
        system.wfs(),
        tel.dt,
        layers=layers,
        fix=fix,
        system=system,
        config=tel.config,
        uncertainty=uncertainty,
        progress=progress,
        **opts.keywords(),
    )
    result.registration = registration
    return result
