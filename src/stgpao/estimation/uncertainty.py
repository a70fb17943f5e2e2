"""Uncertainties of the telemetry fit: block jackknife and parametric bootstrap.

Both repeat the last stage of the fit — the table fit of the velocities and
amplitudes started from the chosen layers, the noise from the temporal
structure function, r0 from the zero-lag structure function — on other
tables, and report the spread of the estimates as 1-σ:

* **jackknife** (``uncertainty="jackknife"``): the tables of the telemetry
  with one of ``B`` contiguous time blocks left out;
  ``σ = sqrt((B − 1)/B Σ_b (θ_b − θ̄)²)``.  Cheap (``B`` refits, no
  simulation), but the blocks of a few seconds of frozen flow share the
  large-scale modes of the slow layers, so it sees only part of the sampling
  error: a lower bound.
* **bootstrap** (``uncertainty="bootstrap"``, parametric): ``n`` replicas
  of the telemetry simulated from the fitted atmosphere and noise (the same
  sensor, frame count and dropout frames; exact translating screens, a seed
  per replica from ``seed``), each fitted the same way;
  ``σ`` = half the replicas' central 68 % range, divided by its expectation
  for as many normal draws (:func:`range_factor`: 0.853 for 10 replicas,
  whose raw half-range is 15 % short of the standard deviation).  It holds
  the whole sampling error of a record of that length (the realisation of
  every layer's screen), at one simulation and one table fit per replica.  Conditional on
  the fitted number of layers: velocity groups the fit has merged are not
  split in the replicas.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .empirical import EmpiricalTables, empirical_tables
from .model import LayerTables, Solution, direction_deg
from .problem import GREEDY_NFEV, Calibration, TableData, TableProblem, refine_slow, refine_velocities

__all__ = [
    "Replica",
    "UNCERTAINTY_METHODS",
    "INFLATION",
    "refit_tables",
    "jackknife",
    "bootstrap",
    "spread",
    "sigma",
    "range_factor",
    "layer_sigmas",
]

#: The uncertainty methods of :func:`stgpao.fit_telemetry`.
UNCERTAINTY_METHODS = ("jackknife", "bootstrap")

#: Factor on the spread of each method that the fit reports as 1-σ (:func:`sigma`).  The block jackknife's
#: blocks share the slow layers' large-scale modes and its five blocks give a spread with four degrees of
#: freedom: its raw spread is a lower bound, and the factor is calibrated so that 2-σ intervals cover the
#: truth on simulated records (``benchmarks/acceptance_fit.py --merge``: the 92 % quantile of
#: ``|error| / (2 σ)`` on 11 calibration records; 301 of 308 estimates covered on 40 other records;
#: ``docs/telemetry-fit.md``).  The bootstrap's spread is used as it is.  It applies to the layers, r0 and
#: L0; the noise's 1-σ takes the raw spread, and its calibration is the model floor
#: (:data:`stgpao.estimation.noise.NOISE_MODEL_FLOOR`).
INFLATION: dict[str, float] = {"jackknife": 3.1, "bootstrap": 1.0}


class Replica(NamedTuple):
    """The estimates of one jackknife block or bootstrap replica."""

    r0_m: float
    fractions: NDArray[np.float64]
    velocities: NDArray[np.float64]
    L0_m: float
    noise_variance: float


def refit_tables(
    model: LayerTables,
    measured: NDArray[np.float64],
    counts: NDArray[np.float64],
    lags: NDArray[np.int64],
    start: Any,
    fit_L0: bool,
    noise_scale: float,
    velocity_tables: "tuple[NDArray[np.float64], NDArray[np.float64]] | None" = None,
) -> Replica:
    """The last stage of the fit on other tables, started from the solution ``start`` (velocities, L0).

    ``measured`` / ``counts`` are cropped tables ``(L, 4, 2D+1, 2D+1)`` / ``(L, 2D+1, 2D+1)`` at ``lags``: the
    noise and r0 come from them, and the velocities and amplitudes too unless ``velocity_tables`` (measured,
    counts) gives the tables of the frames the fit took them from (the first half, with ``layers="auto"``; the
    slow layers' velocities are then refined on ``measured``, as the fit does).
    ``noise_scale`` converts the noise of the tabulated lenslets to the mean over all slopes.
    """
    vt, vc = velocity_tables if velocity_tables is not None else (measured, counts)
    prob = TableProblem(model, vt, vc, 0.25 * float(vc.max()))
    vel, L0 = refine_velocities(prob, start.vel, start.L0, fit_L0, GREEDY_NFEV)
    a, _, _ = prob.solve(vel, L0)
    if velocity_tables is not None:
        # as the fit: the slow layers' velocities from all frames, the amplitudes from the first half
        everything = TableProblem(model, measured, counts, 0.25 * float(counts.max()))
        vel = refine_slow(everything, Solution(vel, a, L0, 0.0), model.wfs.telescope.pitch, model.dt).vel
    scaled, noise = Calibration(model, measured, counts, lags, noise_scale, chosen=True)(Solution(vel, a, L0, 0.0))
    a = scaled.a
    tot = float(np.maximum(a, 0).sum())
    if tot <= 0:
        return Replica(math.nan, a * math.nan, vel, L0, noise)
    return Replica(tot ** (-3 / 5), a / tot, vel, L0, noise)


def jackknife(
    model: LayerTables, emp: EmpiricalTables, crop, start: Any, fit_L0: bool, noise_scale: float, bar=None
) -> list[Replica]:
    """Leave-one-block-out refits of :func:`refit_tables`, one per time block of ``emp``."""
    out = []
    for b in range(emp.n_blocks):
        sel = np.ones(emp.n_blocks, dtype=bool)
        sel[b] = False
        out.append(refit_tables(model, crop(emp.tables(sel)), crop(emp.counts(sel)), emp.lags, start, fit_L0, noise_scale))
        if bar is not None:
            bar.update(1)
    return out


def bootstrap(
    data: TableData,
    start: Any,
    fit_L0: bool,
    config: dict[str, Any],
    valid: NDArray[np.bool_],
    replicas: int,
    seed: int,
    velocity_frames: slice = slice(None),
    bar=None,
) -> list[Replica]:
    """Parametric-bootstrap refits: telemetry simulated from the fitted configuration ``config``.

    Parameters
    ----------
    data : TableData
        The fit's tables: its model tables, frame lags, the lenslets its tables use, the crop and the noise
        scale (the measured tables themselves are not read).
    start : Solution
        The fit, where each refit starts.
    fit_L0 : bool
        Whether the refits fit L0.
    config : dict
        The validated configuration of the fit (:meth:`FitResult.to_config`): the telemetry's sensor and DM, the
        fitted atmosphere, and the S/N of the fitted noise.
    valid : ndarray of bool, (T,)
        The telemetry's valid frames; the replicas have the same frames and dropouts.
    replicas, seed :
        Number of replicas (>= 2) and the seed of their simulations (replica ``i`` uses the ``i``-th child of
        ``numpy.random.SeedSequence(seed)``).
    velocity_frames : slice
        The frames the fit took the velocities and Cn² fractions from; the replicas do the same.
    """
    from ..telemetry import simulate_telemetry  # telemetry builds on estimation: import here

    model, crop, lags, use, noise_scale = data.model, data.crop, data.lags, data.use, data.noise_scale
    out = []
    children = np.random.SeedSequence(seed).spawn(replicas)
    T = int(valid.size)
    whole = velocity_frames == slice(None)
    telescope = model.wfs.telescope
    for child in children:
        tel = simulate_telemetry(config, T, seed=int(child.generate_state(1)[0]), progress=False)
        slopes = tel.slopes.copy()
        slopes[~valid] = np.nan
        emp = empirical_tables(slopes, telescope, lags, tel.dt, blocks=1, use=use)
        vt = None
        if not whole:
            part = empirical_tables(slopes[velocity_frames], telescope, lags, tel.dt, blocks=1, use=use)
            vt = (crop(part.tables()), crop(part.counts()))
        out.append(refit_tables(model, crop(emp.tables()), crop(emp.counts()), emp.lags, start, fit_L0, noise_scale, vt))
        if bar is not None:
            bar.update(1)
    return out


def spread(
    values: "list[float] | NDArray[np.float64]", method: str, centre: float | None = None, circular: bool = False
) -> float:
    """1-σ of jackknife or bootstrap values.

    ``jackknife``: ``sqrt((B − 1)/B Σ (θ_b − θ̄)²)``; ``bootstrap``: half the central 68 % range of the
    replicas (linear interpolation between order statistics) divided by :func:`range_factor` of their number,
    an unbiased estimate of the standard deviation of a normal spread that one wandering replica does not
    inflate.  With
    ``circular`` (degrees) the values are first unwrapped to within ±180° of ``centre``.
    """
    v = np.asarray(values, dtype=float)
    if circular:
        v = (v - float(centre) + 180.0) % 360.0 - 180.0
    v = v[np.isfinite(v)]
    if v.size < 2:
        return math.nan
    if method == "jackknife":
        return float(math.sqrt((v.size - 1) / v.size * np.sum((v - v.mean()) ** 2)))
    # half the central 68 % range: the standard deviation of a normal spread, but not swayed by a replica
    # whose refit let one of two close velocity groups wander off to the other; over few replicas the
    # order statistics fall short of the population quantiles, which range_factor undoes
    q16, q84 = np.percentile(v, [100 * _PHI_MINUS_1, 100 * (1 - _PHI_MINUS_1)])
    return float(0.5 * (q84 - q16) / range_factor(int(v.size)))


#: Φ(−1): the lower end of the central 68.27 % of a normal distribution.
_PHI_MINUS_1 = 0.15865525393145707


@functools.lru_cache(maxsize=128)
def range_factor(n: int) -> float:
    """Expected half central 68 % range of ``n`` standard normal draws (``n >= 2``), as :func:`spread` takes it.

    ``np.percentile`` (linear interpolation) puts the upper end at position ``h = (1 − Φ(−1)) (n − 1)``
    between the order statistics ``X_(j)`` and ``X_(j+1)`` (0-based, ``j = ⌊h⌋``), so its expectation is
    ``(1 − g) m_j + g m_(j+1)`` with ``g = h − j`` and ``m_k = E[X_(k)] = E[Φ⁻¹(U)]``,
    ``U ~ Beta(k + 1, n − k)``; the lower end is its mirror image.  0.740 for 5 draws, 0.853 for 10,
    0.918 for 20, → 1 as ``n`` grows.
    """
    from scipy import stats

    if n < 2:
        raise ValueError(f"range_factor needs n >= 2 draws, got {n!r}")
    h = (1 - _PHI_MINUS_1) * (n - 1)
    j = int(math.floor(h))
    g = h - j

    def m(k: int) -> float:
        return float(stats.beta(k + 1, n - k).expect(stats.norm.ppf))

    return (1 - g) * m(j) + (g * m(j + 1) if g > 0 else 0.0)


def sigma(values: "list[float] | NDArray[np.float64]", method: str, centre: float | None = None, circular: bool = False) -> float:
    """The 1-σ the fit reports: :func:`spread` times the method's calibrated :data:`INFLATION`."""
    return INFLATION[method] * spread(values, method, centre=centre, circular=circular)


def layer_sigmas(
    fractions: NDArray[np.float64], velocities: NDArray[np.float64], reps: list[Replica], method: str
) -> list[tuple[float, float, float]]:
    """Per fitted layer ``(σ Cn² fraction, σ speed m/s, σ direction deg)`` (:func:`sigma`)."""
    out = []
    for l in range(len(fractions)):
        ang = direction_deg(velocities[l])
        out.append(
            (
                sigma([r.fractions[l] for r in reps], method),
                sigma([np.hypot(*r.velocities[l]) for r in reps], method),
                sigma([direction_deg(r.velocities[l]) for r in reps], method, centre=ang, circular=True),
            )
        )
    return out
