"""Closed-loop SCAO on the physical system, with a pure delay of ``d`` frames.

Timing: frame ``k`` is the atmosphere at ``t = k Δt``; the DM holds the
command ``c_k`` during that frame; the SH sees the residual
``φ_k − H c_k`` (HCIPy, photon noise) and gives the calibrated closed-loop
slopes ``s_k``.  The command computed from frame ``k`` is applied at frame
``k + d`` (``d = 2``), the delay the predictors are built for.

Controllers:

* :class:`Integrator` – ``c_{k+d} = c_{k+d−1} + g R₀ s_k`` with ``R₀`` the
  S-GP (latest-frame MMSE) reconstructor and loop gain ``g``;
* :class:`PseudoOpenLoop` – a stgpao reconstructor ``R`` (S-GP + hold,
  WAFF-GP, FF-GP) applied to pseudo-open-loop slopes
  ``s^ol_k = s_k + D c_k`` (``D``: the measured interaction matrix,
  calibrated), stacked over its lags: ``c_{k+d} = R [s^ol_{k−ℓ}]``.

Science: the long-exposure PSF at the science wavelength, normalised to the
peak of the perfect PSF (so its maximum is the Strehl ratio), the residual
RMS over the pupil (piston removed) and residual maps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from numpy.typing import NDArray
from tqdm.auto import tqdm

from ..atmosphere import rad_to_nm
from .optics import PhysicalAO

__all__ = ["Controller", "Integrator", "PseudoOpenLoop", "ClosedLoopRun", "run_closed_loop", "halo_region"]

#: ``controller(k, s_cl, s_ol_history, last_command) → command for frame k + d`` (rad/m in, rad out).
Controller = Callable[[int, NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]


class Integrator:
    """Integrator ``c_{k+d} = c_{k+d−1} + gain · R₀ s_k`` on closed-loop slopes.

    Parameters
    ----------
    R0 : (n_act, 2M)
        Slopes (rad/m) → DM coefficients (rad) of the current frame.
    gain : float
        Loop gain (stable for ``gain < 1`` with a 2-frame delay).
    """

    def __init__(self, R0: NDArray[np.float64], gain: float) -> None:
        self.R0 = np.asarray(R0, dtype=np.float64)
        self.gain = float(gain)

    def __call__(self, k: int, s_cl: NDArray, s_ol: NDArray, last: NDArray) -> NDArray[np.float64]:
        return last + self.gain * (self.R0 @ s_cl)


class PseudoOpenLoop:
    """A stgpao reconstructor on pseudo-open-loop slopes: ``c_{k+d} = R [s^ol_{k−ℓ} for ℓ in lags]``.

    Frames before the first are taken as zero (the warm-up is not scored).
    """

    def __init__(self, R: NDArray[np.float64], lags: tuple[int, ...]) -> None:
        self.R = np.asarray(R, dtype=np.float64)
        self.lags = tuple(int(l) for l in lags)
        self._blocks = np.split(self.R, len(self.lags), axis=1)

    def __call__(self, k: int, s_cl: NDArray, s_ol: NDArray, last: NDArray) -> NDArray[np.float64]:
        out = np.zeros(self.R.shape[0])
        for Rb, l in zip(self._blocks, self.lags):
            if k - l >= 0:
                out += Rb @ s_ol[k - l]
        return out


@dataclass
class ClosedLoopRun:
    """What one closed-loop run measured (frames from ``n_warmup`` on).

    Attributes
    ----------
    rms_nm : (T,)
        Residual RMS over the pupil per frame, nm (all frames, warm-up included).
    psf : (n_focal,)
        Long-exposure PSF at the science wavelength / perfect peak.
    variance_map : (n_pixels²,)
        Temporal variance of the (piston-free) residual per pupil pixel, rad² at λ0.
    snapshot : (n_pixels²,)
        Residual phase (rad at λ0, piston-free) at the last frame.
    strehl_marechal : float
        Mean over frames of ``exp(−σ²)`` at the science wavelength.
    """

    rms_nm: NDArray[np.float64]
    psf: NDArray[np.float64]
    variance_map: NDArray[np.float64]
    snapshot: NDArray[np.float64]
    strehl_marechal: float
    n_warmup: int
    info: dict = field(default_factory=dict)

    @property
    def strehl(self) -> float:
        """Long-exposure Strehl ratio (peak of the normalised LE PSF)."""
        return float(np.max(self.psf))

    @property
    def mean_rms_nm(self) -> float:
        """``sqrt(mean σ²)`` over the scored frames, nm."""
        r = self.rms_nm[self.n_warmup :]
        return float(np.sqrt(np.mean(r**2)))


def run_closed_loop(
    psys: PhysicalAO,
    phase: NDArray[np.float32],
    controller: Controller,
    flux: float,
    slope_gain: float,
    interaction: NDArray[np.float64],
    rng: np.random.Generator,
    delay: int = 2,
    n_warmup: int = 50,
    progress: bool = True,
    label: str = "closed loop",
    science: bool = True,
    record: bool = False,
) -> ClosedLoopRun:
    """Run the loop over the frames of ``phase`` (T, n_pixels², rad at λ0).

    Parameters
    ----------
    controller : Controller
        ``controller(k, s_cl, s_ol_history, last_command) → next command``; ``s_ol_history[j]``
        holds the pseudo-open-loop slopes of frame ``j <= k``.
    flux : float
        Photons per frame entering the pupil (sets the photon noise).
    slope_gain : float
        Sensor gain: calibrated slopes are raw / ``slope_gain``.
    interaction : (2M, n_act)
        Calibrated interaction matrix for the pseudo-open-loop slopes.
    science : bool
        Form the long-exposure PSF, the Maréchal Strehl and the variance map (``False``: only the residual
        RMS, for telemetry, where the PSF is most of the cost).
    record : bool
        Keep the loop's telemetry in ``info``: ``"slopes"`` (T, 2M) the calibrated closed-loop slopes (rad/m),
        ``"commands"`` (T, n_act) the command in force at each frame (rad) and ``"noise"`` (T, 2M) their
        photon noise (the slopes less the noise-free centroids of the same image).
    """
    T = phase.shape[0]
    n_act = interaction.shape[1]
    commands = np.zeros((T + delay, n_act))
    s_ol = np.zeros((T, interaction.shape[0]))
    rms = np.empty(T)
    lam0 = psys.wavelength0
    to_sci = lam0 / psys.science_wavelength
    psf = np.zeros(psys.focal_grid.size)
    s1 = np.zeros(psys.grid.size)
    s2 = np.zeros(psys.grid.size)
    marechal, n_scored = 0.0, 0
    pupil = psys.pupil
    resid = np.zeros(psys.grid.size)
    kept = np.empty_like(s_ol) if record else None
    noise = np.empty_like(s_ol) if record else None
    for k in tqdm(range(T), desc=label, disable=not progress, leave=False):
        c = commands[k]
        resid = phase[k].astype(np.float64) - psys.dm_phase(c)
        image = psys.sh_image(resid)
        s_cl = psys.slopes(rng.poisson(image * flux).astype(np.float64)) / slope_gain
        if kept is not None and noise is not None:
            kept[k] = s_cl
            noise[k] = s_cl - psys.slopes(image) / slope_gain
        s_ol[k] = s_cl + interaction @ c
        commands[k + delay] = controller(k, s_cl, s_ol, commands[k + delay - 1])
        p = resid - resid[pupil].mean()
        rms[k] = float(rad_to_nm(math.sqrt(float(np.mean(p[pupil] ** 2))), lam0))
        if science and k >= n_warmup:
            psf += psys.psf(resid)
            s1 += p
            s2 += p * p
            marechal += math.exp(-float(np.mean(p[pupil] ** 2)) * to_sci**2)
            n_scored += 1
    n = max(n_scored, 1)
    var_map = s2 / n - (s1 / n) ** 2
    var_map[~pupil] = np.nan
    snap = resid - resid[pupil].mean()
    snap[~pupil] = np.nan
    psys.set_dm(None)
    info = {}
    if record:
        info = {"slopes": kept, "commands": commands[:T].copy(), "noise": noise}
    return ClosedLoopRun(rms, psf / n, var_map, snap, marechal / n, n_warmup, info)


def halo_region(
    psys: PhysicalAO, direction_deg: float, r_in: float = 2.0, r_out: float = 7.0, half_angle_deg: float = 30.0
) -> NDArray[np.bool_]:
    """Focal-plane mask of the wind-driven halo: ``r_in ≤ r ≤ r_out`` (λ/D) within ±``half_angle`` of the wind axis.

    Servo-lag error of a frozen-flow layer is largest at spatial frequencies
    parallel to its velocity, so the halo lies along the wind axis (both
    sides), inside the DM control radius ``N/2 λ/D``.
    """
    lod = psys.science_wavelength / psys.D
    x, y = np.asarray(psys.focal_grid.x) / lod, np.asarray(psys.focal_grid.y) / lod
    r = np.hypot(x, y)
    ang = np.degrees(np.arctan2(y, x)) - direction_deg
    ang = (ang + 90.0) % 180.0 - 90.0  # angle to the axis, in (−90, 90]
    return (r >= r_in) & (r <= r_out) & (np.abs(ang) <= half_angle_deg)
