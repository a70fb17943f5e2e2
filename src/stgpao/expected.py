"""The error each predictor is expected to make under the configured atmosphere, beside its model's own claim.

Every stgpao predictor is linear: the DM coefficients of the predicted frame
are ``ĉ = R w`` from the stacked past slopes ``w``.  Whatever model ``R`` was
built from, its DM-coefficient error covariance under a true statistics is

    Cov(c* − R w) = C_post + (R − R_opt)(C_WW + C_n)(R − R_opt)ᵀ

(:meth:`stgpao.posterior.Predictor.error_covariance_dm`), with ``C_post``,
``R_opt`` and ``C_WW`` those of the true model.  The true model here is the
FF-GP of the configured (or fitted) atmosphere, every layer in frozen flow
with its own velocity (:attr:`stgpao.system.AOSystem.true_kernel`), at the
same noise, lags and delay.  Its node map (the piston-free DM surface
variance, :meth:`stgpao.dm.DMLeastSquares.surface_variance`) is the
*expected* error:

* FF-GP: its own posterior (to rounding), the model being the truth;
* S-GP reconstruct-and-hold: the exact hold error
  (:attr:`stgpao.baseline.HoldBaseline.exact_variance_dm`), not the paper's
  error budget;
* WAFF-GP and the FF+WAFF mixture: larger than their own posterior, by as
  much as their averaged wind directions are wrong.

A model's own posterior is what it claims; the expected error is what it
delivers if the configured atmosphere is right.  :func:`expected_error_warnings`
flags a posterior more than :data:`OPTIMISM_LIMIT` optimistic (in RMS nm) and
a predictor expected to do worse than reconstruct-and-hold.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from .atmosphere import Atmosphere
from .baseline import HoldBaseline
from .lags import parse_lags
from .posterior import Predictor
from .system import AOSystem

__all__ = [
    "ExpectedErrorWarning",
    "OPTIMISM_LIMIT",
    "PriorError",
    "expected_variance_dm",
    "prior_errors",
    "rms_nm",
    "expected_error_warnings",
]

#: A model's own posterior is flagged when the expected RMS error exceeds its claimed RMS error by this factor.
OPTIMISM_LIMIT = 1.10


class ExpectedErrorWarning(UserWarning):
    """A predictor's own posterior is optimistic against its expected error, or it is expected to lose to hold."""


@dataclass
class PriorError:
    """One prior's reconstructor, its own error claim and its expected error (DM space, node maps in rad²).

    Attributes
    ----------
    prior : str
        ``"ff"``, ``"waff"``, ``"mix"`` or ``"sgp"`` (S-GP reconstruct-and-hold).
    reconstructor : ndarray (n_actuators, 2pM), float64
        Stacked slopes (rad/m, ``lags`` order, each frame ``[x (M), y (M)]``) → DM coefficients (rad).
    lags : tuple of int
        The frames the reconstructor reads (``(0,)`` for S-GP hold).
    own_variance_dm : ndarray (n_nodes,)
        The model's own claim: its posterior variance map; for S-GP the paper's error budget.
    expected_variance_dm : ndarray (n_nodes,)
        The error variance map expected under the configured atmosphere (FF-GP of all its layers); for S-GP
        the exact reconstruct-and-hold error.
    jitter : float
        Jitter added to the data covariance of the model's factorization (rad²/m²).
    hold : HoldBaseline or None
        The S-GP baseline itself (budget terms, exact error), for ``"sgp"`` only.
    """

    prior: str
    reconstructor: NDArray[np.float64]
    lags: tuple[int, ...]
    own_variance_dm: NDArray[np.float64]
    expected_variance_dm: NDArray[np.float64]
    jitter: float
    hold: HoldBaseline | None = None


def expected_variance_dm(truth: Predictor, R: NDArray[np.floating]) -> NDArray[np.float64]:
    """Node map (rad²) of the DM-space error of reconstructor ``R`` if ``truth``'s model is the atmosphere.

    ``R`` (n_actuators × 2pM) must read the data layout of ``truth`` (its lags, each frame ``[x, y]``);
    it is taken in float64 whatever its dtype.
    """
    R64 = np.asarray(R, dtype=np.float64)
    shape = (truth.dm_ls.n_actuators, truth.n_data)
    if R64.shape != shape:
        raise ValueError(f"R must be {shape} (the truth's lags {list(truth.lags)}), got {R64.shape}")
    return truth.dm_ls.surface_variance(truth.error_covariance_dm(R64))


def prior_errors(
    system: AOSystem, priors: Sequence[str], lags: Sequence[int] | int, delay: float, progress: bool = False, desc: str = "stgpao"
) -> dict[str, PriorError]:
    """Reconstructor, own error and expected error of each prior of ``priors`` on ``system`` (same lags, delay).

    The truth predictor (FF-GP of the system's atmosphere) is built once and is the FF-GP predictor itself when
    ``"ff"`` is requested; it is built after the other GP priors, so one data-covariance factor is held at a
    time (the others' float64 reconstructors are kept until it is ready).  ``"sgp"`` is the reconstruct-and-hold
    baseline, whose expected error is its exact error.  The result keeps the order of ``priors``.
    """
    from tqdm.auto import tqdm

    lags = parse_lags(lags)
    gp = [p for p in priors if p != "sgp"]
    order = [p for p in gp if p != "ff"] + (["ff"] if gp else [])
    bar = tqdm(total=len(order) + ("sgp" in priors), desc=desc, disable=not progress, unit="prior")
    built: list[tuple[str, NDArray[np.float64], NDArray[np.float64], float]] = []
    truth: Predictor | None = None
    for prior in order:
        bar.set_postfix_str(prior)
        pred = system.reconstructor(prior, lags=lags, delay=delay)
        built.append((prior, pred.reconstructor_dm(), pred.variance_dm, pred.jitter))
        if isinstance(pred, Predictor) and prior == "ff":
            truth = pred
        del pred
        bar.update(1)
    out: dict[str, PriorError] = {}
    for prior, R, own, jitter in built:
        if prior in priors:
            assert truth is not None
            out[prior] = PriorError(prior, R, lags, own, expected_variance_dm(truth, R), jitter)
    del truth
    if "sgp" in priors:
        bar.set_postfix_str("sgp")
        hb = system.reconstructor("sgp", delay=delay)
        assert isinstance(hb, HoldBaseline)
        out["sgp"] = PriorError("sgp", hb.reconstructor_dm(), hb.lags, hb.variance_dm, hb.exact_variance_dm, hb.jitter, hb)
        bar.update(1)
    bar.close()
    return {p: out[p] for p in priors}


def rms_nm(variance_map: NDArray[np.float64], atmosphere: Atmosphere) -> float:
    """RMS over the nodes of a variance map (rad² at the atmosphere's wavelength), in nm of optical path."""
    return float(atmosphere.to_nm(np.sqrt(max(float(np.mean(variance_map)), 0.0))))


def expected_error_warnings(errors: Mapping[str, PriorError], atmosphere: Atmosphere, warn: bool = True) -> list[str]:
    """Messages (and :class:`ExpectedErrorWarning` s if ``warn``) about the GP priors' claims.

    A prior is flagged when its expected RMS error exceeds its own posterior's by more than
    :data:`OPTIMISM_LIMIT` (both named in nm), and when it exceeds the exact RMS error of S-GP
    reconstruct-and-hold (when ``errors`` holds ``"sgp"``).  S-GP hold itself is not flagged: its own
    figure is the paper's error budget, reported beside its exact error.
    """
    from .plotting import LABELS

    hold_nm = rms_nm(errors["sgp"].expected_variance_dm, atmosphere) if "sgp" in errors else None
    messages = []
    for p, e in errors.items():
        if p == "sgp":
            continue
        own, exp = rms_nm(e.own_variance_dm, atmosphere), rms_nm(e.expected_variance_dm, atmosphere)
        name = LABELS.get(p, p)
        if exp > OPTIMISM_LIMIT * own:
            messages.append(
                f"{name}: its own posterior claims {own:.1f} nm RMS, but {exp:.1f} nm is expected under the "
                f"configured atmosphere ({exp / own:.2f}x its claim)"
            )
        if hold_nm is not None and exp > hold_nm:
            messages.append(
                f"{name}: {exp:.1f} nm RMS expected under the configured atmosphere, worse than S-GP "
                f"reconstruct-and-hold ({hold_nm:.1f} nm): use hold or FF-GP instead"
            )
    if warn:
        for m in messages:
            warnings.warn(m, ExpectedErrorWarning, stacklevel=2)
    return messages
