"""Turbulence and noise estimation from telemetry (stgpao.estimation), stgpao fit and stgpao evaluate."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stgpao.cli import main
from stgpao.config import default_config, dumps_toml, load_config, validate_config
from stgpao.covariance import CovarianceTables
from stgpao.estimation import LayerTables, empirical_tables, fit_telemetry
from stgpao.estimation.empirical import PAIRS
from stgpao.geometry import Telescope
from stgpao.kernels import FrozenFlowKernel
from stgpao.telemetry import Telemetry, simulate_telemetry, write_telemetry
from stgpao.wfs import ShackHartmann

SMALL = {"telescope": {"diameter": 1.6, "n_lenslets": 8}}
#: The lit-area sensor model (when the package has it): smooth in lag, so the noise estimate does not hinge on
#: power beyond the simulated screens' band (the point-difference stencil's lag-1 decorrelation does).
LIT = "model" in default_config()["wfs"]
WFS_MODELS = [m for m in ("stencil", "lit") if m == "stencil" or LIT]


def _config(layers, snr=10.0):
    return validate_config(
        {
            **SMALL,
            "wfs": {"snr": snr, **({"model": "lit"} if LIT else {})},
            "atmosphere": {"preset": "none", "layers": [{"cn2": c, "speed": s, "direction": d} for c, s, d in layers]},
            "model": {"history": 3, "n_angles": 8},
        }
    )


@pytest.fixture(scope="module")
def one_layer():
    """600 frames, 8x8 lenslets, one 10 m/s layer towards 40 deg, S/N 10."""
    cfg = _config([(1.0, 10.0, 40.0)])
    return cfg, simulate_telemetry(cfg, 600, seed=3, progress=False)


# ------------------------------------------------------------------ empirical tables
def test_empirical_tables_equal_a_direct_sum_over_pairs():
    tel = Telescope(diameter=1.0, obstruction=0.2, n_lenslets=5)
    M, N = tel.n_valid, tel.n_lenslets
    rng = np.random.default_rng(1)
    T = 23
    s = rng.standard_normal((T, 2 * M))
    s[7] = np.nan  # a dropout
    lags = [0, 1, 4]
    emp = empirical_tables(s, tel, lags, 1e-3, blocks=3)
    assert emp.dropouts == 1 and emp.frames_used == T - 1
    tab = emp.tables()
    li = tel.lenslet_index
    comp = {"x": slice(0, M), "y": slice(M, 2 * M)}
    for k, tau in enumerate(lags):
        for p, ab in enumerate(PAIRS):
            acc = np.zeros((2 * N - 1, 2 * N - 1))
            cnt = np.zeros((2 * N - 1, 2 * N - 1))
            for t in range(T - tau):
                if np.isnan(s[t]).any() or np.isnan(s[t + tau]).any():
                    continue
                a, b = s[t + tau, comp[ab[0]]], s[t, comp[ab[1]]]
                for u in range(M):  # s_b at lenslet u, frame t; s_a at u + Δ, frame t + τ
                    for w in range(M):
                        d = li[w] - li[u] + (N - 1)
                        acc[d[0], d[1]] += a[w] * b[u]
                        cnt[d[0], d[1]] += 1
            want = np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)
            np.testing.assert_allclose(tab[k, p], want, atol=1e-12)
            np.testing.assert_array_equal(emp.counts()[k], cnt)
    # blocks partition the pairs: leaving one out and adding it back gives the whole
    sel = np.array([True, False, True])
    n_all, n_sel, n_b = emp.counts(), emp.counts(sel), emp.counts(~sel)
    np.testing.assert_allclose(
        tab * n_all[:, None], emp.tables(sel) * n_sel[:, None] + emp.tables(~sel) * n_b[:, None], atol=1e-9
    )


def test_empirical_tables_refuse_bad_input():
    tel = Telescope(diameter=1.0, obstruction=0.2, n_lenslets=5)
    M = tel.n_valid
    with pytest.raises(ValueError, match="slopes must be"):
        empirical_tables(np.zeros((10, 2 * M + 1)), tel, [0], 1e-3)
    with pytest.raises(ValueError, match="longest lag"):
        empirical_tables(np.zeros((10, 2 * M)), tel, [0, 10], 1e-3)
    with pytest.raises(ValueError, match="no valid frame"):
        empirical_tables(np.full((10, 2 * M), np.nan), tel, [0, 1], 1e-3)


# ------------------------------------------------------------------ model tables
@pytest.mark.parametrize("model,S,exposure", [("stencil", 4, 0.0), ("lit", 4, 1e-3), ("stencil", 1, 0.0), ("lit", "2+1", 0.0)])
def test_layer_tables_equal_covariance_tables_of_a_one_layer_kernel(model, S, exposure):
    if model not in WFS_MODELS:
        pytest.skip("this version has no lit-area sensor model")
    extra = {"model": model, "gain": 1.1} if LIT else {}
    wfs = ShackHartmann(Telescope(1.6, 0.14, 6), S, exposure_time=exposure, exposure_substeps=2, **extra)
    v = np.array([7.0, -3.0])
    lags = [0, 1, 3, 12]
    got = LayerTables(wfs, lags, 2e-3).tables(v, 25.0)
    ct = CovarianceTables(wfs, FrozenFlowKernel(r0=1.0, L0=[25.0], weights=[1.0], velocities=[v]))
    for k, tau in enumerate(lags):
        for p, ab in enumerate(PAIRS):
            np.testing.assert_allclose(got[k, p], ct.slope_slope(tau * 2e-3)[ab], rtol=1e-10, atol=1e-12 * np.abs(got).max())


def test_layer_tables_scale_as_r0_power_and_move_with_the_wind():
    """r0^(-5/3) scaling (CovarianceTables at r0 = 0.2 m), and the lagged peak sits at Δ = −v τ / d."""
    wfs = ShackHartmann(Telescope(3.2, 0.0, 16), 4, **({"model": "stencil"} if LIT else {}))
    v = np.array([10.0, 0.0])  # 10 m/s: 5 lenslets (1 m) in 100 ms
    lt = LayerTables(wfs, [0, 50], 2e-3)
    tab = lt.tables(v, 20.0)
    ct = CovarianceTables(wfs, FrozenFlowKernel(r0=0.2, L0=[20.0], weights=[1.0], velocities=[v]))
    np.testing.assert_allclose(tab[1, 0] * 0.2 ** (-5 / 3), ct.slope_slope(0.1)["xx"], rtol=1e-10)
    m = tab[1, 0] + tab[1, 3]
    iy, ix = np.unravel_index(np.argmax(m), m.shape)
    assert (iy - 15, ix - 15) == (0, -5)
    # tables cut at a displacement are the centre window of the full ones
    cut = LayerTables(wfs, [0, 50], 2e-3, max_displacement=6).tables(v, 20.0)
    np.testing.assert_allclose(cut, tab[..., 15 - 6 : 15 + 7, 15 - 6 : 15 + 7], rtol=1e-12, atol=1e-12)


def test_noise_fit_per_layer_is_exact_on_model_tables_with_another_cn2_split():
    """Tables made of σ² (zero lag and displacement, xx and yy) plus two layers at a Cn² split the fitted
    amplitudes do not share: the per-layer, per-axis fit returns σ² exactly; one shared turbulence shape does not."""
    from stgpao.estimation.noise import noise_from_tables

    wfs = ShackHartmann(Telescope(3.2, 0.0, 16), 4, **({"model": "stencil"} if LIT else {}))
    lags = np.array([0, 1, 2, 3])
    lt = LayerTables(wfs, lags, 2e-3, max_displacement=3)
    slow, fast = lt.tables(np.array([0.0, 6.0]), 20.0), lt.tables(np.array([-25.0, 0.0]), 20.0)
    sigma2 = 0.01 * float(slow[0, 0, 3, 3])
    measured = 0.8 * slow + 0.2 * fast
    measured[0, 0, 3, 3] += sigma2
    measured[0, 3, 3, 3] += sigma2
    fitted = [0.5 * slow, 0.5 * fast]  # a wrong split: the per-layer fit frees each amplitude
    assert noise_from_tables(measured, fitted, lags) == pytest.approx(sigma2, rel=1e-9)
    assert abs(noise_from_tables(measured, fitted, lags, per_layer=False) / sigma2 - 1) > 0.05


def test_slow_layer_refit_moves_only_the_slow_layer_to_the_velocity_of_the_tables():
    """Exact model tables of a 1.5 m/s and a 20 m/s layer (16x16, 3.2 m, 500 Hz: a fifth of a pitch over the
    predictor's 6 frames is 3.3 m/s).  Started 0.3 m/s and 10° off, the slow layer goes to the tables'
    velocity; a fast layer started off stays where it was, and so does every amplitude."""
    from stgpao.estimation.model import Solution
    from stgpao.estimation.problem import TableProblem, refine_slow, slow_layers

    wfs = ShackHartmann(Telescope(3.2, 0.0, 16), 4, **({"model": "stencil"} if LIT else {}))
    dt, pitch = 2e-3, wfs.telescope.pitch
    lags = np.array([0, 1, 2, 4, 8, 16, 32, 64])
    lt = LayerTables(wfs, lags, dt, max_displacement=8)
    true_v = np.array(
        [
            [1.5 * math.cos(math.radians(200)), 1.5 * math.sin(math.radians(200))],
            [20.0 * math.cos(math.radians(60)), 20.0 * math.sin(math.radians(60))],
        ]
    )
    measured = 0.6 * lt.tables(true_v[0], 20.0) + 0.4 * lt.tables(true_v[1], 20.0)
    counts = np.ones(measured.shape[:1] + measured.shape[2:])
    prob = TableProblem(lt, measured, counts, 0.5)
    start = np.array(
        [
            [1.8 * math.cos(math.radians(210)), 1.8 * math.sin(math.radians(210))],
            [20.3 * math.cos(math.radians(70)), 20.3 * math.sin(math.radians(70))],
        ]
    )
    assert list(slow_layers(start, pitch, dt)) == [True, False]
    a = np.array([0.55, 0.45])
    out = refine_slow(prob, Solution(np.stack([start[0], true_v[1]]), a, 20.0, 0.0), pitch, dt)
    assert np.allclose(out.vel[0], true_v[0], atol=1e-3) and np.array_equal(out.a, a)
    off = refine_slow(prob, Solution(start, a, 20.0, 0.0), pitch, dt)
    assert np.array_equal(off.vel[1], start[1]) and np.array_equal(off.a, a)
    assert np.linalg.norm(off.vel[0] - true_v[0]) < 0.5 * np.linalg.norm(start[0] - true_v[0])


# ------------------------------------------------------------------ the fit
def test_fit_recovers_one_layer_r0_and_noise(one_layer):
    cfg, tel = one_layer
    res = fit_telemetry(tel, layers=1, progress=False)
    (lay,) = res.layers
    assert abs(lay.speed_ms - 10.0) < max(4 * lay.speed_sigma_ms, 0.3) and abs(lay.speed_ms - 10.0) < 1.0
    assert abs((lay.direction_deg - 40.0 + 180) % 360 - 180) < max(4 * lay.direction_sigma_deg, 2.0)
    assert abs(res.r0_m - 0.15) < max(4 * res.r0_sigma_m, 0.01) and abs(res.r0_m / 0.15 - 1) < 0.15
    # the noise rests on the interior lenslets only (16 of 48 at 8x8 with the lit model): judged by its uncertainty
    nv = tel.truth["noise_variance"]
    assert abs(res.noise_variance / nv - 1) < 0.3
    assert abs(res.noise_variance - nv) < 3 * res.noise_sigma_rad2_per_m2 + 0.02 * nv
    assert res.noise_note == "estimated"  # a detection: S/N 10 noise is many times its 1-sigma
    assert res.noise_variance > 2 * res.noise_sigma_rad2_per_m2
    assert res.frames_used == 600 and res.dropouts == 0
    # the fitted configuration is a valid config with the telemetry's system and the fitted atmosphere
    cfg_fit = res.to_config()
    assert cfg_fit["telescope"]["n_lenslets"] == 8 and cfg_fit["atmosphere"]["preset"] == "none"
    assert math.isclose(cfg_fit["atmosphere"]["r0"], res.r0_m)
    assert abs(cfg_fit["wfs"]["snr"] / 10.0 - 1) < 0.2  # S/N 10 from the fitted noise
    assert validate_config(__import__("tomllib").loads(dumps_toml(cfg_fit))) == cfg_fit


def test_fit_says_a_noise_far_below_the_turbulence_is_not_resolved_and_reports_an_upper_level():
    # S/N 10^4: the white noise is 1e-8 of the slope variance, far below what 600 frames separate from the
    # layer's own decorrelation within a frame; the fit must not present its estimate as a measurement.  On this
    # record the estimate (0.13) lies between one and two of its 1-sigma (0.12): only a 2-sigma detection counts
    cfg = _config([(1.0, 10.0, 40.0)], snr=1e4)
    tel = simulate_telemetry(cfg, 600, seed=12, progress=False)
    res = fit_telemetry(tel, layers=1, progress=False)
    assert res.noise_note.startswith("not resolved")
    assert res.noise_variance >= res.noise_sigma_rad2_per_m2 > 0
    assert res.noise_variance > tel.truth["noise_variance"]  # an upper level, above the truth


def test_fit_skips_dropouts_and_frames(one_layer):
    cfg, tel = one_layer
    s = tel.slopes.copy()
    s[[5, 100, 101, 400]] = np.nan
    tel2 = Telemetry(slopes=s, dt=tel.dt, config=tel.config)
    res = fit_telemetry(tel2, layers=1, frames=slice(0, 500), progress=False)
    assert res.dropouts == 4 and res.frames_used == 496
    assert abs(res.layers[0].speed_ms - 10.0) < 1.0


@pytest.mark.slow
def test_fit_auto_separates_a_slow_and_a_fast_layer():
    """Two layers, 1.5 m/s and 28 m/s: auto finds both, and the slow one is not mistaken for static."""
    cfg = _config([(0.6, 1.5, 120.0), (0.4, 28.0, 300.0)], snr=10.0)
    tel = simulate_telemetry(cfg, 900, seed=5, progress=False)
    res = fit_telemetry(tel, layers="auto", max_layers=3, progress=False)
    assert "held-out" in res.criterion
    big = [l for l in res.layers if l.cn2_fraction > 0.2]
    assert len(big) == 2
    slow = min(big, key=lambda l: l.speed_ms)
    fast = max(big, key=lambda l: l.speed_ms)
    assert abs(slow.speed_ms - 1.5) < 0.5 and abs((slow.direction_deg - 120 + 180) % 360 - 180) < 20
    # an 8x8 aperture sees a 28 m/s layer for few frames: judged by its stated uncertainty
    assert abs(fast.speed_ms - 28.0) < 3 * fast.speed_sigma_ms + 0.5
    assert abs((fast.direction_deg - 300 + 180) % 360 - 180) < 3 * fast.direction_sigma_deg + 2
    # with a fast layer the noise rests on the model's 1-3 frame decorrelation of that layer: a looser check
    assert abs(res.noise_variance / tel.truth["noise_variance"] - 1) < 0.3


@pytest.mark.slow
def test_fit_closed_loop_through_pseudo_open_loop_slopes():
    """An integrator (gain 0.5, delay 2) on the same atmosphere and noise: the fit of the pseudo-open-loop
    slopes is the fit of the open-loop slopes, and finds the wind."""
    cfg = _config([(1.0, 10.0, 40.0)])
    closed = simulate_telemetry(cfg, 600, seed=5, loop="closed", gain=0.5, delay=2, progress=False)
    opened = simulate_telemetry(cfg, 600, seed=5, loop="open", progress=False)
    assert closed.loop == "closed" and np.abs(closed.slopes - opened.slopes).max() > 0.1 * np.abs(opened.slopes).max()
    rc = fit_telemetry(closed, layers=1, progress=False)
    ro = fit_telemetry(opened, layers=1, progress=False)
    (lc,), (lo,) = rc.layers, ro.layers
    assert lc.speed_ms == pytest.approx(lo.speed_ms, rel=1e-5) and lc.direction_deg == pytest.approx(lo.direction_deg, abs=1e-3)
    assert rc.r0_m == pytest.approx(ro.r0_m, rel=1e-5)
    assert rc.noise_variance == pytest.approx(ro.noise_variance, rel=1e-3)
    assert abs(lc.speed_ms - 10.0) < 1.0 and abs((lc.direction_deg - 40.0 + 180) % 360 - 180) < 5.0


def test_fit_refuses_bad_input(one_layer):
    cfg, tel = one_layer
    nan = Telemetry(slopes=np.full_like(tel.slopes, np.nan), dt=tel.dt, config=tel.config)
    with pytest.raises(ValueError, match="dropout"):
        fit_telemetry(nan, progress=False)
    short = Telemetry(slopes=tel.slopes[:40], dt=tel.dt, config=tel.config)
    with pytest.raises(ValueError, match="at least 64 frames"):
        fit_telemetry(short, progress=False)
    with pytest.raises(ValueError, match="longest lag"):
        fit_telemetry(tel, lags=[0, 1, 2, 3, 200], progress=False)
    with pytest.raises(ValueError, match="layers must be"):
        fit_telemetry(tel, layers=0, progress=False)
    with pytest.raises(ValueError, match="fix accepts only"):
        fit_telemetry(tel, fix={"r0": 0.1}, progress=False)
    with pytest.raises(ValueError, match="Telemetry"):
        fit_telemetry(tel.slopes, progress=False)


# ------------------------------------------------------------------ CLI
@pytest.mark.slow
def test_cli_fit_and_evaluate_write_their_files(one_layer, tmp_path, capsys):
    cfg, tel = one_layer
    path = write_telemetry(tmp_path / "tel.h5", tel)
    assert main(["fit", str(path), "--out", str(tmp_path / "fit"), "--layers", "1", "--frames", ":400", "--no-progress"]) == 0
    d = json.loads((tmp_path / "fit" / "fit.json").read_text())
    for key in (
        "layers",
        "r0_m",
        "r0_sigma_m",
        "L0_m",
        "noise_variance_rad2_per_m2",
        "frames_used",
        "dropouts",
        "criterion",
        "elapsed_s",
        "version",
    ):
        assert key in d
    assert set(d["layers"][0]) >= {
        "cn2_fraction",
        "cn2_fraction_sigma",
        "speed_ms",
        "speed_sigma_ms",
        "direction_deg",
        "direction_sigma_deg",
    }
    assert d["frames_used"] == 400
    fitted = load_config(tmp_path / "fit" / "fitted.toml")
    assert fitted["atmosphere"]["layers"][0]["speed"] == pytest.approx(d["layers"][0]["speed_ms"])
    for f in ("fit.h5", "fit_maps.png", "fit_layers.png"):
        assert (tmp_path / "fit" / f).stat().st_size > 0
    # evaluate the fitted predictors on the held-out frames
    assert (
        main(
            [
                "evaluate",
                str(path),
                "--config",
                str(tmp_path / "fit" / "fitted.toml"),
                "--out",
                str(tmp_path / "ev"),
                "--frames",
                "400:",
                "--no-progress",
            ]
        )
        == 0
    )
    ev = json.loads((tmp_path / "ev" / "evaluate.json").read_text())
    for prior in ("ff", "sgp"):
        assert set(ev[prior]) >= {"measured_rad2", "predicted_rad2", "measured_nm"}
        assert set(ev["truth"][prior]) >= {"measured_rad2", "predicted_rad2", "measured_nm"}
    # the truth FF-GP's measured residual agrees with its predicted one, and FF beats the hold
    t = ev["truth"]["ff"]
    assert abs(t["measured_rad2"] / t["predicted_rad2"] - 1) < 0.25
    assert ev["ff"]["measured_rad2"] < ev["sgp"]["measured_rad2"]
    assert ev["ff"]["measured_rad2"] / t["measured_rad2"] < 1.15
    # each output folder belongs to one run: a manifest lists the files; a rerun needs --overwrite
    from stgpao.files import read_manifest

    for folder, names in (
        ("fit", {"fit.json", "fitted.toml", "fit.h5", "fit_maps.png", "fit_layers.png"}),
        ("ev", {"evaluate.json", "evaluate_residuals.png"}),
    ):
        man = read_manifest(tmp_path / folder)
        assert man["status"] == "complete" and {f["path"] for f in man["files"]} == names
    capsys.readouterr()
    fit_again = ["fit", str(path), "--out", str(tmp_path / "fit"), "--layers", "1", "--frames", ":400", "--no-progress"]
    assert main(fit_again) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main([*fit_again, "--overwrite"]) == 0


def test_cli_fit_bad_files_exit_2_without_output(tmp_path, capsys):
    bad = tmp_path / "not.h5"
    bad.write_text("not an HDF5 file")
    out = tmp_path / "out"
    assert main(["fit", str(bad), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "stgpao: error:" in err and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())
    assert main(["fit", str(bad), "--out", str(out), "--layers", "many"]) == 2
    assert main(["fit", str(bad), "--out", str(out), "--frames", "1-2"]) == 2
