"""Von Kármán statistics: Kolmogorov asymptote, Wiener–Khinchin against a Hankel transform, presets."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate, special

from stgpao.atmosphere import (
    Atmosphere,
    Layer,
    paper_atmosphere,
    structure_function,
    von_karman_covariance,
    von_karman_psd,
)


def test_structure_function_tends_to_kolmogorov():
    r0, L0 = 0.15, 1e6
    r = np.array([1e-3, 1e-2, 5e-2])
    ratio = structure_function(r, r0, L0) / (6.88 * (r / r0) ** (5 / 3))
    assert np.all(np.abs(ratio - 1) < 0.01)


def test_structure_function_outer_scale_saturates_below_kolmogorov():
    # finite L0 removes large-scale power: D_vK < D_Kolmogorov, increasingly with r / L0
    r0, L0 = 0.15, 20.0
    r = np.array([0.01, 0.1, 1.0, 10.0])
    ratio = structure_function(r, r0, L0) / (6.88 * (r / r0) ** (5 / 3))
    assert np.all(ratio < 1) and np.all(np.diff(ratio) < 0)
    assert structure_function(1e4, r0, L0) == pytest.approx(2 * von_karman_covariance(0.0, r0, L0), rel=1e-6)


def test_covariance_is_exact_and_continuous_at_zero():
    c0 = von_karman_covariance(0.0, 0.15, 20.0)
    assert np.isfinite(c0)
    assert von_karman_covariance(1e-8, 0.15, 20.0) == pytest.approx(c0, rel=1e-6)


def _hankel(r: float, r0: float, L0: float) -> float:
    """c(r) = 2π ∫ Φ(f) J0(2π f r) f df, summed between the zeros of J0."""

    def f(x: float) -> float:
        return 2 * math.pi * von_karman_psd(x, r0, L0) * x * (special.j0(2 * math.pi * x * r) if r > 0 else 1.0)

    if r == 0:
        return integrate.quad(f, 0, np.inf, limit=500, epsabs=0, epsrel=1e-11)[0]
    zeros = np.concatenate([[0.0], special.jn_zeros(0, 4000) / (2 * math.pi * r)])
    parts = [integrate.quad(f, a, b, epsabs=0, epsrel=1e-12)[0] for a, b in zip(zeros[:-1], zeros[1:])]
    s = np.cumsum(parts)
    return float(0.5 * (s[-1] + s[-2]))  # average of the last two partial sums of the alternating tail


@pytest.mark.parametrize("r", [0.0, 0.05, 0.4, 2.0, 10.0])
def test_covariance_matches_hankel_transform_of_psd(r):
    r0, L0 = 0.15, 20.0
    assert von_karman_covariance(r, r0, L0) == pytest.approx(_hankel(r, r0, L0), rel=2e-5)


def test_covariance_scales_as_r0_to_minus_five_thirds():
    a = von_karman_covariance([0.0, 0.3], 0.1, 20.0)
    b = von_karman_covariance([0.0, 0.3], 0.2, 20.0)
    np.testing.assert_allclose(a / b, 2 ** (5 / 3), rtol=1e-12)


def test_paper_atmosphere_preset():
    atm = paper_atmosphere()
    assert len(atm.layers) == 7
    assert atm.weights.sum() == pytest.approx(1.0)
    v = np.array([8.5, 6.55, 6.6, 6.7, 22, 9.5, 5.6])
    c = np.array([0.672, 0.051, 0.028, 0.106, 0.08, 0.052, 0.01])
    assert atm.mean_wind_speed == pytest.approx(np.sum(v * c) / c.sum())
    assert atm.wind_speed_53 == pytest.approx((np.sum(v ** (5 / 3) * c) / c.sum()) ** 0.6)
    assert atm.r0_at(550e-9) == pytest.approx(0.168, abs=5e-4)  # the paper's "16.8 cm"
    # velocity convention: direction 90° is +y
    lay = Layer(cn2=1, speed=10, direction=90)
    np.testing.assert_allclose(lay.velocity, [0, 10], atol=1e-12)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        (dict(r0=0.0, L0=20), "r0"),
        (dict(r0=-0.1, L0=20), "r0"),
        (dict(r0=0.15, L0=0.0), "L0"),
        (dict(r0=0.15, L0=-3), "L0"),
        (dict(r0=float("nan"), L0=20), "r0"),
    ],
)
def test_bad_turbulence_parameters_are_refused(kwargs, name):
    with pytest.raises(ValueError, match=name):
        von_karman_covariance(0.1, **kwargs)
    with pytest.raises(ValueError, match=name):
        Atmosphere(layers=(Layer(1, 5, 0),), **kwargs)


@pytest.mark.parametrize("field", ["speed", "direction"])
def test_nan_wind_is_refused(field):
    kw = dict(cn2=1.0, speed=5.0, direction=10.0)
    kw[field] = float("nan")
    with pytest.raises(ValueError, match=field):
        Layer(**kw)


def test_atmosphere_needs_layers():
    with pytest.raises(ValueError, match="layers"):
        Atmosphere(r0=0.15, L0=20, layers=())


def test_tau0_is_where_the_frozen_flow_temporal_structure_function_reaches_one_radian_squared():
    """Kolmogorov frozen flow: D(τ) = Σ w_l 6.88 (|v_l| τ / r0)^(5/3), so D(τ0) = 1 rad² with the 5/3-moment speed."""
    from stgpao.atmosphere import Atmosphere, Layer
    from stgpao.kernels import FrozenFlowKernel

    atm = Atmosphere(
        r0=0.15,
        L0=math.inf,
        layers=(Layer(cn2=0.7, speed=8.0, direction=30.0), Layer(cn2=0.3, speed=25.0, direction=200.0)),
    )
    k = FrozenFlowKernel.from_atmosphere(atm)
    structure = -2 * float(k.relative(0.0, 0.0, atm.tau0))  # 2 (k(0, 0) − k(0, τ0)) at one point
    assert structure == pytest.approx(1.0, rel=1e-3)  # 6.88 against the exact 6.8839
    assert atm.mean_wind_speed == pytest.approx(0.7 * 8 + 0.3 * 25)
    assert atm.wind_speed_53 > atm.mean_wind_speed  # a power mean of order 5/3 exceeds the linear mean
