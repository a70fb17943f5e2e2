"""Independent dense reference computations for the tests (the paper's formulas, point by point)."""

from __future__ import annotations

import numpy as np

from stgpao.kernels import FrozenFlowKernel, Kernel, WindAveragedKernel
from stgpao.posterior import Predictor
from stgpao.wfs import ShackHartmann


def dense_prior(kernel, wfs: ShackHartmann, times):
    """Point-by-point prior over (frames..., target) on the grid nodes: the paper's C_prior."""
    xy = wfs.grid.xy
    X = np.tile(xy, (len(times), 1))
    T = np.repeat(np.asarray(times, float), len(xy))
    return kernel(X[:, 0][:, None] - X[:, 0][None], X[:, 1][:, None] - X[:, 1][None], T[:, None] - T[None])


def state_space(pred: Predictor):
    """Paper eqs. (stgp_posterior), (recontructor): explicit inverses, then the target marginal."""
    wfs = pred.wfs
    times = list(pred.times) + [pred.target_time]
    C = dense_prior(pred.kernel, wfs, times)
    A = wfs.operator.toarray()
    n, p, m = wfs.grid.n_nodes, len(pred.lags), A.shape[0]
    Ab = np.zeros((p * m, (p + 1) * n))
    for a in range(p):
        Ab[a * m : (a + 1) * m, a * n : (a + 1) * n] = A
    Cn_inv = np.eye(p * m) / pred.noise_variance
    C_post = np.linalg.inv(Ab.T @ Cn_inv @ Ab + np.linalg.inv(C))
    R = (C_post @ Ab.T @ Cn_inv)[p * n :]
    Pi = np.eye(n) - 1.0 / n
    return Pi @ C_post[p * n :, p * n :] @ Pi, Pi @ R, C


def prior_kernel(prior: str, atmosphere, n_angles: int = 16) -> Kernel:
    """FF-GP (``"ff"``) or WAFF-GP (``"waff"``, ``n_angles`` directions) of an atmosphere."""
    if prior == "ff":
        return FrozenFlowKernel.from_atmosphere(atmosphere)
    return WindAveragedKernel.from_atmosphere(atmosphere, n_angles=n_angles)
