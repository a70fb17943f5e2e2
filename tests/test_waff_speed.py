"""The WAFF-GP speed |v_avg|: readings, limits, configuration and result records."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from stgpao.atmosphere import PAPER_LAYERS, Atmosphere, Layer, paper_atmosphere, von_karman_covariance
from stgpao.config import build_system, load_config, validate_config
from stgpao.geometry import Telescope
from stgpao.kernels import WindAveragedKernel, waff_speed
from stgpao.system import DEFAULT_WAFF_SPEED, OPTIMAL_SPEED_XATOL, AOSystem, paper_system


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
    with pytest.raises(
        ValueError, match=r"speed must be one of \['vector_mean', 'mean_speed', 'moment_53', 'optimal'\] or a finite"
    ):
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
    assert paper_system(S=1, waff_speed="vector_mean").to_dict()["waff_speed"] == "vector_mean"


def test_config_model_speed_round_trip_and_refusal(tmp_path):
    # the users' default is the packaged one, the same as AOSystem's
    assert validate_config({})["model"]["speed"] == DEFAULT_WAFF_SPEED == AOSystem.waff_speed
    cfg = validate_config({"model": {"speed": "vector_mean"}})
    assert build_system(cfg).waff_speed_m_s == pytest.approx(7.05, abs=0.005)
    for text, expect in (('"mean_speed"', 9.2603), ('"moment_53"', 9.7357), ("4.5", 4.5), ("6", 6.0)):
        p = tmp_path / "c.toml"
        p.write_text(f"[model]\nspeed = {text}\n")
        sysm = build_system(load_config(p))
        assert sysm.waff_speed_m_s == pytest.approx(expect, abs=1e-4)
    for bad in ('"average"', "-2.0", "true", "[1.0]"):
        p = tmp_path / "bad.toml"
        p.write_text(f"[model]\nspeed = {bad}\n")
        with pytest.raises(ValueError, match=r"model\.speed.*vector_mean.*mean_speed.*moment_53.*optimal"):
            load_config(p)


@pytest.mark.slow
def test_prediction_summary_records_the_speed(tmp_path):
    from stgpao.experiments.prediction import run_prediction
    from stgpao.files import read_hdf5

    cfg = validate_config(
        {
            "telescope": {"n_lenslets": 4, "diameter": 0.8},
            "model": {"priors": ["waff", "sgp"], "n_angles": 8, "history": 2, "speed": "mean_speed"},
        }
    )
    s = run_prediction(cfg, tmp_path, progress=False)
    assert s["system"]["waff_speed_m_s"] == pytest.approx(9.2603, abs=1e-4)
    assert s["system"]["waff_speed_reading"] == "mean_speed"
    assert s["kernels"]["waff"]["speed"] == pytest.approx(9.2603, abs=1e-4)
    h5 = read_hdf5(tmp_path / "results.h5")
    assert h5["waff_speed_reading"] == "mean_speed" and h5["config"]["model"]["speed"] == "mean_speed"


# ------------------------------------------------------------------ the 5/3 moment and the optimal speed
def test_moment_53_against_a_hand_value():
    # 0.75 at 8 m/s and 0.25 at 12 m/s, any directions: (0.75 * 8^(5/3) + 0.25 * 12^(5/3))^(3/5);
    # 8^(5/3) = 32 and 12^(5/3) = 62.898 give 39.7244^(3/5) = 9.1082 m/s
    atm = two_layers(0.75, 8.0, 0.0, 0.25, 12.0, 90.0)
    v, reading = waff_speed(atm, speed="moment_53")
    assert reading == "moment_53" and v == pytest.approx(9.1082, abs=2e-4)
    assert v == pytest.approx(atm.wind_speed_53, rel=1e-12)  # the speed that sets τ0
    # above the mean speed, below the fastest layer; one layer alone is its own speed
    assert waff_speed(atm, speed="mean_speed")[0] < v < 12.0
    assert waff_speed(atm, [0], speed="moment_53")[0] == pytest.approx(8.0, rel=1e-12)
    k = WindAveragedKernel.from_atmosphere(atm, speed="moment_53", n_angles=8)
    assert k.speed == pytest.approx(v) and k.to_dict()["speed_reading"] == "moment_53"


def test_the_optimal_reading_needs_a_system():
    with pytest.raises(ValueError, match="sensor, noise and design.*AOSystem"):
        waff_speed(paper_atmosphere(), speed="optimal")


def crossing() -> Atmosphere:
    """Three layers 8/15/25 m/s in crossing directions: |v_avg| = 2.5 m/s against a 12.3 m/s mean speed."""
    return Atmosphere(r0=0.15, L0=20.0, layers=(Layer(0.60, 8.0, 0.0), Layer(0.25, 15.0, 108.0), Layer(0.15, 25.0, 252.0)))


#: 8×8 lenslets at the paper's 0.2 m pitch.
SMALL = {"diameter": 1.6, "obstruction": 0.14, "n_lenslets": 8}


def small(speed, **kw) -> AOSystem:
    return AOSystem(
        telescope=Telescope(**SMALL),
        atmosphere=crossing(),
        S=2,
        snr=100.0,
        n_angles=8,
        waff_speed=speed,
        waff_lags=3,
        waff_delay=2.0,
        **kw,
    )


def expected_error(sysm: AOSystem, lags=3, delay=2.0) -> float:
    """Mean over the nodes of WAFF-GP's DM-space error map under the system's (frozen-flow) atmosphere, rad²."""
    truth = sysm.predictor("ff", lags=lags, delay=delay, phase_space=False)
    R = sysm.predictor("waff", lags=lags, delay=delay, phase_space=False).reconstructor_dm()
    return float(np.mean(sysm.dm_least_squares().surface_variance(truth.error_covariance_dm(R))))


def closed_form(reading: str) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the low vector mean of crossing winds
        return expected_error(small(reading))


@pytest.mark.slow
def test_optimal_is_no_worse_than_the_other_readings():
    opt = small("optimal")
    others = {r: closed_form(r) for r in ("vector_mean", "mean_speed", "moment_53")}
    e_opt = expected_error(opt)
    assert all(e_opt <= e * (1 + 1e-9) for e in others.values()), (e_opt, others)
    # crossing winds: the vector mean (2.5 m/s) is far from the best speed
    assert others["vector_mean"] > 1.05 * e_opt
    rec = opt.optimal_waff_speed()
    assert 0.0 <= rec["speed_m_s"] <= 25.0 and rec["bounds_m_s"] == [0.0, 25.0]
    assert rec["expected_variance_rad2"] == pytest.approx(e_opt, rel=1e-9)
    assert rec["candidates"]["moment_53"]["expected_variance_rad2"] == pytest.approx(others["moment_53"], rel=1e-9)
    assert rec["lags"] == [0, 1, 2] and rec["delay_frames"] == 2.0 and rec["evaluations"] >= 4
    # used, recorded and cached
    k = opt.kernel("waff")
    assert k.speed == rec["speed_m_s"] and k.speed_reading == "optimal"
    assert opt.optimal_waff_speed() is rec
    d = opt.to_dict()
    assert d["waff_speed"] == "optimal" and d["waff_speed_search"]["speed_m_s"] == rec["speed_m_s"]
    # a minimum: 1 m/s either side (well beyond the search tolerance) is not better
    assert OPTIMAL_SPEED_XATOL < 1.0
    for dv in (-1.0, 1.0):
        assert expected_error(small(rec["speed_m_s"] + dv)) >= e_opt * (1 - 1e-9)


def test_optimal_speed_of_the_mixture_tunes_its_waff_part_only():
    sysm = small("optimal", ff_layers=(0,))
    rec = sysm.optimal_waff_speed("mix")
    assert rec["bounds_m_s"] == [0.0, 25.0]  # the fastest of layers 1 and 2
    (part,) = [p for p in sysm.kernel("mix").parts if isinstance(p, WindAveragedKernel)]
    assert part.speed == rec["speed_m_s"] and part.speed_reading == "optimal"
    assert part.weight == pytest.approx(0.40)
    every = small("optimal", ff_layers=(0, 1, 2))
    with pytest.raises(ValueError, match="no WAFF part"):
        every.optimal_waff_speed("mix")
    assert not any(isinstance(p, WindAveragedKernel) for p in getattr(every.kernel("mix"), "parts", []))


def test_default_reading_on_crossing_winds_is_not_worse_than_hold():
    # the users' default, through the configuration as `stgpao run` builds it
    layers = [{"cn2": lay.cn2, "speed": lay.speed, "direction": lay.direction} for lay in crossing().layers]
    cfg = validate_config(
        {
            "telescope": SMALL,
            "wfs": {"S": 2, "snr": 100.0, "noise": "uniform"},
            "atmosphere": {"preset": "none", "layers": layers},
            "model": {"history": 3, "delay": 2.0, "n_angles": 8},
        }
    )
    sysm = build_system(cfg)
    assert sysm.waff_speed == DEFAULT_WAFF_SPEED and list(sysm.waff_lags) == [0, 1, 2] and sysm.waff_delay == 2.0
    hold = float(np.mean(sysm.hold_baseline(delay=2.0).exact_variance_dm))
    assert expected_error(sysm) < hold
    # the paper's reading is worse than hold here: the reason for the default
    assert closed_form("vector_mean") > hold


def test_the_reproduction_keeps_the_papers_reading():
    import inspect

    from stgpao.experiments import discretization, greedy, history, reproduce, variance
    from stgpao.experiments.paper_setup import PAPER_WAFF_SPEED, make_system

    assert PAPER_WAFF_SPEED == "vector_mean"
    assert inspect.signature(reproduce.run).parameters["waff_speed"].default == "vector_mean"
    for mod in (variance, discretization, history, greedy):
        assert inspect.signature(mod.compute).parameters["waff_speed"].default == "vector_mean"
    sysm = make_system(True, 1, 100.0)
    assert sysm.waff_speed == "vector_mean" and sysm.kernel("waff").speed_reading == "vector_mean"
    assert sysm.waff_speed_m_s == pytest.approx(7.05, abs=0.005)
    assert make_system(True, 1, 100.0, waff_speed="mean_speed").waff_speed == "mean_speed"


def test_banks_and_fitted_configurations_get_the_default():
    from stgpao.bank import condition_config
    from stgpao.config import default_config

    cfg = condition_config(default_config(), {"r0": 0.12, "speed_scale": 2.0})
    assert cfg["model"]["speed"] == DEFAULT_WAFF_SPEED
    # a fit's configuration is the telemetry's system sections with the fitted atmosphere: no [model] of its own
    from stgpao.telemetry.files import SYSTEM_SECTIONS

    assert "model" not in SYSTEM_SECTIONS
    layers = [{"cn2": 0.7, "speed": 6.0, "direction": 0.0}, {"cn2": 0.3, "speed": 20.0, "direction": 100.0}]
    fitted = validate_config({"atmosphere": {"preset": "none", "layers": layers}})
    assert build_system(fitted).kernel("waff").speed_reading == DEFAULT_WAFF_SPEED
