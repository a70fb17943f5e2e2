"""The non-predictive S-GP baseline: reconstruct the latest frame, hold it for d frames.

Two error measures (docs/method.md, "The S-GP baseline"):

* the paper's **error budget**: spatial posterior variance of the latest
  frame plus the temporal variance ``Var(φ(t + dΔt) − φ(t))`` under the true
  atmosphere (``2c(0) − 2k(τ)`` in phase space; its DM-filtered version in
  DM space), both piston-free;
* the **exact** error covariance of the reconstruct-and-hold estimator under
  the true atmosphere, which includes the cross term the budget drops.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from .dm import DeformableMirror, DMLeastSquares
from .kernels import Kernel
from .posterior import Predictor, cached_array
from .wfs import ShackHartmann

__all__ = ["HoldBaseline"]


@dataclass(repr=False)
class HoldBaseline:
    """S-GP reconstruct-and-hold, evaluated under a true spatiotemporal kernel.

    Parameters
    ----------
    wfs : ShackHartmann
    spatial_kernel : Kernel
        The S-GP prior (static).
    true_kernel : Kernel
        The atmosphere's spatiotemporal kernel (e.g. FF-GP of all layers).
    delay : float
        Hold time in frames.
    dt : float
        Frame period in seconds.
    noise_variance : float or ndarray (2M,)
        Slope-noise variance in rad²/m²: the mean σ² (spread by the sensor's
        ``noise`` model) or one variance per slope of a frame.
    dm : DeformableMirror, optional
    phase_space : bool, optional
    """

    wfs: ShackHartmann
    spatial_kernel: Kernel
    true_kernel: Kernel
    delay: float
    dt: float
    noise_variance: float | NDArray[np.float64]
    dm: DeformableMirror | None = None
    phase_space: bool | None = None

    def __post_init__(self) -> None:
        self.dm = self.dm if self.dm is not None else DeformableMirror(self.wfs.telescope)
        common: dict[str, Any] = dict(dt=self.dt, noise_variance=self.noise_variance, dm=self.dm, phase_space=self.phase_space)
        self.spatial = Predictor(self.wfs, self.spatial_kernel, lags=[0], delay=0.0, **common)
        self.truth = Predictor(self.wfs, self.true_kernel, lags=[0], delay=self.delay, dm_ls=self.spatial.dm_ls, **common)

    def __repr__(self) -> str:
        """Two lines: the spatial prior that reconstructs, the hold, and the prior the error is judged under."""
        nv = self.noise_variance
        return "\n".join(
            [
                f"HoldBaseline (S-GP): reconstruct the latest frame with {type(self.spatial_kernel).__name__}, "
                f"hold it {self.delay:g} frames ({self.delay * self.dt * 1e3:.3g} ms)",
                f"  error judged under {type(self.true_kernel).__name__}; {self.wfs.n_lenslets} lenslets, "
                f"noise variance {float(np.mean(nv)):.3g} rad²/m²",
            ]
        )

    # ------------------------------------------- the Reconstructor protocol
    #: The prior's name (:class:`stgpao.posterior.Reconstructor`).
    kind: ClassVar[str] = "sgp"

    @property
    def lags(self) -> tuple[int, ...]:
        """Past frames read: the latest only, ``(0,)``."""
        return (0,)

    @property
    def dm_ls(self) -> DMLeastSquares:
        """The DM fitting operator of the node maps (the spatial predictor's)."""
        return self.spatial.dm_ls

    @property
    def jitter(self) -> float:
        """Jitter added to the spatial predictor's data covariance (rad²/m²)."""
        return self.spatial.jitter

    @property
    def variance_dm(self) -> NDArray[np.float64]:
        """The model's own DM-space error claim: the paper's error budget :attr:`budget_variance_dm` (rad²).

        The exact error of reconstruct-and-hold under the true kernel is :attr:`exact_variance_dm`.
        """
        return self.budget_variance_dm

    def reconstructor_dm(self, dtype: type = np.float64) -> NDArray:
        """``R`` (n_act × 2M): the latest frame's slopes (rad/m) → DM coefficients (rad), held ``delay`` frames."""
        return self.spatial.reconstructor_dm(dtype)

    def predict(self, slopes: NDArray) -> NDArray[np.float64]:
        """DM coefficients (rad) for frame ``k + delay`` from the slopes ``(..., 2M)`` (rad/m) of frame ``k``."""
        return self.spatial.predict(slopes)

    @property
    def tau(self) -> float:
        """Hold time ``d Δt`` in seconds."""
        return self.delay * self.dt

    # ---------------------------------------------------------------- DM space
    @cached_array
    def temporal_covariance_dm(self) -> NDArray[np.float64]:
        """DM-coefficient covariance of ``φ(t + τ) − φ(t)`` under the true kernel."""
        proj = self.truth.projection
        P0 = self.truth.prior_covariance_dm
        Q = proj.covariance(self.tau, symmetric=False)
        C = 2 * P0 - Q - Q.T
        return 0.5 * (C + C.T)

    @cached_array
    def temporal_variance_dm(self) -> NDArray[np.float64]:
        """DM-space temporal variance map (rad²)."""
        return self.truth.dm_ls.surface_variance(self.temporal_covariance_dm)

    @cached_array
    def budget_variance_dm(self) -> NDArray[np.float64]:
        """The paper's budget in DM space: spatial posterior + temporal variance (rad²)."""
        return self.spatial.posterior_variance_dm + self.temporal_variance_dm

    @cached_array
    def exact_covariance_dm(self) -> NDArray[np.float64]:
        """Exact DM-coefficient error covariance of reconstruct-and-hold (rad²)."""
        return self.truth.error_covariance_dm(self.spatial.reconstructor_dm())

    @cached_array
    def exact_variance_dm(self) -> NDArray[np.float64]:
        """Exact DM-space error variance map of reconstruct-and-hold (rad²)."""
        return self.truth.dm_ls.surface_variance(self.exact_covariance_dm)

    # ------------------------------------------------------------- phase space
    @cached_array
    def temporal_variance_phase(self) -> NDArray[np.float64]:
        """Piston-free ``Var(φ(t + τ) − φ(t))`` at the nodes (rad²)."""
        t = self.truth.tables
        k0, r0, c0, g0 = t.node_diagonal_stats(0.0)
        kt, rt, ct, gt = t.node_diagonal_stats(self.tau)
        return 2 * (k0 - r0 - c0 + g0) - 2 * (kt - rt - ct + gt)

    @cached_array
    def budget_variance_phase(self) -> NDArray[np.float64]:
        """The paper's budget in phase space (rad²)."""
        return self.spatial.posterior_variance_phase + self.temporal_variance_phase

    @cached_array
    def exact_variance_phase(self) -> NDArray[np.float64]:
        """Exact phase-space error variance of reconstruct-and-hold (rad²)."""
        return self.truth.error_variance_phase(self.spatial.reconstructor_phase())
