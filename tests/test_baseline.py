"""S-GP reconstruct-and-hold: temporal term, budget vs exact error."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import Atmosphere, Layer, structure_function
from stgpao.geometry import Telescope
from stgpao.system import AOSystem


@pytest.fixture(scope="module")
def small_system():
    return AOSystem(telescope=Telescope(1.2, 0.0, 6), S=4, snr=50)


def test_temporal_variance_is_the_frozen_flow_structure_function():
    # one layer: Var(φ(x, t+τ) − φ(x, t)) = D(|v| τ), before piston removal
    atm = Atmosphere(r0=0.15, L0=20.0, layers=(Layer(1.0, 10.0, 30.0),))
    sysm = AOSystem(telescope=Telescope(1.2, 0.0, 6), atmosphere=atm, S=4, snr=50)
    hb = sysm.hold_baseline(delay=2.0)
    k = sysm.true_kernel
    tau = hb.tau
    pointwise = 2 * k.variance - 2 * float(k(0.0, 0.0, tau))
    assert pointwise == pytest.approx(float(structure_function(10.0 * tau, 0.15, 20.0)), rel=1e-9)
    # piston removal can only lower it, and not by much for a 4 cm shift
    t = hb.temporal_variance_phase
    assert np.all(t <= pointwise * (1 + 1e-9)) and np.all(t > 0.5 * pointwise)


def test_budget_and_exact_hold_error(small_system):
    sysm = small_system
    hb = sysm.hold_baseline(delay=2.0)
    ff = sysm.predictor("ff", lags=[0], delay=2.0)
    # reconstruct-and-hold is never better than the optimal predictor from the same frame
    assert np.all(hb.exact_variance_dm >= ff.posterior_variance_dm * (1 - 1e-9))
    assert np.all(hb.exact_variance_phase >= ff.posterior_variance_phase * (1 - 1e-9))
    # the budget drops a cross term: it differs from the exact error, but by a modest amount
    rel = np.sum(hb.budget_variance_dm) / np.sum(hb.exact_variance_dm)
    assert rel != pytest.approx(1.0, abs=1e-6)
    assert 0.8 < rel < 1.25
    # holding for zero frames leaves only the spatial posterior
    hb0 = sysm.hold_baseline(delay=0.0)
    np.testing.assert_allclose(hb0.exact_variance_dm, hb0.spatial.posterior_variance_dm, rtol=1e-8)
    np.testing.assert_allclose(hb0.temporal_variance_dm, 0.0, atol=1e-9)


def test_prediction_gain_ordering(small_system):
    sysm = small_system
    hb = sysm.hold_baseline(delay=2.0)
    ff = sysm.predictor("ff", lags=5, delay=2.0)
    waff = sysm.predictor("waff", lags=5, delay=2.0)
    g_ff = np.median(hb.budget_variance_dm / ff.posterior_variance_dm)
    g_waff = np.median(hb.budget_variance_dm / waff.posterior_variance_dm)
    assert g_ff > g_waff > 1.0
