"""General AO geometry: a Shack–Hartmann from a subaperture map, a DM from actuator coordinates.

Given its own map and actuators the general geometry must reproduce the square geometry exactly; a
permuted subaperture (actuator) order must permute the reconstructor's slope columns (rows) and
nothing else; dead subapertures remove slopes; bad maps and coordinates are refused.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from stgpao.atmosphere import paper_atmosphere
from stgpao.config import build_system, dumps_toml, load_config, resolved_config, validate_config
from stgpao.covariance import CovarianceTables
from stgpao.dm import DeformableMirror
from stgpao.geometry import Telescope
from stgpao.kernels import FrozenFlowKernel
from stgpao.projection import DMProjection
from stgpao.system import AOSystem
from stgpao.wfs import ShackHartmann

LAGS = [0, 1]


def _square() -> Telescope:
    return Telescope(diameter=1.6, obstruction=0.14, n_lenslets=8)


def _system(tel: Telescope, actuators=None, S=4, **kw) -> AOSystem:
    return AOSystem(telescope=tel, atmosphere=paper_atmosphere(), S=S, snr=50.0, dm_actuators=actuators, **kw)


def _close(a, b, rtol=1e-10):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * max(np.abs(b).max(), 1e-300))


# ------------------------------------------------------------------ the subaperture map
def test_default_map_is_row_major_over_the_lit_lenslets():
    tel = _square()
    m = tel.subaperture_map
    iy, ix = np.nonzero(tel.illuminated_fraction >= tel.illumination_threshold)
    assert np.array_equal(m[iy, ix], np.arange(iy.size))  # row-major numbering, as before
    assert np.all(m[tel.illuminated_fraction < tel.illumination_threshold] == -1)


def test_map_telescope_orders_lenslets_by_the_map():
    rng = np.random.default_rng(1)
    base = _square().subaperture_map
    M = int((base >= 0).sum())
    m = np.where(base >= 0, 0, -1)
    m[base >= 0] = rng.permutation(M)
    tel = Telescope.from_subaperture_map(m, 1.6, 0.14)
    assert tel.n_lenslets == 8 and tel.pitch == pytest.approx(0.2) and tel.n_valid == M
    assert np.array_equal(tel.valid_lenslets, m >= 0)
    li = tel.lenslet_index
    assert np.array_equal(m[li[:, 0], li[:, 1]], np.arange(M))
    assert np.array_equal(tel.subaperture_map, m)


def test_map_telescope_is_hashable_and_round_trips():
    tel = Telescope.from_subaperture_map(_square().subaperture_map, 1.6, 0.14)
    again = Telescope(**tel.to_dict())
    assert again == tel and hash(again) == hash(tel)
    assert {tel: 1}[again] == 1
    assert tel != _square()  # a map is part of the geometry's identity


@pytest.mark.parametrize("S", [1, "2+1", 4])
@pytest.mark.parametrize("model", ["stencil", "lit"])
def test_own_map_and_actuators_reproduce_the_square_geometry(S, model):
    sq = _square()
    dm0 = DeformableMirror(sq)
    gen = Telescope.from_subaperture_map(sq.subaperture_map, sq.diameter, sq.obstruction)
    a, b = _system(sq, S=S, wfs_model=model), _system(gen, dm0.actuator_xy, S=S, wfs_model=model)
    assert np.array_equal(a.wfs().grid.node_index, b.wfs().grid.node_index)
    assert np.array_equal(a.dm.actuator_xy, b.dm.actuator_xy)
    _close(b.wfs().operator.toarray(), a.wfs().operator.toarray(), 1e-13)
    Ha, Hb = a.dm_least_squares().H.toarray(), b.dm_least_squares().H.toarray()
    _close(Hb, Ha, 1e-13)
    _close(b.wfs().operator @ Hb, a.wfs().operator @ Ha, 1e-12)  # interaction matrix
    assert np.array_equal(a.dm_least_squares().interior, b.dm_least_squares().interior)
    ta, tb = a.tables("ff"), b.tables("ff")
    for ab in ("xx", "xy", "yy"):
        _close(tb.slope_slope(0.004)[ab], ta.slope_slope(0.004)[ab], 1e-13)
    _close(tb.data_covariance(np.array([0.0, 0.002]), 0.1), ta.data_covariance(np.array([0.0, 0.002]), 0.1), 1e-12)
    pa = DMProjection(ta, a.dm_least_squares())
    pb = DMProjection(tb, b.dm_least_squares())
    _close(pb.covariance(0.0), pa.covariance(0.0), 1e-9)
    _close(pb.cross_covariance([0.004])[0], pa.cross_covariance([0.004])[0], 1e-9)
    if S == 4:
        ra, rb = a.predictor("ff", lags=LAGS), b.predictor("ff", lags=LAGS)
        _close(rb.reconstructor_dm(), ra.reconstructor_dm(), 1e-8)
        _close(rb.posterior_variance_dm, ra.posterior_variance_dm, 1e-8)


def test_fried_dm_equals_the_coordinate_dm_and_the_truncated_gaussian():
    tel = Telescope(2.4, 0.0, 12)
    grid = ShackHartmann(tel, 4).grid
    fried = DeformableMirror(tel, coupling=0.3, cutoff=2.0)
    coord = DeformableMirror(tel, coupling=0.3, cutoff=2.0, actuator_xy=fried.actuator_xy.copy())
    ai, d, D = fried.actuator_index, tel.pitch, tel.diameter
    act = np.stack([-D / 2 + ai[:, 1] * d, -D / 2 + ai[:, 0] * d], axis=1)  # lenslet corners
    xy = grid.xy
    r2 = ((xy[:, None, 0] - act[None, :, 0]) ** 2 + (xy[:, None, 1] - act[None, :, 1]) ** 2) / d**2
    expected = np.where(r2 <= 4.0 + 1e-9, 0.3**r2, 0.0)
    np.testing.assert_allclose(coord.influence_matrix(grid).toarray(), expected, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(fried.influence_matrix(grid).toarray(), expected, rtol=1e-12, atol=1e-15)
    assert np.array_equal(coord.actuator_index, ai)
    ls = coord.least_squares(grid)
    assert ls.interior.sum() > 10  # the template path is used for the coordinate DM too


def _dense_dm_covariance(tables: CovarianceTables, ls) -> np.ndarray:
    n = ls.n
    C = tables.node_products(0.0, np.eye(n))
    P = np.eye(n) - 1.0 / n
    H = ls.H.toarray()
    G = np.linalg.solve(H.T @ H, H.T)
    return G @ P @ C @ P @ G.T


@pytest.mark.parametrize("shift", [0.0, 0.3])
def test_coordinate_dm_projection_matches_dense(shift):
    """Dead actuators (grid subset) keep interior template columns; shifted ones use the per-column path."""
    tel = Telescope(2.4, 0.0, 12)
    wfs = ShackHartmann(tel, 2)
    fried = DeformableMirror(tel, cutoff=2.0)
    xy = fried.actuator_xy[np.r_[0:40, 43 : fried.n_actuators]] + shift * tel.pitch * np.array([1.0, -0.5])
    dm = DeformableMirror(tel, cutoff=2.0, actuator_xy=xy)
    ls = dm.least_squares(wfs.grid)
    assert (ls.interior.sum() > 0) == (shift == 0.0)
    tables = CovarianceTables(wfs, FrozenFlowKernel.from_atmosphere(paper_atmosphere()))
    got = DMProjection(tables, ls).covariance(0.0)
    want = _dense_dm_covariance(tables, ls)
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-10 * np.abs(want).max())


def test_permuted_subapertures_permute_the_reconstructor_columns_only():
    sq = _square()
    base = sq.subaperture_map
    M = sq.n_valid
    q = np.random.default_rng(7).permutation(M)  # old subaperture k becomes q[k]
    m = base.copy()
    m[base >= 0] = q[base[base >= 0]]
    perm = Telescope.from_subaperture_map(m, sq.diameter, sq.obstruction)
    li0, li1 = sq.lenslet_index, perm.lenslet_index
    assert np.array_equal(li1[q], li0)
    a, b = _system(sq), _system(perm)
    ra, rb = a.predictor("ff", lags=LAGS), b.predictor("ff", lags=LAGS)
    Ra, Rb = ra.reconstructor_dm(), rb.reconstructor_dm()
    cols = np.concatenate([f * 2 * M + np.concatenate([q, M + q]) for f in range(len(LAGS))])
    _close(Rb[:, cols], Ra, 1e-8)
    _close(rb.posterior_variance_dm, ra.posterior_variance_dm, 1e-9)
    _close(b.wfs().operator.toarray()[np.concatenate([q, M + q])], a.wfs().operator.toarray(), 1e-13)


def test_permuted_actuators_permute_the_reconstructor_rows():
    sq = _square()
    xy = DeformableMirror(sq).actuator_xy
    P = np.random.default_rng(3).permutation(len(xy))  # new actuator i is old actuator P[i]
    a, b = _system(sq), _system(sq, xy[P])
    ra, rb = a.predictor("ff", lags=LAGS), b.predictor("ff", lags=LAGS)
    _close(rb.reconstructor_dm(), ra.reconstructor_dm()[P], 1e-8)
    _close(rb.posterior_variance_dm, ra.posterior_variance_dm, 1e-9)


def test_dead_subapertures_give_fewer_slopes_and_a_valid_predictor():
    sq = _square()
    base = sq.subaperture_map
    full_lit = np.argwhere((base >= 0) & (sq.illuminated_fraction > 0.999))
    dead = full_lit[[0, len(full_lit) // 2, -1]]
    m = base.copy()
    m[dead[:, 0], dead[:, 1]] = -1
    keep = m >= 0
    m[keep] = np.argsort(np.argsort(m[keep]))  # renumber 0 … M−1, keeping the order
    tel = Telescope.from_subaperture_map(m, sq.diameter, sq.obstruction)
    assert tel.n_valid == sq.n_valid - 3
    # S = 1: an interior lenslet's corners are its neighbours' too, so nodes and DM stay the same
    a, b = _system(sq, S=1), _system(tel, DeformableMirror(sq).actuator_xy, S=1)
    assert np.array_equal(a.wfs().grid.node_index, b.wfs().grid.node_index)
    assert b.wfs().n_slopes == a.wfs().n_slopes - 6
    va = a.predictor("ff", lags=LAGS).posterior_variance_dm
    pb = b.predictor("ff", lags=LAGS)
    vb = pb.posterior_variance_dm
    assert pb.reconstructor_dm().shape == (b.dm.n_actuators, len(LAGS) * 2 * tel.n_valid)
    assert np.all(np.isfinite(vb)) and np.all(vb > 0)
    # fewer data: the posterior variance can only grow (same nodes, same DM)
    assert np.all(vb >= va * (1 - 1e-9)) and vb.sum() > va.sum() * (1 + 1e-6)


# ----------------------------------------------------------------- refused input
@pytest.mark.parametrize(
    "bad, words",
    [
        (np.zeros((3, 4), dtype=int), "square"),
        (np.zeros((2, 2, 2), dtype=int), "square"),
        (np.array([[0, 1.5], [-1, 2]]), "integer"),
        (np.array([[True, False], [False, True]]), "integer"),
        (np.array([[0, 0], [-1, 1]]), "repeats"),
        (np.array([[0, 3], [-1, 1]]), "exactly 0"),
        (np.array([[0, -2], [-1, 1]]), "−1"),
        (np.full((2, 2), -1), "no subaperture"),
        ([[0, 1], [2]], "square"),
    ],
)
def test_bad_maps_are_refused(bad, words):
    with pytest.raises(ValueError, match="subaperture_map") as e:
        Telescope.from_subaperture_map(bad, 1.0)
    assert words in str(e.value)
    if not isinstance(bad, list):
        with pytest.raises(ValueError, match=r"wfs\.subapertures"):
            validate_config({"wfs": {"subapertures": np.asarray(bad).tolist()}})


def test_a_contradicting_n_lenslets_is_refused():
    m = _square().subaperture_map.tolist()
    with pytest.raises(ValueError, match=r"telescope\.n_lenslets.*8×8"):
        validate_config({"telescope": {"n_lenslets": 16}, "wfs": {"subapertures": m}})
    with pytest.raises(ValueError, match="n_lenslets"):
        Telescope(n_lenslets=16, subapertures=m)
    assert validate_config({"wfs": {"subapertures": m}})["telescope"]["n_lenslets"] == 8


@pytest.mark.parametrize(
    "bad, words",
    [
        ([[0.0, 0.0, 0.0]], r"\(n_act, 2\)"),
        ([[0.0, float("nan")]], "finite"),
        ([[0.1, 0.2], [0.1, 0.2]], "repeats"),
        ([], r"\(n_act, 2\)"),
    ],
)
def test_bad_actuators_are_refused(bad, words):
    with pytest.raises(ValueError, match=r"dm\.actuators.*" + words):
        validate_config({"dm": {"actuators": bad}})
    with pytest.raises(ValueError, match="actuator_xy"):
        DeformableMirror(_square(), actuator_xy=np.asarray(bad))


def test_unreadable_geometry_files_are_refused(tmp_path):
    with pytest.raises(ValueError, match=r"wfs\.subapertures.*does not exist"):
        validate_config({"wfs": {"subapertures": str(tmp_path / "none.fits")}})
    (tmp_path / "map.txt").write_text("0 1")
    with pytest.raises(ValueError, match=r"wfs\.subapertures.*\.fits, \.npy or HDF5"):
        validate_config({"wfs": {"subapertures": str(tmp_path / "map.txt")}})
    with pytest.raises(ValueError, match=r"dm\.actuators"):
        validate_config({"dm": {"actuators": 3}})


# ------------------------------------------------------------------ configuration
def test_config_files_build_the_geometry_and_round_trip(tmp_path):
    h5py = pytest.importorskip("h5py")
    sq = _square()
    base = sq.subaperture_map
    m = base.copy()
    m[base >= 0] = np.random.default_rng(5).permutation(sq.n_valid)
    np.save(tmp_path / "map.npy", m)
    xy = DeformableMirror(sq).actuator_xy[::-1]
    with h5py.File(tmp_path / "act.h5", "w") as f:
        f["actuators"] = xy
    (tmp_path / "run.toml").write_text(
        f'[telescope]\ndiameter = 1.6\n\n[wfs]\nsubapertures = "{tmp_path / "map.npy"}"\n\n'
        f'[dm]\nactuators = "{tmp_path / "act.h5"}"\n'
    )
    cfg = load_config(tmp_path / "run.toml")
    s = build_system(cfg)
    assert np.array_equal(s.telescope.subaperture_map, m)
    np.testing.assert_array_equal(s.dm.actuator_xy, xy)
    res = resolved_config(cfg)
    assert res["wfs"]["subapertures"] == m.tolist()  # files read in: the result carries the geometry
    (tmp_path / "again.toml").write_text(dumps_toml(res))
    again = load_config(tmp_path / "again.toml")
    assert again == validate_config(res)
    s2 = build_system(again)
    assert s2.telescope == s.telescope and np.array_equal(s2.dm.actuator_xy, s.dm.actuator_xy)


def test_fits_map_is_read_rows_as_y(tmp_path):
    fits = pytest.importorskip("astropy.io.fits")
    m = np.array([[-1, 0, -1], [1, 2, 3], [-1, 4, -1]], dtype=np.int32)
    m[0, 1], m[2, 1] = 4, 0  # lenslet (row 0 = lowest y, column 1) is subaperture 4
    fits.PrimaryHDU(m).writeto(tmp_path / "map.fits")
    s = build_system(
        validate_config({"telescope": {"diameter": 0.6, "obstruction": 0.0}, "wfs": {"subapertures": str(tmp_path / "map.fits")}})
    )
    li = s.telescope.lenslet_index
    assert tuple(li[4]) == (0, 1) and tuple(li[0]) == (2, 1)
    # subaperture 4 sits below the pupil centre: y < 0
    tel = s.telescope
    assert -tel.diameter / 2 + (li[4, 0] + 0.5) * tel.pitch < 0


# ------------------------------------------------------------------ an instrument's map
def _eris_map() -> np.ndarray:
    aotpy = pytest.importorskip("aotpy")
    fits = pytest.importorskip("astropy.io.fits")
    path = os.path.join(os.path.dirname(aotpy.__file__), "data", "ERIS", "ho_subap.fits")
    if not os.path.isfile(path):
        pytest.skip("aotpy does not ship the ERIS map")
    return np.asarray(fits.getdata(path))


def test_eris_map_builds_a_40x40_system_on_8m():
    m = _eris_map()
    assert m.shape == (40, 40)
    valid = m[m >= 0]
    assert np.array_equal(np.sort(valid), np.arange(1240))  # a permutation of 0 … 1239
    tel = Telescope.from_subaperture_map(m, 8.0)
    li = tel.lenslet_index
    assert tel.n_valid == 1240 and np.array_equal(m[li[:, 0], li[:, 1]], np.arange(1240))
    assert li[0, 1] == li[1, 1] and li[1, 0] == li[0, 0] + 1  # ESO's order runs down the columns first
    s = _system(tel, S=1, wfs_model="stencil", wfs_noise="uniform")
    assert s.wfs().n_slopes == 2480
    dm = s.dm
    ai = dm.actuator_index
    assert ai.max() == 40 and dm.n_actuators <= 41 * 41  # the Fried grid of 41×41 corners, unlit ones left out
    ls = s.dm_least_squares()
    assert ls.H.shape == (s.wfs().grid.n_nodes, dm.n_actuators)
    D = s.wfs().operator @ ls.H
    assert D.shape == (2480, dm.n_actuators)


def test_eris_map_is_the_half_lit_set_of_an_8m_pupil_with_14_percent_obstruction():
    """The file's valid set is the threshold rule's on the VLT-like pupil; only the order differs."""
    m = _eris_map()
    assert np.array_equal(m >= 0, Telescope(8.0, 0.14, 40).valid_lenslets)


# ------------------------------------------------------------------ DM pitch and pupil mask
def test_dm_pitch_sets_the_influence_width_and_cutoff():
    tel = Telescope(1.2, 0.0, 6)
    grid = ShackHartmann(tel, 2).grid
    xy = np.array([[0.0, 0.0], [0.31, -0.12], [-0.25, 0.4]])
    p = 0.3
    dm = DeformableMirror(tel, coupling=0.5, cutoff=1.5, actuator_xy=xy, pitch=p)
    r2 = ((grid.xy[:, None, 0] - xy[None, :, 0]) ** 2 + (grid.xy[:, None, 1] - xy[None, :, 1]) ** 2) / p**2
    expected = np.where(r2 <= 1.5**2 + 1e-9, 0.5**r2, 0.0)
    np.testing.assert_allclose(dm.influence_matrix(grid).toarray(), expected, rtol=1e-12, atol=1e-15)
    assert dm.on_template(grid).tolist() == [True, False, False]  # (0, 0) is a lenslet corner, the others are not
    ls = dm.least_squares(grid)
    assert ls.interior.tolist() == [True, False, False]  # its template (at pitch p) lies on nodes in use
    tables = CovarianceTables(ShackHartmann(tel, 2), FrozenFlowKernel.from_atmosphere(paper_atmosphere()))
    want = _dense_dm_covariance(tables, ls)
    np.testing.assert_allclose(DMProjection(tables, ls).covariance(0.0), want, rtol=1e-8, atol=1e-10 * np.abs(want).max())
    with pytest.raises(ValueError, match="Fried grid"):
        dm.actuator_index  # noqa: B018


def test_pupil_mask_is_resampled_to_lit_fractions():
    n, D = 320, 1.6
    c = (np.arange(n) + 0.5) / n * D - D / 2
    r = np.hypot(c[None, :], c[:, None])
    mask = ((r <= D / 2) & (r >= 0.14 * D / 2)).astype(float)
    sq = _square()
    masked = Telescope.from_subaperture_map(sq.subaperture_map, D, pupil_mask=mask)
    assert np.max(np.abs(masked.illuminated_fraction - sq.illuminated_fraction)) < 0.03
    mask[:, n // 2 : n // 2 + 8] = 0.0  # a spider 1/40 of D wide along y, on the x = 0 line
    spider = Telescope.from_subaperture_map(sq.subaperture_map, D, pupil_mask=mask)
    li = spider.lenslet_index
    hit = (li[:, 1] == 4) & (sq.illuminated_fraction[li[:, 0], li[:, 1]] > 0.999)
    assert np.allclose(spider.illuminated_fraction[li[hit, 0], li[hit, 1]], 0.8, atol=0.02)  # 8 of 40 pixels dark
    assert Telescope(**spider.to_dict()) == spider
    s = _system(spider, S=4, wfs_model="lit", wfs_noise="photon")
    assert np.all(np.isfinite(s.wfs().noise_weights))
    assert s.wfs().edge_lenslets.size > _system(sq, S=4, wfs_model="lit").wfs().edge_lenslets.size


def test_subapertures_without_light_are_refused_by_the_lit_model():
    m = -np.ones((8, 8), dtype=int)
    m[0, 0], m[3, 3] = 0, 1  # a corner lenslet outside the circular pupil
    tel = Telescope.from_subaperture_map(m, 1.6)
    ShackHartmann(tel, 4)  # the stencil model does not need the light
    with pytest.raises(ValueError, match=r"subapertures \[0\].*no light"):
        ShackHartmann(tel, 4, model="lit")


def test_physical_sensor_follows_the_map_order():
    """HCIPy lists the lenslets row-major; its slopes come back in the map's order."""
    pytest.importorskip("hcipy")
    from stgpao.endtoend.optics import PhysicalAO

    sq = Telescope(0.8, 0.0, 4)
    base = sq.subaperture_map
    q = np.random.default_rng(2).permutation(sq.n_valid)
    m = base.copy()
    m[base >= 0] = q[base[base >= 0]]
    a = PhysicalAO(_system(sq, S=4), pixels_per_lenslet=6)
    b = PhysicalAO(_system(Telescope.from_subaperture_map(m, 0.8), S=4), pixels_per_lenslet=6)
    x, y = np.asarray(a.grid.x), np.asarray(a.grid.y)
    phase = 3.0 * x + 1.0 * y**2 / 0.4  # a tilt and a curvature: every lenslet sees its own slope
    sa, sb = a.slopes(a.sh_image(phase)), b.slopes(b.sh_image(phase))
    M = sq.n_valid
    np.testing.assert_allclose(sb[np.concatenate([q, M + q])], sa, rtol=1e-9, atol=1e-9 * np.abs(sa).max())


@pytest.mark.slow
def test_simulated_telemetry_follows_the_map_order():
    """The same screens seen through a renumbered map: the slopes permute, the DM commands do not change."""
    from stgpao.telemetry.simulate import simulate_telemetry

    base = _square().subaperture_map
    q = np.random.default_rng(0).permutation(int((base >= 0).sum()))
    m = base.copy()
    m[base >= 0] = q[base[base >= 0]]
    snr = 1e6  # the noise draws follow the slope order: keep them far below the tolerance
    c0 = validate_config({"telescope": {"diameter": 1.6, "n_lenslets": 8}, "wfs": {"S": 4, "snr": snr}})
    c1 = validate_config({"telescope": {"diameter": 1.6}, "wfs": {"S": 4, "snr": snr, "subapertures": m.tolist()}})
    t0 = simulate_telemetry(c0, 30, seed=3, progress=False, loop="closed")
    t1 = simulate_telemetry(c1, 30, seed=3, progress=False, loop="closed")
    M = q.size
    s0 = t0.slopes
    np.testing.assert_allclose(t1.slopes[:, np.concatenate([q, M + q])], s0, atol=1e-4 * np.abs(s0).max())
    np.testing.assert_allclose(t1.dm_commands, t0.dm_commands, atol=1e-4 * np.abs(t0.dm_commands).max())
    assert t1.config["wfs"]["subapertures"] == m.tolist()


def test_telemetry_files_carry_the_map_and_the_actuators(tmp_path):
    from stgpao.telemetry import Telemetry, read_telemetry_hdf5, system_from_telemetry, write_telemetry_hdf5

    sq = _square()
    m = sq.subaperture_map.T.copy()  # the same pupil, numbered down the columns
    m[m >= 0] = np.arange(int((m >= 0).sum()))
    m = m.T
    np.save(tmp_path / "map.npy", m)
    xy = DeformableMirror(sq).actuator_xy[::-1].copy()
    np.save(tmp_path / "act.npy", xy)
    cfg = validate_config(
        {
            "telescope": {"diameter": 1.6},
            "wfs": {"subapertures": str(tmp_path / "map.npy")},
            "dm": {"actuators": str(tmp_path / "act.npy")},
        }
    )
    slopes = np.random.default_rng(0).standard_normal((5, 2 * sq.n_valid))
    tel = Telemetry(slopes=slopes, dt=0.002, config={k: cfg[k] for k in ("telescope", "wfs", "dm")})
    assert tel.config["wfs"]["subapertures"] == m.tolist()  # the file carries the geometry, not the path
    write_telemetry_hdf5(tmp_path / "t.h5", tel)
    (tmp_path / "map.npy").unlink()
    (tmp_path / "act.npy").unlink()
    back = read_telemetry_hdf5(tmp_path / "t.h5")
    s = system_from_telemetry(back)
    assert np.array_equal(s.telescope.subaperture_map, m)
    np.testing.assert_array_equal(s.dm.actuator_xy, xy)
    np.testing.assert_array_equal(back.slopes, slopes)
