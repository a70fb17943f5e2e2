"""Uncertainties of the telemetry fit (stgpao.estimation.uncertainty): jackknife formula, bootstrap replicas."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stgpao.cli import main
from stgpao.config import validate_config
from stgpao.estimation import fit_telemetry
from stgpao.estimation.fit import fit_slopes
from stgpao.estimation.uncertainty import spread
from stgpao.telemetry import simulate_telemetry, system_from_telemetry, write_telemetry


@pytest.fixture(scope="module")
def small():
    """400 frames of an 8x8 system, one 10 m/s layer towards 40 deg, S/N 10."""
    cfg = validate_config(
        {
            "telescope": {"diameter": 1.6, "n_lenslets": 8},
            "wfs": {"snr": 10.0},
            "atmosphere": {"preset": "none", "layers": [{"cn2": 1.0, "speed": 10.0, "direction": 40.0}]},
        }
    )
    return cfg, simulate_telemetry(cfg, 400, seed=7, progress=False)


def test_jackknife_spread_of_leave_one_out_means_is_the_standard_error():
    """For the mean, the delete-one jackknife variance is exactly s² / n (s the sample standard deviation)."""
    x = np.random.default_rng(1).normal(3.0, 2.0, 9)
    loo = [(x.sum() - xi) / (x.size - 1) for xi in x]
    assert spread(loo, "jackknife") == pytest.approx(np.std(x, ddof=1) / math.sqrt(x.size), rel=1e-12)


def test_bootstrap_spread_is_a_normal_sigma_that_one_outlier_does_not_inflate():
    x = np.random.default_rng(2).normal(0.0, 2.0, 4000)
    assert spread(x, "bootstrap") == pytest.approx(2.0, rel=0.05)
    y = np.array([0.1, -0.3, 0.2, 0.0, -0.1, 0.25, -0.2, 0.05, 0.15, 40.0])  # one replica wandered off
    assert spread(y, "bootstrap") < 0.5 < np.std(y, ddof=1)


def test_bootstrap_spread_of_few_replicas_is_an_unbiased_sigma_and_its_2_sigma_covers_like_student_t():
    """Over 10 replicas the raw half 68 % range is 15 % short of σ; corrected, the mean over many sets is σ,
    and ±2 of it covers a new draw as often as Student's t with 9 degrees of freedom allows (~92 %)."""
    from scipy import stats

    rng = np.random.default_rng(3)
    for n in (5, 10):
        sets = rng.normal(0.0, 3.0, (4000, n))
        s = np.array([spread(row, "bootstrap") for row in sets])
        assert s.mean() == pytest.approx(3.0, rel=0.02)
        # a fresh draw falls within ±2 of its set's σ nearly as often as t(n − 1) allows (89 % / 92 %; the
        # range is a little noisier than the standard deviation); the uncorrected range covered 80 % / 88 %
        z = rng.normal(0.0, 3.0, sets.shape[0])
        cover = float(np.mean(np.abs(z) <= 2 * s))
        assert cover >= (0.86 if n == 5 else 0.905)
        assert cover <= 2 * stats.norm.cdf(2.0) - 1 + 0.01


def test_spread_of_directions_unwraps_around_the_estimate():
    a = spread([359.0, 1.0, 0.5, 358.0], "jackknife", centre=0.0, circular=True)
    assert a == pytest.approx(spread([-1.0, 1.0, 0.5, -2.0], "jackknife"), rel=1e-12)
    assert a < 3.0  # not the ~200 deg of the raw numbers
    assert math.isnan(spread([1.0], "bootstrap"))
    assert spread([359.0, 1.0, 0.5, 358.0], "bootstrap", centre=0.0, circular=True) < 3.0


@pytest.mark.slow
def test_bootstrap_replicas_are_seeded_and_the_cli_passes_them_through(small, tmp_path, capsys):
    cfg, tel = small
    a = fit_telemetry(tel, layers=1, uncertainty="bootstrap", replicas=3, seed=5, progress=False)
    (la,) = a.layers
    assert a.uncertainty == "bootstrap" and a.to_json_dict()["uncertainty"] == "bootstrap"
    assert 0 < la.speed_sigma_ms < 2.0 and 0 < la.direction_sigma_deg < 20.0 and 0 < a.r0_sigma_m < 0.05
    # the estimates are the fit's, whatever the uncertainty method
    j = fit_telemetry(tel, layers=1, progress=False)
    assert j.uncertainty == "jackknife"
    assert la.speed_ms == j.layers[0].speed_ms and a.r0_m == j.r0_m and a.noise_variance == j.noise_variance
    assert la.speed_sigma_ms != j.layers[0].speed_sigma_ms
    # the CLI passes method, replicas and seed through: the same seed gives the same replicas
    path = write_telemetry(tmp_path / "tel.h5", tel)
    rc = main(
        [
            "fit",
            str(path),
            "--out",
            str(tmp_path / "fit"),
            "--layers",
            "1",
            "--uncertainty",
            "bootstrap",
            "--replicas",
            "3",
            "--seed",
            "5",
            "--no-progress",
        ]
    )
    assert rc == 0
    rec = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert rec["uncertainty"] == "bootstrap"
    assert rec["layers"][0]["speed_sigma_ms"] == la.speed_sigma_ms and rec["r0_sigma_m"] == a.r0_sigma_m
    assert main(["fit", str(path), "--out", str(tmp_path / "fit1"), "--uncertainty", "bootstrap", "--replicas", "1"]) == 2
    assert not (tmp_path / "fit1").exists()
    capsys.readouterr()


def test_uncertainty_settings_are_checked(small):
    cfg, tel = small
    with pytest.raises(ValueError, match="uncertainty"):
        fit_telemetry(tel, layers=1, uncertainty="bayes", progress=False)
    with pytest.raises(ValueError, match="replicas"):
        fit_telemetry(tel, layers=1, uncertainty="bootstrap", replicas=1, progress=False)
    wfs = system_from_telemetry(tel).wfs()
    with pytest.raises(ValueError, match="config"):
        fit_slopes(tel.slopes, wfs, tel.dt, layers=1, uncertainty="bootstrap", progress=False)
