"""End-to-end validation against HCIPy (optional extra ``stgpao[hcipy]``).

The quick run (~200 open-loop frames, short loops) takes about a minute on
two cores; it runs once per session (module fixture).  Every HCIPy test
skips cleanly when HCIPy is not installed; the install-hint test always runs.
"""

from __future__ import annotations

import json
import math
import sys

import numpy as np
import pytest


def test_missing_hcipy_says_how_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "hcipy", None)  # makes `import hcipy` raise ImportError
    from stgpao.experiments.hcipy_validation import run

    with pytest.raises(ImportError, match=r"stgpao\[hcipy\]"):
        run(tmp_path, quick=True, progress=False)


def test_hcipy_layer_follows_stgpao_frozen_flow_convention():
    """HCIPy's InfiniteAtmosphericLayer(velocity=v) gives φ(x, t) = φ0(x + v t), as stgpao assumes."""
    hp = pytest.importorskip("hcipy")
    grid = hp.make_pupil_grid(32, 1.0)
    delta = 1.0 / 32
    v = np.array([3 * delta / 0.01, 0.0])  # three pixels per 10 ms along +x
    layer = hp.InfiniteAtmosphericLayer(grid, 1e-13, L0=20.0, velocity=v, seed=1)
    phi0 = np.asarray(layer.phase_for(500e-9)).reshape(32, 32)
    layer.evolve_until(0.01)
    phi1 = np.asarray(layer.phase_for(500e-9)).reshape(32, 32)
    # φ(x, t) = φ0(x + 3δ): column j at t equals column j + 3 at 0
    np.testing.assert_allclose(phi1[:, :-3], phi0[:, 3:], atol=1e-9 * np.abs(phi0).max())
    assert not np.allclose(phi1[:, 3:], phi0[:, :-3])


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    pytest.importorskip("hcipy")
    from stgpao.experiments.hcipy_validation import run

    out = tmp_path_factory.mktemp("hcipy_quick")
    return out, run(out, quick=True, progress=False, seed=0)


@pytest.mark.slow
def test_quick_run_writes_the_contracted_files_and_keys(quick_run):
    out, res = quick_run
    on_disk = json.loads((out / "results.json").read_text())
    assert (out / "results.h5").stat().st_size > 0
    for name in on_disk["figures"]:
        assert (out / name).stat().st_size > 0
    for m in ("sgp", "waff", "ff"):
        for k in ("measured_nm", "predicted_nm", "ratio"):
            assert math.isfinite(on_disk["open_loop"][m][k])
    for m in ("integrator", "sgp", "waff", "ff"):
        for k in ("rms_nm", "strehl_h"):
            assert math.isfinite(on_disk["closed_loop"][m][k])
    assert on_disk["model_error"]


@pytest.mark.slow
def test_calibration_gain_sign_and_axes(quick_run):
    cal = quick_run[1]["calibration"]
    # Nyquist-sampled spots in a 4 λ/d field: the small-signal centroid gain is just below 1
    assert 0.8 < cal["gain"] < 1.0
    assert abs(cal["gain_x"] - cal["gain_y"]) < 0.02
    assert abs(cal["cross_xy"]) < 0.02 and abs(cal["cross_yx"]) < 0.02  # no axis swap, no sign flip
    assert cal["interaction_misfit"] < 0.2
    assert 0.8 < cal["turbulence_gain"] < 1.1


@pytest.mark.slow
def test_telemetry_noise_matches_the_requested_snr(quick_run):
    tel = quick_run[1]["telemetry"]
    for snr in ("100", "4"):
        assert abs(tel["by_snr"][snr]["achieved_snr"] / float(snr) - 1) < 0.1
    # the measured slope variance agrees with the stgpao model of the same atmosphere
    assert 0.7 < tel["slope_variance_measured"] / tel["slope_variance_model"] < 1.4


#: Largest measured / expected variance ratio of the physical sensor on the full run (2000 frames,
#: slopes against the reference slopes, docs/VALIDATION.md: FF-GP at S/N 100, 0.98; its own sampling
#: error there is about 0.08 / sqrt(10) = 0.03).  The slight pessimism of the stencil model (0.91-0.98)
#: is inside the lower bound 1 - 3 sigma.
PHYSICAL_SENSOR_EXCESS = 0.98


def _sampling_spread(res: dict) -> float:
    """Relative standard error of a measured residual variance of the quick run, from its two halves.

    The measured variance is a mean over N = 200 frames, but the frames are not independent: the
    strongest layer crosses the 3.2 m pupil in D / v = 0.38 s = 188 frames, so the low-order residual
    decorrelates over the whole run.  The two halves h1, h2 are the closest to independent estimates
    the run has; the full-run mean has relative variance Var(h) / (2 h^2), whose estimate is
    ((h1 - h2) / (h1 + h2))^2, pooled over the three predictors and two S/N (rms).
    """
    rel = [
        (r["ratio_first_half"] - r["ratio_second_half"]) / (r["ratio_first_half"] + r["ratio_second_half"])
        for by_model in res.values()
        for r in by_model.values()
    ]
    return math.sqrt(sum(x * x for x in rel) / len(rel))


@pytest.mark.slow
def test_open_loop_prediction_beats_hold_and_matches_prediction(quick_run):
    """Measured against predicted DM-space variance, with bounds from the run's own sampling spread.

    ``ratio`` = measured / the model's own prediction = ``ratio_to_true_atmosphere`` x (expected error
    under the true atmosphere / own prediction).  The second factor is a property of the models: 1 for
    FF-GP and S-GP + hold, whose models are the true atmosphere, and for WAFF-GP its known optimism.
    The first is statistics (sigma: the relative standard error of a 200-frame variance estimate,
    :func:`_sampling_spread`) times the physical sensor's departure from the linear model.  Hence:
    the exact linear sensor, and the physical sensor with the edge lenslets' unexplained slope
    variance counted as noise, must lie within 1 +- 3 sigma; the physical sensor within
    1 - 3 sigma (the optimal predictor's error cannot be lower) and its full-run excess x (1 + 3 sigma).
    """
    res = quick_run[1]["open_loop_by_snr"]
    sigma = _sampling_spread(res)
    assert sigma < 0.15  # else 200 frames cannot resolve the sensor's excess at all (0.08 on seed 0)
    lo, hi = 1 - 3 * sigma, PHYSICAL_SENSOR_EXCESS * (1 + 3 * sigma)
    for snr in ("100", "4"):
        r = res[snr]
        # a frozen-flow sign slip would make FF-GP worse than holding the last frame
        assert r["ff"]["measured_nm"] < r["waff"]["measured_nm"] < r["sgp"]["measured_nm"]
        # the predictions: FF-GP's posterior is the least error of any linear predictor under the true
        # atmosphere; FF-GP and S-GP + hold predict their error under it exactly
        ff_nm = r["ff"]["predicted_nm"]
        for m in ("sgp", "waff"):
            assert r[m]["expected_under_true_atmosphere_nm"] > ff_nm
        for m in ("sgp", "ff"):
            assert r[m]["expected_under_true_atmosphere_nm"] == pytest.approx(r[m]["predicted_nm"], rel=1e-9)
            assert r[m]["ratio"] == pytest.approx(r[m]["ratio_to_true_atmosphere"], rel=1e-9)
        for m in ("sgp", "waff", "ff"):
            assert abs(r[m]["linear_sensor_ratio_to_true_atmosphere"] - 1) < 3 * sigma
            assert abs(r[m]["edge_model_error_noise_ratio_to_true_atmosphere"] - 1) < 3 * sigma
            assert lo < r[m]["ratio_to_true_atmosphere"] < hi
            # with the gain measured on the turbulence the model holds; the flat-wavefront gain overstates it
            assert r[m]["flat_gain_ratio_to_true_atmosphere"] > r[m]["ratio_to_true_atmosphere"]
        # the partly lit lenslets' flat-wavefront offsets, left in the slopes, cost FF-GP most
        assert r["ff"]["no_reference_ratio_to_true_atmosphere"] > r["ff"]["ratio_to_true_atmosphere"]


@pytest.mark.slow
def test_reference_slopes_are_the_partly_lit_lenslets_offsets(quick_run):
    """A flat wavefront's centroids: zero on fully lit lenslets by symmetry, not on the partly lit ones."""
    h5py = pytest.importorskip("h5py")
    from stgpao.system import paper_system

    out, res = quick_run
    with h5py.File(out / "results.h5", "r") as f:
        ref = np.asarray(f["calibration/reference_slopes"])
    lit = np.tile(paper_system().wfs().lit_fraction, 2)
    edge, interior = ref[lit < 0.999], ref[lit >= 0.999]
    assert np.sqrt(np.mean(interior**2)) < 0.1 * np.sqrt(np.mean(edge**2))
    assert 0.15 < res["sensor_model"]["reference_slopes_edge_rms_over_slope_rms"] < 0.5


@pytest.mark.slow
def test_dither_gain_on_turbulence_is_below_the_flat_gain(quick_run):
    sm = quick_run[1]["sensor_model"]
    dz = sm["dither"]
    assert 0.7 < dz["gain"] < dz["gain_flat"] < 1.05  # a broadened, truncated spot moves less per unit tilt
    assert abs(dz["gain_x"] - dz["gain_y"]) < 0.03
    assert 0.8 < sm["gain_on_turbulence"] < 1.0


def test_binned_centroid_is_hcipys_centre_of_gravity():
    pytest.importorskip("hcipy")
    from stgpao.endtoend.optics import PhysicalAO
    from stgpao.system import paper_system

    psys = PhysicalAO(paper_system(), 12, spot_sampling=3.0)
    x, y = np.asarray(psys.grid.x), np.asarray(psys.grid.y)
    image = psys.sh_image(3 * np.sin(5 * x + 2 * y) + 20 * x)
    s = psys.raw_slopes(image)
    np.testing.assert_allclose(psys._binned_centroids(image), s, rtol=1e-9, atol=1e-9 * np.abs(s).max())
    # with 12 pupil pixels per lenslet the S = 4 nodes are pixel centres: the sampling is exact
    np.testing.assert_allclose(psys.sample_nodes(x), psys.system.wfs().grid.xy[:, 0], atol=1e-12)


@pytest.mark.slow
def test_closed_loop_ff_beats_best_integrator(quick_run):
    cl = quick_run[1]["closed_loop"]
    assert cl["ff"]["rms_nm"] < cl["integrator"]["rms_nm"]
    assert cl["ff"]["strehl_h"] > cl["integrator"]["strehl_h"]
    for m in ("integrator", "sgp", "waff", "ff"):
        assert 0.0 < cl[m]["strehl_h"] <= 1.0
        # long-exposure Strehl close to Maréchal's estimate from the residual RMS
        assert abs(cl[m]["strehl_h"] - cl[m]["strehl_marechal_h"]) < 0.1


@pytest.mark.slow
def test_wrong_wind_direction_costs_ff_gp(quick_run):
    me = quick_run[1]["model_error"]["100"]
    wrong = [v for v in me["variants"] if v["kind"] == "direction" and abs(v["direction_error_deg"]) == 30]
    assert wrong and all(v["measured_nm"] > me["ff_nm"] for v in wrong)
    # stgpao's error of the mismatched reconstructor under the true atmosphere also grows
    assert all(v["expected_nm"] > v["own_posterior_nm"] for v in wrong)


@pytest.mark.slow
def test_model_gain_term_reproduces_the_hcipy_interaction_matrix(quick_run):
    """ShackHartmann(gain=g) A H against HCIPy's push-pull interaction matrix (raw slopes per coefficient)."""
    h5py = pytest.importorskip("h5py")
    from stgpao.system import paper_system

    out, res = quick_run
    with h5py.File(out / "results.h5", "r") as f:
        D = np.asarray(f["calibration/D_meas"])
    g = res["calibration"]["gain"]
    cfg = res["config"]
    sysm = paper_system(S=4, wfs_model=cfg["wfs_model"], wfs_gain=g)
    model = np.asarray((sysm.wfs().operator @ sysm.dm_least_squares().H).todense())
    unit = np.asarray((paper_system(S=4, wfs_model=cfg["wfs_model"]).wfs().operator @ sysm.dm_least_squares().H).todense())
    np.testing.assert_allclose(model, g * unit, rtol=1e-12, atol=1e-12 * np.abs(unit).max())
    misfit = np.linalg.norm(D - model) / np.linalg.norm(model)
    assert misfit < 0.12 and misfit < np.linalg.norm(D - unit) / np.linalg.norm(unit)
