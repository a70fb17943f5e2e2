"""Stationarity tables and their fast paths against dense point-by-point covariances.

The dense references use the hand-written frozen-flow kernel and lenslet
stencils of ``tests/oracles.py``, so a slip in the frozen-flow sign or in a
stencil shows here as well as in the kernel and sensor tests.
"""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import paper_atmosphere, structure_function, von_karman_covariance
from stgpao.covariance import CovarianceTables
from stgpao.geometry import Telescope
from stgpao import kernels
from stgpao.kernels import FrozenFlowKernel
from stgpao.system import AOSystem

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
@pytest.mark.parametrize("L0", [20.0, 1e4])
def test_tabulated_von_karman_equals_the_bessel_function(L0: float) -> None:
    # from r = 0 through the whole table to beyond x = 2πr/L0 = 700, where the shape is below 1e-300
    r = np.concatenate([[0.0], np.geomspace(1e-6, 200 * L0, 600)])
    c0 = float(von_karman_covariance(0.0, 0.15, L0))
    exact, tab = von_karman_covariance(r, 0.15, L0), von_karman_covariance(r, 0.15, L0, tabulated=True)
    assert np.max(np.abs(tab - exact)) < 1e-13 * c0
    D, Dt = structure_function(r, 0.15, L0), structure_function(r, 0.15, L0, tabulated=True)
    assert np.max(np.abs(Dt - D)) < 2e-13 * c0
    small = r < 0.3 * L0 / (2 * np.pi)  # the series region: the same evaluation
    np.testing.assert_array_equal(Dt[small], D[small])


@pytest.mark.parametrize("tau", [2e-3, -7e-3, 3.1e-2])
def test_tabulated_von_karman_lattice_matches_direct(tau: float) -> None:
    s = AOSystem(telescope=Telescope(1.6, 0.14, 8), atmosphere=paper_atmosphere(), S=4)
    t = s.tables("mix")
    for k in (s.kernel("ff"), s.kernel("mix"), 2.0 * s.kernel("ff")):
        fast, direct = k.lattice_table(t.grid.h, t.half, tau), k.lattice(t.grid.h, t.half, tau)
        assert np.max(np.abs(fast - direct) / np.abs(direct)) < 1e-12
        # the relative form (what the tables hold) against the exact structure function, scaled by the variance
        fast, direct = k.lattice_table(t.grid.h, t.half, tau, relative=True), k.relative_lattice(t.grid.h, t.half, tau)
        assert np.max(np.abs(fast - direct)) < 1e-12 * k.variance


class _RenamedFrozenFlow(FrozenFlowKernel):
    """A subclass that changes nothing: it must keep the frozen-flow kernel's fast lattice."""


def test_a_frozen_flow_subclass_takes_the_fast_path_with_identical_tables(monkeypatch, two_layer_atm) -> None:
    tel = Telescope(diameter=1.2, obstruction=0.1, n_lenslets=6)
    wfs = stencil_sensor(tel, 4)
    base = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    sub = _RenamedFrozenFlow(base.r0, base.L0s, base.weights, base.velocities)
    taus = (2e-3, -6e-3)
    ref = CovarianceTables(wfs, base + 0.5 * base)
    ref_tables = [ref.kernel_table(tau) for tau in taus]

    # the exact (slow) frozen-flow lattice is not called for the subclass, alone, summed or scaled
    def slow(*args, **kwargs):
        raise AssertionError("the exact frozen-flow lattice was called: the subclass lost the fast path")

    monkeypatch.setattr(kernels.FrozenFlowKernel, "relative_lattice", slow)
    monkeypatch.setattr(kernels.FrozenFlowKernel, "lattice", slow)
    got = CovarianceTables(wfs, sub + 0.5 * sub)
    for tau, K in zip(taus, ref_tables):
        np.testing.assert_array_equal(got.kernel_table(tau), K)


@pytest.mark.parametrize("S", [1, "2+1", 4])
def test_cross_covariance_products_match_gather(S) -> None:
    s = AOSystem(telescope=Telescope(1.2, 0.14, 6), atmosphere=paper_atmosphere(), S=S, exposure_time=1e-3, exposure_substeps=2)
    t = s.tables("ff")
    rng = np.random.default_rng(3)
    V = rng.standard_normal((t.grid.n_nodes, 5))
    taus = [4e-3, 1.1e-2]
    for tau, P in zip(taus, t.cross_covariance_products(taus, V, chunk=2)):
        ref = V.T @ t.cross_covariance_frame(tau)
        assert np.max(np.abs(P - ref)) < 1e-10 * np.max(np.abs(ref))
