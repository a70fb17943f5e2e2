"""The WAFF-GP speed |v_avg|: readings, limits, configuration and result records."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from stgpao.atmosphere import PAPER_LAYERS, Atmosphere, Layer, paper_atmosphere, von_karman_covariance
from stgpao.config import build_system, load_config, validate_config
from stgpao.kernels import WindAveragedKernel, waff_speed
from stgpao.system import AOSystem, paper_system


def two_layers(w1: float, s1: float, d1: float, w2: float, s2: float, d2: float) -> Atmosphere:
    return Atmosphere(r0=0.15, L0=20.0, layers=(Layer(w1, s1, d1), Layer(w2, s2, d2)))


def test_opposite_winds_of_equal_weight_give_zero_and_warn():
    atm = two_layers(0.5, 10.0, 30.0, 0.5, 10.0, 210.0)
    with pytest.warns(UserWarning, match="mean_speed"):
        k = WindAveragedKernel.from_atmosphere(atm)
    assert k.speed == pytest.approx(0.0, abs=1e-12)
    assert k.speed_reading == "vector_mean"
    # the limit: a static prior, the same at every lag as at lag 0
    r = np.linspace(0.0, 2.0, 7)
    np.testing.assert_allclose(k(r, 0 * r, 0.02), von_karman_covariance(r, 0.15, 20.0), rtol=1e-9, atol=1e-12)
    # the mean speed ignores the directions
    assert waff_speed(atm, speed="mean_speed") == (pytest.approx(10.0), "mean_speed")


def test_parallel_winds_give_the_weighted_mean_speed():
    atm = two_layers(0.6, 5.0, 40.0, 0.4, 10.0, 40.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        v, reading = waff_speed(atm)
    assert reading == "vector_mean" and v == pytest.approx(0.6 * 5.0 + 0.4 * 10.0, rel=1e-12)
    assert waff_speed(atm, speed="mean_speed")[0] == pytest.approx(7.0, rel=1e-12)


def test_perpendicular_winds_against_a_hand_computation():
    # 0.75 · 8 m/s along +x and 0.25 · 12 m/s along +y: mean velocity (6, 3) m/s
    atm = two_layers(0.75, 8.0, 0.0, 0.25, 12.0, 90.0)
    assert waff_speed(atm)[0] == pytest.approx(math.sqrt(45.0), rel=1e-12)
    assert waff_speed(atm, speed="mean_speed")[0] == pytest.approx(9.0, rel=1e-12)
    # one layer alone: its own speed, whatever the reading
    assert waff_speed(atm, [1])[0] == pytest.approx(12.0, rel=1e-12)


def test_paper_layers():
    atm = paper_atmosphere()
    w = np.array([c for _, _, c in PAPER_LAYERS])
    vx = sum(c * s * math.cos(math.radians(d)) for d, s, c in PAPER_LAYERS)
    vy = sum(c * s * math.sin(math.radians(d)) for d, s, c in PAPER_LAYERS)
    assert waff_speed(atm)[0] == pytest.approx(math.hypot(vx, vy) / w.sum(), rel=1e-12)
    assert waff_speed(atm)[0] == pytest.approx(7.05, abs=0.005)
    assert waff_speed(atm, speed="mean_speed")[0] == pytest.approx(9.26, abs=0.005)


def test_the_three_readings_and_the_record():
    atm = paper_atmosphere()
    for speed, reading in (("vector_mean", "vector_mean"), ("mean_speed", "mean_speed"), (4.5, "given"), (0, "given")):
        k = WindAveragedKernel.from_atmosphere(atm, speed=speed, n_angles=8)
        assert k.speed_reading == reading
        assert k.to_dict()["speed_reading"] == reading and k.to_dict()["speed"] == k.speed
    assert WindAveragedKernel.from_atmosphere(atm, speed=4.5).speed == 4.5
    # a slower WAFF-GP decorrelates less at a given lag
    slow = WindAveragedKernel.from_atmosphere(atm)
    fast = WindAveragedKernel.from_atmosphere(atm, speed="mean_speed")
    assert float(slow(0.0, 0.0, 0.01)) > float(fast(0.0, 0.0, 0.01))


@pytest.mark.parametrize("bad", ["magnitude", "", -1.0, float("nan"), float("inf"), True, None, [7.0]])
def test_bad_speed_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match=r"speed must be one of \['vector_mean', 'mean_speed'\] or a finite number"):
        WindAveragedKernel.from_atmosphere(paper_atmosphere(), speed=bad)
    with pytest.raises(ValueError, match="waff_speed"):
        AOSystem(waff_speed=bad)


def test_system_passes_the_reading_to_waff_and_mix():
    sysm = paper_system(S=1, waff_speed="mean_speed")
    assert sysm.kernel("waff").speed == pytest.approx(9.2603, abs=1e-4)
    # the WAFF part of the mixture: layers 1..6, Cn²-weighted mean of their speeds
    rest = PAPER_LAYERS[1:]
    expect = sum(c * s for _, s, c in rest) / sum(c for _, _, c in rest)
    (waff_part,) = [p for p in sysm.kernel("mix").parts if isinstance(p, WindAveragedKernel)]
    assert waff_part.speed == pytest.approx(expect, rel=1e-12) and waff_part.speed_reading == "mean_speed"
    d = sysm.to_dict()
    assert d["waff_speed"] == "mean_speed" and d["waff_speed_m_s"] == pytest.approx(9.2603, abs=1e-4)
    assert paper_system(S=1).to_dict()["waff_speed"] == "vector_mean"


def test_config_model_speed_round_trip_and_refusal(tmp_path):
    assert validate_config({})["model"]["speed"] == "vector_mean"
    assert build_system(validate_config({})).waff_speed_m_s == pytest.approx(7.05, abs=0.005)
    for text, expect in (('"mean_speed"', 9.2603), ("4.5", 4.5), ("6", 6.0)):
        p = tmp_path / "c.toml"
        p.write_text(f"[model]\nspeed = {text}\n")
        sysm = build_system(load_config(p))
        assert sysm.waff_speed_m_s == pytest.approx(expect, abs=1e-4)
    for bad in ('"average"', "-2.0", "true", "[1.0]"):
        p = tmp_path / "bad.toml"
        p.write_text(f"[model]\nspeed = {bad}\n")
        with pytest.raises(ValueError, match=r"model\.speed.*vector_mean.*mean_speed"):
            load_config(p)


def test_prediction_summary_records_the_speed(tmp_path):
    from stgpao.experiments.prediction import run_prediction
    from stgpao.files import read_hdf5

    cfg = validate_config({"telescope": {"n_lenslets": 4, "diameter": 0.8}, "model": {"priors": ["waff", "sgp"],
                           "n_angles": 8, "history": 2, "speed": "mean_speed"}})
    s = run_prediction(cfg, tmp_path, progress=False)
    assert s["system"]["waff_speed_m_s"] == pytest.approx(9.2603, abs=1e-4)
    assert s["system"]["waff_speed_reading"] == "mean_speed"
    assert s["kernels"]["waff"]["speed"] == pytest.approx(9.2603, abs=1e-4)
    h5 = read_hdf5(tmp_path / "results.h5")
    assert h5["waff_speed_reading"] == "mean_speed" and h5["config"]["model"]["speed"] == "mean_speed"
