"""Frame-design targets (stgpao.design) against independent Predictor fits."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao import AOSystem
from stgpao.design import (
    DesignEvaluator,
    HistorySweep,
    exchange_step,
    greedy_selection,
    history_sweep,
    latest_frames_equivalent,
)


@pytest.fixture(scope="module")
def system():
    from stgpao.atmosphere import paper_atmosphere
    from stgpao.geometry import Telescope

    tel = Telescope(diameter=0.8, obstruction=0.0, n_lenslets=4)
    return AOSystem(telescope=tel, atmosphere=paper_atmosphere(), S=2, snr=50.0)


@pytest.fixture(scope="module")
def ev_ff(system):
    return DesignEvaluator(system, "ff", delay=2.0)


def _predictor_target(system, prior, lags, delay=2.0):
    p = system.predictor(prior, lags=lags, delay=delay)
    return float(np.sqrt(p.a_optimality_dm()))


@pytest.mark.parametrize("prior", ["ff", "waff"])
@pytest.mark.parametrize("lags", [[0], [0, 1, 2], [0, 4, 9], [3, 1]])
def test_target_equals_predictor(system, prior, lags):
    ev = DesignEvaluator(system, prior, delay=2.0)
    assert ev.target(lags) == pytest.approx(_predictor_target(system, prior, lags), rel=1e-9)


def test_target_at_fractional_delay(system):
    ev = DesignEvaluator(system, "ff", delay=1.5)
    assert ev.target([0, 2]) == pytest.approx(_predictor_target(system, "ff", [0, 2], delay=1.5), rel=1e-9)


def test_history_sweep_matches_independent_fits(system):
    ev = DesignEvaluator(system, "waff")
    sw = history_sweep(ev, 6)
    fresh = DesignEvaluator(system, "waff")
    np.testing.assert_allclose(sw.target, [fresh.target(p) for p in range(1, 7)], rtol=1e-9)
    assert sw.relative[0] == 1.0
    assert np.all(np.diff(sw.target) <= 1e-12 * sw.target[0]), "more history must never be worse"


def test_traces_added_equals_full_factorisation(system, ev_ff):
    fresh = DesignEvaluator(system, "ff")
    got = fresh.traces_added([0, 3], [1, 2, 7])
    want = [DesignEvaluator(system, "ff").trace([0, 3, j]) for j in (1, 2, 7)]
    np.testing.assert_allclose(got, want, rtol=1e-10)
    with pytest.raises(ValueError, match="already in the base"):
        fresh.traces_added([0, 3], [3])


def test_greedy_steps_are_argmins_of_brute_force(system):
    ev = DesignEvaluator(system, "ff")
    res = greedy_selection(ev, n_frames=4, n_candidates=8, exchange=True)
    assert res.chosen[0] == 0 and len(set(res.chosen)) == 4 and max(res.chosen) < 8
    brute = DesignEvaluator(system, "ff")
    chosen = [0]
    for step in res.steps:
        cands = [l for l in range(8) if l not in chosen]
        assert step["candidates"] == cands
        vals = [brute.target(chosen + [l]) for l in cands]
        np.testing.assert_allclose(step["target"], vals, rtol=1e-9)
        assert step["chosen"] == cands[int(np.argmin(vals))]
        chosen.append(step["chosen"])
    assert chosen == res.chosen
    # targets never increase along the greedy path (adding data never hurts)
    assert all(b <= a * (1 + 1e-12) for a, b in zip(res.targets, res.targets[1:]))
    assert res.exchange_target <= res.target * (1 + 1e-12)
    assert 0 in res.exchanged and len(res.exchanged) == 4


def test_exchange_step_reaches_a_local_optimum(system):
    ev = DesignEvaluator(system, "ff")
    bad = [0, 1, 2]  # consecutive frames are a poor 3-frame design at this noise level
    design, tgt, swaps = exchange_step(ev, bad, n_candidates=10)
    assert tgt <= ev.target(bad)
    assert 0 in design
    # a local optimum: no single swap improves it
    for out in design:
        if out == 0:
            continue
        for inn in range(10):
            if inn not in design:
                trial = [inn if l == out else l for l in design]
                assert ev.target(trial) >= tgt * (1 - 1e-10)
    for s in swaps:
        assert s["out"] != 0


def test_latest_frames_equivalent():
    sw = HistorySweep(np.arange(1, 5), np.array([1.0, 0.8, 0.7, 0.65]))
    assert latest_frames_equivalent(sw, 0.75) == pytest.approx(2.5)
    assert latest_frames_equivalent(sw, 1.2) == 1.0
    assert latest_frames_equivalent(sw, 0.5) == float("inf")


def test_bad_inputs(system, ev_ff):
    with pytest.raises(ValueError, match="prior"):
        DesignEvaluator(system, "kolmogorov")
    with pytest.raises(ValueError, match="delay"):
        DesignEvaluator(system, "ff", delay=-1)
    with pytest.raises(ValueError, match="distinct"):
        ev_ff.target([0, 0])
    with pytest.raises(ValueError, match="empty"):
        ev_ff.target([])
    with pytest.raises(ValueError, match="integers"):
        ev_ff.target([0, -2])
    with pytest.raises(ValueError, match="n_frames"):
        greedy_selection(ev_ff, n_frames=6, n_candidates=5)
    with pytest.raises(ValueError, match="max_frames"):
        history_sweep(ev_ff, 0)
    with pytest.raises(ValueError, match="n_candidates"):
        exchange_step(ev_ff, [0, 7], n_candidates=5)


def test_coefficient_space_target(system):
    ev = DesignEvaluator(system, "ff", space="dm_coefficients")
    p = system.predictor("ff", lags=[0, 2])
    assert ev.target([0, 2]) == pytest.approx(float(np.sqrt(np.trace(p.posterior_covariance_dm))), rel=1e-9)
    with pytest.raises(ValueError, match="space"):
        DesignEvaluator(system, "ff", space="pupil")


def test_an_older_single_frame_predicts_worse(system):
    # lag ℓ is the frame at t = −ℓ Δt, so predicting 2 frames ahead from lag ℓ spans (2 + ℓ) Δt:
    # the expected error grows with ℓ (were lags counted forward it would shrink up to ℓ = 2)
    traces = [system.predictor("ff", lags=[lag], delay=2.0).a_optimality_dm() for lag in range(4)]
    assert np.all(np.diff(traces) > 0), traces
