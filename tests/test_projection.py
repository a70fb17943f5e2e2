"""DM influence template, interior actuators, and the table-based DM projections against dense ones."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.covariance import CovarianceTables
from stgpao.dm import DeformableMirror
from stgpao.geometry import Telescope
from stgpao.kernels import FrozenFlowKernel
from stgpao.posterior import Predictor
from stgpao.projection import DMProjection
from stgpao.wfs import ShackHartmann

from oracles import prior_kernel, state_space


@pytest.fixture
def medium_telescope() -> Telescope:
    """8×8 lenslets over 1.6 m, no obstruction: with a 2-pitch influence cutoff some actuators are interior."""
    return Telescope(diameter=1.6, obstruction=0.0, n_lenslets=8)


@pytest.mark.parametrize("S", [1, "2+1", 3, 4])
def test_influence_matrix_is_the_truncated_gaussian(S, medium_telescope):
    grid = ShackHartmann(medium_telescope, S).grid
    dm = DeformableMirror(medium_telescope, coupling=0.3, cutoff=2.5)
    H = dm.influence_matrix(grid).toarray()
    xy, act, d = grid.xy, dm.actuator_xy, medium_telescope.pitch
    r2 = ((xy[:, None, 0] - act[None, :, 0]) ** 2 + (xy[:, None, 1] - act[None, :, 1]) ** 2) / d**2
    expected = np.where(r2 <= 2.5**2 + 1e-9, 0.3**r2, 0.0)
    np.testing.assert_allclose(H, expected, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("S", [1, "2+1", 3])
def test_interior_actuators_have_their_whole_cutoff_disc_on_nodes_in_use(S, medium_telescope):
    grid = ShackHartmann(medium_telescope, S).grid
    dm = DeformableMirror(medium_telescope, cutoff=2.0)
    fit = dm.least_squares(grid)
    # every lattice point (in use or not) within the cutoff of each actuator
    pad = 3 * grid.stride + 2
    k = np.arange(-pad, grid.n_side + pad)
    c = -medium_telescope.diameter / 2 + (k + grid.node_offset) * grid.h
    X, Y = np.meshgrid(c, c)
    d = medium_telescope.pitch
    lattice = np.stack([X.ravel(), Y.ravel()], axis=1)
    expected = []
    for ax, ay in dm.actuator_xy:
        near = np.hypot(lattice[:, 0] - ax, lattice[:, 1] - ay) <= 2.0 * d + 1e-9
        used = np.hypot(grid.xy[:, 0] - ax, grid.xy[:, 1] - ay) <= 2.0 * d + 1e-9
        expected.append(near.sum() == used.sum())
    np.testing.assert_array_equal(fit.interior, expected)
    assert 4 <= fit.interior.sum() < fit.n_actuators  # both kinds are exercised


@pytest.mark.parametrize("S, exposure", [(1, False), ("2+1", False), (3, True)])
@pytest.mark.slow
def test_table_projection_equals_dense_projection(S, exposure, medium_telescope, two_layer_atm):
    extra = dict(exposure_time=1.2e-3, exposure_substeps=3) if exposure else {}
    wfs = ShackHartmann(medium_telescope, S, **extra)
    k = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    tables = CovarianceTables(wfs, k)
    fit = DeformableMirror(medium_telescope, cutoff=2.0).least_squares(wfs.grid)
    proj = DMProjection(tables, fit)
    assert proj.interior.size >= 4 and proj.edge.size >= 4
    G = fit.project(np.eye(wfs.grid.n_nodes))  # dense G Π
    xy = wfs.grid.xy
    for tau in (0.0, 3e-3):
        C = k(xy[:, 0][:, None] - xy[:, 0][None], xy[:, 1][:, None] - xy[:, 1][None], tau)
        dense = G @ C @ G.T
        np.testing.assert_allclose(proj.covariance(tau), dense, rtol=1e-9, atol=1e-9 * np.abs(dense).max())
    taus = [3e-3, 7e-3]
    for tau, B in zip(taus, proj.cross_covariance(taus)):
        dense = G @ tables.cross_covariance_frame(tau)  # the gathered node–slope covariance (tested dense elsewhere)
        np.testing.assert_allclose(B, dense, rtol=1e-9, atol=1e-9 * np.abs(dense).max())


@pytest.mark.parametrize("S, prior", [(1, "ff"), ("2+1", "waff")])
@pytest.mark.slow
def test_dm_space_with_interior_actuators_equals_state_space(S, prior, medium_telescope, two_layer_atm):
    wfs = ShackHartmann(medium_telescope, S)
    k = prior_kernel(prior, two_layer_atm, n_angles=12)
    dm = DeformableMirror(medium_telescope, cutoff=2.0)
    pred = Predictor(wfs, k, lags=[0, 2], delay=1.5, dt=two_layer_atm.dt, snr=20, dm=dm).factorize()
    assert pred.projection.interior.size >= 4
    C_post, R, _ = state_space(pred)
    G = pred.dm_ls.project(np.eye(wfs.grid.n_nodes))
    np.testing.assert_allclose(pred.reconstructor_dm(), G @ R, rtol=1e-8, atol=1e-8 * np.abs(G @ R).max())
    Cdm = G @ C_post @ G.T
    np.testing.assert_allclose(pred.posterior_covariance_dm, Cdm, atol=1e-8 * np.abs(Cdm).max())
    # the fast surface variance is the diagonal of Π H C Hᵀ Π
    PiH = pred.dm_ls.H.toarray()
    PiH -= PiH.mean(axis=0, keepdims=True)
    np.testing.assert_allclose(pred.posterior_variance_dm, np.einsum("ij,jk,ik->i", PiH, Cdm, PiH), rtol=1e-8)


def test_projection_refuses_a_fit_on_another_grid(medium_telescope, two_layer_atm):
    k = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    tables = CovarianceTables(ShackHartmann(medium_telescope, 1), k)
    fit = DeformableMirror(medium_telescope).least_squares(ShackHartmann(medium_telescope, 2).grid)
    with pytest.raises(ValueError, match="same PhaseGrid"):
        DMProjection(tables, fit)


def test_mirror_symmetries_are_found_only_where_they_hold(medium_telescope, two_layer_atm):
    wfs = ShackHartmann(medium_telescope, 3)
    k = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    proj = DMProjection(CovarianceTables(wfs, k), DeformableMirror(medium_telescope, cutoff=2.0).least_squares(wfs.grid))
    gens = proj._mirror_symmetries(0.0)  # isotropic at equal times, centred pupil: both flips and the transpose
    assert len(gens) == 3
    for p in gens:
        assert sorted(p) == list(range(proj.dm_ls.n_actuators)) and np.any(p != np.arange(p.size))
    # with the wind the lag-τ kernel has none of them (layers at 31° and 200°)
    assert proj._mirror_symmetries(3e-3) == []
