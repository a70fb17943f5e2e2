"""Choosing the layers of the telemetry fit: how many velocity groups, where, and whether L0 is resolved.

Method steps 4–6 of ``docs/telemetry-fit.md``: layers are added one at a time at peaks of the table residual
(matching pursuit, each fitted layer also tried split in two); with ``layers="auto"`` the number ``K`` is
chosen on held-out frames by the prediction error of the FF-GP built from each fit (:mod:`.criterion`), weak
fast layers are searched, and ``L0`` is fitted where that held-out error resolves it (:func:`resolve_L0`).
:func:`choose_layers` runs it all and returns a :class:`LayerChoice`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

from ..wfs import ShackHartmann
from .criterion import (
    DM_DELAY,
    DM_LAGS,
    FAST_GAIN,
    FAST_ROUNDS,
    HELDOUT_DELAY,
    HELDOUT_PAST,
    MIN_AUTO_SHARE,
    DMScore,
    fast_layer_search,
    heldout_error,
    prediction_errors,
)
from .empirical import empirical_tables
from .model import Solution, direction_deg, summarise
from .problem import (
    FINAL_NFEV,
    GREEDY_NFEV,
    MAX_SPEED,
    SLOW_REFIT_PITCHES,
    Calibration,
    TableData,
    TableProblem,
    refine_slow,
    refine_velocities,
    slow_layers,
)
from .settings import FitPlan

__all__ = ["LayerChoice", "choose_layers", "refine_prediction", "resolve_L0", "L0_GAIN", "L0_RANGE"]

#: Relative fall of the held-out criterion a fitted L0 must bring to replace the held one (as a fast layer).
L0_GAIN = 0.01
#: Range (m) of the outer scale the fit considers.
L0_RANGE = (2.0, 1000.0)
#: Held-out errors closer than this (relative) to the best count as equal; the smallest such K wins.
_HELDOUT_TOLERANCE = 1e-3
#: Layers slower than this many pitches per predictor horizon keep their table velocity in the refinement.
_SLOW_PITCHES = 0.05
#: Iterations of the prediction-error refinement of the velocities (each costs 2K + 1 predictor builds).
_PREDICTION_NFEV = 5


def _candidates(
    prob: TableProblem,
    measured: NDArray[np.float64],
    vel: NDArray[np.float64],
    a: NDArray[np.float64],
    L0: float,
    counts: NDArray[np.float64],
    pitch: float,
    dt: float,
    per_lag: int = 3,
) -> list[NDArray[np.float64]]:
    """Starting velocities for a new layer: the highest local maxima of the xx + yy residual map at each lag >= 1.

    Several peaks per lag, so that a layer the residual of the slow ones hides at the centre is proposed too.
    """
    from scipy.ndimage import maximum_filter

    resid = prob.residual_maps(vel, a, L0, measured)
    L, _, W, _ = measured.shape
    N = (W + 1) // 2
    out = []
    for k, tau in enumerate(prob.model.lags):
        if tau == 0:
            continue
        ok = counts[k] >= max(counts[k].max() * 0.25, 1)
        m = np.where(ok, resid[k, 0] + resid[k, 3], -np.inf)
        peaks = np.argwhere((m == maximum_filter(m, size=3, mode="constant", cval=-np.inf)) & np.isfinite(m) & (m > 0))
        peaks = sorted(peaks.tolist(), key=lambda q: -m[q[0], q[1]])[:per_lag]
        for iy, ix in peaks:
            dy = dx = 0.0
            if 0 < iy < W - 1 and np.isfinite(m[iy - 1, ix]) and np.isfinite(m[iy + 1, ix]):
                den = m[iy - 1, ix] - 2 * m[iy, ix] + m[iy + 1, ix]
                dy = 0.5 * (m[iy - 1, ix] - m[iy + 1, ix]) / den if den < 0 else 0.0
            if 0 < ix < W - 1 and np.isfinite(m[iy, ix - 1]) and np.isfinite(m[iy, ix + 1]):
                den = m[iy, ix - 1] - 2 * m[iy, ix] + m[iy, ix + 1]
                dx = 0.5 * (m[iy, ix - 1] - m[iy, ix + 1]) / den if den < 0 else 0.0
            shift = np.array([ix - (N - 1) + np.clip(dx, -0.5, 0.5), iy - (N - 1) + np.clip(dy, -0.5, 0.5)])
            v = -shift * pitch / (tau * dt)
            if np.hypot(*v) < MAX_SPEED:
                out.append(v)
    if not out:
        out.append(np.zeros(2))
    # peaks of different lags often give the same velocity: keep one of those within _CANDIDATE_MERGE m/s
    kept: list[NDArray[np.float64]] = []
    for v in out:
        if all(np.hypot(*(v - u)) > _CANDIDATE_MERGE for u in kept):
            kept.append(v)
    return kept


#: Candidate velocities closer than this (m/s) are one candidate.
_CANDIDATE_MERGE = 0.1


#: Speed factors of the two halves of a split layer (same direction): a velocity group that has merged a
#: slower and a faster layer is split into one slower and one faster than it.
_SPLIT_FACTORS = ((0.55, 1.3), (0.8, 1.6), (0.3, 1.1))


def _split_trials(vel: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    """Trial velocity sets with one fitted layer replaced by two along its direction (``_SPLIT_FACTORS``)."""
    out = []
    for j in range(len(vel)):
        rest = np.delete(vel, j, axis=0)
        for lo, hi in _SPLIT_FACTORS:
            out.append(np.vstack([rest, lo * vel[j], hi * vel[j]]))
    return out


def _greedy_step(
    prob: TableProblem, measured, counts, vel, a, L0: float, fit_L0: bool, pitch: float, dt: float, max_nfev: int
) -> Solution:
    """Add one layer at the best residual-peak candidate, then refit all layers."""
    best = None
    trials = [np.vstack([vel, c]) for c in _candidates(prob, measured, vel, a, L0, counts, pitch, dt)]
    trials += _split_trials(vel)
    for trial in trials:
        cst = prob.cost(trial, L0)
        if best is None or cst < best[0]:
            best = (cst, trial)
    assert best is not None
    vel, L0 = refine_velocities(prob, best[1], L0, fit_L0, max_nfev)
    a, r, _ = prob.solve(vel, L0)
    return Solution(vel.copy(), a.copy(), L0, float(np.sum(r**2)))


def _greedy(
    prob: TableProblem,
    measured,
    counts,
    k_max: int,
    L0: float,
    fit_L0: bool,
    pitch: float,
    dt: float,
    max_nfev: int,
    progress=None,
) -> list[Solution]:
    vel, a = np.zeros((0, 2)), np.zeros(0)
    sols = []
    for _ in range(k_max):
        sol = _greedy_step(prob, measured, counts, vel, a, L0, fit_L0, pitch, dt, max_nfev)
        vel, a, L0 = sol.vel, sol.a, sol.L0
        sols.append(sol)
        if progress is not None:
            progress.update(1)
    return sols


def refine_prediction(
    prob: TableProblem, wfs: ShackHartmann, sol: Solution, noise_variance: float, slopes: NDArray[np.float64], dt: float
) -> Solution:
    """Refine the velocities on the slope-prediction error of the fitted frames (amplitudes from the tables).

    The table fit's velocities are biased where the sampling error of a few seconds of tables is correlated
    (weak or merged layers, low S/N); the mean squared error of the FF-GP prediction of frame ``t + 2`` from
    ``t, t − 1`` over the same frames measures what the fit is for.  For each trial velocity set the layer
    amplitudes (Cn², r0) stay those of the table fit (non-negative least squares at those velocities).
    The velocities are adjusted on the first half of the frames and kept only where they also lower the
    prediction error of the second half, and keep every layer.
    """
    half = slopes.shape[0] // 2
    # layers that move less than _SLOW_PITCHES of a pitch over the predictor's horizon keep the table velocity:
    # the prediction barely sees their motion, the long lags of the tables do
    free = ~slow_layers(sol.vel, wfs.telescope.pitch, dt, HELDOUT_DELAY + HELDOUT_PAST - 1, _SLOW_PITCHES)
    if not free.any():
        return sol

    def full_vel(x):
        v = sol.vel.copy()
        v[free] = x.reshape(-1, 2)
        return v

    def fun(x, part=slice(0, half), start=0):
        v = full_vel(x)
        a, _, _ = prob.solve(v, sol.L0)
        if not np.any(a > 0):
            return np.full(slopes.shape[1], 1e6)
        err = prediction_errors(wfs, Solution(v, a, sol.L0, 0.0), noise_variance, slopes[part], start, dt)
        return err.ravel() / math.sqrt(max(err.size, 1))

    x0 = np.clip(sol.vel[free].ravel(), -0.999 * MAX_SPEED, 0.999 * MAX_SPEED)
    res = least_squares(
        fun,
        x0,
        method="trf",
        bounds=(-MAX_SPEED, MAX_SPEED),
        x_scale=1.0,
        diff_step=1e-3,
        max_nfev=_PREDICTION_NFEV,
        xtol=1e-3,
        ftol=1e-6,
    )
    v = full_vel(res.x)
    a, r, _ = prob.solve(v, sol.L0)
    check = slice(max(half - HELDOUT_PAST - HELDOUT_DELAY, 0), None)
    before = float(np.sum(fun(x0, check, HELDOUT_PAST + HELDOUT_DELAY) ** 2))
    after = float(np.sum(fun(res.x, check, HELDOUT_PAST + HELDOUT_DELAY) ** 2))
    if not after < before or not np.all(a > 0):
        # no held-out gain, or it merged layers the tables and the choice of K keep apart: keep the table fit
        return sol
    return Solution(v, a, sol.L0, float(np.sum(r**2)))


def _heldout_candidates(
    data: TableData,
    plan: FitPlan,
    slopes: NDArray[np.float64],
    wfs: ShackHartmann,
    dt: float,
    split: int,
    selection: list,
    bar,
    dm_score: "DMScore | None" = None,
) -> tuple[list[Solution], list[float], TableProblem, Calibration]:
    """Fits of K = 1, 2, ... layers on frames ``0..split-1`` and their held-out FF-GP prediction errors; also the
    training problem and its :class:`~.problem.Calibration`.

    Appends one record per K to ``selection``; stops two steps past the best.
    """
    pitch = wfs.telescope.pitch
    half_emp = empirical_tables(slopes[:split], wfs.telescope, plan.lags, dt, blocks=1, use=data.use)
    train_meas, train_counts = data.crop(half_emp.tables()), data.crop(half_emp.counts())
    train = TableProblem(data.model, train_meas, train_counts, 0.25 * float(train_counts.max()))
    calibrate = Calibration(data.model, train_meas, train_counts, half_emp.lags, data.noise_scale)
    scores: list[float] = []
    sols: list[Solution] = []
    vel0, a0, L0k = np.zeros((0, 2)), np.zeros(0), plan.L0
    for K in range(1, plan.k_max + 1):
        sol = _greedy_step(train, train_meas, train_counts, vel0, a0, L0k, bool(plan.fit_L0), pitch, dt, GREEDY_NFEV)
        vel0, a0, L0k = sol.vel, sol.a, sol.L0
        sols.append(sol)
        sol, nv = calibrate(sol)
        if dm_score is not None:
            scores.append(dm_score.error(sol, nv, split, slopes.shape[0]))
        else:
            scores.append(heldout_error(wfs, sol, nv, slopes, split, dt))
        r0k, fr, _ = summarise(sol)
        selection.append(
            {
                "K": K,
                ("heldout_dm_prediction_error_rad2" if dm_score is not None else "heldout_prediction_error_rad2_per_m2"): scores[
                    -1
                ],
                "train_table_residual": sol.cost,
                "r0_m": r0k,
                "layers": [
                    {"cn2_fraction": float(f), "speed_ms": float(np.hypot(*v)), "direction_deg": direction_deg(v)}
                    for f, v in zip(fr, sol.vel)
                ],
            }
        )
        if bar is not None:
            bar.update(2)
        if K >= 3 and scores[-1] > min(scores) and scores[-2] > min(scores):
            break  # two steps past the best: stop
    return sols, scores, train, calibrate


def _prune(prob: TableProblem, vel: NDArray[np.float64], L0: float) -> Solution:
    """The amplitudes for ``vel``, with the layers under ``MIN_AUTO_SHARE`` of the Cn² dropped (the rest re-solved)."""
    a, r, _ = prob.solve(vel, L0)
    share = np.maximum(a, 0) / max(float(np.maximum(a, 0).sum()), 1e-300)
    if np.any(share < MIN_AUTO_SHARE) and np.any(share >= MIN_AUTO_SHARE):
        vel = vel[share >= MIN_AUTO_SHARE]
        a, r, _ = prob.solve(vel, L0)
    return Solution(vel, a, L0, float(np.sum(r**2)))


def resolve_L0(
    train: TableProblem, calibrate: Calibration, sol: Solution, dm_score: DMScore, split: int, T: int, selection: list
) -> tuple[Solution, bool, str]:
    """Fit L0 where the telemetry resolves it: the held-out criterion decides.

    ``L0`` is fitted to the training tables (``train``) with the chosen velocities and Cn² fractions held
    (bounded scalar minimisation of the table residual over ``log L0`` in :data:`L0_RANGE`); it replaces the
    held ``sol.L0`` only if the held-out DM-space prediction error (frames ``split..T-1``, the one K was chosen
    on, r0 and noise recalibrated at that L0) falls by more than :data:`L0_GAIN`.  Returns the solution,
    whether L0 was fitted, and a note; ``selection`` gains one record.
    """
    from scipy.optimize import minimize_scalar

    def heldout(s: Solution) -> float:
        scaled, nv = calibrate(s)
        return dm_score.error(scaled, nv, split, T)

    res = minimize_scalar(
        lambda x: train.cost(sol.vel, math.exp(x)),
        bounds=tuple(math.log(v) for v in L0_RANGE),
        method="bounded",
        options={"xatol": 0.05},
    )
    L0_fit = float(math.exp(res.x))
    trial = Solution(sol.vel, sol.a, L0_fit, sol.cost)
    h_held, h_fit = heldout(sol), heldout(trial)
    kept = bool(h_fit < h_held * (1 - L0_GAIN))
    selection.append(
        {
            "L0_test": len(selection),
            "L0_held_m": float(sol.L0),
            "L0_fitted_m": L0_fit,
            "heldout_held": h_held,
            "heldout_fitted": h_fit,
            "kept": kept,
        }
    )
    change = 100 * (h_fit / h_held - 1)
    if kept:
        return (
            trial,
            True,
            (
                f"fitted: L0 {L0_fit:.3g} m lowers the held-out error by {-change:.2g} % against "
                f"{sol.L0:g} m (more than {100 * L0_GAIN:g} %)"
            ),
        )
    return (
        sol,
        False,
        (
            f"held, not fitted: the tables' L0 ({L0_fit:.3g} m) changes the held-out error by "
            f"{change:+.2g} % against {sol.L0:g} m (a fitted L0 must lower it by more than {100 * L0_GAIN:g} %)"
        ),
    )


@dataclass
class LayerChoice:
    """The layers :func:`choose_layers` chose.

    Attributes
    ----------
    best : Solution
        Velocities, amplitudes (before r0 and noise are calibrated) and L0.
    problem : TableProblem
        The table problem on all the fitted frames.
    criterion : str
        How the number of layers was chosen.
    velocity_frames : slice
        The frames the velocities and Cn² fractions were fitted on.
    fit_L0 : bool
        Whether L0 was fitted (else held); ``L0_note`` says why.
    L0_note : str
    """

    best: Solution
    problem: TableProblem
    criterion: str
    velocity_frames: slice
    fit_L0: bool
    L0_note: str


def _criterion_text(dm: bool, split: int, T: int, n_scores: int, K: int) -> str:
    """The ``FitResult.criterion`` of ``layers="auto"``."""
    if dm:
        what = (
            f"held-out DM-space prediction: layers fitted on frames 0..{split - 1}, K (of 1..{n_scores}) "
            f"minimising the mean squared DM surface of the least-squares reconstruction of the error of the FF-GP "
            f"slope prediction of frame t+{DM_DELAY} from frames t..t-{len(DM_LAGS) - 1}"
        )
    else:
        what = (
            f"held-out slope prediction: layers fitted on frames 0..{split - 1}, K (of 1..{n_scores}) minimising "
            f"the mean squared error of the FF-GP prediction of frame t+{HELDOUT_DELAY} from frames "
            f"t..t-{HELDOUT_PAST - 1}"
        )
    criterion = (
        f"{what} over frames {split}..{T - 1}; the smallest K within {100 * _HELDOUT_TOLERANCE:g} % of the best "
        f"(K = {K}), less layers under {100 * MIN_AUTO_SHARE:g} % of the Cn²"
    )
    if dm:
        criterion += (
            f"; then up to {FAST_ROUNDS} weak fast layers, each kept where it lowers that held-out error "
            f"by more than {100 * FAST_GAIN:g} % (fast-layer search), before and after each less any "
            f"group whose removal lowers it by as much; the velocities of layers that move less than "
            f"{SLOW_REFIT_PITCHES:g} pitch over the predictor's horizon refined on all frames"
        )
    return criterion


def _auto_layers(
    data: TableData, plan: FitPlan, slopes: NDArray[np.float64], wfs: ShackHartmann, dt: float, system, selection: list, bar
) -> LayerChoice:
    """``layers="auto"``: K chosen on the held-out half (see :func:`choose_layers`)."""
    T = slopes.shape[0]
    split = T // 2
    fit_L0 = bool(plan.fit_L0)
    L0_note = _L0_note(plan)
    dm_score = DMScore(system, slopes) if system is not None else None
    sols, scores, train, calibrate = _heldout_candidates(data, plan, slopes, wfs, dt, split, selection, bar, dm_score)
    # the smallest K within 0.1 % of the best held-out error (smaller differences are not resolved)
    K = int(np.nonzero(np.asarray(scores) <= min(scores) * (1 + _HELDOUT_TOLERANCE))[0][0]) + 1
    criterion = _criterion_text(dm_score is not None, split, T, len(scores), K)
    full = data.problem()
    start = sols[K - 1]
    if dm_score is not None:
        # the layers the held-out DM-space error validated: velocities, L0 and Cn² fractions of the fit on the
        # first half (a refit to all frames moved the paper's merged groups and cost the predictor up to 8 %),
        # less any group under MIN_AUTO_SHARE of the Cn² (a by-product of the greedy search more often than
        # turbulence; a spurious fast one costs the predictor); r0 and the noise from all frames below
        best = fast_layer_search(calibrate, _prune(train, start.vel, start.L0), dm_score, split, T, selection)
        if plan.fit_L0 is None:
            best, fit_L0, L0_note = resolve_L0(train, calibrate, best, dm_score, split, T, selection)
        best = refine_slow(full, best, wfs.telescope.pitch, dt)
        velocity_frames = slice(0, split)
    else:
        vel, L0f = refine_velocities(full, start.vel, start.L0, fit_L0, FINAL_NFEV)
        best = _prune(full, vel, L0f)
        velocity_frames = slice(None)
    if bar is not None:
        bar.update(2 * (plan.k_max - len(scores)))
    return LayerChoice(best, full, criterion, velocity_frames, fit_L0, L0_note)


def _L0_note(plan: FitPlan) -> str:
    """Why L0 is held or fitted, before the held-out criterion has had its say."""
    if plan.fit_L0 is None:
        return "held, not fitted (the held-out DM-space criterion, which decides, needs layers='auto' and the system)"
    return "fitted (fix={} asks for it)" if plan.fit_L0 else f"held, not fitted (fix L0 = {plan.L0:g} m)"


def choose_layers(
    data: TableData, plan: FitPlan, slopes: NDArray[np.float64], wfs: ShackHartmann, dt: float, system, selection: list, bar=None
) -> LayerChoice:
    """The layers of the fit: K chosen on held-out frames (``plan.auto``) or K fixed.

    ``plan.fit_L0`` ``None``: L0 decided by :func:`resolve_L0` where the held-out DM-space criterion is available
    (``system`` given), else held.  ``selection`` gains one record per candidate K (and per round of the
    fast-layer search and the L0 test); ``bar`` (tqdm) advances by the steps of the search.
    """
    if plan.auto:
        return _auto_layers(data, plan, slopes, wfs, dt, system, selection, bar)
    fit_L0 = bool(plan.fit_L0)
    pitch = wfs.telescope.pitch
    full = data.problem()
    sols = _greedy(full, data.measured, data.counts, plan.k_max, plan.L0, fit_L0, pitch, dt, GREEDY_NFEV, bar)
    vel, L0f = refine_velocities(full, sols[-1].vel, sols[-1].L0, fit_L0, FINAL_NFEV)
    a, r, _ = full.solve(vel, L0f)
    best = Solution(vel, a, L0f, float(np.sum(r**2)))
    return LayerChoice(best, full, f"fixed: K = {plan.k_max} layers as requested", slice(None), fit_L0, _L0_note(plan))
