"""Measured edge-lenslet rows (:class:`stgpao.wfs.EdgeRows`) and their least-squares estimate.

References: dense ``A C Aᵀ`` from the hand-written frozen-flow kernel of
``tests/oracles.py`` with the operator whose rows were replaced by hand, and a
synthetic sensor with a known linear response for the regression.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from stgpao.covariance import CovarianceTables
from stgpao.endtoend.edge_response import measure_edge_rows, partly_lit_lenslets
from stgpao.geometry import Telescope
from stgpao.kernels import FrozenFlowKernel
from stgpao.wfs import EdgeRows, ShackHartmann

from oracles import atmosphere_layers, dense_prior, frozen_flow_covariance


def _random_rows(wfs: ShackHartmann, lenslets, rng) -> EdgeRows:
    """Rows of random weights on the nodes within one pitch of each lenslet centre, summing to zero."""
    tel, xy = wfs.telescope, wfs.grid.xy
    li, d, D = tel.lenslet_index, tel.pitch, tel.diameter
    R = np.zeros((2 * len(lenslets), wfs.grid.n_nodes))
    for k, e in enumerate(lenslets):
        c = np.array([-D / 2 + (li[e, 1] + 0.5) * d, -D / 2 + (li[e, 0] + 0.5) * d])
        near = np.nonzero(np.all(np.abs(xy - c) <= d, axis=1))[0]
        for ax in (0, 1):
            w = rng.standard_normal(near.size) / d
            R[k + ax * len(lenslets), near] = w - w.mean()
    return EdgeRows(np.asarray(lenslets), sp.csr_matrix(R), "test")


def test_edge_rows_replace_exactly_their_rows_of_the_operator():
    tel = Telescope(diameter=1.6, obstruction=0.2, n_lenslets=6)
    base = ShackHartmann(tel, 4, gain=0.9)
    lens = partly_lit_lenslets(base)
    E = _random_rows(base, lens, np.random.default_rng(0))
    wfs = ShackHartmann(tel, 4, gain=0.9, edge_rows=E)
    M = wfs.n_lenslets
    A, A0 = wfs.operator.toarray(), base.operator.toarray()
    rows = np.concatenate([lens, lens + M])
    other = np.setdiff1d(np.arange(2 * M), rows)
    np.testing.assert_array_equal(A[other], A0[other])  # the others keep the stencil and the gain
    np.testing.assert_array_equal(A[rows], E.rows.toarray())  # absolute: the gain does not scale them
    np.testing.assert_array_equal(wfs.edge_lenslets, np.sort(lens))
    assert lens.size > 0 and wfs.to_dict()["edge_rows"]["lenslets"] == lens.tolist()


@pytest.mark.parametrize("model", ["stencil", "lit"])
@pytest.mark.slow
def test_tables_with_measured_edge_rows_equal_dense_A_C_At(model, two_layer_atm):
    tel = Telescope(diameter=1.6, obstruction=0.2, n_lenslets=6)
    base = ShackHartmann(tel, 4, model=model)
    lens = partly_lit_lenslets(base)[::2]  # some of them: with "lit" the others stay lit-model edge rows
    wfs = ShackHartmann(
        tel, 4, model=model, gain=0.9, noise="photon", edge_rows=_random_rows(base, lens, np.random.default_rng(3))
    )
    t = CovarianceTables(wfs, FrozenFlowKernel.from_atmosphere(two_layer_atm))
    layers = atmosphere_layers(two_layer_atm)
    kern = lambda dx, dy, tau: frozen_flow_covariance(dx, dy, tau, two_layer_atm.r0, layers)  # noqa: E731
    times = np.array([0.0, -2e-3, -6e-3])
    A = wfs.operator.toarray()
    Ab = np.kron(np.eye(len(times)), A)
    ref = Ab @ dense_prior(kern, wfs, times) @ Ab.T
    C = t.data_covariance(times, noise_variance=0.0, lower_only=False)
    np.testing.assert_allclose(C, ref, rtol=1e-9, atol=1e-10 * np.abs(ref).max())
    xy = wfs.grid.xy
    V = np.random.default_rng(1).standard_normal((wfs.grid.n_nodes, 3))
    for tau, P in zip([3e-3, 7e-3], t.cross_covariance_products([3e-3, 7e-3], V)):
        Kt = kern(xy[:, 0][:, None] - xy[:, 0][None], xy[:, 1][:, None] - xy[:, 1][None], tau)
        np.testing.assert_allclose(P, V.T @ Kt @ A.T, rtol=1e-8, atol=1e-10 * np.abs(P).max())


@pytest.mark.slow
def test_regression_recovers_a_known_edge_response():
    """A sensor whose edge slopes are a known linear response plus white error: the rows come back."""
    tel = Telescope(diameter=1.6, obstruction=0.2, n_lenslets=6)
    wfs = ShackHartmann(tel, 4)
    rng = np.random.default_rng(7)
    lens = partly_lit_lenslets(wfs)
    true = _random_rows(wfs, lens, rng)
    phys = ShackHartmann(tel, 4, edge_rows=true)
    T = 4000
    phase = rng.standard_normal((T, wfs.grid.n_nodes)) + 3.0 * rng.standard_normal((T, 1))  # any piston
    slopes = phys.slopes(phase) + 0.05 * rng.standard_normal((T, wfs.n_slopes)) / tel.pitch
    got = measure_edge_rows(wfs, slopes, phase, radius=1.0, ridge=0.0)
    np.testing.assert_array_equal(got.lenslets, lens)
    err = np.linalg.norm((got.rows - true.rows).toarray()) / np.linalg.norm(true.rows.toarray())
    assert err < 0.02
    np.testing.assert_allclose(np.asarray(got.rows.sum(axis=1)).ravel(), 0.0, atol=1e-9 / tel.pitch)  # piston-blind
    # a smaller square cannot hold the response: the fit is worse
    small = measure_edge_rows(wfs, slopes, phase, radius=0.5, ridge=0.0)
    assert np.linalg.norm((small.rows - true.rows).toarray()) / np.linalg.norm(true.rows.toarray()) > 5 * err


def test_edge_rows_are_checked():
    tel = Telescope(diameter=1.6, obstruction=0.2, n_lenslets=6)
    wfs = ShackHartmann(tel, 4)
    n, M = wfs.grid.n_nodes, wfs.n_lenslets
    with pytest.raises(ValueError, match="edge_rows.rows"):
        ShackHartmann(tel, 4, edge_rows=EdgeRows(np.array([0, 1]), sp.csr_matrix((3, n))))
    with pytest.raises(ValueError, match="edge_rows.lenslets"):
        ShackHartmann(tel, 4, edge_rows=EdgeRows(np.array([0, M]), sp.csr_matrix((4, n))))
    with pytest.raises(ValueError, match="edge_rows.lenslets"):
        ShackHartmann(tel, 4, edge_rows=EdgeRows(np.array([1, 1]), sp.csr_matrix((4, n))))
    with pytest.raises(ValueError, match="EdgeRows"):
        ShackHartmann(tel, 4, edge_rows=(np.array([0]), sp.csr_matrix((2, n))))
    with pytest.raises(ValueError, match="slopes must be"):
        measure_edge_rows(wfs, np.zeros((10, 3)), np.zeros((10, n)))


def test_system_carries_the_edge_rows_at_its_discretization():
    from stgpao.system import AOSystem

    tel = Telescope(diameter=1.6, obstruction=0.2, n_lenslets=6)
    base = ShackHartmann(tel, 4)
    E = _random_rows(base, partly_lit_lenslets(base), np.random.default_rng(5))
    s = AOSystem(telescope=tel, S=4, wfs_edge_rows=E)
    np.testing.assert_array_equal(s.wfs().edge_lenslets, E.lenslets)
    assert s.wfs(8).edge_rows is None  # rows live on the grid of S only
    assert s.to_dict()["wfs_edge_rows"]["lenslets"] == E.lenslets.tolist()
    assert s.tables("ff").edge.size == 2 * E.lenslets.size


def test_config_key_wfs_edge_rows_loads_a_file_and_refuses_bad_ones(tmp_path):
    from stgpao.config import build_system, validate_config
    from stgpao.wfs import load_edge_rows, save_edge_rows

    tel = {"diameter": 1.6, "obstruction": 0.2, "n_lenslets": 6}
    base = build_system(validate_config({"telescope": tel})).wfs()
    E = _random_rows(base, partly_lit_lenslets(base), np.random.default_rng(9))
    path = tmp_path / "edge_rows.h5"
    save_edge_rows(path, E, {"test": True})
    back = load_edge_rows(path)
    np.testing.assert_array_equal(back.lenslets, E.lenslets)
    assert abs(back.rows - E.rows).max() == 0
    s = build_system(validate_config({"telescope": tel, "wfs": {"edge_rows": str(path)}}))
    np.testing.assert_array_equal(s.wfs().operator[E.lenslets].toarray(), E.rows[: E.lenslets.size].toarray())
    assert build_system(validate_config({})).wfs_edge_rows is None  # the default: no measured rows
    with pytest.raises(ValueError, match="wfs.edge_rows"):
        validate_config({"wfs": {"edge_rows": 3}})
    with pytest.raises(ValueError, match="wfs.edge_rows.*does not exist"):
        build_system(validate_config({"wfs": {"edge_rows": str(tmp_path / "missing.h5")}}))
    with pytest.raises(ValueError, match="wfs.edge_rows.*edge_rows.rows"):  # rows of another sensor
        build_system(validate_config({"wfs": {"edge_rows": str(path)}}))
