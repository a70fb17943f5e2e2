"""S-GP reconstruct-and-hold: temporal term, budget vs exact error."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import Atmosphere, Layer, structure_function
from stgpao.geometry import Telescope
from stgpao.system import AOSystem

from oracles import dense_joint


@pytest.fixture(scope="module")
def small_system():
    return AOSystem(telescope=Telescope(1.2, 0.0, 6), S=4, snr=50)


def test_temporal_variance_is_the_frozen_flow_structure_function():
    # one layer: Var(φ(x, t+τ) − φ(x, t)) = D(|v| τ), before piston removal
    atm = Atmosphere(r0=0.15, L0=20.0, layers=(Layer(1.0, 10.0, 30.0),))
    sysm = AOSystem(telescope=Telescope(1.2, 0.0, 6), atmosphere=atm, S=4, snr=50)
    hb = sysm.hold_baseline(delay=2.0)
    k = sysm.true_kernel
    tau = hb.tau
    pointwise = 2 * k.variance - 2 * float(k(0.0, 0.0, tau))
    assert pointwise == pytest.approx(float(structure_function(10.0 * tau, 0.15, 20.0)), rel=1e-9)
    # piston removal can only lower it, and not by much for a 4 cm shift
    t = hb.temporal_variance_phase
    assert np.all(t <= pointwise * (1 + 1e-9)) and np.all(t > 0.5 * pointwise)


def test_budget_and_exact_hold_error(small_system):
    sysm = small_system
    hb = sysm.hold_baseline(delay=2.0)
    ff = sysm.predictor("ff", lags=[0], delay=2.0)
    # reconstruct-and-hold is never better than the optimal predictor from the same frame
    assert np.all(hb.exact_variance_dm >= ff.posterior_variance_dm * (1 - 1e-9))
    assert np.all(hb.exact_variance_phase >= ff.posterior_variance_phase * (1 - 1e-9))
    # holding for zero frames leaves only the spatial posterior
    hb0 = sysm.hold_baseline(delay=0.0)
    np.testing.assert_allclose(hb0.exact_variance_dm, hb0.spatial.posterior_variance_dm, rtol=1e-8)


def test_budget_terms_and_the_dropped_cross_term_equal_the_dense_ones(small_system):
    # error of hold: Π φ(τ) − R w(0) = Δ + e0 with Δ = Π (φ(τ) − φ(0)), e0 = Π φ(0) − R w(0).
    # The budget is Var Δ + Var e0; the exact error adds X + Xᵀ, X = Cov(Δ, e0) =
    # Π (C_τ0 − C_00) (Π − Aᵀ Rᵀ), here from the hand-written kernel and stencil.
    hb = small_system.hold_baseline(delay=2.0)
    C, Ab, _ = dense_joint(hb.truth)  # nodes at t = 0 (the frame), then at t = τ (the target)
    n = hb.wfs.grid.n_nodes
    A = Ab[:, :n]
    Pi = np.eye(n) - 1.0 / n
    C00, Ct0 = C[:n, :n], C[n:, :n]
    fit = hb.truth.dm_ls
    G = fit.project(np.eye(n))
    temporal = G @ Pi @ (2 * C00 - Ct0 - Ct0.T) @ Pi @ G.T
    scale = np.abs(G @ Pi @ C00 @ Pi @ G.T).max()  # the terms cancel from this size; FFT round-off ~1e-9 of it
    np.testing.assert_allclose(hb.temporal_covariance_dm, temporal, rtol=0, atol=1e-8 * scale)
    X = Pi @ (Ct0 - C00) @ (Pi - A.T @ hb.spatial.reconstructor_phase().T)
    cross = fit.surface_variance(G @ (X + X.T) @ G.T)
    np.testing.assert_allclose(hb.exact_variance_dm - hb.budget_variance_dm, cross, rtol=0, atol=1e-8 * scale)
    # the cross term is not negligible: a few per cent of the total here
    assert abs(cross.sum()) > 0.01 * hb.exact_variance_dm.sum()


def test_prediction_gain_ordering(small_system):
    sysm = small_system
    hb = sysm.hold_baseline(delay=2.0)
    ff = sysm.predictor("ff", lags=5, delay=2.0)
    waff = sysm.predictor("waff", lags=5, delay=2.0)
    g_ff = np.median(hb.budget_variance_dm / ff.posterior_variance_dm)
    g_waff = np.median(hb.budget_variance_dm / waff.posterior_variance_dm)
    assert g_ff > g_waff > 1.0
