"""The telemetry fit's r0 from the zero-lag structure function, its high-pass, and its DM-space criterion."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.config import validate_config
from stgpao.estimation import LayerTables, empirical_tables
from stgpao.estimation.criterion import DMScore
from stgpao.estimation.model import Solution, summarise
from stgpao.estimation.noise import r0_scale
from stgpao.estimation.problem import HighPass
from stgpao.telemetry import simulate_telemetry, system_from_telemetry

SMALL = {"telescope": {"diameter": 1.6, "n_lenslets": 8}}


def _velocity(speed, direction):
    th = np.radians(direction)
    return np.array([speed * np.cos(th), speed * np.sin(th)])


@pytest.fixture(scope="module")
def two_layers():
    cfg = validate_config(
        {
            **SMALL,
            "wfs": {"snr": 30.0},
            "atmosphere": {
                "preset": "none",
                "layers": [{"cn2": 0.7, "speed": 8.0, "direction": 30.0}, {"cn2": 0.3, "speed": 15.0, "direction": 200.0}],
            },
        }
    )
    tel = simulate_telemetry(cfg, 800, seed=7, progress=False)
    return cfg, tel


@pytest.mark.slow
def test_r0_scale_ignores_constants_noise_and_velocities(two_layers):
    """κ fits D(Δ) = E(0) − σ² − E(Δ) at lag 0: a constant per table (sampled tip/tilt) does not change it, the
    white noise at Δ = 0 is taken out, and any velocity gives the same lag-0 model (instantaneous frames)."""
    cfg, tel = two_layers
    wfs = system_from_telemetry(tel).wfs()
    lags = [0, 1, 2, 3, 6]
    lt = LayerTables(wfs, lags, tel.dt)
    turb = 0.7 * lt.tables(_velocity(8.0, 30.0), 20.0) + 0.3 * lt.tables(_velocity(15.0, 200.0), 20.0)
    counts = np.ones(turb.shape[:1] + turb.shape[2:])
    meas = 1.37 * turb + np.arange(turb.shape[0] * 4).reshape(turb.shape[0], 4, 1, 1)  # constants per (lag, pair)
    c = (turb.shape[-1] - 1) // 2
    meas[0, 0, c, c] += 5.0  # noise
    meas[0, 3, c, c] += 5.0
    assert r0_scale(meas, turb, counts, np.array(lags), noise=5.0) == pytest.approx(1.37, rel=1e-12)
    assert r0_scale(meas, turb, counts, np.array(lags)) > 1.37  # the noise left in reads as turbulence
    other = lt.tables(_velocity(3.0, 100.0), 20.0)
    assert r0_scale(1.37 * other, turb, counts, np.array(lags)) == pytest.approx(1.37, rel=1e-9)


@pytest.mark.slow
def test_r0_from_the_structure_function_on_simulated_telemetry(two_layers):
    """On 800 frames of an 8x8 system, the zero-lag structure function gives r0 within 5 % from the true
    layers' tables in each half of the record."""
    cfg, tel = two_layers
    wfs = system_from_telemetry(tel).wfs()
    lags = [0, 1, 2, 3]
    lt = LayerTables(wfs, lags, tel.dt)
    unit = 0.7 * lt.tables(_velocity(8.0, 30.0), 20.0) + 0.3 * lt.tables(_velocity(15.0, 200.0), 20.0)
    for part in (slice(0, 400), slice(400, 800)):
        emp = empirical_tables(tel.slopes[part], wfs.telescope, lags, tel.dt)
        # amplitude r0^(-5/3) for the r0 = 1 m tables, the true noise taken out
        kappa = r0_scale(emp.tables(), unit, emp.counts(), emp.lags, tel.truth["noise_variance"])
        assert kappa ** (-3 / 5) == pytest.approx(tel.truth["atmosphere"]["r0"], rel=0.05)


def test_high_pass_removes_constants_and_keeps_the_noise_out():
    rng = np.random.default_rng(0)
    t = rng.standard_normal((3, 4, 11, 11))
    ok = np.ones((3, 11, 11), dtype=bool)
    hp = HighPass(ok, 0, 2.0)
    shifted = t + np.arange(12).reshape(3, 4, 1, 1)
    assert np.allclose(hp(shifted), hp(t), atol=1e-10)
    noisy = t.copy()
    noisy[0, 0, 5, 5] += 100.0
    noisy[0, 3, 5, 5] += 100.0
    assert np.allclose(hp(noisy), hp(t))
    assert np.abs(hp(t)).max() > 0.1  # not the zero map
    assert np.array_equal(HighPass(ok, 0, None)(t), t)


@pytest.mark.slow
def test_dm_score_prefers_the_true_layers(two_layers):
    """The held-out DM-space prediction error of the FF-GP of the true layers is below that of a wrong wind."""
    cfg, tel = two_layers
    system = system_from_telemetry(tel)
    score = DMScore(system, tel.slopes)
    a = np.array([0.7, 0.3]) * 0.15 ** (-5 / 3)
    true = Solution(np.array([_velocity(8.0, 30.0), _velocity(15.0, 200.0)]), a, 20.0, 0.0)
    wrong = Solution(np.array([_velocity(8.0, 120.0), _velocity(15.0, 200.0)]), a, 20.0, 0.0)
    assert summarise(true)[0] == pytest.approx(0.15)
    nv = tel.truth["noise_variance"]
    e_true = score.error(true, nv, 400, 800)
    e_wrong = score.error(wrong, nv, 400, 800)
    assert np.isfinite(e_true) and e_true < 0.8 * e_wrong


@pytest.mark.slow
def test_dm_score_is_proper_against_spurious_layers():
    """One frozen layer on the paper's 16x16 system (1000 frames, S/N 100): the DM-space score ranks the true
    layer above a fit with two spurious small layers (which the table fit produced on this record), as the
    error against the true DM coefficients does.  Scoring the FF-GP's DM-coefficient prediction against the
    least-squares reconstruction of the frame's slopes instead ranked the spurious fit 18 % better (the
    reconstruction's aliasing is frozen flow too); the conditional-mean slope prediction reconstructed alike
    cannot be beaten by a wrong model in expectation."""
    from stgpao.experiments.evaluate import evaluate_predictors

    cfg = validate_config(
        {"wfs": {"snr": 100.0}, "atmosphere": {"preset": "none", "layers": [{"cn2": 1.0, "speed": 8.5, "direction": 80.2}]}}
    )
    tel = simulate_telemetry(cfg, 1000, seed=101, progress=False)
    system = system_from_telemetry(tel)
    score = DMScore(system, tel.slopes)
    r0 = 0.15
    true = Solution(np.array([_velocity(8.5, 80.2)]), np.array([1.0]) * r0 ** (-5 / 3), 20.0, 0.0)
    fr = np.array([0.89, 0.055, 0.055])
    spurious = Solution(
        np.array([_velocity(8.47, 80.3), _velocity(6.22, 356.1), _velocity(45.1, 305.9)]), fr * r0 ** (-5 / 3), 20.0, 0.0
    )
    nv = tel.truth["noise_variance"]
    e_true, e_spur = score.error(true, nv, 500, 1000), score.error(spurious, nv, 500, 1000)
    assert e_true < 0.9 * e_spur
    # the ranking of the error against the true DM coefficients (the acceptance's measure)
    ms_true = evaluate_predictors(
        system_from_telemetry(tel, atmosphere=tel.truth["atmosphere"], snr=100.0),
        tel.slopes,
        tel.truth_dm,
        ["ff"],
        (0, 1, 2, 3, 4),
        2,
        500,
        1000,
        progress=False,
    )
    atm = {
        "preset": "none",
        "r0": r0,
        "layers": [
            {"cn2": float(f), "speed": float(np.hypot(*v)), "direction": float(np.degrees(np.arctan2(v[1], v[0])))}
            for f, v in zip(fr, spurious.vel)
        ],
    }
    ms_spur = evaluate_predictors(
        system_from_telemetry(tel, atmosphere=atm, snr=100.0),
        tel.slopes,
        tel.truth_dm,
        ["ff"],
        (0, 1, 2, 3, 4),
        2,
        500,
        1000,
        progress=False,
    )
    assert ms_true["ff"]["measured_rad2"] < ms_spur["ff"]["measured_rad2"]
