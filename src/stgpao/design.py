"""Bayesian experimental design of the frame history (paper sec. 4 and 5.4).

The design variable is the set of past frames (lags, 0 = latest) the
predictor uses.  Its expected loss is the **A-optimality target in DM space**,
as in the paper: the square root of the trace, over the grid nodes, of the
DM-fitted, piston-free posterior covariance of the predicted frame,

    U(lags) = sqrt( tr_nodes( Π H C_post,DM(lags) Hᵀ Π ) )      [rad],

which is ``sqrt(Predictor.a_optimality_dm())``.  It does not depend on the
data, only on the design (Gaussian, linear setting).

:class:`DesignEvaluator` computes it for many designs cheaply and exactly:
it shares one :class:`~stgpao.covariance.CovarianceTables` (the system's
cache) across all designs, projects the cross-covariance of each candidate
lag onto the DM once, and uses ``tr(C Q)`` with ``Q = Hᵀ Π H`` so that no
node-space map is formed.  Per design only the data covariance
``C_WW + σ²I`` (2pM square) is factored.  The results equal those of
:class:`~stgpao.posterior.Predictor` to round-off (the tests check it).

* :func:`history_sweep`: the p latest frames, p = 1..P, from *one*
  factorisation (the data covariance of the p latest frames is the leading
  block of the P-frame one, so its Cholesky factor and ``Z = L⁻¹Bᵀ`` are the
  leading blocks too);
* :func:`greedy_selection`: the paper's greedy choice out of the last K
  frames (latest always included), recording every candidate's target at
  every step, followed by an optional **exchange step** (swap one chosen frame
  for an unchosen one while that lowers the target).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cholesky, solve_triangular
from threadpoolctl import threadpool_limits

from .checks import check_int, check_nonnegative
from .geometry import Discretization, parse_discretization
from .linalg import factorize
from .lags import parse_lags
from .projection import DMProjection

if TYPE_CHECKING:  # pragma: no cover
    from .system import AOSystem

#: Spaces in which the A-optimality trace is taken.
SPACES = ("dm", "dm_coefficients")

#: Designs with at most this many data rows are evaluated with one BLAS thread.
SMALL_BLAS = 4096

__all__ = [
    "DesignEvaluator",
    "HistorySweep",
    "GreedyResult",
    "history_sweep",
    "greedy_selection",
    "exchange_step",
    "latest_frames_equivalent",
]


class DesignEvaluator:
    """DM-space A-optimality target of frame designs for one system, prior and delay.

    Parameters
    ----------
    system : AOSystem
        The AO system (its noise variance, DM and shared covariance tables are used).
    prior : str
        ``"ff"``, ``"waff"``, ``"sgp"`` or ``"mix"``.
    delay : float
        Delay in frames (>= 0); the target frame is at ``t = delay · Δt``.
    S : discretization, optional
        Model discretization (default: the system's).
    space : {"dm", "dm_coefficients"}
        ``"dm"`` (default, the paper's): trace over the grid nodes of the
        piston-free DM surface covariance, ``Q = HᵀΠH``.
        ``"dm_coefficients"``: trace of the actuator-coefficient covariance,
        ``Q = I`` (another reading of "projected to DM space").

    Notes
    -----
    ``trace(lags)`` is ``tr(C_post,DM Q)`` in rad²; with ``space="dm"``
    (``Q = HᵀΠH``) it equals ``Predictor(lags).a_optimality_dm()``, with
    ``"dm_coefficients"`` it is ``tr(Predictor(lags).posterior_covariance_dm)``.
    ``target(lags)`` is its square root (rad).  Results are cached by the *set* of lags (the target does not
    depend on their order).
    """

    def __init__(
        self, system: "AOSystem", prior: str, delay: float = 2.0, S: Discretization | None = None, space: str = "dm"
    ) -> None:
        from .system import PRIORS

        if prior not in PRIORS:
            raise ValueError(f"prior must be one of {list(PRIORS)!r}, got {prior!r}")
        if space not in SPACES:
            raise ValueError(f"space must be one of {list(SPACES)!r}, got {space!r}")
        self.space = space
        self.system = system
        self.prior = prior
        self.S = system.S if S is None else parse_discretization(S)
        self.delay = check_nonnegative("delay", delay)
        self.dt = float(system.atmosphere.dt)
        self.tables = system.tables(prior, self.S)
        self.dm_ls = system.dm_least_squares(self.S)
        self.noise_variance = float(system.noise_variance)
        self.n_slopes = system.wfs(self.S).n_slopes
        H = self.dm_ls.H
        cs = self.dm_ls.col_sums
        if space == "dm":
            self.Q = (self.dm_ls.Ht @ H).toarray() - np.outer(cs, cs) / self.dm_ls.n  # HᵀΠH
        else:
            self.Q = np.eye(self.dm_ls.n_actuators)
        self.projection = DMProjection(self.tables, self.dm_ls)
        self.prior_covariance_dm = self.projection.covariance(0.0)
        self.prior_trace = float(np.sum(self.prior_covariance_dm * self.Q))
        self._cross: dict[int, NDArray[np.float64]] = {}
        self._cache: dict[tuple[int, ...], float] = {}
        self.n_evaluations = 0

    # -------------------------------------------------------------- pieces
    def cross_dm(self, lag: int) -> NDArray[np.float64]:
        """``G Π Cov(φ*, w(−lag Δt))``: (n_act × 2M) DM projection of one frame's cross-covariance."""
        lag = int(lag)
        self._project([lag])
        return self._cross[lag]

    def _project(self, lags: Iterable[int]) -> None:
        """Project the frames of ``lags`` not cached yet, in one pass (the column FFTs are shared)."""
        todo = sorted({int(l) for l in lags} - set(self._cross))
        if todo:
            Bs = self.projection.cross_covariance([(self.delay + l) * self.dt for l in todo])
            self._cross.update(zip(todo, Bs))

    def row_reductions(self, lags: Iterable[int] | int) -> NDArray[np.float64]:
        """Per data row, the reduction of the trace (rad²) in the order of ``lags``.

        The trace of the design made of the first ``k`` frames of ``lags`` is
        ``prior_trace − sum(row_reductions[: k · 2M])`` (Cholesky nesting).
        """
        lags = parse_lags(lags)
        fac = self._factor(lags)
        self._project(lags)
        B = np.concatenate([self.cross_dm(l) for l in lags], axis=1)
        Z = fac.solve_lower(B.T)
        self.n_evaluations += 1
        return np.einsum("ij,ij->i", Z @ self.Q, Z)

    def _factor(self, lags: tuple[int, ...]):
        times = -np.asarray(lags, dtype=float) * self.dt
        return factorize(lambda: self.tables.data_covariance(times, self.noise_variance), what="data covariance C_WW + C_n")

    def traces_added(self, base: Iterable[int], candidates: Iterable[int]) -> list[float]:
        """Traces (rad²) of the designs ``base + [j]`` for every ``j`` in ``candidates``.

        ``base`` is factored once; each candidate then costs a block-Cholesky
        update (one 2M × 2M factorisation and triangular solves) instead of a
        full factorisation.  Exact, like :meth:`trace`.
        """
        base = parse_lags(base)
        cands = [int(j) for j in candidates]
        out: list[float] = [float("nan")] * len(cands)
        todo = []
        for i, j in enumerate(cands):
            if j in base:
                raise ValueError(f"candidate lag {j} is already in the base design {list(base)!r}")
            key = tuple(sorted(base + (j,)))
            if key in self._cache:
                out[i] = self._cache[key]
            else:
                todo.append(i)
        if not todo:
            return out
        self._project(base + tuple(cands[i] for i in todo))
        # many small BLAS calls: one thread avoids the thread hand-off cost, which
        # dominates at these sizes (and is severe on a loaded machine)
        with threadpool_limits(1 if self.n_slopes * (len(base) + 1) <= SMALL_BLAS else None):
            self._traces_added(base, cands, todo, out)
        return out

    def _traces_added(self, base: tuple[int, ...], cands: list[int], todo: list[int], out: list[float]) -> None:
        fb = self._factor(base)
        Bb = np.concatenate([self.cross_dm(l) for l in base], axis=1)
        Zb = fb.solve_lower(Bb.T)
        trb = self.prior_trace - float(np.sum((Zb @ self.Q) * Zb))
        n = fb.n
        for i in todo:
            j = cands[i]
            lags = base + (j,)
            times = -np.asarray(lags, dtype=float) * self.dt
            C = self.tables.data_covariance(times, self.noise_variance)  # lower blocks + full diagonal blocks
            X = fb.solve_lower(np.ascontiguousarray(C[n:, :n].T)).T  # C_jb L_b^{-T}
            Sjj = C[n:, n:] - X @ X.T
            try:
                Ljj = cholesky(0.5 * (Sjj + Sjj.T), lower=True, check_finite=False)
            except np.linalg.LinAlgError:
                out[i] = self.trace(lags)
                continue
            Zj = solve_triangular(Ljj, self.cross_dm(j).T - X @ Zb, lower=True, check_finite=False)
            tr = trb - float(np.sum((Zj @ self.Q) * Zj))
            self.n_evaluations += 1
            self._cache[tuple(sorted(lags))] = tr
            out[i] = tr

    # -------------------------------------------------------------- targets
    def trace(self, lags: Iterable[int] | int) -> float:
        """``tr_nodes`` of the DM-space posterior covariance for the design ``lags`` (rad²)."""
        lags = parse_lags(lags)
        key = tuple(sorted(lags))
        if key not in self._cache:
            self._cache[key] = self.prior_trace - float(np.sum(self.row_reductions(key)))
        return self._cache[key]

    def target(self, lags: Iterable[int] | int) -> float:
        """A-optimality target ``sqrt(trace)`` in rad (the paper's expected L2 error)."""
        return float(np.sqrt(max(self.trace(lags), 0.0)))


# ------------------------------------------------------------------ history
@dataclass
class HistorySweep:
    """Targets of the ``p`` latest frames, ``p = 1..max_frames``.

    Attributes
    ----------
    n_frames : ndarray of int
    target : ndarray
        ``sqrt(trace)`` in rad.
    relative : ndarray
        ``target / target[0]`` (relative to the latest frame alone).
    """

    n_frames: NDArray[np.int64]
    target: NDArray[np.float64]

    @property
    def relative(self) -> NDArray[np.float64]:
        return self.target / self.target[0]


def history_sweep(evaluator: DesignEvaluator, max_frames: int = 16) -> HistorySweep:
    """A-optimality target for the 1..``max_frames`` latest consecutive frames.

    One factorisation of the ``max_frames`` design gives every shorter one
    (its data covariance is the leading principal block), so this costs one
    predictor fit.
    """
    P = check_int("max_frames", max_frames, 1)
    red = evaluator.row_reductions(P)
    m = evaluator.n_slopes
    cum = np.cumsum(red)
    traces = evaluator.prior_trace - cum[m - 1 :: m]
    for p, tr in enumerate(traces, start=1):
        evaluator._cache.setdefault(tuple(range(p)), float(tr))
    return HistorySweep(np.arange(1, P + 1), np.sqrt(np.maximum(traces, 0.0)))


def latest_frames_equivalent(sweep: HistorySweep, value: float) -> float:
    """Number of latest frames (interpolated linearly) whose relative target equals ``value``.

    Returns ``inf`` if even ``max_frames`` frames do not reach ``value`` and 1.0
    if one frame already does.
    """
    rel = sweep.relative
    n = sweep.n_frames.astype(float)
    if value >= rel[0]:
        return 1.0
    if value < rel[-1]:
        return float("inf")
    # rel is non-increasing (more data never hurts); interpolate on the reversed arrays
    return float(np.interp(value, rel[::-1], n[::-1]))


# ------------------------------------------------------------------- greedy
@dataclass
class GreedyResult:
    """Outcome of :func:`greedy_selection`.

    Attributes
    ----------
    chosen : list of int
        Lags in the order the algorithm included them (``chosen[0] == 0``).
    steps : list of dict
        One per greedy step: ``candidates`` (lags tried), ``target`` (rad, of
        the chosen set plus each candidate), ``chosen`` (lag picked).
    targets : list of float
        Target (rad) after each inclusion, starting with ``[0]`` alone.
    exchanged : list of int
        The design after the exchange step (sorted); equal to ``sorted(chosen)``
        when no swap helped or the step was not run.
    exchange_target : float
        Its target (rad).
    swaps : list of dict
        Accepted swaps: ``out``, ``in``, ``target`` (rad).
    n_candidates : int
        ``K``: candidates were lags ``0..K−1``.
    """

    chosen: list[int]
    steps: list[dict] = field(default_factory=list)
    targets: list[float] = field(default_factory=list)
    exchanged: list[int] = field(default_factory=list)
    exchange_target: float = float("nan")
    swaps: list[dict] = field(default_factory=list)
    n_candidates: int = 0

    @property
    def target(self) -> float:
        """Target (rad) of the greedy design."""
        return self.targets[-1]


def greedy_selection(
    evaluator: DesignEvaluator,
    n_frames: int = 5,
    n_candidates: int = 18,
    exchange: bool = True,
    progress=None,
) -> GreedyResult:
    """Greedy choice of ``n_frames`` lags out of ``0..n_candidates−1``, the latest (0) always included.

    At each step every unchosen lag is added in turn to the chosen set and
    the one with the lowest DM-space A-optimality target is kept (the paper's
    sec. 5.4.1).  With ``exchange`` an exchange step follows (see
    :func:`exchange_step`).

    Parameters
    ----------
    evaluator : DesignEvaluator
    n_frames : int
        Frames in the final design (>= 1, <= n_candidates).
    n_candidates : int
        ``K``: the last K frames (lags 0..K−1) are candidates.
    exchange : bool
        Run the exchange step afterwards.
    progress : callable, optional
        Called with no argument after each design evaluation (e.g. a tqdm ``update``).
    """
    n_frames = check_int("n_frames", n_frames, 1)
    K = check_int("n_candidates", n_candidates, 1)
    if n_frames > K:
        raise ValueError(f"n_frames ({n_frames}) must be <= n_candidates ({K})")
    tick = progress if progress is not None else (lambda: None)
    chosen = [0]
    res = GreedyResult(chosen=chosen, n_candidates=K)
    res.targets.append(evaluator.target([0]))
    tick()
    while len(chosen) < n_frames:
        cands = [l for l in range(K) if l not in chosen]
        vals = [float(np.sqrt(max(t, 0.0))) for t in evaluator.traces_added(chosen, cands)]
        for _ in cands:
            tick()
        best = int(np.argmin(vals))
        chosen.append(cands[best])
        res.steps.append({"candidates": cands, "target": vals, "chosen": cands[best]})
        res.targets.append(vals[best])
    res.exchanged = sorted(chosen)
    res.exchange_target = res.targets[-1]
    if exchange and 1 < n_frames < K:
        design, tgt, swaps = exchange_step(evaluator, chosen, K, progress=progress)
        res.exchanged, res.exchange_target, res.swaps = sorted(design), tgt, swaps
    return res


def exchange_step(
    evaluator: DesignEvaluator,
    design: Sequence[int],
    n_candidates: int,
    keep: Sequence[int] = (0,),
    max_sweeps: int = 10,
    progress=None,
) -> tuple[list[int], float, list[dict]]:
    """Improve a design by swapping one frame for an unchosen one while that lowers the target.

    Each sweep tries every (chosen, unchosen) pair, chosen lags in ``keep``
    excepted, and accepts the best improving swap; it stops when none
    improves or after ``max_sweeps``.

    Returns
    -------
    design : list of int
    target : float
        Its target (rad).
    swaps : list of dict
        ``{"out": lag, "in": lag, "target": rad}`` per accepted swap.
    """
    K = check_int("n_candidates", n_candidates, 1)
    design = list(parse_lags(design))
    if any(l >= K for l in design):
        raise ValueError(f"design lags must be < n_candidates ({K}), got {design!r}")
    tick = progress if progress is not None else (lambda: None)
    current = evaluator.target(design)
    swaps: list[dict] = []
    for _ in range(check_int("max_sweeps", max_sweeps, 1)):
        best = (current, None, None)
        for out in design:
            if out in keep:
                continue
            rest = [l for l in design if l != out]
            ins = [l for l in range(K) if l not in design]
            for inn, tr in zip(ins, evaluator.traces_added(rest, ins)):
                v = float(np.sqrt(max(tr, 0.0)))
                tick()
                if v < best[0] * (1 - 1e-12):
                    best = (v, out, inn)
        if best[1] is None:
            break
        current = best[0]
        design = [best[2] if l == best[1] else l for l in design]
        swaps.append({"out": best[1], "in": best[2], "target": current})
    return design, current, swaps
