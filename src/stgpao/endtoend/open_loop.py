"""Open-loop prediction on telemetry: the measured DM-space residual of a predictor.

For each evaluated frame ``k`` (the latest), the predictor's data vector
stacks the slopes of frames ``k − ℓ`` for its lags ``ℓ`` (stgpao's layout),
the DM coefficients ``ĉ = R w`` predict frame ``k + d``, and the truth is the
least-squares DM fit ``c* = G Π φ(k + d)`` of the HCIPy phase at the S-grid
nodes.  The measured DM-space residual variance map is the frame average of
``(Π H (c* − ĉ))²`` at the nodes, the same quantity as stgpao's
``posterior_variance_dm`` (and ``exact_variance_dm`` for S-GP + hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..atmosphere import Atmosphere, Layer
from ..dm import DMLeastSquares
from ..kernels import FrozenFlowKernel
from ..lags import stack_history  # re-exported: also importable from here
from ..posterior import Predictor
from ..system import AOSystem

__all__ = [
    "PredictorSpec",
    "stack_history",
    "dm_residual_variance",
    "paper_predictors",
    "mismatched_ff",
    "perturbed_atmosphere",
    "truth_predictor",
]


@dataclass
class PredictorSpec:
    """A reconstructor and what stgpao predicts its error to be.

    Attributes
    ----------
    name : str
    R : (n_act, 2pM)
        DM reconstructor (stacked slopes in ``lags`` order → coefficients).
    lags : tuple of int
    predicted_map : (n_nodes,)
        The model's own DM-space error variance map (rad²): posterior variance,
        or the exact hold error for S-GP.
    truth_map : (n_nodes,)
        Its error variance under the true (FF, all layers) atmosphere (rad²).
    """

    name: str
    R: NDArray[np.float64]
    lags: tuple[int, ...]
    predicted_map: NDArray[np.float64]
    truth_map: NDArray[np.float64]


def dm_residual_variance(
    spec: PredictorSpec,
    slopes: NDArray[np.float64],
    truth_coefs: NDArray[np.float64],
    fit: DMLeastSquares,
    frames: NDArray[np.int64],
    delay: int,
    chunk: int = 500,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Measured DM-space residual of ``spec`` on telemetry.

    Returns
    -------
    variance_map : (n_nodes,)
        Frame-averaged squared residual surface (rad²).
    per_frame : (n_frames,)
        Node-averaged squared residual per frame (rad²).
    """
    acc = np.zeros(fit.n)
    per = np.empty(len(frames))
    for a in range(0, len(frames), chunk):
        f = frames[a : a + chunk]
        est = stack_history(slopes, spec.lags, f) @ spec.R.T
        surf = fit.surface(truth_coefs[f + delay] - est)
        acc += np.sum(surf**2, axis=0)
        per[a : a + chunk] = np.mean(surf**2, axis=1)
    return acc / len(frames), per


def truth_predictor(system: AOSystem, noise_variance: float, lags=5, delay: float = 2.0) -> Predictor:
    """FF-GP of the true atmosphere: its ``error_covariance_dm(R)`` is the true error of any ``R``."""
    return system.predictor("ff", lags=lags, delay=delay, noise_variance=noise_variance)


def paper_predictors(system: AOSystem, noise_variance: float, p: int = 5, delay: float = 2.0) -> dict[str, PredictorSpec]:
    """S-GP + hold, WAFF-GP and FF-GP (``p`` latest frames, ``delay`` frames) at noise ``σ²`` (rad²/m²)."""
    fit = system.dm_least_squares()
    hold = system.hold_baseline(delay=delay, noise_variance=noise_variance)
    out = {"sgp": PredictorSpec("sgp", hold.reconstructor_dm(), hold.lags, hold.exact_variance_dm, hold.exact_variance_dm)}
    truth = truth_predictor(system, noise_variance, p, delay)
    for prior in ("waff", "ff"):
        pr = system.reconstructor(prior, lags=p, delay=delay, noise_variance=noise_variance)
        R = pr.reconstructor_dm()
        tmap = fit.surface_variance(truth.error_covariance_dm(R)) if prior != "ff" else pr.variance_dm
        out[prior] = PredictorSpec(prior, R, pr.lags, pr.variance_dm, tmap)
    return out


def perturbed_atmosphere(atmosphere: Atmosphere, rotate_deg: float = 0.0, speed_factor: float = 1.0) -> Atmosphere:
    """The same atmosphere with every wind direction rotated by ``rotate_deg`` and speeds scaled."""
    layers = tuple(
        Layer(cn2=l.cn2, speed=l.speed * speed_factor, direction=l.direction + rotate_deg, L0=l.L0) for l in atmosphere.layers
    )
    return Atmosphere(atmosphere.r0, atmosphere.L0, layers, atmosphere.wavelength, atmosphere.dt)


def mismatched_ff(
    system: AOSystem,
    wrong: Atmosphere,
    noise_variance: float,
    p: int = 5,
    delay: float = 2.0,
    name: str = "ff_wrong",
    truth: Predictor | None = None,
) -> PredictorSpec:
    """FF-GP built on a wrong atmosphere; ``truth_map`` is its error under the true one.

    ``truth`` (from :func:`truth_predictor` at the same noise, lags and delay) is reused if given.
    """
    wfs, fit = system.wfs(), system.dm_least_squares()
    pr = Predictor(
        wfs,
        FrozenFlowKernel.from_atmosphere(wrong),
        lags=p,
        delay=delay,
        dt=system.atmosphere.dt,
        noise_variance=noise_variance,
        dm=system.dm,
        dm_ls=fit,
    )
    R = pr.reconstructor_dm()
    if truth is None:
        truth = truth_predictor(system, noise_variance, p, delay)
    return PredictorSpec(name, R, pr.lags, pr.posterior_variance_dm, fit.surface_variance(truth.error_covariance_dm(R)))
