"""Independent dense reference computations for the tests (the paper's formulas, point by point).

The frozen-flow kernel (:func:`frozen_flow_covariance`) and the lenslet
stencils (:func:`sensor_matrix`) here are written out by hand from their
definitions, with no call into ``stgpao.kernels``, ``stgpao.atmosphere`` or
``stgpao.wfs``, so that the conventions they pin cannot drift together with
the code under test:

* frozen flow ``ψ(x, t) = φ(x + v t)``: ``Cov(ψ(x1, t1), ψ(x2, t2)) =
  Σ_l ρ_l c_l(|x1 − x2 + (t1 − t2) v_l|)``;
* frame lag ``ℓ`` is at ``t = −ℓ Δt`` (lag 0, the latest frame, at 0) and the
  predicted frame at ``t = +d Δt``;
* S = 1 (Fried) slope: mean of the two edge differences over the pitch;
  S = 4: mean of the 4 × 3 neighbour differences inside the lenslet over the
  pixel size; each frame ``[s_x of the M valid lenslets, s_y]``.
"""

from __future__ import annotations

import inspect
import math

import numpy as np
from scipy.special import gamma, kv

from stgpao.kernels import FrozenFlowKernel, Kernel, WindAveragedKernel
from stgpao.posterior import Predictor
from stgpao.wfs import ShackHartmann


# ----------------------------------------------------------------- von Kármán, frozen flow
def von_karman(r, r0: float, L0: float):
    """Von Kármán phase covariance (rad²) written out: the standard constant with 2^(5/6), not the paper's √2."""
    r = np.abs(np.asarray(r, dtype=float))
    const = gamma(11 / 6) / (2 ** (5 / 6) * math.pi ** (8 / 3)) * (24 / 5 * gamma(6 / 5)) ** (5 / 6)
    x = 2 * math.pi * r / L0
    with np.errstate(invalid="ignore"):
        shape = np.where(x > 0, x ** (5 / 6) * kv(5 / 6, np.where(x > 0, x, 1.0)), 2 ** (-1 / 6) * gamma(5 / 6))
    return const * (L0 / r0) ** (5 / 3) * shape


def frozen_flow_covariance(dx, dy, tau, r0: float, layers):
    """``Σ_l w_l c(|δ + τ v_l|)`` with ``layers`` = [(weight, L0, speed m/s, direction deg)], δ = x1 − x2, τ = t1 − t2."""
    dx, dy, tau = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (dx, dy, tau)))
    out = np.zeros(dx.shape)
    for w, L0, speed, direction in layers:
        vx = speed * math.cos(math.radians(direction))
        vy = speed * math.sin(math.radians(direction))
        out += w * von_karman(np.sqrt((dx + tau * vx) ** 2 + (dy + tau * vy) ** 2), r0, L0)
    return out


def atmosphere_layers(atm, idx=None):
    """``[(weight, L0, speed, direction)]`` of an Atmosphere, read from its plain fields (weights normalised here)."""
    lays = list(atm.layers) if idx is None else [atm.layers[i] for i in idx]
    total = sum(l.cn2 for l in atm.layers)
    return [(l.cn2 / total, atm.L0 if l.L0 is None else l.L0, l.speed, l.direction) for l in lays]


def kernel_layers(kernel: FrozenFlowKernel):
    """``[(weight, L0, speed, direction)]`` from a FrozenFlowKernel's parameters (not its evaluation)."""
    out = []
    for w, L0, v in zip(kernel.weights, kernel.L0s, kernel.velocities):
        out.append((float(w), float(L0), float(math.hypot(v[0], v[1])), math.degrees(math.atan2(v[1], v[0]))))
    return out


def prior_function(kernel: Kernel):
    """A callable ``k(dx, dy, tau)``: the hand-written frozen flow for a FrozenFlowKernel, the kernel itself otherwise."""
    if type(kernel) is FrozenFlowKernel:
        layers = kernel_layers(kernel)
        return lambda dx, dy, tau: frozen_flow_covariance(dx, dy, tau, kernel.r0, layers)
    return kernel


# ----------------------------------------------------------------------- lenslet stencils
def stencil_sensor(telescope, S, **kwargs) -> ShackHartmann:
    """A ShackHartmann with the plain stencil slope model, uniform noise and unit gain, whatever the defaults."""
    params = inspect.signature(ShackHartmann).parameters
    for key, value in (("model", "stencil"), ("noise", "uniform"), ("gain", 1.0)):
        if key in params:
            kwargs.setdefault(key, value)
    return ShackHartmann(telescope, S, **kwargs)


def _node_lookup(wfs: ShackHartmann):
    h = wfs.grid.h
    return {(int(round(x / h * 2)), int(round(y / h * 2))): k for k, (x, y) in enumerate(wfs.grid.xy)}, h


def sensor_matrix(wfs: ShackHartmann):
    """Dense ``A`` (2M × n_nodes) for S = 1 or S = 4, built lenslet by lenslet from node coordinates."""
    S = wfs.S
    if S not in (1, 4):
        raise ValueError("the hand-written stencils cover S = 1 and S = 4 only")
    tel = wfs.telescope
    d, D = tel.pitch, tel.diameter
    ids, h = _node_lookup(wfs)
    node = lambda x, y: ids[(int(round(x / h * 2)), int(round(y / h * 2)))]  # noqa: E731
    M = tel.n_valid
    A = np.zeros((2 * M, wfs.grid.n_nodes))
    for m, (i, j) in enumerate(tel.lenslet_index):  # lenslet (row i, column j) covers [x0, x0 + d] × [y0, y0 + d]
        x0, y0 = -D / 2 + j * d, -D / 2 + i * d
        if S == 1:  # corners; s_x = [(φ(x0+d, y0) − φ(x0, y0)) + (φ(x0+d, y0+d) − φ(x0, y0+d))] / (2d)
            for y in (y0, y0 + d):
                A[m, node(x0 + d, y)] += 1 / (2 * d)
                A[m, node(x0, y)] -= 1 / (2 * d)
            for x in (x0, x0 + d):
                A[M + m, node(x, y0 + d)] += 1 / (2 * d)
                A[M + m, node(x, y0)] -= 1 / (2 * d)
        else:  # 4 × 4 pixel centres at x0 + (k + 1/2) h; mean of the 4 × 3 neighbour differences / h
            hp = d / 4
            c = x0 + (np.arange(4) + 0.5) * hp
            r = y0 + (np.arange(4) + 0.5) * hp
            for a in range(4):
                for b in range(3):
                    A[m, node(c[b + 1], r[a])] += 1 / (12 * hp)
                    A[m, node(c[b], r[a])] -= 1 / (12 * hp)
                    A[M + m, node(c[a], r[b + 1])] += 1 / (12 * hp)
                    A[M + m, node(c[a], r[b])] -= 1 / (12 * hp)
    return A


def _plain_stencil_sensor(wfs: ShackHartmann) -> bool:
    """True where the hand-written stencil describes ``wfs`` (S = 1 or 4, the plain stencil model, unit gain)."""
    model = getattr(wfs, "model", "stencil")
    gain = float(getattr(wfs, "gain", 1.0))
    return wfs.S in (1, 4) and model == "stencil" and gain == 1.0 and wfs.exposure_time == 0.0


def frame_times(pred: Predictor):
    """Times of the data frames and of the target from the convention alone: ``−ℓ Δt`` and ``+d Δt`` (s)."""
    return [-float(l) * pred.dt for l in pred.lags], float(pred.delay) * pred.dt


# ------------------------------------------------------------------------ dense posteriors
def dense_prior(kernel, wfs: ShackHartmann, times):
    """Point-by-point prior over (frames..., target) on the grid nodes: the paper's C_prior."""
    xy = wfs.grid.xy
    X = np.tile(xy, (len(times), 1))
    T = np.repeat(np.asarray(times, float), len(xy))
    return kernel(X[:, 0][:, None] - X[:, 0][None], X[:, 1][:, None] - X[:, 1][None], T[:, None] - T[None])


def dense_joint(pred: Predictor):
    """The dense ingredients of the paper's posterior, independent of the predictor's own conventions.

    Returns ``(C, Ab, noise)``: the joint node prior over (frames in ``lags``
    order, target) from the hand-written kernel where it applies, the
    block-diagonal sensor matrix (hand-written stencils for S = 1 and 4), and
    the noise variance per stacked slope.
    """
    wfs = pred.wfs
    t_frames, t_target = frame_times(pred)
    C = dense_prior(prior_function(pred.kernel), wfs, t_frames + [t_target])
    A = sensor_matrix(wfs) if _plain_stencil_sensor(wfs) else wfs.operator.toarray()
    n, p, m = wfs.grid.n_nodes, len(pred.lags), A.shape[0]
    Ab = np.zeros((p * m, (p + 1) * n))
    for a in range(p):
        Ab[a * m : (a + 1) * m, a * n : (a + 1) * n] = A
    nv = np.asarray(pred.noise_variance, dtype=float).ravel()
    if nv.size == 1:  # the mean σ², spread over the slopes by the sensor's noise model (uniform: ones)
        nv = nv[0] * np.asarray(getattr(wfs, "noise_weights", np.ones(m)), dtype=float)
    noise = np.tile(nv, p)
    return C, Ab, noise


def state_space(pred: Predictor):
    """Paper eqs. (stgp_posterior), (recontructor): explicit inverses, then the target marginal."""
    C, Ab, noise = dense_joint(pred)
    n, p = pred.wfs.grid.n_nodes, len(pred.lags)
    Cn_inv = np.diag(1.0 / noise)
    C_post = np.linalg.inv(Ab.T @ Cn_inv @ Ab + np.linalg.inv(C))
    R = (C_post @ Ab.T @ Cn_inv)[p * n :]
    Pi = np.eye(n) - 1.0 / n
    return Pi @ C_post[p * n :, p * n :] @ Pi, Pi @ R, C


def dense_error_covariance(pred: Predictor, R_phase):
    """Covariance of ``Π φ* − R W`` under the dense joint prior, for a phase-space estimator ``R`` (n_nodes × 2pM)."""
    C, Ab, noise = dense_joint(pred)
    n, p = pred.wfs.grid.n_nodes, len(pred.lags)
    Pi = np.eye(n) - 1.0 / n
    A_data = Ab[:, : p * n]
    C_ww = A_data @ C[: p * n, : p * n] @ A_data.T + np.diag(noise)
    C_tw = Pi @ C[p * n :, : p * n] @ A_data.T
    C_tt = Pi @ C[p * n :, p * n :] @ Pi
    return C_tt - R_phase @ C_tw.T - C_tw @ R_phase.T + R_phase @ C_ww @ R_phase.T


def prior_kernel(prior: str, atmosphere, n_angles: int = 16) -> Kernel:
    """FF-GP (``"ff"``) or WAFF-GP (``"waff"``, ``n_angles`` directions) of an atmosphere."""
    if prior == "ff":
        return FrozenFlowKernel.from_atmosphere(atmosphere)
    return WindAveragedKernel.from_atmosphere(atmosphere, n_angles=n_angles)
