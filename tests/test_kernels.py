"""Kernels: frozen-flow shifts, WAFF quadrature convergence, lattices equal point evaluation."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import Atmosphere, Layer, paper_atmosphere, structure_function, von_karman_covariance
from stgpao.kernels import FrozenFlowKernel, SpatialKernel, WindAveragedKernel

from oracles import atmosphere_layers, frozen_flow_covariance


def test_one_layer_integer_pixel_shift_equals_shifted_spatial_kernel():
    h, half = 0.05, 12
    dt = 2e-3
    # velocity chosen so that v·dt = (3 h, −2 h): an integer-pixel shift per frame
    v = np.array([3 * h, -2 * h]) / dt
    ff = FrozenFlowKernel(0.15, [20.0], [1.0], [v])
    sp = SpatialKernel(0.15, 20.0)
    K0 = sp.lattice(h, half, 0.0)
    K1 = ff.lattice(h, half, dt)
    # k_FF(δ, τ) = c(|δ + τ v|): K1[iy, ix] = K0[iy − 2, ix + 3]
    np.testing.assert_allclose(K1[2:, :-3], K0[:-2, 3:], rtol=1e-13)
    # two frames: shift doubles
    K2 = ff.lattice(h, half, 2 * dt)
    assert K2[half + 4, half - 6] == pytest.approx(K0[half, half], rel=1e-13)


def test_frozen_flow_sign_convention():
    # ψ(x, t) = φ(x + v t): the value at x at time τ is the value at x + vτ at time 0,
    # so Cov(ψ(x, τ), ψ(x + vτ, 0)) is the full variance.
    v = np.array([10.0, 0.0])
    ff = FrozenFlowKernel(0.15, [20.0], [1.0], [v])
    tau = 0.01
    # δ = x1 − x2 = x − (x + vτ) = −vτ
    assert ff(-v[0] * tau, 0.0, tau) == pytest.approx(ff.variance, rel=1e-14)
    # the opposite shift decorrelates by the structure function at 2|v|τ
    D = 2 * (ff.variance - float(ff(+v[0] * tau, 0.0, tau)))
    assert D == pytest.approx(float(structure_function(2 * v[0] * tau, 0.15, 20.0)), rel=1e-9)


def test_stationary_symmetry_k_delta_tau_equals_k_minus_delta_minus_tau(two_layer_atm):
    ff = FrozenFlowKernel.from_atmosphere(two_layer_atm)
    rng = np.random.default_rng(1)
    dx, dy, tau = rng.normal(size=(3, 50)) * [[0.5], [0.5], [0.01]]
    np.testing.assert_allclose(ff(dx, dy, tau), ff(-dx, -dy, -tau), rtol=1e-14)


@pytest.mark.parametrize("kind", ["ff", "waff", "sgp", "sum"])
def test_lattice_equals_point_evaluation(kind, two_layer_atm):
    atm = two_layer_atm
    k = {
        "ff": FrozenFlowKernel.from_atmosphere(atm),
        "waff": WindAveragedKernel.from_atmosphere(atm, speed="mean_speed", n_angles=12, speed_spread=2.0, n_speeds=3),
        "sgp": SpatialKernel.from_atmosphere(atm),
        "sum": FrozenFlowKernel.from_atmosphere(atm, [0]) + WindAveragedKernel.from_atmosphere(atm, [1]),
    }[kind]
    h, half, tau = 0.1, 7, 4e-3
    v = np.arange(-half, half + 1) * h
    DX, DY = np.meshgrid(v, v, indexing="xy")
    # FF-GP against the hand-written frozen-flow kernel (its lattice is its own point evaluation)
    ref = frozen_flow_covariance(DX, DY, tau, atm.r0, atmosphere_layers(atm)) if kind == "ff" else k(DX, DY, tau)
    np.testing.assert_allclose(k.lattice(h, half, tau), ref, rtol=1e-12)


def test_waff_quadrature_converges_in_n_angles():
    atm = paper_atmosphere()
    rho = np.linspace(0, 1.0, 21)
    tau = 6e-3
    vals = {n: WindAveragedKernel.from_atmosphere(atm, n_angles=n).radial(rho, tau) for n in (2, 4, 8, 16, 32, 64)}
    errs = [np.max(np.abs(vals[n] - vals[64])) for n in (2, 4, 8, 16)]
    assert np.all(np.diff(errs) < 0)
    # the integrand has an r^(5/3) cusp where |δ| = |v|τ, so convergence is
    # algebraic there, still ~1e-8 of the variance at the default n = 32
    assert np.max(np.abs(vals[32] - vals[64])) < 1e-7 * vals[64].max()


def test_waff_is_isotropic_and_spatial_at_equal_times():
    atm = paper_atmosphere()
    w = WindAveragedKernel.from_atmosphere(atm)
    r = np.linspace(0, 2, 9)
    np.testing.assert_allclose(w(r, 0 * r, 0.0), von_karman_covariance(r, atm.r0, atm.L0), rtol=1e-14)
    th = 0.7
    np.testing.assert_allclose(w(r * np.cos(th), r * np.sin(th), 4e-3), w(r, 0 * r, 4e-3), rtol=1e-12)


def test_waff_equals_direction_average_of_one_layer_ff():
    atm = Atmosphere(r0=0.15, L0=20.0, layers=(Layer(1.0, 12.0, 0.0),))
    w = WindAveragedKernel.from_atmosphere(atm, n_angles=64)
    n = 720
    th = 2 * np.pi * np.arange(n) / n
    vel = 12.0 * np.stack([np.cos(th), np.sin(th)], axis=1)
    ff = FrozenFlowKernel(0.15, [20.0] * n, np.full(n, 1.0 / n), vel)
    assert w(0.3, 0.1, 5e-3) == pytest.approx(float(ff(0.3, 0.1, 5e-3)), rel=1e-10)


def test_sum_and_scale_compose():
    atm = paper_atmosphere()
    a = FrozenFlowKernel.from_atmosphere(atm, [0, 1])
    b = WindAveragedKernel.from_atmosphere(atm, [2, 3, 4, 5, 6])
    s = a + b
    assert s(0.2, 0.1, 2e-3) == pytest.approx(float(a(0.2, 0.1, 2e-3) + b(0.2, 0.1, 2e-3)))
    assert (2.0 * a)(0.2, 0.0, 1e-3) == pytest.approx(2 * float(a(0.2, 0.0, 1e-3)))
    # the mixture keeps the total spatial statistics
    assert s.variance == pytest.approx(SpatialKernel.from_atmosphere(atm).variance, rel=1e-12)


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda: WindAveragedKernel(0.15, 20, speed=float("nan")), "speed"),
        (lambda: WindAveragedKernel(0.15, 20, speed=5, n_angles=0), "n_angles"),
        (lambda: FrozenFlowKernel(0.15, [20], [1.0], [[np.nan, 1.0]]), "velocit"),
        (lambda: SpatialKernel(-1, 20), "r0"),
        (lambda: FrozenFlowKernel.from_atmosphere(paper_atmosphere(), [9]), "layers"),
    ],
)
def test_bad_kernel_parameters(make, name):
    with pytest.raises(ValueError, match=name):
        make()
