"""Shack–Hartmann stencils: exact on tilt, blind to piston, converging to the average gradient."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.geometry import PhaseGrid, Telescope, paper_telescope, parse_discretization
from stgpao.wfs import ShackHartmann

ALL_S = [1, "2+1", 2, 4, 6, 8]


@pytest.mark.parametrize("S", ALL_S)
def test_exact_on_tilt(S):
    tel = paper_telescope()
    wfs = ShackHartmann(tel, S)
    xy = wfs.grid.xy
    ax, ay = 0.37, -1.25  # rad/m
    s = wfs.slopes(ax * xy[:, 0] + ay * xy[:, 1] + 0.3)
    M = wfs.n_lenslets
    np.testing.assert_allclose(s[:M], ax, rtol=1e-12)
    np.testing.assert_allclose(s[M:], ay, rtol=1e-12)


@pytest.mark.parametrize("S", ALL_S)
def test_zero_on_piston(S):
    wfs = ShackHartmann(paper_telescope(), S)
    s = wfs.slopes(np.full(wfs.grid.n_nodes, 4.2))
    assert np.max(np.abs(s)) < 1e-10


def _average_gradient(tel: Telescope, a: float, b: float, c: float):
    """Exact lenslet-average gradient of φ = sin(a x + b y + c) (closed form)."""
    d, D = tel.pitch, tel.diameter
    i, j = tel.lenslet_index[:, 0], tel.lenslet_index[:, 1]
    x0, y0 = -D / 2 + j * d, -D / 2 + i * d
    x1, y1 = x0 + d, y0 + d
    F = lambda x, y: np.sin(a * x + b * y + c)  # noqa: E731
    # ∬ ∂x φ = ∫ [φ(x1, y) − φ(x0, y)] dy, and ∫ sin(a x + b y + c) dy = −cos(...)/b
    Iy = lambda x: (-np.cos(a * x + b * y1 + c) + np.cos(a * x + b * y0 + c)) / b  # noqa: E731
    Ix = lambda y: (-np.cos(a * x1 + b * y + c) + np.cos(a * x0 + b * y + c)) / a  # noqa: E731
    gx = (Iy(x1) - Iy(x0)) / d**2
    gy = (Ix(y1) - Ix(y0)) / d**2
    del F
    return np.concatenate([gx, gy])


def test_converges_to_continuous_average_gradient():
    tel = paper_telescope()
    a, b, c = 9.0, -6.5, 0.4  # rad/m: ~1.8 and 1.3 rad across a lenslet
    truth = _average_gradient(tel, a, b, c)
    errs = []
    for S in [2, 4, 8, 16, 32]:
        wfs = ShackHartmann(tel, S)
        xy = wfs.grid.xy
        s = wfs.slopes(np.sin(a * xy[:, 0] + b * xy[:, 1] + c))
        errs.append(np.sqrt(np.mean((s - truth) ** 2)) / np.sqrt(np.mean(truth**2)))
    errs = np.array(errs)
    assert np.all(np.diff(errs) < 0), errs
    assert errs[-1] < 0.01
    # first-order convergence of the telescoped stencil: halving h halves the error
    np.testing.assert_allclose(errs[1:] / errs[:-1], 0.5, atol=0.12)
    # the vertex grids integrate the edges: "2+1" beats Fried on a smooth field
    e = {}
    for S in [1, "2+1"]:
        wfs = ShackHartmann(tel, S)
        xy = wfs.grid.xy
        s = wfs.slopes(np.sin(a * xy[:, 0] + b * xy[:, 1] + c))
        e[S] = np.sqrt(np.mean((s - truth) ** 2))
    assert e["2+1"] < e[1]


def test_grid_sizes_match_the_geometry():
    tel = paper_telescope()
    assert PhaseGrid(tel, 1).n_side == 17
    assert PhaseGrid(tel, "2+1").n_side == 33
    assert PhaseGrid(tel, 8).n_side == 128
    wfs = ShackHartmann(tel, 4)
    assert wfs.operator.shape == (2 * tel.n_valid, wfs.grid.n_nodes)
    # each slope touches S rows × 2 columns of pixels
    assert np.all(np.diff(wfs.operator.indptr) == 8)


def test_valid_subapertures_follow_threshold():
    lo = Telescope(3.2, 0.14, 16, illumination_threshold=0.01).n_valid
    hi = Telescope(3.2, 0.14, 16, illumination_threshold=0.9).n_valid
    assert lo >= paper_telescope().n_valid > hi and lo > hi
    frac = paper_telescope().illuminated_fraction
    assert np.all((frac >= 0) & (frac <= 1))
    np.testing.assert_allclose(frac, frac[::-1, ::-1])  # the pupil is centred


@pytest.mark.parametrize("S", [0, -4, "3+1", "abc", 2.5, None, True])
def test_unknown_discretization_is_refused(S):
    with pytest.raises(ValueError, match="S"):
        parse_discretization(S)


def test_image_vector_round_trip():
    g = PhaseGrid(paper_telescope(), 4)
    v = np.arange(g.n_nodes, dtype=float)
    img = g.to_image(v)
    assert np.isnan(img).sum() == g.n_side**2 - g.n_nodes
    np.testing.assert_array_equal(g.to_vector(img), v)
    with pytest.raises(ValueError, match="entries"):
        g.to_image(v[:-1])


def test_exposure_offsets():
    wfs = ShackHartmann(paper_telescope(), 4, exposure_time=2e-3, exposure_substeps=4)
    np.testing.assert_allclose(wfs.exposure_offsets, [0.25e-3, 0.75e-3, 1.25e-3, 1.75e-3])
    with pytest.raises(ValueError, match="exposure_time"):
        ShackHartmann(paper_telescope(), 4, exposure_time=-1)
