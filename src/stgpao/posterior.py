"""Data-space GP regression for the predicted frame (docs/method.md, "The posterior in data space").

The paper writes the posterior in state space,
``C_post = (AᵀC_n⁻¹A + C_prior⁻¹)⁻¹``.  By the Woodbury identity the marginal
of the predicted frame is

    mean = C_*W (C_WW + C_n)⁻¹ W,     cov = C_** − C_*W (C_WW + C_n)⁻¹ C_W*,

with ``C_WW`` of the size of the data (2pM slopes).  It is factored once by
Cholesky (:mod:`stgpao.linalg`); the prior is never inverted and no explicit
inverse is formed.  DM-space quantities are projected first
(``B = G Π C_*W``, a few hundred rows), then

    Z = L⁻¹ Bᵀ,   C_post,DM = P_DM − ZᵀZ,   R_DM = (L⁻ᵀ Z)ᵀ.

With ``precision="float32"`` (systems whose float64 data covariance does not
fit in memory, e.g. an ELT-class sensor) the data covariance is built in
float32 and factored in float32, and ``X = (C_WW + C_n)⁻¹ Bᵀ`` is solved in
float64 by iterative refinement (:class:`stgpao.linalg.RefinedCholesky`), the
residuals computed by a float64 operator that never stores the matrix
(:meth:`CovarianceTables.data_covariance_operator`); then
``C_post,DM = P_DM − B X`` and ``R_DM = Xᵀ``.

Conventions: frame lags ``ℓ >= 0`` count frames back from the latest, which
is at ``t = 0``; frame ``ℓ`` is at ``t = −ℓ Δt`` and the predicted frame at
``t = d Δt`` (``d``, the delay in frames, may be any real >= 0).  The data
vector stacks the frames in the order of ``lags``, each frame as
``[s_x (M), s_y (M)]`` in rad/m.  Phase is in rad; covariances in rad².
"""

from __future__ import annotations

import time
from functools import cached_property
from typing import Iterable, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from .covariance import CovarianceTables
from .dm import DeformableMirror, DMLeastSquares
from .kernels import Kernel
from .linalg import CholeskyFactor, RefinedCholesky, factorize, largest_eigenvalue
from .projection import DMProjection
from .checks import check_nonnegative, check_positive, check_range
from .lags import parse_lags
from .wfs import ShackHartmann

__all__ = ["Predictor", "Reconstructor", "cached_array", "read_only"]


def read_only(array: NDArray) -> NDArray:
    """A read-only view of ``array``: what a cached property returns cannot be edited in place by its reader."""
    view = np.asarray(array).view()
    view.setflags(write=False)
    return view


class cached_array(cached_property):
    """A :func:`functools.cached_property` whose array is computed once and returned read-only (:func:`read_only`)."""

    def __get__(self, instance, owner=None):  # type: ignore[override]
        if instance is None:
            return self
        cache = instance.__dict__
        if self.attrname not in cache:
            cache[self.attrname] = read_only(self.func(instance))
        return cache[self.attrname]


#: Phase-space products are kept by default while n_nodes × n_data stays below this.
PHASE_SPACE_LIMIT = 40_000_000
#: Precisions of the data-covariance factorization (``Predictor(precision=...)``).
PRECISIONS = ("float64", "float32")
#: Jitter steps (× mean diagonal) of the float32 factorization: smaller ones vanish in float32 rounding;
#: the refinement removes the jitter's effect (it contracts by about jitter / (σ² + jitter)).
FLOAT32_JITTER_STEPS = (0.0, 1e-6, 1e-5, 1e-4)


#: The parameters a Predictor's factorization and cached results depend on: fixed after construction.
_DEFINING = frozenset(
    {"wfs", "kernel", "lags", "delay", "dt", "noise_variance", "snr", "dm", "dm_ls", "tables", "phase_space", "precision"}
)
#: Largest delay accepted, in frames (the prediction horizon).
MAX_DELAY_FRAMES = 1000.0
#: Accepted slope S/N: beyond these the noise variance σ² = slope variance / snr² under- or overflows
#: (or the data covariance is singular to working precision).
SNR_RANGE: tuple[float, float] = (1e-3, 1e6)


@runtime_checkable
class Reconstructor(Protocol):
    """What every stgpao reconstructor offers, GP predictor or S-GP reconstruct-and-hold.

    :meth:`stgpao.system.AOSystem.reconstructor` returns one: a
    :class:`Predictor` for ``"ff"``, ``"waff"`` and ``"mix"``, a
    :class:`stgpao.baseline.HoldBaseline` for ``"sgp"``.  The DM coefficients
    meant for frame ``k + delay`` are ``R w``, with ``R = reconstructor_dm()``
    and ``w`` the slopes (rad/m) of frames ``k − ℓ`` for ``ℓ`` in ``lags``,
    stacked in that order, each frame ``[s_x (M), s_y (M)]``.

    Attributes
    ----------
    kind : str
        The prior: ``"ff"``, ``"waff"``, ``"mix"`` or ``"sgp"`` (``"gp"`` for a
        :class:`Predictor` built outside :class:`~stgpao.system.AOSystem`).
    lags : tuple of int
        Past frames read, counted back from the latest (``(0,)`` for S-GP hold).
    delay : float
        Frames between the latest slopes and the frame the coefficients are for.
    dt : float
        Frame period in seconds.
    wfs : ShackHartmann
    dm : DeformableMirror
    dm_ls : DMLeastSquares
        The DM fitting operator of the node maps.
    jitter : float
        Jitter added to the factored data covariance (rad²/m²).
    variance_dm : ndarray (n_nodes,)
        The model's own DM-space error claim, rad²: the posterior variance map
        of a GP predictor, the paper's error budget for S-GP hold.
    """

    @property
    def kind(self) -> str: ...

    @property
    def lags(self) -> tuple[int, ...]: ...

    @property
    def delay(self) -> float: ...

    @property
    def dt(self) -> float: ...

    @property
    def wfs(self) -> ShackHartmann: ...

    @property
    def dm(self) -> DeformableMirror | None: ...

    @property
    def dm_ls(self) -> DMLeastSquares: ...

    @property
    def jitter(self) -> float: ...

    @property
    def variance_dm(self) -> NDArray[np.float64]: ...

    def reconstructor_dm(self, dtype: type = np.float64) -> NDArray:
        """``R`` (n_act × 2pM): stacked slopes (rad/m) → DM coefficients (rad), in ``dtype``."""
        ...

    def predict(self, slopes: NDArray) -> NDArray[np.float64]:
        """DM coefficients (rad) from stacked slopes ``(..., 2pM)`` (rad/m)."""
        ...


class Predictor:
    """Minimum-variance predictor of the frame ``delay`` frames after the latest one.

    A predictor is immutable: its factorization and every cached result
    depend on its parameters, so setting one (``p.delay = 3``) raises
    ``AttributeError``; build a new predictor instead.

    Parameters
    ----------
    wfs : ShackHartmann
        Sensor model (telescope and discretization S).
    kernel : Kernel
        Spatiotemporal prior (FF-GP, WAFF-GP, S-GP, or a sum of them).
    lags : int or sequence of int
        Past frames used (0 = latest); an int ``p`` means lags ``0..p−1``.
    delay : float
        Delay ``d`` in frames (real, >= 0); the target is at ``t = d Δt``.
    dt : float
        Frame period Δt in seconds.
    noise_variance : float or ndarray (2M,), optional
        White slope noise in rad²/m²: the mean variance σ² (float; spread over
        the slopes by the sensor's ``noise`` model, :mod:`stgpao.wfs`), or one
        variance per slope of a frame (the same in every frame).  Either this
        or ``snr``.
    snr : float, optional
        S/N with the mean noise variance ``σ² = mean(diag(A C Aᵀ)) / snr²``
        (docs/method.md, "Noise").
    dm : DeformableMirror, optional
        DM for DM-space outputs; default: the telescope's Fried DM with κ = 0.4.
    phase_space : bool, optional
        Keep the phase-space (node) products too; default when small enough.
    tables : CovarianceTables, optional
        Shared table cache (must be for the same ``wfs`` and ``kernel``).
    dm_ls : DMLeastSquares, optional
        DM least-squares operator on the sensor's grid; default: ``dm.least_squares(wfs.grid)``.
    precision : {"float64", "float32"}
        Precision of the data covariance and its Cholesky factor.
        ``"float32"`` halves the memory of the largest array (``4 (2pM)²``
        bytes): the DM-space outputs are then solved in float64 by iterative
        refinement against a float64 operator (:attr:`refinement` records
        its convergence); DM space only (``phase_space`` must be False) and no
        :attr:`whitened_cross_dm`.  Default ``"float64"``.
    """

    def __init__(
        self,
        wfs: ShackHartmann,
        kernel: Kernel,
        lags: Iterable[int] | int = 5,
        delay: float = 2.0,
        dt: float = 2e-3,
        noise_variance: float | NDArray[np.float64] | None = None,
        snr: float | None = None,
        dm: DeformableMirror | None = None,
        phase_space: bool | None = None,
        tables: CovarianceTables | None = None,
        dm_ls: DMLeastSquares | None = None,
        precision: str = "float64",
    ) -> None:
        if not isinstance(wfs, ShackHartmann):
            raise ValueError(f"wfs must be a ShackHartmann, got {type(wfs).__name__}")
        self.wfs = wfs
        self.kernel = kernel
        self.lags = parse_lags(lags)
        self.delay = check_nonnegative("delay", delay)
        if self.delay > MAX_DELAY_FRAMES:
            raise ValueError(f"delay must be between 0 and {MAX_DELAY_FRAMES:g} frames, got {delay!r}")
        self.dt = check_positive("dt", dt)
        if tables is not None and (tables.wfs is not wfs or tables.kernel is not kernel):
            raise ValueError("tables must have been built for the same wfs and kernel")
        self.tables = tables if tables is not None else CovarianceTables(wfs, kernel)
        if noise_variance is None:
            if snr is None:
                raise ValueError("give noise_variance (rad²/m²) or snr (> 0)")
            snr = check_range("snr", snr, *SNR_RANGE, why="noise variance = mean slope variance / snr²")
            noise_variance = self.tables.slope_variance() / snr**2
        if np.ndim(noise_variance) == 0:
            self.noise_variance: float | NDArray[np.float64] = check_positive("noise_variance", noise_variance)
        else:
            self.noise_variance = wfs.slope_noise_variance(noise_variance)
        self.snr = snr
        self.dm = dm if dm is not None else DeformableMirror(wfs.telescope)
        self.dm_ls = dm_ls if dm_ls is not None else self.dm.least_squares(wfs.grid)
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
        self.precision = precision
        n_data = 2 * wfs.n_lenslets * len(self.lags)
        if phase_space is None:
            phase_space = precision == "float64" and wfs.grid.n_nodes * n_data <= PHASE_SPACE_LIMIT
        if phase_space and precision != "float64":
            raise ValueError(f"phase_space=True needs precision='float64' (precision={precision!r} is DM space only)")
        self.phase_space = bool(phase_space)
        self._fitted = False
        #: The prior's name when built by :meth:`stgpao.system.AOSystem.predictor`, else ``"gp"``.
        self.kind: str = "gp"
        self._initialised = True

    def __setattr__(self, name: str, value: object) -> None:
        if name in _DEFINING and self.__dict__.get("_initialised", False):
            raise AttributeError(
                f"Predictor.{name} cannot be changed: the factorization and every cached result depend on it; "
                f"build a new Predictor (e.g. AOSystem.predictor(prior, lags=..., delay=...))"
            )
        object.__setattr__(self, name, value)

    def __repr__(self) -> str:
        """Three lines: prior and frame design, data and noise, precision and state."""
        lags = self.lags
        design = f"lags 0–{len(lags) - 1}" if lags == tuple(range(len(lags))) and len(lags) > 1 else f"lags {list(lags)}"
        nv = self.noise_variance
        noise = f"{float(np.mean(nv)):.3g} rad²/m²" + (" (mean of per-slope values)" if np.ndim(nv) else "")
        state = "factorized" if self._fitted else "not factorized yet"
        return "\n".join(
            [
                f"Predictor: {type(self.kernel).__name__} prior, {len(lags)} frames ({design}), "
                f"predicts {self.delay:g} frames ahead ({self.target_time * 1e3:.3g} ms at dt = {self.dt * 1e3:.3g} ms)",
                f"  data 2pM = {self.n_data} slopes ({self.wfs.n_lenslets} lenslets), noise variance {noise}, "
                f"DM {self.dm.n_actuators} actuators",
                f"  {self.precision}, phase space {'on' if self.phase_space else 'off'}, {state}",
            ]
        )

    # --------------------------------------------------------------- geometry
    @property
    def times(self) -> NDArray[np.float64]:
        """Frame times in seconds (latest frame at 0)."""
        return -np.asarray(self.lags, dtype=float) * self.dt

    @property
    def target_time(self) -> float:
        """Time of the predicted frame, ``delay · dt`` (s)."""
        return self.delay * self.dt

    @property
    def slope_noise_variance(self) -> NDArray[np.float64]:
        """Noise variance of each slope of a frame (2M,), rad²/m²."""
        return self.wfs.slope_noise_variance(self.noise_variance)

    @property
    def n_data(self) -> int:
        """Length of the stacked data vector, ``2 p M``."""
        return 2 * self.wfs.n_lenslets * len(self.lags)

    # -------------------------------------------------------------- fitting
    def factorize(self) -> "Predictor":
        """Factor ``C_WW + σ²I`` and project the cross-covariance (idempotent)."""
        if self._fitted:
            return self
        t = self.tables
        if self.precision == "float32":
            return self._factorize_float32()
        self.factor: CholeskyFactor = factorize(
            lambda: t.data_covariance(self.times, self.noise_variance), what="data covariance C_WW + C_n"
        )
        self.cross_dm = self._project_cross_covariance()
        if self.phase_space:
            M2 = self.wfs.n_slopes
            Xp = np.empty((self.wfs.grid.n_nodes, self.n_data))
            for a, ta in enumerate(self.times):
                X = t.cross_covariance_frame(self.target_time - ta)
                Xp[:, a * M2 : (a + 1) * M2] = X - X.mean(axis=0, keepdims=True)
                del X
        else:
            Xp = None
        B = self.cross_dm
        self._Zdm = self.factor.solve_lower(B.T)
        if Xp is not None:
            self._Zph = self.factor.solve_lower(Xp.T)
            del Xp
        self._fitted = True
        return self

    def _factorize_float32(self) -> "Predictor":
        """Float32 factor, float64 refined ``X = (C_WW + C_n)⁻¹ Bᵀ`` (n_data × n_act)."""
        t = self.tables
        t0 = time.perf_counter()
        self.cross_dm = self._project_cross_covariance()  # before the large matrix: its work arrays are freed first
        t1 = time.perf_counter()
        self.factor = factorize(
            lambda: t.data_covariance(self.times, self.noise_variance, dtype=np.float32),
            what="data covariance C_WW + C_n (float32)",
            jitter_steps=FLOAT32_JITTER_STEPS,
        )
        t2 = time.perf_counter()
        self.data_operator = t.data_covariance_operator(self.times, self.noise_variance)
        self._solver = RefinedCholesky(self.factor, self.data_operator)
        self._Xdm, info = self._solver.solve(self.cross_dm.T, progress=self.n_data > 20_000)
        info.update(cross_covariance_s=t1 - t0, data_covariance_cholesky_s=t2 - t1, refined_solve_s=time.perf_counter() - t2)
        #: Convergence of the refinement and seconds per stage (:meth:`RefinedCholesky.solve`).
        self.refinement: dict = info
        self._fitted = True
        return self

    @cached_property
    def condition_bound(self) -> float:
        """Upper bound on the 2-norm condition number of ``C_WW + C_n``: ``λ_max / min σ²``.

        ``C_WW`` is positive semi-definite, so ``λ_min >= min σ²`` (the
        smallest slope-noise variance); ``λ_max`` by Lanczos on the float64
        data operator.  Iterative refinement of a float32 factor converges
        where ``κ ε₃₂ ≪ 1`` (:class:`stgpao.linalg.RefinedCholesky`).
        """
        op = (
            self.data_operator
            if self.precision == "float32"
            else (self.tables.data_covariance_operator(self.times, self.noise_variance))
        )
        lam = largest_eigenvalue(op, self.n_data)
        return float(lam / np.min(self.slope_noise_variance))

    @cached_property
    def projection(self) -> DMProjection:
        """DM-space projections of this predictor's covariances (:mod:`stgpao.projection`)."""
        return DMProjection(self.tables, self.dm_ls)

    def _project_cross_covariance(self) -> NDArray[np.float64]:
        """``B = G Π C_*W`` (n_act × 2pM) without forming the node-size ``C_*W``."""
        taus = [self.target_time - ta for ta in self.times]
        return np.concatenate(self.projection.cross_covariance(taus), axis=1)

    @property
    def whitened_cross_dm(self) -> NDArray[np.float64]:
        """``Z = L⁻¹ Bᵀ`` (2pM × n_act): DM-space cross-covariance whitened by the data factor (float64 precision)."""
        if self.precision != "float64":
            raise ValueError("whitened_cross_dm needs precision='float64' (a float32 factor whitens only to float32)")
        return self.factorize()._Zdm

    @property
    def whitened_cross_phase(self) -> NDArray[np.float64]:
        """``L⁻¹ (Π C_*W)ᵀ`` (2pM × n_nodes): phase-space cross-covariance whitened by the data factor."""
        self._require_phase()
        return self._Zph

    @property
    def jitter(self) -> float:
        """Jitter added to the diagonal of ``C_WW + C_n`` (rad²/m²; 0 if none)."""
        return self.factorize().factor.jitter

    # ------------------------------------------------------------- DM space
    @cached_array
    def prior_covariance_dm(self) -> NDArray[np.float64]:
        """Prior covariance of the DM coefficients of the (piston-free) target frame, rad²."""
        return self.projection.covariance(0.0)

    @cached_array
    def posterior_covariance_dm(self) -> NDArray[np.float64]:
        """Posterior covariance of the DM coefficients of the predicted frame, rad²."""
        self.factorize()
        if self.precision == "float32":
            C = self.prior_covariance_dm - self.cross_dm @ self._Xdm
        else:
            C = self.prior_covariance_dm - self._Zdm.T @ self._Zdm
        return 0.5 * (C + C.T)

    @cached_array
    def posterior_variance_dm(self) -> NDArray[np.float64]:
        """DM-space posterior variance map at the grid nodes (piston-free), rad²."""
        return self.dm_ls.surface_variance(self.posterior_covariance_dm)

    @property
    def variance_dm(self) -> NDArray[np.float64]:
        """The model's own DM-space error claim: :attr:`posterior_variance_dm` (rad², :class:`Reconstructor`)."""
        return self.posterior_variance_dm

    @cached_array
    def prior_variance_dm(self) -> NDArray[np.float64]:
        """DM-space prior variance map at the grid nodes, rad²."""
        return self.dm_ls.surface_variance(self.prior_covariance_dm)

    def reconstructor_dm(self, dtype: type = np.float64) -> NDArray:
        """``R_DM`` (n_act × 2pM): stacked past slopes (rad/m) → DM coefficients (rad)."""
        self.factorize()
        if self.precision == "float32":
            return np.ascontiguousarray(self._Xdm.T, dtype=dtype)
        return np.ascontiguousarray(self.factor.solve_upper(self._Zdm).T, dtype=dtype)

    def a_optimality_dm(self) -> float:
        """``tr`` of the DM-space posterior covariance over the grid nodes (rad²)."""
        return float(np.sum(self.posterior_variance_dm))

    @cached_property
    def _predict_reconstructor(self) -> NDArray[np.float64]:
        return self.reconstructor_dm()

    def predict(self, slopes: NDArray) -> NDArray[np.float64]:
        """Posterior-mean DM coefficients (rad) from stacked slopes (rad/m).

        ``slopes`` is one stacked frame ``(2pM,)`` or a batch ``(n, 2pM)``
        (any leading axes); the float64 reconstructor is computed on the
        first call and kept, so each call is one matrix product.
        """
        slopes = np.asarray(slopes, dtype=float)
        if slopes.ndim == 0 or slopes.shape[-1] != self.n_data:
            raise ValueError(f"slopes must have {self.n_data} entries on the last axis (2pM), got {slopes.shape}")
        if not np.all(np.isfinite(slopes)):
            raise ValueError("slopes must be finite numbers; got NaN or inf (a dropped frame? mask it out first)")
        return slopes @ self._predict_reconstructor.T

    # ---------------------------------------------------------- phase space
    def _require_phase(self) -> None:
        if not self.phase_space:
            raise ValueError("this Predictor was built with phase_space=False; rebuild with phase_space=True")
        self.factorize()

    @cached_array
    def prior_variance_phase(self) -> NDArray[np.float64]:
        """Piston-free prior variance at the grid nodes (rad²)."""
        k0, rows, cols, grand = self.tables.node_diagonal_stats(0.0)
        return k0 - rows - cols + grand

    @cached_array
    def posterior_variance_phase(self) -> NDArray[np.float64]:
        """Piston-free posterior variance of the predicted phase at the grid nodes (rad²)."""
        self._require_phase()
        return self.prior_variance_phase - np.einsum("ij,ij->j", self._Zph, self._Zph)

    def posterior_covariance_phase(self) -> NDArray[np.float64]:
        """Full piston-free posterior covariance of the predicted phase at the nodes (rad²).

        Dense ``n_nodes × n_nodes``: meant for small grids (refused above 8000 nodes).
        """
        self._require_phase()
        n = self.wfs.grid.n_nodes
        if n > 8000:
            raise ValueError(f"posterior_covariance_phase is dense; the grid has {n} nodes (> 8000): use the diagonal")
        C = self.tables.node_products(0.0, np.eye(n))
        C = 0.5 * (C + C.T)
        C -= C.mean(axis=0, keepdims=True)
        C -= C.mean(axis=1, keepdims=True)
        C -= self._Zph.T @ self._Zph
        return 0.5 * (C + C.T)

    def reconstructor_phase(self, dtype: type = np.float64) -> NDArray:
        """``R`` (n_nodes × 2pM): stacked slopes → piston-free predicted phase (rad)."""
        self._require_phase()
        return np.ascontiguousarray(self.factor.solve_upper(self._Zph).T, dtype=dtype)

    # ------------------------------------------------ error of another estimator
    def error_covariance_dm(self, R: NDArray[np.float64]) -> NDArray[np.float64]:
        """DM-coefficient error covariance of estimator ``R`` if this predictor's model is true.

        ``Cov(c* − R W) = C_post + (R − R_opt)(C_WW + C_n)(R − R_opt)ᵀ``, where
        ``R`` maps the same data layout (``lags``) to DM coefficients.
        """
        self.factorize()
        R = np.asarray(R, dtype=float)
        if R.shape != (self.dm_ls.n_actuators, self.n_data):
            raise ValueError(f"R must be {(self.dm_ls.n_actuators, self.n_data)}, got {R.shape}")
        if self.precision == "float32":
            D = R - self.reconstructor_dm()
            return self.posterior_covariance_dm + D @ self.data_operator(np.ascontiguousarray(D.T))
        D = self.factor.matmul_lower(R - self.reconstructor_dm())
        return self.posterior_covariance_dm + D @ D.T

    def error_variance_phase(self, R: NDArray[np.float64]) -> NDArray[np.float64]:
        """Phase-space error variance map of estimator ``R`` (n_nodes × 2pM) under this model."""
        self._require_phase()
        R = np.asarray(R, dtype=float)
        if R.shape != (self.wfs.grid.n_nodes, self.n_data):
            raise ValueError(f"R must be {(self.wfs.grid.n_nodes, self.n_data)}, got {R.shape}")
        D = self.factor.matmul_lower(R - self.reconstructor_phase())
        return self.posterior_variance_phase + np.einsum("ij,ij->i", D, D)

    def summary(self) -> dict:
        """Small dictionary describing this predictor (for result files)."""
        return {
            "kernel": self.kernel.to_dict(),
            "S": self.wfs.S,
            "wfs": self.wfs.to_dict(),
            "lags": list(self.lags),
            "delay": self.delay,
            "dt": self.dt,
            "noise_variance": float(np.mean(self.noise_variance)),
            "snr": self.snr,
            "n_data": self.n_data,
            "jitter": self.jitter,
            "precision": self.precision,
        }
