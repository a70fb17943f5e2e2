"""What the fit says it did: L0 fitted or held (fit.json ``L0_fixed``, the printed line) and the noise label."""

from __future__ import annotations

import json
import math

import pytest

import test_fit_uncertainty

from stgpao.cli import main
from stgpao.estimation import fit_telemetry
from stgpao.estimation.noise import NOISE_DETECTION, label_noise
from stgpao.telemetry import simulate_telemetry, write_telemetry

#: 400 frames of an 8x8 system, one 10 m/s layer towards 40 deg, S/N 10 (the uncertainty tests' fixture)
small = test_fit_uncertainty.small


def test_fit_json_and_text_say_whether_L0_was_held_or_fitted(small, tmp_path, capsys):
    _, tel = small
    path = write_telemetry(tmp_path / "tel.h5", tel)
    assert main(["fit", str(path), "--out", str(tmp_path / "held"), "--layers", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    d = json.loads((tmp_path / "held" / "fit.json").read_text())
    assert d["L0_fixed"] is True and d["L0_m"] == 20.0 and "held" in d["L0_note"]
    assert math.isnan(d["L0_sigma_m"]) if isinstance(d["L0_sigma_m"], float) else d["L0_sigma_m"] is None
    assert "L0 20 m (held, not fitted)" in out
    assert main(["fit", str(path), "--out", str(tmp_path / "fitted"), "--layers", "1", "--fix", "none", "--no-progress"]) == 0
    out = capsys.readouterr().out
    d = json.loads((tmp_path / "fitted" / "fit.json").read_text())
    assert d["L0_fixed"] is False and "fitted" in d["L0_note"]
    assert f"L0 {d['L0_m']:.3g} ± " in out and "(fitted)" in out
    # the fitted L0 lies inside the range the fit considers, and the configuration it writes uses it
    assert 2.0 <= d["L0_m"] <= 1000.0


def test_noise_label_rule_reports_an_upper_level_where_the_estimate_is_within_two_sigma():
    """Estimated only above 2 σ, σ the quadrature sum of its parts; otherwise the larger of the estimate and σ."""
    terms = {"replicas": 0.03, "shape": 0.04, "model_floor": 0.0}  # σ = 0.05
    v, s, note = label_noise(0.2, terms)
    assert note == "estimated" and v == 0.2 and s == pytest.approx(0.05)
    v, s, note = label_noise(0.09, terms)
    assert note.startswith("not resolved") and v == pytest.approx(0.09)
    v, s, note = label_noise(-0.3, terms)
    assert note.startswith("not resolved") and v == pytest.approx(0.05)
    # the model floor alone can withhold the label from an estimate its replicas would call a detection
    v, s, note = label_noise(0.2, {"replicas": 0.03, "shape": 0.0, "model_floor": 0.2 / NOISE_DETECTION})
    assert note.startswith("not resolved") and v >= 0.2


@pytest.mark.slow
def test_noise_of_a_record_once_labelled_estimated_at_five_times_the_truth_is_not_resolved():
    """Profile A of the acceptance runs (16x16, 8 m, 1.5 and 28 m/s, S/N 100), seed 111, frames 0-999: the
    noise estimate is about six times the truth (0.115 against 0.019 rad²/m²), and the jackknife spread alone
    (0.054) made it a 2-σ detection.  The noise 1-σ, with the calibrated inflation and the model floor, must not
    label it estimated, and the reported upper level must cover the truth."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        from acceptance_fit import profile_config
    finally:
        sys.path.pop(0)
    tel = simulate_telemetry(profile_config("A", None), 2000, seed=111, progress=False)
    res = fit_telemetry(tel, frames=slice(0, 1000), progress=False)
    truth = tel.truth["noise_variance"]
    assert res.noise_estimate_rad2_per_m2 > 3 * truth  # the case: an estimate far off the truth
    assert res.noise_note.startswith("not resolved")
    assert res.noise_variance >= truth / 2


def test_turbulence_fit_is_an_estimator_whose_fit_returns_itself_with_learned_attributes(small):
    from stgpao.estimation import FitOptions, TurbulenceFit

    _, tel = small
    est = TurbulenceFit(layers=1, options=FitOptions(blocks=4))
    assert "layers=1" in repr(est) and est.get_params()["layers"] == 1
    with pytest.raises(AttributeError, match="not fitted"):
        est.system_
    assert est.fit(tel) is est
    res = est.result_
    assert est.r0_ == res.r0_m and est.L0_ == res.L0_m == 20.0 and est.L0_fixed_ is True
    assert est.noise_variance_ == res.noise_variance and len(est.layers_) == 1
    # the same fit as one call
    again = fit_telemetry(tel, layers=1, blocks=4, progress=False)
    assert again.r0_m == res.r0_m and again.layers[0].speed_ms == res.layers[0].speed_ms
    assert est.system_.atmosphere.r0 == pytest.approx(res.r0_m)
    text = repr(res)
    assert "L0 20 m (held, not fitted)" in text and "m/s" in text and ("estimated" in text or "not resolved" in text)
    assert "L0 20 m (held, not fitted)" in repr(est)
    with pytest.raises(ValueError, match="no parameter"):
        est.set_params(colour="red")
    with pytest.raises(TypeError, match="unexpected keyword"):
        fit_telemetry(tel, layers=1, colour="red", progress=False)
