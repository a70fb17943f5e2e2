"""One interface for every reconstructor: AOSystem.reconstructor and the Reconstructor protocol.

The S-GP hold must reconstruct the latest frame with the spatial posterior and claim the paper's budget;
a GP prior must be the predictor itself.  Expected values come from the Predictor and HoldBaseline APIs
built here directly, or from the algebra ``c = R w``.
"""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import Atmosphere, Layer
from stgpao.baseline import HoldBaseline
from stgpao.geometry import Telescope
from stgpao.posterior import Predictor, Reconstructor
from stgpao.system import AOSystem

LAYERS = (Layer(cn2=0.6, speed=10.0, direction=0.0), Layer(cn2=0.4, speed=20.0, direction=90.0))


@pytest.fixture(scope="module")
def system() -> AOSystem:
    return AOSystem(telescope=Telescope(diameter=1.6, n_lenslets=8), atmosphere=Atmosphere(0.12, 25.0, LAYERS), S=1, snr=20.0)


@pytest.mark.parametrize("prior", ["ff", "waff", "mix"])
def test_a_gp_prior_gives_its_predictor(system, prior):
    r = system.reconstructor(prior, lags=3, delay=1.5)
    assert isinstance(r, Predictor) and isinstance(r, Reconstructor)
    assert (r.kind, r.lags, r.delay) == (prior, (0, 1, 2), 1.5)
    direct = Predictor(
        system.wfs(),
        system.kernel(prior),
        lags=3,
        delay=1.5,
        dt=system.atmosphere.dt,
        noise_variance=system.noise_variance,
        dm=system.dm,
    )
    np.testing.assert_allclose(r.reconstructor_dm(), direct.reconstructor_dm(), rtol=1e-10, atol=1e-14)
    np.testing.assert_array_equal(r.variance_dm, r.posterior_variance_dm)


def test_sgp_holds_the_spatial_reconstruction_and_claims_the_budget(system):
    r = system.reconstructor("sgp", lags=4, delay=2.0)  # lags are the latest frame's whatever is asked
    assert isinstance(r, HoldBaseline) and isinstance(r, Reconstructor)
    assert (r.kind, r.lags, r.delay) == ("sgp", (0,), 2.0)
    spatial = Predictor(
        system.wfs(),
        system.kernel("sgp"),
        lags=[0],
        delay=0.0,
        dt=system.atmosphere.dt,
        noise_variance=system.noise_variance,
        dm=system.dm,
    )
    R = r.reconstructor_dm()
    assert R.shape == (system.dm.n_actuators, system.wfs().n_slopes)
    np.testing.assert_allclose(R, spatial.reconstructor_dm(), rtol=1e-10, atol=1e-14)
    # the budget: spatial posterior plus the temporal variance of the hold, both positive
    np.testing.assert_allclose(r.variance_dm, spatial.posterior_variance_dm + r.temporal_variance_dm, rtol=1e-10)
    assert np.all(r.temporal_variance_dm > 0)
    assert r.reconstructor_dm(np.float32).dtype == np.float32


@pytest.mark.parametrize("prior", ["ff", "sgp"])
def test_predict_is_the_reconstructor_applied_to_the_stacked_slopes(system, prior):
    r = system.reconstructor(prior, lags=2, delay=2.0)
    R = r.reconstructor_dm()
    w = np.random.default_rng(3).normal(size=(4, R.shape[1]))
    np.testing.assert_allclose(r.predict(w), w @ R.T, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="slopes must have"):
        r.predict(w[:, :-1])


def test_bad_requests_are_refused(system):
    with pytest.raises(ValueError, match="prior"):
        system.reconstructor("hold")
    with pytest.raises(ValueError, match="precision"):
        system.reconstructor("sgp", precision="float32")


@pytest.mark.parametrize("prior", ["ff", "sgp"])
def test_a_given_noise_variance_replaces_the_systems(system, prior):
    nv = np.linspace(0.5, 2.0, system.wfs().n_slopes) * system.noise_variance  # one variance per slope
    r = system.reconstructor(prior, lags=2, delay=2.0, noise_variance=nv)
    lags = (0,) if prior == "sgp" else (0, 1)
    kernel = system.kernel(prior)
    direct = Predictor(
        system.wfs(),
        kernel,
        lags=lags,
        delay=0.0 if prior == "sgp" else 2.0,
        dt=system.atmosphere.dt,
        noise_variance=nv,
        dm=system.dm,
    )
    np.testing.assert_allclose(r.reconstructor_dm(), direct.reconstructor_dm(), rtol=1e-10, atol=1e-14)
    own = system.reconstructor(prior, lags=2, delay=2.0)
    # more noise on average (1.25x): a larger own error claim
    assert np.mean(r.variance_dm) > np.mean(own.variance_dm)
