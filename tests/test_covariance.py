"""Stationarity tables and their fast paths against dense point-by-point covariances.

The dense references use the hand-written frozen-flow kernel and lenslet
stencils of ``tests/oracles.py``, so a slip in the frozen-flow sign or in a
stencil shows here as well as in the kernel and sensor tests.
"""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import paper_atmosphere
from stgpao.covariance import CovarianceTables, _fast_lattice
from stgpao.geometry import Telescope
from stgpao.kernels import FrozenFlowKernel
from stgpao.system import AOSystem
from stgpao.wfs import ShackHartmann

from oracles import atmosphere_layers, dense_prior, frozen_flow_covariance, sensor_matrix, stencil_sensor


def _hand_kernel(atm):
    layers = atmosphere_layers(atm)
    return lambda dx, dy, tau: frozen_flow_covariance(dx, dy, tau, atm.r0, layers)


@pytest.mark.parametrize("S", [1, 4])
def test_data_covariance_equals_the_dense_oracle(S, two_layer_atm):
    tel = Telescope(diameter=0.8, obstruction=0.0, n_lenslets=4)
    wfs = stencil_sensor(tel, S)
    t = CovarianceTables(wfs, FrozenFlowKernel.from_atmosphere(two_layer_atm))
    times = np.array([0.0, -2e-3, -6e-3])  # lags 0, 1, 3 at Δt = 2 ms
    C = t.data_covariance(times, noise_variance=0.0, lower_only=False)
    A = sensor_matrix(wfs)
    Cd = dense_prior(_hand_kernel(two_layer_atm), wfs, times)
    n, p = wfs.grid.n_nodes, len(times)
    Ab = np.kron(np.eye(p), A)
    ref = Ab @ Cd @ Ab.T
    np.testing.assert_allclose(C, ref, rtol=1e-9, atol=1e-10 * np.abs(ref).max())
    assert C.shape == (p * A.shape[0], p * A.shape[0]) and Cd.shape == (p * n, p * n)


@pytest.mark.parametrize("S", [1, 4])
def test_node_slope_cross_covariance_equals_the_dense_oracle(S, two_layer_atm):
    tel = Telescope(diameter=0.8, obstruction=0.0, n_lenslets=4)
    wfs = stencil_sensor(tel, S)
    t = CovarianceTables(wfs, FrozenFlowKernel.from_atmosphere(two_layer_atm))
    tau = 7e-3  # target 7 ms after the frame
    xy = wfs.grid.xy
    dx, dy = xy[:, 0][:, None] - xy[:, 0][None], xy[:, 1][:, None] - xy[:, 1][None]
    ref = _hand_kernel(two_layer_atm)(dx, dy, tau) @ sensor_matrix(wfs).T
    np.testing.assert_allclose(t.cross_covariance_frame(tau), ref, rtol=1e-9, atol=1e-10 * np.abs(ref).max())


def test_slope_variance_is_the_mean_diagonal(two_layer_atm):
    tel = Telescope(diameter=1.2, obstruction=0.2, n_lenslets=6)
    wfs = stencil_sensor(tel, 4)
    t = CovarianceTables(wfs, FrozenFlowKernel.from_atmosphere(two_layer_atm))
    A = sensor_matrix(wfs)
    xy = wfs.grid.xy
    C0 = _hand_kernel(two_layer_atm)(xy[:, 0][:, None] - xy[:, 0][None], xy[:, 1][:, None] - xy[:, 1][None], 0.0)
    assert t.slope_variance() == pytest.approx(np.mean(np.diag(A @ C0 @ A.T)), rel=1e-10)


# --- the fast paths of the core agree with the direct ones ----------------------------------------
@pytest.mark.parametrize("tau", [2e-3, -7e-3, 3.1e-2])
def test_tabulated_von_karman_lattice_matches_direct(tau: float) -> None:
    s = AOSystem(telescope=Telescope(1.6, 0.14, 8), atmosphere=paper_atmosphere(), S=4)
    t = s.tables("mix")
    for k in (s.kernel("ff"), s.kernel("mix"), 2.0 * s.kernel("ff")):
        fast, direct = _fast_lattice(k, t.grid.h, t.half, tau), k.lattice(t.grid.h, t.half, tau)
        assert np.max(np.abs(fast - direct) / np.abs(direct)) < 1e-12


@pytest.mark.parametrize("S", [1, "2+1", 4])
def test_cross_covariance_products_match_gather(S) -> None:
    s = AOSystem(telescope=Telescope(1.2, 0.14, 6), atmosphere=paper_atmosphere(), S=S, exposure_time=1e-3,
                 exposure_substeps=2)
    t = s.tables("ff")
    rng = np.random.default_rng(3)
    V = rng.standard_normal((t.grid.n_nodes, 5))
    taus = [4e-3, 1.1e-2]
    for tau, P in zip(taus, t.cross_covariance_products(taus, V, chunk=2)):
        ref = V.T @ t.cross_covariance_frame(tau)
        assert np.max(np.abs(P - ref)) < 1e-10 * np.max(np.abs(ref))
