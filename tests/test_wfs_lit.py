"""The lit-area slope model, photon-noise weights and the optical gain.

References are written out here: the lit-area mean of an analytic gradient by
dense quadrature (no bilinear interpolant), the interior stencil from its
closed form, dense ``A C Aᵀ`` from the hand-written frozen-flow kernel of
``tests/oracles.py`` and the state-space posterior with a per-slope noise.
"""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import paper_atmosphere
from stgpao.covariance import CovarianceTables
from stgpao.geometry import Telescope, paper_telescope
from stgpao.kernels import FrozenFlowKernel
from stgpao.posterior import Predictor
from stgpao.system import AOSystem
from stgpao.wfs import ShackHartmann

from oracles import atmosphere_layers, dense_prior, frozen_flow_covariance, state_space


def _lit_mean_gradient(tel: Telescope, grad, n: int = 400):
    """Mean of ``grad(x, y) -> (gx, gy)`` over the lit part of every valid lenslet, by an n × n mid-point rule."""
    d, D = tel.pitch, tel.diameter
    u = (np.arange(n) + 0.5) / n * d
    out = np.empty((2, tel.n_valid))
    for m, (i, j) in enumerate(tel.lenslet_index):
        x, y = np.meshgrid(-D / 2 + j * d + u, -D / 2 + i * d + u)
        lit = tel.in_pupil(x, y)
        gx, gy = grad(x, y)
        out[0, m], out[1, m] = gx[lit].mean(), gy[lit].mean()
    return out.ravel()


@pytest.mark.parametrize("S", [1, "2+1", 4, 6])
def test_lit_model_is_exact_for_tilt_and_blind_to_piston(S):
    tel = paper_telescope()
    wfs = ShackHartmann(tel, S, model="lit", gain=0.8)
    xy = wfs.grid.xy
    s = wfs.slopes(0.37 * xy[:, 0] - 1.25 * xy[:, 1] + 0.3)
    M = wfs.n_lenslets
    np.testing.assert_allclose(s[:M], 0.8 * 0.37, rtol=1e-11)
    np.testing.assert_allclose(s[M:], 0.8 * -1.25, rtol=1e-11)
    assert np.max(np.abs(wfs.slopes(np.full(wfs.grid.n_nodes, 4.2)))) < 1e-10
    assert wfs.edge_lenslets.size > 0  # the annular pupil has partly lit lenslets


def test_interior_lit_stencil_is_the_interpolated_edge_difference():
    """S = 4: s_x = Σ_r ω_r [(φ_{r,4} + φ_{r,3}) − (φ_{r,0} + φ_{r,−1})] / (2d), ω = (1, 7, 8, 8, 7, 1)/32."""
    tel = paper_telescope()
    wfs = ShackHartmann(tel, 4, model="lit")
    d = tel.pitch
    omega = np.array([1, 7, 8, 8, 7, 1]) / 32
    ref = np.zeros((6, 6))
    ref[:, 4] = ref[:, 5] = omega / (2 * d)
    ref[:, 0] = ref[:, 1] = -omega / (2 * d)
    assert wfs.stencil_shift == 1
    np.testing.assert_allclose(wfs.stencil_x, ref, atol=1e-12 / d)
    np.testing.assert_allclose(wfs.stencil_y, ref.T, atol=1e-12 / d)
    # the vertex grids already sample the lenslet edges: their lit interior stencil is the paper's
    for S in (1, "2+1"):
        np.testing.assert_allclose(
            ShackHartmann(tel, S, model="lit").stencil_x, ShackHartmann(tel, S, model="stencil").stencil_x, atol=1e-12
        )


@pytest.mark.slow
def test_lit_model_matches_a_dense_quadrature_over_partly_lit_lenslets():
    tel = paper_telescope()
    a, b, c = 7.0, -5.0, 0.4  # rad/m: ~1.4 and 1.0 rad across a lenslet
    grad = lambda x, y: (a * np.cos(a * x + b * y + c), b * np.cos(a * x + b * y + c))  # noqa: E731
    truth = _lit_mean_gradient(tel, grad, n=200)
    M = tel.n_valid
    edge = ShackHartmann(tel, 4, model="lit").edge_lenslets
    part = ShackHartmann(tel, 4).lit_fraction < 0.999
    rows = np.concatenate([part, part])
    errs = {}
    for model, S in (("lit", 4), ("lit", 8), ("stencil", 8)):
        wfs = ShackHartmann(tel, S, model=model)
        xy = wfs.grid.xy
        s = wfs.slopes(np.sin(a * xy[:, 0] + b * xy[:, 1] + c))
        errs[model, S] = np.sqrt(np.mean((s - truth)[rows] ** 2) / np.mean(truth[rows] ** 2))
    assert part.sum() >= 40 and set(np.nonzero(part)[0]) <= set(edge) and M == 204
    # the lit model converges to the lit-area mean (second order in h); the square stencil does not
    assert errs["lit", 4] < 0.03
    assert errs["lit", 8] / errs["lit", 4] < 0.3
    assert errs["stencil", 8] > 5 * errs["lit", 4]


@pytest.mark.parametrize("S", [1, 4])
@pytest.mark.slow
def test_tables_with_edge_rows_equal_dense_A_C_At(S, two_layer_atm):
    tel = Telescope(diameter=1.6, obstruction=0.2, n_lenslets=6)
    wfs = ShackHartmann(tel, S, model="lit", gain=0.9, noise="photon")
    assert wfs.edge_lenslets.size > 0
    t = CovarianceTables(wfs, FrozenFlowKernel.from_atmosphere(two_layer_atm))
    layers = atmosphere_layers(two_layer_atm)
    kern = lambda dx, dy, tau: frozen_flow_covariance(dx, dy, tau, two_layer_atm.r0, layers)  # noqa: E731
    times = np.array([0.0, -2e-3, -6e-3])
    A = wfs.operator.toarray()
    p = len(times)
    Ab = np.kron(np.eye(p), A)
    ref = Ab @ dense_prior(kern, wfs, times) @ Ab.T
    C = t.data_covariance(times, noise_variance=0.0, lower_only=False)
    np.testing.assert_allclose(C, ref, rtol=1e-9, atol=1e-10 * np.abs(ref).max())
    assert abs(t.slope_variance() / np.mean(np.diag(ref[: A.shape[0], : A.shape[0]])) - 1) < 1e-9
    xy = wfs.grid.xy
    Kx = kern(xy[:, 0][:, None] - xy[:, 0][None], xy[:, 1][:, None] - xy[:, 1][None], 7e-3)
    np.testing.assert_allclose(t.cross_covariance_frame(7e-3), Kx @ A.T, rtol=1e-9, atol=1e-10 * np.abs(Kx @ A.T).max())
    V = np.random.default_rng(1).standard_normal((wfs.grid.n_nodes, 3))
    for tau, P in zip([3e-3, 7e-3], t.cross_covariance_products([3e-3, 7e-3], V)):
        Kt = kern(xy[:, 0][:, None] - xy[:, 0][None], xy[:, 1][:, None] - xy[:, 1][None], tau)
        np.testing.assert_allclose(P, V.T @ Kt @ A.T, rtol=1e-8, atol=1e-10 * np.abs(P).max())


@pytest.mark.slow
def test_dm_cross_covariance_with_edge_rows_uses_interior_and_edge_actuators(two_layer_atm):
    tel = Telescope(diameter=4.0, obstruction=0.1, n_lenslets=20)
    s = AOSystem(
        telescope=tel, atmosphere=two_layer_atm, S=4, dm_cutoff=1.5, wfs_model="lit", exposure_time=1e-3, exposure_substeps=2
    )
    pr = s.predictor("ff", lags=2)
    proj = pr.projection
    assert proj.interior.size > 0 and proj.edge.size > 0 and pr.tables.edge.size > 0
    for tau in (2e-3, 5e-3):
        X = pr.tables.cross_covariance_frame(tau)
        ref = np.vstack([pr.dm_ls.Ht @ X, X.sum(axis=0, keepdims=True)])
        np.testing.assert_allclose(proj.raw_cross([tau])[0], ref, rtol=1e-9, atol=1e-11 * np.abs(ref).max())


def test_photon_noise_weights_scale_with_the_inverse_lit_fraction():
    tel = paper_telescope()
    wfs = ShackHartmann(tel, 4, noise="photon")
    f = wfs.lit_fraction
    w = wfs.noise_weights
    assert abs(w.mean() - 1) < 1e-12
    np.testing.assert_allclose(w[: tel.n_valid] * f, w[: tel.n_valid][np.argmax(f)] * f.max(), rtol=1e-12)
    assert 1.3 < w.max() / w.min() <= 2.0 + 1e-9  # valid lenslets are at least half lit
    np.testing.assert_array_equal(ShackHartmann(tel, 4).noise_weights, 1.0)
    # the S/N sets the MEAN noise variance; the data covariance carries σ² w on its diagonal
    t = CovarianceTables(wfs, FrozenFlowKernel.from_atmosphere(paper_atmosphere(), [0]))
    C0 = t.data_covariance(np.array([0.0, -2e-3]), 0.0, lower_only=False)
    C1 = t.data_covariance(np.array([0.0, -2e-3]), 0.5, lower_only=False)
    np.testing.assert_allclose(np.diag(C1 - C0), 0.5 * np.tile(w, 2), rtol=1e-12)
    with pytest.raises(ValueError, match="noise_variance"):
        t.data_covariance(np.array([0.0]), np.ones(5))


def test_per_slope_noise_posterior_equals_the_state_space_formula(two_layer_atm):
    tel = Telescope(diameter=0.8, obstruction=0.25, n_lenslets=4)
    wfs = ShackHartmann(tel, 1, model="lit", noise="photon")
    kernel = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    nv = 0.02 * np.random.default_rng(3).uniform(0.5, 2.0, wfs.n_slopes)
    pred = Predictor(wfs, kernel, lags=[0, 2], delay=1.5, dt=2e-3, noise_variance=nv, phase_space=True)
    C_post, R, _ = state_space(pred)
    np.testing.assert_allclose(pred.posterior_variance_phase, np.diag(C_post), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(pred.reconstructor_phase(), R, rtol=1e-6, atol=1e-8 * np.abs(R).max())
    np.testing.assert_allclose(pred.slope_noise_variance, nv)


def test_gain_scales_slopes_and_reconstructor_not_the_posterior():
    """Slopes g A φ with noise g² σ²: the same information, so the posterior is unchanged and R scales as 1/g."""
    tel = Telescope(diameter=1.2, obstruction=0.2, n_lenslets=6)
    atm = paper_atmosphere()
    out = {}
    for g in (1.0, 0.85):
        s = AOSystem(telescope=tel, atmosphere=atm, S=4, snr=30.0, wfs_model="lit", wfs_noise="photon", wfs_gain=g)
        assert (
            abs(
                s.noise_variance
                / (g * g * AOSystem(telescope=tel, atmosphere=atm, S=4, snr=30.0, wfs_model="lit").noise_variance)
                - 1
            )
            < 1e-12
        )
        pr = s.predictor("ff", lags=3)
        out[g] = (pr.posterior_variance_dm, pr.reconstructor_dm())
        xy = s.wfs().grid.xy
        np.testing.assert_allclose(s.wfs().slopes(xy[:, 0])[: tel.n_valid], g, rtol=1e-11)
    np.testing.assert_allclose(out[0.85][0], out[1.0][0], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(out[0.85][1] * 0.85, out[1.0][1], rtol=1e-7, atol=1e-9 * np.abs(out[1.0][1]).max())


def test_bad_sensor_options_are_refused():
    tel = paper_telescope()
    for kw, word in (({"model": "square"}, "model"), ({"noise": "poisson"}, "noise"), ({"gain": 0.0}, "gain")):
        with pytest.raises(ValueError, match=word):
            ShackHartmann(tel, 4, **kw)
