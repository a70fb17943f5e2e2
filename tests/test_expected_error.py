"""The error expected under the configured atmosphere, beside each model's own posterior (stgpao.expected).

Expected values come from the Predictor API or from dense covariance algebra written out here, never from the
summary functions under test.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings

import numpy as np
import pytest

from stgpao.config import build_system, dumps_toml, model_settings, validate_config
from stgpao.expected import ExpectedErrorWarning, expected_error_warnings, expected_variance_dm, prior_errors
from stgpao.kernels import FrozenFlowKernel
from stgpao.posterior import Predictor
from stgpao.system import AOSystem

SMALL = {"diameter": 1.6, "n_lenslets": 8}
#: Three layers in crossing directions: the Cn²-weighted mean velocity is 2.7 m/s against a mean speed of 14 m/s.
CROSSING = [(0.40, 8.0, 0.0), (0.35, 15.0, 120.0), (0.25, 25.0, 240.0)]


def _crossing_config(priors=("ff", "waff", "sgp")) -> dict:
    return validate_config(
        {
            "telescope": SMALL,
            "atmosphere": {"preset": "none", "layers": [{"cn2": c, "speed": s, "direction": d} for c, s, d in CROSSING]},
            # the paper's WAFF-GP reading of |v_avg|: far from every layer's speed when the winds cross
            "model": {"priors": list(priors), "history": 3, "n_angles": 16, "speed": "vector_mean"},
        }
    )


def _rms_nm(system: AOSystem, vmap: np.ndarray) -> float:
    return float(system.atmosphere.wavelength / (2 * math.pi) * 1e9 * math.sqrt(np.mean(vmap)))


def _dense_expected_map(truth: Predictor, R: np.ndarray) -> np.ndarray:
    """``diag Π H E Hᵀ Π`` with ``E = P − R Bᵀ − B Rᵀ + R (C_WW + C_n) Rᵀ`` written out densely."""
    C = truth.tables.data_covariance(truth.times, truth.noise_variance, lower_only=False)
    B = truth.factorize().cross_dm  # Cov(c*, w)
    P = truth.prior_covariance_dm
    E = P - R @ B.T - B @ R.T + R @ C @ R.T
    S = truth.dm_ls.surface(np.eye(truth.dm_ls.n_actuators))  # (n_act, n_nodes): piston-free surface per actuator
    return np.einsum("an,ab,bn->n", S, E, S)


@pytest.fixture(scope="module")
def crossing():
    cfg = _crossing_config()
    system = build_system(cfg)
    ms = model_settings(cfg)
    return cfg, system, ms, prior_errors(system, ms["priors"], ms["lags"], ms["delay"])


# ------------------------------------------------------------------ the maps
def test_ff_gp_expected_error_is_its_posterior_under_its_own_atmosphere(crossing):
    _, system, ms, errors = crossing
    pred = system.predictor("ff", lags=ms["lags"], delay=ms["delay"])
    np.testing.assert_allclose(errors["ff"].expected_variance_dm, pred.posterior_variance_dm, rtol=1e-8)
    # against a truth that shares nothing with it (own tables, float32 reconstructor): equal to rounding too
    truth = Predictor(
        system.wfs(),
        FrozenFlowKernel.from_atmosphere(system.atmosphere),
        lags=ms["lags"],
        delay=ms["delay"],
        dt=system.atmosphere.dt,
        noise_variance=system.noise_variance,
        dm=system.dm,
    )
    np.testing.assert_allclose(expected_variance_dm(truth, pred.reconstructor_dm()), pred.posterior_variance_dm, rtol=1e-8)


def test_waff_gp_expected_error_exceeds_its_posterior_on_crossing_winds(crossing):
    _, system, ms, errors = crossing
    waff = system.predictor("waff", lags=ms["lags"], delay=ms["delay"])
    truth = system.predictor("ff", lags=ms["lags"], delay=ms["delay"])
    R = waff.reconstructor_dm()
    dense = _dense_expected_map(truth, R)
    np.testing.assert_allclose(errors["waff"].expected_variance_dm, dense, rtol=1e-7)
    np.testing.assert_allclose(errors["waff"].own_variance_dm, waff.posterior_variance_dm, rtol=1e-12)
    assert np.all(dense > waff.posterior_variance_dm)
    assert np.mean(dense) > 1.21 * np.mean(waff.posterior_variance_dm)  # > 10 % optimistic in RMS
    # the optimal (FF-GP) error is a lower bound node by node; the exact hold error is the hold's expected error
    assert np.all(dense >= truth.posterior_variance_dm * (1 - 1e-9))
    hold = system.hold_baseline(delay=ms["delay"])
    np.testing.assert_allclose(errors["sgp"].expected_variance_dm, hold.exact_variance_dm, rtol=1e-12)


def test_expected_error_refuses_a_reconstructor_of_another_layout(crossing):
    _, system, ms, _ = crossing
    truth = system.predictor("ff", lags=ms["lags"], delay=ms["delay"])
    with pytest.raises(ValueError, match="lags"):
        expected_variance_dm(truth, np.zeros((system.dm.n_actuators, 2 * system.telescope.n_valid)))


# ------------------------------------------------------------------ the warning
def test_warning_fires_on_crossing_waff_gp_naming_both_errors(crossing):
    _, system, _, errors = crossing
    own = _rms_nm(system, errors["waff"].own_variance_dm)
    exp = _rms_nm(system, errors["waff"].expected_variance_dm)
    hold = _rms_nm(system, errors["sgp"].expected_variance_dm)
    with pytest.warns(ExpectedErrorWarning) as rec:
        messages = expected_error_warnings(errors, system.atmosphere)
    text = " ".join(str(w.message) for w in rec)
    assert f"{own:.1f} nm" in text and f"{exp:.1f} nm" in text and "WAFF-GP" in text
    assert (exp > hold) == ("reconstruct-and-hold" in text)
    assert messages == [str(w.message) for w in rec]
    assert not any("FF-GP:" in m and not m.startswith("WAFF") for m in messages)


def test_no_warning_on_the_papers_ff_gp():
    from stgpao import paper_system

    system = paper_system(S=2)
    errors = prior_errors(system, ["ff", "sgp"], 5, 2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", ExpectedErrorWarning)
        assert expected_error_warnings(errors, system.atmosphere) == []
    np.testing.assert_allclose(errors["ff"].expected_variance_dm, errors["ff"].own_variance_dm, rtol=1e-8)


# ------------------------------------------------------------------ run / demo summary
@pytest.mark.slow
def test_run_summary_has_the_expected_keys_and_keeps_the_old_ones(tmp_path):
    from stgpao.experiments.prediction import run_prediction

    cfg = _crossing_config()
    with pytest.warns(ExpectedErrorWarning):
        s = run_prediction(cfg, tmp_path / "run", progress=False)
    system = build_system(cfg)
    ms = model_settings(cfg)
    ff = system.predictor("ff", lags=ms["lags"], delay=ms["delay"])
    waff = system.predictor("waff", lags=ms["lags"], delay=ms["delay"])
    hold = system.hold_baseline(delay=ms["delay"])
    waff_expected = system.dm_least_squares().surface_variance(ff.error_covariance_dm(waff.reconstructor_dm()))
    # the posterior's keys keep their meaning
    for p, v in {
        "ff": ff.posterior_variance_dm,
        "waff": waff.posterior_variance_dm,
        "sgp": hold.budget_variance_dm,
        "sgp_exact": hold.exact_variance_dm,
    }.items():
        assert s["rms_dm_nm"][p] == pytest.approx(_rms_nm(system, v), rel=1e-9)
    assert s["gain_dm"]["waff"]["median"] == pytest.approx(
        np.median(hold.budget_variance_dm / waff.posterior_variance_dm), rel=1e-9
    )
    assert s["gain_dm_exact"]["ff"]["max"] == pytest.approx(np.max(hold.exact_variance_dm / ff.posterior_variance_dm), rel=1e-9)
    # the new ones
    assert s["rms_dm_expected_nm"]["ff"] == pytest.approx(_rms_nm(system, ff.posterior_variance_dm), rel=1e-8)
    assert s["rms_dm_expected_nm"]["waff"] == pytest.approx(_rms_nm(system, waff_expected), rel=1e-9)
    assert s["rms_dm_expected_nm"]["sgp"] == pytest.approx(_rms_nm(system, hold.exact_variance_dm), rel=1e-9)
    g = hold.exact_variance_dm / waff_expected
    assert s["gain_dm_expected"]["waff"] == pytest.approx({"median": np.median(g), "min": np.min(g), "max": np.max(g)}, rel=1e-9)
    assert s["rms_dm_expected_nm"]["waff"] > 1.1 * s["rms_dm_nm"]["waff"]
    assert s["rank_expected"][0] == "ff"
    assert any(w.startswith("WAFF-GP") for w in s["warnings"])
    assert "variance_dm_expected.png" in s["figures"]
    on_disk = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert on_disk["warnings"] == s["warnings"]
    import h5py

    with h5py.File(tmp_path / "run" / "results.h5", "r") as f:
        ds = f["variance_dm_expected_rad2/waff"]
        assert ds.attrs["units"] == "rad^2" and "expected" in ds.attrs["description"]
        np.testing.assert_allclose(ds[()], waff_expected, rtol=1e-9)


# ------------------------------------------------------------------ evaluate on telemetry without truth
def test_evaluate_without_truth_reports_the_reconstructed_residual(tmp_path):
    from stgpao.experiments.evaluate import run_evaluate
    from stgpao.telemetry import interaction_matrix, simulate_telemetry, write_telemetry
    from stgpao.telemetry.simulate import integrator_reconstructor

    cfg = validate_config(
        {
            "telescope": SMALL,
            "wfs": {"snr": 10.0},
            "atmosphere": {"preset": "none", "layers": [{"cn2": 1.0, "speed": 10.0, "direction": 40.0}]},
            "model": {"priors": ["ff", "sgp"], "history": 3, "n_angles": 8, "speed": "vector_mean"},
        }
    )
    tel = simulate_telemetry(cfg, 400, seed=5, progress=False)
    bare = dataclasses.replace(tel, truth=None, truth_dm=None)
    path = write_telemetry(tmp_path / "tel.h5", bare)
    (tmp_path / "c.toml").write_text(dumps_toml(cfg))
    ev = run_evaluate(path, tmp_path / "c.toml", tmp_path / "ev", frames=slice(100, None), progress=False)
    assert "truth" not in ev
    system = build_system(cfg)
    # the least-squares reconstruction of the predicted frame's own noise is a floor of the measured figure
    R_ls = integrator_reconstructor(interaction_matrix(system))
    fit = system.dm_least_squares()
    per_slope = system.wfs().slope_noise_variance(system.noise_variance)
    floor = float(np.sum(np.mean(fit.surface(R_ls.T) ** 2, axis=1) * per_slope))
    for p in ("ff", "sgp"):
        v = ev[p]
        assert math.isfinite(v["measured_reconstructed_rad2"]) and v["measured_reconstructed_rad2"] > 0.8 * floor
        assert "measured_rad2" not in v
        assert v["expected_rad2"] >= v["predicted_rad2"] * (1 - 1e-8) if p == "ff" else v["expected_rad2"] > 0
    assert ev["ff"]["measured_reconstructed_rad2"] < ev["sgp"]["measured_reconstructed_rad2"]
    assert ev["figures"] == ["evaluate_residuals.png"]
    assert (tmp_path / "ev" / "evaluate_residuals.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    on_disk = json.loads((tmp_path / "ev" / "evaluate.json").read_text())
    assert on_disk["ff"]["measured_reconstructed_rad2"] == pytest.approx(ev["ff"]["measured_reconstructed_rad2"])
