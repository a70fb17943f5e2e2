"""Monte Carlo calibration: empirical prediction errors match the posterior variance."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.geometry import Telescope
from stgpao.kernels import FrozenFlowKernel, SpatialKernel
from stgpao.posterior import Predictor
from stgpao.sampling import noisy_slopes, sample_data_and_target, sample_phase
from stgpao.system import AOSystem
from stgpao.wfs import ShackHartmann

N_DRAWS = 3000


@pytest.fixture(scope="module")
def mc_setup():
    from stgpao.atmosphere import paper_atmosphere

    atm = paper_atmosphere()
    tel = Telescope(0.8, 0.0, 4)
    wfs = ShackHartmann(tel, 4)
    k = FrozenFlowKernel.from_atmosphere(atm)
    pred = Predictor(wfs, k, lags=[0, 1, 2], delay=2.0, dt=atm.dt, snr=10).factorize()
    rng = np.random.default_rng(2024)
    times = list(pred.times) + [pred.target_time]
    phi = sample_phase(k, wfs.grid.xy, times, N_DRAWS, rng)  # independent dense sampler
    W = np.concatenate([noisy_slopes(wfs, phi[:, a], pred.noise_variance, rng) for a in range(3)], axis=1)
    return pred, phi, W


def test_phase_space_error_variance_matches_posterior(mc_setup):
    pred, phi, W = mc_setup
    truth = phi[:, -1] - phi[:, -1].mean(axis=1, keepdims=True)  # piston-free
    err = truth - W @ pred.reconstructor_phase().T
    emp = np.mean(err**2, axis=0)
    assert np.sum(emp) == pytest.approx(np.sum(pred.posterior_variance_phase), rel=0.05)
    # node by node within sampling error (~ sqrt(2/N) ≈ 2.6 %): the median ratio is near 1
    assert np.median(emp / pred.posterior_variance_phase) == pytest.approx(1.0, abs=0.05)
    # the errors are unbiased
    assert np.all(np.abs(err.mean(axis=0)) < 5 * np.sqrt(pred.posterior_variance_phase / len(err)))


def test_dm_space_error_variance_matches_posterior(mc_setup):
    pred, phi, W = mc_setup
    c_true = pred.dm_ls.project_phase(phi[:, -1])
    err = pred.dm_ls.surface(c_true - pred.predict(W))
    assert np.sum(np.mean(err**2, axis=0)) == pytest.approx(np.sum(pred.posterior_variance_dm), rel=0.05)


def test_prediction_beats_the_prior(mc_setup):
    pred, phi, W = mc_setup
    truth = phi[:, -1] - phi[:, -1].mean(axis=1, keepdims=True)
    assert np.sum(np.mean(truth**2, axis=0)) == pytest.approx(np.sum(pred.prior_variance_phase), rel=0.08)
    assert np.sum(pred.posterior_variance_phase) < 0.1 * np.sum(pred.prior_variance_phase)


def test_joint_sampler_matches_posterior_and_hold_baseline():
    sysm = AOSystem(telescope=Telescope(0.8, 0.0, 4), S="2+1", snr=20)
    truth = sysm.predictor("ff", lags=[0, 1], delay=2.0).factorize()
    W, c = sample_data_and_target(truth, 4000, np.random.default_rng(7))
    err = sysm.dm_least_squares().surface(c - truth.predict(W))
    assert np.sum(np.mean(err**2, axis=0)) == pytest.approx(np.sum(truth.posterior_variance_dm), rel=0.05)
    # the exact reconstruct-and-hold error of S-GP, by Monte Carlo on frame 0 only
    hb = sysm.hold_baseline(delay=2.0)
    R = hb.spatial.reconstructor_dm()
    M2 = sysm.wfs().n_slopes
    err_h = sysm.dm_least_squares().surface(c - W[:, :M2] @ R.T)
    assert np.sum(np.mean(err_h**2, axis=0)) == pytest.approx(np.sum(hb.exact_variance_dm), rel=0.05)
    assert np.sum(hb.exact_variance_dm) > np.sum(truth.posterior_variance_dm)


def test_samplers_are_reproducible_and_need_a_seed():
    k = SpatialKernel(0.15, 20.0)
    xy = np.array([[0.0, 0.0], [0.1, 0.0]])
    a = sample_phase(k, xy, [0.0], 3, 5)
    b = sample_phase(k, xy, [0.0], 3, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="rng"):
        sample_phase(k, xy, [0.0], 3, None)


def test_the_old_module_name_is_a_deprecated_alias() -> None:
    import importlib
    import sys

    import stgpao.sampling

    sys.modules.pop("stgpao.simulate", None)
    with pytest.warns(DeprecationWarning, match="stgpao.sampling"):
        old = importlib.import_module("stgpao.simulate")
    assert old.sample_data_and_target is stgpao.sampling.sample_data_and_target
