"""The conventions that decide between prediction and anti-prediction, pinned against hand-written oracles.

* frozen flow ``ψ(x, t) = φ(x + v t)`` (the pattern moves toward −v);
* frame lag ``ℓ`` is the frame at ``t = −ℓ Δt`` (lag 0 the latest, at 0), the
  predicted frame is at ``t = +d Δt``;
* the S = 1 and S = 4 slope stencils, and the slope layout ``[s_x (M), s_y (M)]``.
"""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import Atmosphere, Layer
from stgpao.geometry import Telescope
from stgpao.kernels import FrozenFlowKernel, SpatialKernel
from stgpao.posterior import Predictor
from stgpao.wfs import ShackHartmann

from oracles import atmosphere_layers, frozen_flow_covariance, sensor_matrix, stencil_sensor, von_karman


def test_oracle_von_karman_has_the_kolmogorov_limit():
    # the oracle itself: D(r) = 2 (c(0) − c(r)) = 6.88 (r/r0)^(5/3) [1 − 1.485 (r/L0)^(1/3) + …]
    # for r ≪ L0 (the paper's √2 in place of 2^(5/6) would be 26 % off)
    r, r0, L0 = 0.01, 0.15, 1e4
    D = 2 * (von_karman(0.0, r0, L0) - von_karman(r, r0, L0))
    assert D == pytest.approx(6.88 * (r / r0) ** (5 / 3) * (1 - 1.485 * (r / L0) ** (1 / 3)), rel=1e-3)


def test_frozen_flow_kernel_equals_the_hand_written_one(two_layer_atm):
    k = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    rng = np.random.default_rng(7)
    dx, dy = rng.uniform(-0.6, 0.6, size=(2, 40))
    for tau in (0.0, 2e-3, -6e-3, 1.3e-2):
        ref = frozen_flow_covariance(dx, dy, tau, two_layer_atm.r0, atmosphere_layers(two_layer_atm))
        np.testing.assert_allclose(k(dx, dy, tau), ref, rtol=1e-12)


def test_frozen_flow_pattern_moves_toward_minus_v():
    # one layer moving at v = (10, 0) m/s: ψ(x, τ) = φ(x + vτ) = ψ(x + vτ, 0), so the
    # covariance of ψ(x, τ) with ψ(x + vτ, 0) (δ = x1 − x2 = −vτ) is the full variance
    atm = Atmosphere(r0=0.15, L0=20.0, layers=(Layer(1.0, 10.0, 0.0),))
    k = FrozenFlowKernel.from_atmosphere(atm)
    tau = 4e-3
    assert float(k(-10.0 * tau, 0.0, tau)) == pytest.approx(k.variance, rel=1e-13)
    assert float(k(+10.0 * tau, 0.0, tau)) < 0.999 * k.variance


def _upwind_system():
    tel = Telescope(diameter=1.2, obstruction=0.0, n_lenslets=6)
    # one layer at 50 m/s along +x: 0.2 m (one pitch) per 2 ms frame
    atm = Atmosphere(r0=0.15, L0=20.0, layers=(Layer(1.0, 50.0, 0.0),))
    return tel, atm


def test_the_predictable_side_of_the_pupil_is_the_minus_v_side():
    # ψ(x, t + τ) = ψ(x + vτ, t): the future at x is the present at x + vτ (the pattern
    # moves toward −v).  With v along +x, nodes whose source x + vτ lies inside the pupil
    # (the −x side) are predictable from the latest frame; near the +x edge, where new
    # turbulence enters, they are not.
    tel, atm = _upwind_system()
    wfs = ShackHartmann(tel, 4)
    pred = Predictor(wfs, FrozenFlowKernel.from_atmosphere(atm), lags=[0], delay=2.0, dt=atm.dt, snr=100)
    x = wfs.grid.xy[:, 0]
    var = pred.posterior_variance_phase
    assert np.mean(var[x > 0.3]) > 3 * np.mean(var[x < -0.3])


def test_frame_lag_times_and_target_time():
    tel, atm = _upwind_system()
    pred = Predictor(ShackHartmann(tel, 1), SpatialKernel.from_atmosphere(atm), lags=[0, 3, 1], delay=1.5, dt=2e-3, snr=10)
    np.testing.assert_array_equal(pred.times, [0.0, -6e-3, -2e-3])
    assert pred.target_time == pytest.approx(3e-3)


def test_an_older_frame_is_a_longer_prediction():
    # stationarity: predicting 1 frame ahead from lag 1 (t = −Δt) is predicting over 2Δt,
    # exactly like predicting 2 frames ahead from the latest frame; over 0Δt it would differ
    tel, atm = _upwind_system()
    atm = Atmosphere(r0=0.15, L0=20.0, layers=(Layer(0.7, 13.0, 30.0), Layer(0.3, 31.0, 200.0)))
    wfs = ShackHartmann(tel, 4)
    k = FrozenFlowKernel.from_atmosphere(atm)
    common = dict(dt=atm.dt, noise_variance=1.0)
    old = Predictor(wfs, k, lags=[1], delay=1.0, **common)
    latest = Predictor(wfs, k, lags=[0], delay=2.0, **common)
    now = Predictor(wfs, k, lags=[0], delay=0.0, **common)
    np.testing.assert_allclose(old.posterior_variance_dm, latest.posterior_variance_dm, rtol=1e-9)
    assert old.a_optimality_dm() > 1.5 * now.a_optimality_dm()


def test_data_vector_stacks_frames_in_lags_order(two_layer_atm):
    # the data covariance block (a, b) is the slope covariance of frames lags[a], lags[b]
    tel = Telescope(diameter=0.8, obstruction=0.0, n_lenslets=4)
    wfs = stencil_sensor(tel, 4)
    k = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    pred = Predictor(wfs, k, lags=[2, 0], delay=1.0, dt=two_layer_atm.dt, noise_variance=1e-3)
    C = pred.tables.data_covariance(pred.times, 0.0, lower_only=False)
    A = sensor_matrix(wfs)
    xy = wfs.grid.xy
    dx, dy = xy[:, 0][:, None] - xy[:, 0][None], xy[:, 1][:, None] - xy[:, 1][None]
    m = A.shape[0]
    # block (1, 0): frame lag 0 (t = 0) against frame lag 2 (t = −2Δt), t1 − t2 = +2Δt
    ref = A @ frozen_flow_covariance(dx, dy, 2 * two_layer_atm.dt, two_layer_atm.r0, atmosphere_layers(two_layer_atm)) @ A.T
    np.testing.assert_allclose(C[m:, :m], ref, rtol=1e-9, atol=1e-11 * np.abs(ref).max())


@pytest.mark.parametrize("S", [1, 4])
def test_sensor_operator_equals_the_hand_written_stencil(S):
    tel = Telescope(diameter=1.6, obstruction=0.3, n_lenslets=8)
    wfs = stencil_sensor(tel, S)
    np.testing.assert_allclose(wfs.operator.toarray(), sensor_matrix(wfs), rtol=1e-13, atol=1e-13)


def test_slope_layout_is_x_then_y():
    tel = Telescope(diameter=1.6, obstruction=0.3, n_lenslets=8)
    wfs = ShackHartmann(tel, 4)
    x = wfs.grid.xy[:, 0]
    s = wfs.slopes(0.5 * x)  # a pure x tilt of 0.5 rad/m
    M = wfs.n_lenslets
    np.testing.assert_allclose(s[:M], 0.5, rtol=1e-12)
    np.testing.assert_allclose(s[M:], 0.0, atol=1e-12)
