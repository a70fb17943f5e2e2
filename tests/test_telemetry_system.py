"""Telemetry carries its system: Telemetry.system() and Telemetry.truth_system()."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from stgpao.config import build_system, validate_config
from stgpao.telemetry import Telemetry, system_from_telemetry

CONFIG = {"telescope": {"diameter": 1.6, "n_lenslets": 8}}
TRUTH_ATM = {
    "r0": 0.1,
    "L0": 30.0,
    "layers": [{"cn2": 0.7, "speed": 12.0, "direction": 45.0}, {"cn2": 0.3, "speed": 25.0, "direction": 200.0}],
}


@pytest.fixture()
def tel() -> Telemetry:
    n_slopes = build_system(validate_config(CONFIG)).wfs().n_slopes
    slopes = np.random.default_rng(1).normal(size=(6, n_slopes))
    return Telemetry(
        slopes=slopes, dt=1e-3, config=CONFIG, truth={"atmosphere": TRUTH_ATM, "wfs": {"snr": 30.0}, "noise_variance": 0.1}
    )


def test_the_system_is_the_files_system_and_built_once(tel):
    s = tel.system()
    assert s.to_dict() == system_from_telemetry(tel).to_dict()
    assert s.atmosphere.dt == tel.dt and s.wfs().n_slopes == tel.n_slopes
    assert tel.system() is s
    s2 = tel.system(snr=7.0)
    assert s2 is not s and s2.snr == 7.0 and tel.system(snr=7.0) is s2


def test_the_truth_system_has_the_simulated_atmosphere_and_snr(tel):
    t = tel.truth_system()
    assert t.snr == 30.0
    assert t.atmosphere.r0 == pytest.approx(0.1) and [l.speed for l in t.atmosphere.layers] == [12.0, 25.0]
    expected = system_from_telemetry(tel, atmosphere=TRUTH_ATM, snr=30.0)
    assert t.to_dict() == expected.to_dict()
    assert tel.truth_system() is t
    assert tel.truth_system(S=2).S == 2


def test_a_changed_record_builds_a_new_system(tel):
    s = tel.system()
    tel.config = {**tel.config, "dm": {**tel.config["dm"], "coupling": 0.3}}
    assert tel.system() is not s and tel.system().coupling == 0.3
    t = tel.truth_system()
    tel.truth = {**tel.truth, "wfs": {"snr": 12.0}}
    assert tel.truth_system() is not t and tel.truth_system().snr == 12.0


def test_without_truth_the_true_system_is_refused(tel):
    bare = dataclasses.replace(tel, truth=None)
    with pytest.raises(ValueError, match="no truth"):
        bare.truth_system()
    with pytest.raises(ValueError, match="unknown AOSystem override"):
        bare.system(colour="blue")
