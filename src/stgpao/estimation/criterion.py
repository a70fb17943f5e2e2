"""The fit's held-out criterion and its search for weak fast layers.

Both score a candidate fit (:class:`~stgpao.estimation.model.Solution`) by what it is for: the FF-GP
built from it predicts frames of the telemetry (their conditional mean under the fitted layers and
noise) and its error is measured where the DM acts (:class:`DMScore`, proper: the true atmosphere
minimises its expected value).  :func:`fast_layer_search` uses it to add weak fast layers, which the
table residual of a few seconds of telemetry hides under the slow layers' sampling error (see
``docs/telemetry-fit.md``, method steps 5 and 6).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from ..wfs import ShackHartmann
from .model import Solution, direction_deg, summarise

__all__ = [
    "HELDOUT_DELAY",
    "HELDOUT_PAST",
    "DM_LAGS",
    "DM_DELAY",
    "MIN_AUTO_SHARE",
    "FAST_ROUNDS",
    "FAST_GAIN",
    "DMScore",
    "prediction_errors",
    "heldout_error",
    "fast_layer_search",
]

#: Held-out criterion without the system: predict frame t + 2 (``HELDOUT_DELAY``) from frames t, t−1
#: (``HELDOUT_PAST`` frames; the FF-GP in slope space).
HELDOUT_DELAY = 2
HELDOUT_PAST = 2
#: Smallest noise variance of the selection predictor, relative to the slope variance (S/N 100).
_HELDOUT_MIN_NOISE = 1e-4


def _turbulence_covariance(wfs: ShackHartmann, sol: Solution, times: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    """The fitted layers' slope covariance of frames at ``times`` (s), ``(2pM, 2pM)`` without noise, and the
    mean slope variance (rad²/m²)."""
    from ..covariance import CovarianceTables
    from ..kernels import FrozenFlowKernel

    r0, frac, vel = summarise(sol)
    keep = frac > 0
    kern = FrozenFlowKernel(r0=r0, L0=[sol.L0] * int(keep.sum()), weights=frac[keep], velocities=vel[keep])
    tabs = CovarianceTables(wfs, kern)
    return tabs.data_covariance(times, 0.0, lower_only=False), tabs.slope_variance()


def _noise_covariance(wfs: ShackHartmann, noise_variance: float, slope_variance: float, frames: int) -> NDArray[np.float64]:
    """Diagonal of the selection predictor's noise over ``frames`` frames: the sensor's noise model at
    ``noise_variance``, never below :data:`_HELDOUT_MIN_NOISE` of ``slope_variance`` (a noise estimate near zero,
    unresolved at high S/N, would make it interpolate the noise)."""
    nv = max(noise_variance, _HELDOUT_MIN_NOISE * slope_variance)
    return np.tile(nv * np.asarray(wfs.noise_weights, dtype=float), frames)


def _prediction_times(past: int, delay: int, dt: float) -> NDArray[np.float64]:
    return np.array([delay] + [-l for l in range(past)], dtype=float) * dt


def prediction_errors(
    wfs: ShackHartmann,
    sol: Solution,
    noise_variance: float,
    slopes: NDArray[np.float64],
    start: int,
    dt: float,
    past: int = HELDOUT_PAST,
    delay: int = HELDOUT_DELAY,
    covariance: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """Errors ``(frames, n_slopes)`` (rad/m) of the FF-GP slope prediction built from ``sol`` on frames >= ``start``.

    The prediction is ``E[s(t + delay) | s(t), …, s(t − past + 1)]`` under the fitted frozen-flow layers and
    noise; frames whose window holds a dropout are skipped.  ``covariance``: the data covariance of frames
    ``t + delay, t, …, t − past + 1`` (with noise) to use instead of the one of ``sol`` and ``noise_variance``.
    """
    from scipy.linalg import cho_factor, cho_solve

    from ..lags import evaluable_frames, stack_history

    if covariance is None:
        C, sv = _turbulence_covariance(wfs, sol, _prediction_times(past, delay, dt))
        C[np.diag_indices_from(C)] += _noise_covariance(wfs, noise_variance, sv, past + 1)
    else:
        C = covariance
    n = wfs.n_slopes
    cho = cho_factor(C[n:, n:], lower=True)
    R = cho_solve(cho, C[n:, :n]).T  # (n, pn): E[w(t+d) | w(t), w(t−1), …]
    lags = tuple(range(past))
    # latest frames t >= start (their past frames may reach back before it)
    t = evaluable_frames(~np.isnan(slopes).any(axis=1), lags, delay, max(start - past + 1, 0), slopes.shape[0])
    if t.size == 0:
        return np.zeros((0, n))
    return slopes[t + delay] - stack_history(slopes, lags, t) @ R.T


def heldout_error(
    wfs: ShackHartmann, sol: Solution, noise_variance: float, slopes: NDArray[np.float64], split: int, dt: float
) -> float:
    """Mean squared error (rad²/m² per slope) of the FF-GP slope prediction built from ``sol`` on frames >= ``split``."""
    err = prediction_errors(wfs, sol, noise_variance, slopes, split, dt)
    return float(np.mean(err**2)) if err.size else math.inf


#: Past frames and delay of the DM-space selection predictor (the configuration default: p = 5, delay 2).
DM_LAGS = (0, 1, 2, 3, 4)
DM_DELAY = 2


class DMScore:
    """Held-out DM-space prediction error of the FF-GP built from a fit: what the fit is for.

    A candidate fit's FF-GP predicts the slopes of frame ``k + d`` from frames ``k, …, k − p + 1``
    (:data:`DM_LAGS`, delay :data:`DM_DELAY`: the configuration default) as their conditional mean under
    the fitted layers and noise; the score is the mean squared piston-free DM surface of the least-squares
    reconstruction (:func:`stgpao.telemetry.simulate.integrator_reconstructor` of the interaction matrix) of
    the prediction error.  The target — the reconstruction of frame ``k + d``'s own slopes — is predicted by
    its conditional mean, so the true atmosphere and noise minimise the expected score: a proper criterion
    in the space the DM represents.  (Comparing the FF-GP's *DM-coefficient* prediction with that
    reconstruction is not: the reconstruction's aliasing of the unrepresented slope content is frozen flow
    too, and spurious layers that help predict it scored up to 18 % better than the truth while doubling
    the error against the true coefficients.)  In slope space the error is dominated by the slope content
    the DM does not represent, which hides the differences between candidate fits.
    """

    def __init__(self, system, slopes: NDArray[np.float64]) -> None:
        from ..telemetry import interaction_matrix
        from ..telemetry.simulate import integrator_reconstructor

        self.system = system
        self.slopes = np.asarray(slopes, dtype=float)
        self.R = integrator_reconstructor(interaction_matrix(system))
        dm_ls = system.dm_least_squares()
        n_act = system.dm.n_actuators
        Hs = dm_ls.surface(np.eye(n_act))  # (n_act, n_nodes): the piston-free surface of each actuator
        w, U = np.linalg.eigh(Hs @ Hs.T / Hs.shape[1])
        self.metric = U * np.sqrt(np.maximum(w, 0.0))  # |e @ metric|² = mean squared surface of coefficients e
        self.wfs = system.wfs()

    def errors(
        self,
        sol: "Solution",
        noise_variance: float,
        start: int,
        stop: int,
        past: int = len(DM_LAGS),
        covariance: NDArray[np.float64] | None = None,
    ) -> NDArray[np.float64]:
        """Metric-weighted DM errors ``(frames, n_act)``: the predictions of frames ``k + d`` from ``past`` frames
        whose past frames and target lie in ``[start, stop)`` (as :func:`stgpao.lags.evaluable_frames`);
        ``covariance`` as in :func:`prediction_errors`."""
        e = prediction_errors(
            self.wfs,
            sol,
            noise_variance,
            self.slopes[:stop],
            start + past - 1,
            self.system.atmosphere.dt,
            past,
            DM_DELAY,
            covariance,
        )
        return (e @ self.R.T) @ self.metric

    def error(
        self,
        sol: "Solution",
        noise_variance: float,
        start: int,
        stop: int,
        past: int = len(DM_LAGS),
        covariance: NDArray[np.float64] | None = None,
    ) -> float:
        """Mean squared DM surface (rad²) of the prediction error on ``[start, stop)`` (``past`` frames per prediction)."""
        e = self.errors(sol, noise_variance, start, stop, past, covariance)
        return float(np.sum(e**2) / max(e.shape[0], 1)) if e.size else math.inf


#: With ``layers="auto"``, velocity groups below this share of the Cn² are dropped from the chosen fit.
MIN_AUTO_SHARE = 0.02

#: Rounds of the fast-layer search after the choice of K (each adds at most one layer).
FAST_ROUNDS = 2
#: Directions screened by the fast-layer search, and the speed (m/s) they are screened at.
_FAST_DIRECTIONS = 12
_FAST_SPEED = 20.0
#: Cn² share given to a screened velocity (the other layers keep their proportions).
_FAST_SHARE = 0.05
#: Speeds (m/s) searched along the screened direction.
_FAST_SPEED_RANGE = (10.0, 45.0)
#: Directions (deg) either side of the screened one searched at that speed.
_FAST_DIRECTION_RANGE = 20.0
#: Largest Cn² share of a layer the fast-layer search adds.
_FAST_MAX_SHARE = 0.4
#: Past frames of the screening predictor (the criterion's delay; fewer frames than its five, for speed; with
#: two the error hardly depends on a fast layer's speed).
_FAST_PAST = 3
#: The search runs where the screening predictor's history covariance has at most this many rows
#: (``_FAST_PAST`` × slopes: 1200 on the paper's 16×16 system; 7200 on a 40×40 one, where one screening
#: evaluation would cost seconds).
_FAST_MAX_ROWS = 4000
#: Relative fall of the held-out criterion a layer of the fast-layer search must bring to be kept (it was chosen
#: out of a grid on the fitted frames: a stricter test than the choice of K's).
FAST_GAIN = 0.01


def fast_layer_search(
    calibrate: Callable[[Solution], tuple[Solution, float]],
    best: Solution,
    dm_score: DMScore,
    split: int,
    T: int,
    selection: list,
) -> Solution:
    """Add weak fast layers that the table residual does not propose, where the held-out criterion improves.

    The table residual of a few seconds of telemetry is dominated by the sampling error of the strong slow
    layers (their few large eddies, frozen and moving): a fast layer with a few per cent of the Cn² changes
    it by less than that error — the table fit often gives it no amplitude at all — though it dominates
    what an FF-GP mispredicts.  Each round screens, by the DM-space prediction error on the fitted frames
    ``0..split-1`` (a :data:`_FAST_PAST`-frame predictor, delay 2), a new layer with :data:`_FAST_SHARE` of
    the Cn² (the other layers keep their proportions): first at :data:`_FAST_SPEED` in
    :data:`_FAST_DIRECTIONS` directions, then along the best direction in speed
    (:data:`_FAST_SPEED_RANGE`), then in direction (± :data:`_FAST_DIRECTION_RANGE`), then its share (up
    to :data:`_FAST_MAX_SHARE`).  The layer is kept only if the held-out criterion (frames ``split..T-1``,
    the one K was chosen on) falls by more than :data:`FAST_GAIN` and its share is at least
    :data:`MIN_AUTO_SHARE`.  Before the first round and after each kept layer, groups whose removal lowers
    the held-out criterion by more than :data:`FAST_GAIN` are dropped (:func:`_drop_groups`).  Skipped
    (``best`` returned) on systems whose screening covariance would exceed :data:`_FAST_MAX_ROWS` rows.
    ``selection`` gains one record per round and per dropped group.
    """
    from scipy.optimize import minimize_scalar

    wfs = dm_score.wfs
    if _FAST_PAST * wfs.n_slopes > _FAST_MAX_ROWS:
        return best
    times = _prediction_times(_FAST_PAST, DM_DELAY, dm_score.system.atmosphere.dt)

    def heldout(sol: Solution) -> float:
        scaled, nv = calibrate(sol)
        return dm_score.error(scaled, nv, split, T)

    cur, h_cur = _drop_groups(best, heldout(best), heldout, selection)
    for _ in range(FAST_ROUNDS):
        scaled, nv = calibrate(cur)
        total = float(scaled.a.sum())
        turb, sv = _turbulence_covariance(wfs, scaled, times)
        noise = _noise_covariance(wfs, nv, sv, _FAST_PAST + 1)

        def layer(theta: float, speed: float) -> NDArray[np.float64]:
            """Covariance of one layer at ``speed`` toward ``theta`` (rad) with all of the Cn²."""
            v = speed * np.array([[math.cos(theta), math.sin(theta)]])
            return _turbulence_covariance(wfs, Solution(v, np.array([total]), cur.L0, 0.0), times)[0]

        def screen(one: NDArray[np.float64], share: float = _FAST_SHARE) -> float:
            C = (1 - share) * turb + share * one
            C[np.diag_indices_from(C)] += noise
            return dm_score.error(scaled, nv, 0, split, _FAST_PAST, C)

        thetas = np.arange(_FAST_DIRECTIONS) * 2 * math.pi / _FAST_DIRECTIONS
        theta = float(thetas[int(np.argmin([screen(layer(th, _FAST_SPEED)) for th in thetas]))])
        speed = float(
            minimize_scalar(
                lambda sp: screen(layer(theta, sp)), bounds=_FAST_SPEED_RANGE, method="bounded", options={"xatol": 0.5}
            ).x
        )
        half = math.radians(_FAST_DIRECTION_RANGE)
        theta = float(
            minimize_scalar(
                lambda th: screen(layer(th, speed)),
                bounds=(theta - half, theta + half),
                method="bounded",
                options={"xatol": math.radians(2.0)},
            ).x
        )
        one = layer(theta, speed)
        share = float(
            minimize_scalar(lambda f: screen(one, f), bounds=(0.0, _FAST_MAX_SHARE), method="bounded", options={"xatol": 0.005}).x
        )
        v_new = speed * np.array([math.cos(theta), math.sin(theta)])
        record = {
            "fast_layer_search": len(selection),
            "speed_ms": speed,
            "direction_deg": direction_deg(v_new),
            "cn2_fraction": share,
            "heldout_before": h_cur,
        }
        selection.append(record)
        trial = Solution(
            np.vstack([cur.vel, v_new]), np.concatenate([cur.a * (1 - share), [share * cur.a.sum()]]), cur.L0, cur.cost
        )
        if share >= MIN_AUTO_SHARE:
            record["heldout_after"] = heldout(trial)
        record["kept"] = bool(share >= MIN_AUTO_SHARE and record["heldout_after"] < h_cur * (1 - FAST_GAIN))
        if not record["kept"]:
            break
        # the new layer may take over what a group of the table fit stood in for: drop such groups
        cur, h_cur = _drop_groups(trial, record["heldout_after"], heldout, selection, keep=len(trial.vel) - 1)
    return cur


def _drop_groups(
    sol: Solution, h: float, heldout: Callable[[Solution], float], selection: list, keep: int | None = None
) -> tuple[Solution, float]:
    """Backward elimination on the held-out criterion: drop the velocity group whose removal lowers it most
    (the others keep their amplitudes, rescaled to the same total), while that lowers it by more than
    :data:`FAST_GAIN`; never the group ``keep`` nor the last one.  Returns the solution and its criterion.

    A group the table fit places at a velocity where the atmosphere has none (e.g. a fast group standing in
    for the sampling structure of the slow layers) can lower the held-out criterion against fewer layers and
    still cost the predictor more than it gains once a layer nearer the truth is in the set.  ``selection``
    gains one record per group dropped.
    """
    while len(sol.vel) > 1:
        best_j, best_h, best_trial = -1, h, sol
        for j in range(len(sol.vel)):
            if j == keep:
                continue
            rest = np.arange(len(sol.vel)) != j
            a = sol.a[rest]
            if a.sum() <= 0:
                continue
            trial = Solution(sol.vel[rest], a * (sol.a.sum() / a.sum()), sol.L0, sol.cost)
            ht = heldout(trial)
            if ht < best_h:
                best_j, best_h, best_trial = j, ht, trial
        if best_j < 0 or best_h >= h * (1 - FAST_GAIN):
            break
        share = float(sol.a[best_j] / sol.a.sum())
        v = sol.vel[best_j]
        selection.append(
            {
                "dropped_group": len(selection),
                "speed_ms": float(np.hypot(*v)),
                "direction_deg": direction_deg(v),
                "cn2_fraction": share,
                "heldout_before": h,
                "heldout_after": best_h,
            }
        )
        if keep is not None and best_j < keep:
            keep -= 1
        sol, h = best_trial, best_h
    return sol, h
