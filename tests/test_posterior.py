"""Data-space posterior against the paper's state-space formula, and its basic laws."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stgpao.covariance import CovarianceTables
from stgpao.kernels import FrozenFlowKernel, SpatialKernel, WindAveragedKernel
from stgpao.lags import parse_lags
from stgpao.posterior import Predictor
from stgpao.wfs import ShackHartmann

from oracles import dense_error_covariance, dense_prior, prior_function, prior_kernel, sensor_matrix, state_space, stencil_sensor


@pytest.mark.parametrize("S", [1, "2+1", 4])
@pytest.mark.parametrize("prior", ["ff", "waff"])
@pytest.mark.slow
def test_data_space_equals_state_space(S, prior, tiny_telescope, two_layer_atm):
    wfs = ShackHartmann(tiny_telescope, S)
    k = prior_kernel(prior, two_layer_atm, n_angles=16)
    pred = Predictor(wfs, k, lags=[0, 2], delay=1.5, dt=two_layer_atm.dt, snr=20).factorize()
    C_post, R, C = state_space(pred)
    assert np.linalg.cond(C) < 1e10  # the oracle itself is trustworthy
    np.testing.assert_allclose(pred.posterior_variance_phase, np.diag(C_post), rtol=1e-8, atol=1e-8 * np.max(np.diag(C_post)))
    assert np.max(np.abs(pred.reconstructor_phase() - R)) <= 1e-8 * np.max(np.abs(R))
    np.testing.assert_allclose(pred.posterior_covariance_phase(), C_post, atol=1e-8 * np.max(np.diag(C_post)))
    # DM space: the fit of the phase-space quantities
    G = pred.dm_ls.project(np.eye(wfs.grid.n_nodes))
    np.testing.assert_allclose(pred.reconstructor_dm(), G @ R, rtol=1e-8, atol=1e-8 * np.abs(G @ R).max())
    Cdm = G @ C_post @ G.T
    np.testing.assert_allclose(pred.posterior_covariance_dm, Cdm, atol=1e-8 * np.abs(Cdm).max())


@pytest.mark.slow
def test_tables_equal_dense_slope_covariance_with_exposure_averaging(tiny_telescope, two_layer_atm):
    # the dense reference: hand-written frozen-flow kernel and S = 4 stencil (tests/oracles.py)
    wfs = stencil_sensor(tiny_telescope, 4, exposure_time=1.5e-3, exposure_substeps=3)
    k = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    hand = prior_function(k)
    tables = CovarianceTables(wfs, k)
    times = np.array([0.0, -2e-3, -6e-3])
    C = tables.data_covariance(times, noise_variance=0.0, lower_only=False)
    sub = np.concatenate([t + wfs.exposure_offsets for t in times])
    Cd = dense_prior(hand, wfs, sub)
    n, A = wfs.grid.n_nodes, sensor_matrix(wfs)
    ns = len(wfs.exposure_offsets)
    Aexp = np.zeros((len(times) * A.shape[0], len(sub) * n))
    for a in range(len(times)):
        for j in range(ns):
            Aexp[a * A.shape[0] : (a + 1) * A.shape[0], (a * ns + j) * n : (a * ns + j + 1) * n] = A / ns
    np.testing.assert_allclose(C, Aexp @ Cd @ Aexp.T, rtol=1e-10, atol=1e-10 * np.abs(C).max())
    # node–slope cross-covariance at the target time
    X = tables.cross_covariance_frame(4e-3 - times[1])
    Cx = dense_prior(hand, wfs, np.concatenate([[4e-3], times[1] + wfs.exposure_offsets]))
    Xd = Cx[:n, n:] @ np.concatenate([A / ns] * ns, axis=1).T
    np.testing.assert_allclose(X, Xd, rtol=1e-10, atol=1e-10 * np.abs(Xd).max())


def test_node_products_equal_dense(tiny_telescope, two_layer_atm, rng):
    wfs = ShackHartmann(tiny_telescope, "2+1")
    k = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    t = CovarianceTables(wfs, k)
    X = rng.normal(size=(wfs.grid.n_nodes, 5))
    xy = wfs.grid.xy
    # the tables hold the kernel less its point variance k(0, 0) (a constant piston-free products remove);
    # the reference is the hand-written frozen-flow kernel
    hand = prior_function(k)
    C = hand(xy[:, 0][:, None] - xy[:, 0][None], xy[:, 1][:, None] - xy[:, 1][None], 3e-3) - hand(0.0, 0.0, 0.0)
    np.testing.assert_allclose(t.node_products(3e-3, X), C @ X, rtol=1e-9, atol=1e-9 * np.abs(C @ X).max())


@pytest.mark.parametrize("S", [1, 4])
def test_posterior_variance_never_above_prior(S, tiny_telescope, atm):
    wfs = ShackHartmann(tiny_telescope, S)
    for k in (FrozenFlowKernel.from_atmosphere(atm), SpatialKernel.from_atmosphere(atm)):
        pred = Predictor(wfs, k, lags=3, delay=2, dt=atm.dt, snr=4)
        assert np.all(pred.posterior_variance_phase <= pred.prior_variance_phase + 1e-9)
        assert np.all(pred.posterior_variance_phase > 0)
        assert np.all(pred.posterior_variance_dm <= pred.prior_variance_dm + 1e-9)
        assert np.all(pred.posterior_variance_dm > 0)
        # the DM posterior covariance stays positive semi-definite
        assert np.linalg.eigvalsh(pred.posterior_covariance_dm).min() > -1e-9 * pred.prior_variance_dm.max()


@settings(max_examples=15, deadline=None)
@given(
    lags=st.lists(st.integers(0, 12), min_size=1, max_size=4, unique=True),
    extra=st.integers(0, 12),
    delay=st.floats(0.0, 4.0),
)
@pytest.mark.slow
def test_adding_a_past_frame_never_increases_the_trace(lags, extra, delay):
    from stgpao.atmosphere import paper_atmosphere
    from stgpao.geometry import Telescope

    if extra in lags:
        extra = max(lags) + 1
    atm = paper_atmosphere()
    wfs = ShackHartmann(Telescope(0.8, 0.0, 4), 1)
    k = FrozenFlowKernel.from_atmosphere(atm)
    t = CovarianceTables(wfs, k)
    a = Predictor(wfs, k, lags=lags, delay=delay, dt=atm.dt, snr=10, tables=t)
    b = Predictor(wfs, k, lags=list(lags) + [extra], delay=delay, dt=atm.dt, snr=10, tables=t, dm_ls=a.dm_ls)
    assert b.a_optimality_dm() <= a.a_optimality_dm() * (1 + 1e-10)
    assert np.sum(b.posterior_variance_phase) <= np.sum(a.posterior_variance_phase) * (1 + 1e-10)


def test_predict_is_the_state_space_posterior_mean(tiny_telescope, two_layer_atm, rng):
    wfs = ShackHartmann(tiny_telescope, 4)
    pred = Predictor(wfs, FrozenFlowKernel.from_atmosphere(two_layer_atm), lags=2, dt=two_layer_atm.dt, snr=50)
    W = rng.normal(size=(3, pred.n_data))
    _, R, _ = state_space(pred)  # the paper's reconstructor, from the hand-written kernel and stencil
    G = pred.dm_ls.project(np.eye(wfs.grid.n_nodes))
    ref = W @ (G @ R).T
    np.testing.assert_allclose(pred.predict(W), ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
    R32 = pred.reconstructor_dm(np.float32)
    assert R32.dtype == np.float32 and np.allclose(R32, pred.reconstructor_dm(), rtol=1e-6, atol=1e-6 * abs(R32).max())
    with pytest.raises(ValueError, match="slopes"):
        pred.predict(W[:, :-1])


@pytest.mark.slow
def test_error_of_another_estimator_equals_the_dense_error(tiny_telescope, two_layer_atm):
    wfs = ShackHartmann(tiny_telescope, 4)
    ff = Predictor(wfs, FrozenFlowKernel.from_atmosphere(two_layer_atm), lags=2, dt=two_layer_atm.dt, snr=50)
    waff = Predictor(
        wfs, WindAveragedKernel.from_atmosphere(two_layer_atm), lags=2, dt=two_layer_atm.dt, noise_variance=ff.noise_variance
    )
    # Cov(G Π φ* − R W) for the WAFF-GP reconstructor under the FF-GP truth, from the dense joint prior
    G = ff.dm_ls.project(np.eye(wfs.grid.n_nodes))
    E = dense_error_covariance(ff, waff.reconstructor_phase())
    ref = G @ E @ G.T
    got = ff.error_covariance_dm(waff.reconstructor_dm())
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
    np.testing.assert_allclose(ff.error_variance_phase(waff.reconstructor_phase()), np.diag(E), rtol=1e-8)
    # a mis-specified prior is worse under the true model
    assert np.trace(got) > np.trace(ff.posterior_covariance_dm)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(lags=[]), "lags"),
        (dict(lags=0), "history"),
        (dict(lags=[0, -1]), "lags"),
        (dict(lags=[0, 0]), "distinct"),
        (dict(delay=-1.0), "delay"),
        (dict(delay=float("nan")), "delay"),
        (dict(snr=None), "snr"),
        (dict(snr=-3), "snr"),
        (dict(snr=None, noise_variance=0.0), "noise_variance"),
    ],
)
def test_bad_predictor_inputs(kwargs, name, tiny_telescope, atm):
    wfs = ShackHartmann(tiny_telescope, 1)
    base = dict(lags=2, delay=2.0, dt=atm.dt, snr=10)
    base.update(kwargs)
    with pytest.raises(ValueError, match=name):
        Predictor(wfs, FrozenFlowKernel.from_atmosphere(atm), **base)


def test_parse_lags():
    assert parse_lags(3) == (0, 1, 2)
    assert parse_lags([0, 5, 13]) == (0, 5, 13)


def test_dm_projection_matches_direct_projection_with_exposure_averaging(tiny_telescope, two_layer_atm):
    wfs = ShackHartmann(tiny_telescope, 4, exposure_time=1.2e-3, exposure_substeps=3)
    k = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    pred = Predictor(wfs, k, lags=[0, 3], delay=1.7, dt=two_layer_atm.dt, snr=30).factorize()
    direct = np.concatenate(
        [pred.dm_ls.project(pred.tables.cross_covariance_frame(pred.target_time - t)) for t in pred.times], axis=1
    )
    np.testing.assert_allclose(pred.cross_dm, direct, rtol=1e-9, atol=1e-9 * np.abs(direct).max())
    # and the DM prior equals the projection of the dense node covariance (hand-written kernel)
    xy = wfs.grid.xy
    C = prior_function(k)(xy[:, 0][:, None] - xy[:, 0][None], xy[:, 1][:, None] - xy[:, 1][None], 0.0)
    G = pred.dm_ls.project(np.eye(wfs.grid.n_nodes))
    np.testing.assert_allclose(pred.prior_covariance_dm, G @ C @ G.T, rtol=1e-9, atol=1e-9 * np.abs(C).max())
