"""Integrators: the non-predictive baselines, tuned on training telemetry.

**What "integrator" means on open-loop telemetry.**  An integrator drives
the DM from the residual the sensor sees; with a linear sensor the
closed-loop slopes are the pseudo-open-loop slopes less the DM's,
``s^cl_k = s_k − D c_k`` (``D`` the interaction matrix, ``c_k`` the command
in force at frame ``k``).  So the loop can be run on recorded (pseudo-)open-
loop slopes exactly, frame by frame, with the loop's delay of ``d`` frames:

    e_k = R₀ (s_k − D c_k),    c_{k+d} = (1 − ℓ) c_{k+d−1} + M e_k,

``R₀`` the latest-frame reconstructor (rad per rad/m), ``ℓ`` the leak and
``M = g I`` (plain integrator) or ``M = B diag(g_j) P`` (modal gains on a
modal basis, :mod:`stgpao.controllers.modes`).  The residual is
``c*_k − c_k`` (``c*`` the true DM coefficients of frame ``k``), the same
DM-space quantity as a predictor's ``c*_{k+d} − ĉ``, and with the same
turbulence and noise it is what the closed loop of the linear sensor leaves
(:func:`stgpao.telemetry.simulate.simulate_telemetry`, ``loop="closed"``,
is this loop with ``ℓ = 0``).

* **Plain integrator at its best gain**: ``g`` and ``ℓ`` minimise the
  training telemetry's mean reconstructed residual ``eᵀ W e`` (``W`` the
  surface metric: the DM-space residual plus a constant noise term, since
  the noise of frame ``k`` is independent of ``c_k``), a bounded scalar
  search (:func:`scipy.optimize.minimize_scalar`) in ``g`` for each leak of
  a small grid.  No truth is used.
* **Optimised modal gains** (Gendron & Léna 1994): per mode ``j`` the
  one-sided temporal PSD of the pseudo-open-loop modal coefficient,
  ``Φ_j(f)`` (:func:`scipy.signal.welch`), less the white noise floor
  ``2 σ²_j / f_s``, is the turbulence PSD; the gain minimises
  ``∫ |E(f)|² Φ_turb(f) + |N(f)|² 2σ²_j/f_s df`` with the rejection
  ``E = 1/(1 + G)`` and noise transfer ``N = G/(1 + G)``,
  ``G(z) = g z^(−d) / (1 − (1 − ℓ) z^(−1))``, over a grid of stable
  gains.  The noise ``σ²_j`` is the propagated slope noise when it is known
  (e.g. from the telemetry fit) or, as Gendron & Léna do, the PSD's
  high-frequency floor.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..checks import check_int, check_positive
from .modes import ModalBasis

__all__ = [
    "integrator_reconstructor",
    "IntegratorSettings",
    "run_integrator",
    "gain_limit",
    "tune_integrator",
    "modal_gain_cost",
    "optimal_modal_gains",
    "tune_modal_integrator",
    "IntegratorController",
]


def integrator_reconstructor(D: NDArray[np.float64], regularization: float = 1e-3) -> NDArray[np.float64]:
    """Tikhonov least-squares reconstructor ``R = (DᵀD + α I)⁻¹ Dᵀ`` (n_act × 2M).

    ``α = regularization × mean eigenvalue of DᵀD``: modes the sensor sees
    well are inverted, poorly seen ones (waffle, edge actuators) get a gain
    ``λ/(λ + α) < 1``, so ``R D`` has eigenvalues in ``[0, 1)`` and the
    integrator is stable for every gain below the delay's limit.
    """
    check_positive("regularization", regularization)
    DtD = D.T @ D
    alpha = regularization * float(np.trace(DtD)) / DtD.shape[0]
    return np.linalg.solve(DtD + alpha * np.eye(DtD.shape[0]), D.T)


@dataclass(frozen=True)
class IntegratorSettings:
    """An integrator: ``c_{k+d} = (1 − leak) c_{k+d−1} + M R₀ (s_k − D c_k)``.

    Attributes
    ----------
    gain_matrix : (n_act, n_act)
        ``M``: ``g I`` or ``B diag(g_j) P``.
    leak : float
    delay : int
    info : dict
        How it was tuned (gains, leak, criterion).
    """

    gain_matrix: NDArray[np.float64]
    leak: float
    delay: int
    info: dict = field(default_factory=dict)


def gain_limit(delay: int, leak: float = 0.0) -> float:
    """Largest stable scalar gain of ``G(z) = g z^(−d)/(1 − (1−ℓ) z^(−1))`` (poles of ``1 + G`` inside the unit circle)."""
    d = check_int("delay", delay, 1)

    def stable(g: float) -> bool:
        poly = np.zeros(d + 1)
        poly[0], poly[1] = 1.0, -(1.0 - leak)
        poly[d] += g  # z^d − (1−ℓ) z^(d−1) + g
        return bool(np.all(np.abs(np.roots(poly)) < 1.0))

    lo, hi = 0.0, 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def run_integrator(
    slopes: NDArray[np.float64],
    R0: NDArray[np.float64],
    D: NDArray[np.float64],
    gain_matrix: NDArray[np.float64],
    leak: float,
    delay: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Run the integrator on (pseudo-)open-loop slopes (module notes).

    Returns
    -------
    commands : (T, n_act)
        The command in force at each frame (rad); zero for the first ``d`` frames.
    residual : (T, n_act)
        ``e_k = R₀ (s_k − D c_k)``, the reconstructed residual (0 at dropout frames, which are held).
    """
    s = np.asarray(slopes, dtype=np.float64)
    T = s.shape[0]
    n_act = D.shape[1]
    d = check_int("delay", delay, 1)
    RD = R0 @ D
    Rs = s @ R0.T
    good = np.isfinite(Rs).all(axis=1)
    Rs[~good] = 0.0
    c = np.zeros((T + d, n_act))
    e = np.zeros((T, n_act))
    keep = 1.0 - float(leak)
    M = np.asarray(gain_matrix, dtype=np.float64)
    for k in range(T):
        if good[k]:
            e[k] = Rs[k] - RD @ c[k]
        c[k + d] = keep * c[k + d - 1] + M @ e[k]
    return c[:T], e


def _criterion(e: NDArray[np.float64], W: NDArray[np.float64], start: int) -> float:
    x = e[start:]
    return float(np.mean(np.sum((x @ W) * x, axis=1)))


def tune_integrator(
    slopes: NDArray[np.float64],
    R0: NDArray[np.float64],
    D: NDArray[np.float64],
    W: NDArray[np.float64],
    delay: int = 2,
    leaks: tuple[float, ...] = (0.0, 0.003, 0.01, 0.03),
    warmup: int = 50,
) -> IntegratorSettings:
    """The plain integrator at its best gain and leak on training slopes (module notes).

    ``W`` is the surface metric (:func:`stgpao.controllers.modes.surface_metric`).
    """
    from scipy.optimize import minimize_scalar

    d = check_int("delay", delay, 1)
    n_act = D.shape[1]
    eye = np.eye(n_act)
    if np.shape(slopes)[0] <= warmup + d:
        raise ValueError(f"tuning the integrator needs more than {warmup + d} training frames, got {np.shape(slopes)[0]}")
    best: dict[str, Any] | None = None
    scan = []
    for leak in leaks:
        g_max = gain_limit(d, leak)

        def cost(g: float) -> float:
            _, e = run_integrator(slopes, R0, D, g * eye, leak, d)
            return _criterion(e, W, warmup)

        r = minimize_scalar(cost, bounds=(0.01, 0.98 * g_max), method="bounded", options={"xatol": 5e-3})
        row = {"leak": float(leak), "gain": float(r.x), "criterion_rad2": float(r.fun)}
        scan.append(row)
        if best is None or row["criterion_rad2"] < best["criterion_rad2"]:
            best = row
    assert best is not None
    info = {
        "kind": "integrator",
        **best,
        "scan": scan,
        "criterion": "mean e^T W e of the reconstructed residual, training frames",
    }
    return IntegratorSettings(best["gain"] * eye, best["leak"], d, info)


def modal_gain_cost(
    freqs: NDArray[np.float64],
    psd_turbulence: NDArray[np.float64],
    noise_density: NDArray[np.float64],
    gains: NDArray[np.float64],
    delay: int,
    dt: float,
    leak: float = 0.0,
) -> NDArray[np.float64]:
    """Residual variance ``∫ |E|² Φ_turb + |N|² Φ_noise df`` for each gain and mode → (n_gains, n_modes).

    ``freqs`` (n_f,) in Hz on ``[0, 1/(2 dt)]``, one-sided densities
    ``psd_turbulence`` (n_f, n_modes) and ``noise_density`` (n_modes,), in
    rad²/Hz; the integral is the trapezoid rule over ``freqs``.
    """
    f = np.asarray(freqs, dtype=np.float64)
    z1 = np.exp(-2j * np.pi * f * dt)  # z^(-1)
    g = np.asarray(gains, dtype=np.float64)[:, None]
    den = 1.0 - (1.0 - leak) * z1[None, :]  # G = g z^(-d) / den; E = den / (den + g z^(-d)), N = 1 − E
    num = g * z1[None, :] ** delay
    E2 = np.abs(den / (den + num)) ** 2
    N2 = np.abs(num / (den + num)) ** 2
    wq = np.zeros_like(f)  # trapezoid weights
    df = np.diff(f)
    wq[:-1] += 0.5 * df
    wq[1:] += 0.5 * df
    turb = (E2 * wq) @ np.asarray(psd_turbulence, dtype=np.float64)
    noise = (N2 * wq).sum(axis=1)[:, None] * np.asarray(noise_density, dtype=np.float64)[None, :]
    return turb + noise


def optimal_modal_gains(
    freqs: NDArray[np.float64],
    psd: NDArray[np.float64],
    noise_variance: NDArray[np.float64] | None,
    delay: int,
    dt: float,
    leak: float = 0.0,
    n_gains: int = 200,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-mode gains minimising :func:`modal_gain_cost` from measured PSDs (Gendron & Léna 1994).

    Parameters
    ----------
    freqs, psd :
        One-sided PSDs of the (pseudo-open-loop) modal coefficients, ``(n_f,)`` Hz and ``(n_f, n_modes)`` rad²/Hz.
    noise_variance : (n_modes,) or None
        Noise variance of each modal coefficient (rad²); ``None``: the
        median PSD over the highest fifth of the frequencies, as a white floor.
    delay, dt, leak :
        Loop delay (frames), frame period (s), leak.

    Returns
    -------
    gains : (n_modes,)
    noise_variance : (n_modes,)
        The noise used (rad²).
    """
    psd = np.asarray(psd, dtype=np.float64)
    fs = 1.0 / dt
    if noise_variance is None:
        top = freqs >= 0.8 * freqs.max()
        noise_density = np.median(psd[top], axis=0)
        noise_variance = noise_density * fs / 2.0
    else:
        noise_variance = np.asarray(noise_variance, dtype=np.float64)
        noise_density = 2.0 * noise_variance / fs
    turb = np.clip(psd - noise_density[None, :], 0.0, None)
    grid = np.linspace(0.0, 0.98 * gain_limit(delay, leak), n_gains + 1)[1:]
    cost = modal_gain_cost(freqs, turb, noise_density, grid, delay, dt, leak)
    return grid[np.argmin(cost, axis=0)], noise_variance


def tune_modal_integrator(
    modal: NDArray[np.float64],
    basis: ModalBasis,
    dt: float,
    delay: int = 2,
    noise_variance: NDArray[np.float64] | None = None,
    nperseg: int = 512,
    leak: float = 0.0,
) -> IntegratorSettings:
    """Modal-gain integrator from the temporal spectra of training modal coefficients ``modal`` (T, n_modes).

    Dropout (NaN) frames are replaced by zero before the PSD (they cost a
    little power, not a bias in the gains' ranking).
    """
    from scipy.signal import welch

    d = check_int("delay", delay, 1)
    m = np.nan_to_num(np.asarray(modal, dtype=np.float64))
    if m.shape[0] < 2 * min(nperseg, m.shape[0] // 2) or m.shape[0] < 16:
        raise ValueError(f"the modal gains need at least 16 training frames, got {m.shape[0]}")
    seg = min(nperseg, m.shape[0] // 2)
    f, P = welch(m, fs=1.0 / dt, nperseg=seg, axis=0, detrend="constant")
    gains, nv = optimal_modal_gains(f, P, noise_variance, d, dt, leak)
    M = basis.modes @ (gains[:, None] * basis.projection)
    info = {
        "kind": "modal_integrator",
        "gains": gains.tolist(),
        "noise_variance_rad2": nv.tolist(),
        "leak": leak,
        "nperseg": seg,
        "noise": "given" if noise_variance is not None else "PSD floor",
    }
    return IntegratorSettings(M, leak, d, info)


class IntegratorController:
    """An :class:`IntegratorSettings` as a closed-loop controller of :func:`stgpao.endtoend.closed_loop.run_closed_loop`.

    ``c_{k+d} = (1 − leak) c_{k+d−1} + M R₀ s^cl_k`` on the closed-loop slopes.
    """

    def __init__(self, settings: IntegratorSettings, R0: NDArray[np.float64]) -> None:
        self.MR = settings.gain_matrix @ np.asarray(R0, dtype=np.float64)
        self.keep = 1.0 - settings.leak

    def __call__(self, k: int, s_cl: NDArray, s_ol: NDArray, last: NDArray) -> NDArray[np.float64]:
        return self.keep * last + self.MR @ s_cl
