"""Float32 factorization with float64 iterative refinement (``Predictor(precision="float32")``)."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.atmosphere import paper_atmosphere
from stgpao.geometry import Telescope
from stgpao.linalg import REFINEMENT_TOL, CholeskyFactor, RefinedCholesky, RefinementError, cholesky_inplace, largest_eigenvalue
from stgpao.posterior import Predictor
from stgpao.resources import estimate_sizes
from stgpao.sampling import sample_data_and_target
from stgpao.system import AOSystem


def _system(N: int, model: str = "stencil", noise: str = "uniform") -> AOSystem:
    return AOSystem(
        telescope=Telescope(0.2 * N, 0.14, N), atmosphere=paper_atmosphere(), S=4, snr=100.0, wfs_model=model, wfs_noise=noise
    )


def _pair(sysm: AOSystem, p: int = 5) -> tuple[Predictor, Predictor]:
    kw = dict(
        lags=p,
        delay=2.0,
        dt=sysm.atmosphere.dt,
        noise_variance=sysm.noise_variance,
        dm=sysm.dm,
        dm_ls=sysm.dm_least_squares(),
        tables=sysm.tables("ff"),
        phase_space=False,
    )
    wfs, k = sysm.wfs(), sysm.kernel("ff")
    return Predictor(wfs, k, **kw), Predictor(wfs, k, precision="float32", **kw)


def _spd(n: int, cond: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    lam = np.geomspace(1.0, 1.0 / cond, n)
    return (Q * lam) @ Q.T, lam


@pytest.mark.parametrize("model,noise", [("stencil", "uniform"), ("lit", "photon")])
def test_data_covariance_operator_is_the_symmetric_matrix_the_factorization_reads(model, noise):
    sysm = _system(8, model, noise)
    p = sysm.predictor("ff", lags=[0, 3, 1], delay=1.5)
    t = p.tables
    C = t.data_covariance(p.times, p.noise_variance)
    full = np.tril(C) + np.tril(C, -1).T
    op = t.data_covariance_operator(p.times, p.noise_variance, chunk=7)
    X = np.random.default_rng(1).standard_normal((p.n_data, 20))
    assert np.abs(op(X) - full @ X).max() <= 1e-12 * np.abs(full @ X).max()
    assert np.allclose(op(X[:, 0]), full @ X[:, 0], rtol=0, atol=1e-12 * np.abs(full).max())
    # float32 matrix is the float64 one rounded: no element off by more than one float32 ulp
    C32 = t.data_covariance(p.times, p.noise_variance, dtype=np.float32)
    assert C32.dtype == np.float32
    assert np.all(np.abs(C32 - C) <= np.abs(C) * np.finfo(np.float32).eps * 1.01)  # the diagonal rounds twice (+ noise)


@pytest.mark.slow
def test_float32_blocked_cholesky_matches_lapack():
    A, _ = _spd(300, 1e3, 0)
    a = np.ascontiguousarray(A, dtype=np.float32)
    assert cholesky_inplace(a, tile=100, block=64) == 0
    L = np.tril(a).astype(float)
    # backward error of a float32 Cholesky: ‖LLᵀ − A‖ / ‖A‖ ~ n ε₃₂
    assert np.linalg.norm(L @ L.T - A) / np.linalg.norm(A) < 300 * np.finfo(np.float32).eps
    assert np.linalg.norm(L @ L.T - A) / np.linalg.norm(A) > np.finfo(np.float64).eps * 1e3  # float32 arithmetic


def test_refinement_contracts_by_the_factor_error_and_reaches_float64():
    n = 200
    A, lam = _spd(n, 1e4, 2)
    delta = 0.05 * lam.min()  # factor of A + δI: error contraction ρ = max δ / (λ + δ) = 0.05 / 1.05
    a = np.ascontiguousarray(A + delta * np.eye(n), dtype=np.float32)
    assert cholesky_inplace(a) == 0
    solver = RefinedCholesky(CholeskyFactor(a), lambda X: A @ X)
    b = np.random.default_rng(3).standard_normal((n, 5))
    x, info = solver.solve(b, tol=1e-10)  # above the float64 floor of the residual (~κ ε₆₄ = 1e-12)
    rho = delta / (lam.min() + delta)
    assert info["contraction"] <= 1.5 * rho  # residual ratios are bounded by ρ (κ(A) ρ-norm effects aside)
    assert info["residual_history"][-1] <= 1e-10
    assert np.abs(x - np.linalg.solve(A, b)).max() <= 1e-6 * np.abs(x).max()  # κ × residual


def test_refinement_refuses_a_factor_that_does_not_contract():
    n = 50
    A, _ = _spd(n, 10.0, 4)
    a = np.ascontiguousarray(A / 3, dtype=np.float32)  # Â⁻¹A = 3I: the error grows by 2 per step
    assert cholesky_inplace(a) == 0
    with pytest.raises(RefinementError, match="precision='float64'"):
        RefinedCholesky(CholeskyFactor(a), lambda X: A @ X).solve(np.ones((n, 2)))


def test_largest_eigenvalue():
    A, lam = _spd(120, 50.0, 5)
    assert largest_eigenvalue(lambda X: A @ X, 120) == pytest.approx(lam.max(), rel=1e-6)


@pytest.mark.slow
def test_float32_path_matches_float64_on_a_16x16_system():
    """Posterior variance map and R on simulated telemetry: the refined float32 path agrees to 1e-6 relative.

    Without refinement the float32 solve is off by ~1e-5 (variance) and ~1e-4 (R) here, so the
    tolerance fails if the refinement does not run or does not converge.
    """
    p64, p32 = _pair(_system(16))
    v64, v32 = p64.posterior_variance_dm, p32.posterior_variance_dm
    assert np.max(np.abs(v32 - v64) / v64) < 1e-6
    R64, R32 = p64.reconstructor_dm(), p32.reconstructor_dm()
    W, _ = sample_data_and_target(p64, 50, np.random.default_rng(7))
    rel = np.linalg.norm(W @ (R32 - R64).T, axis=1) / np.linalg.norm(W @ R64.T, axis=1)
    assert rel.max() < 1e-6
    assert p32.factor.data.dtype == np.float32
    assert p32.refinement["residual_history"][-1] <= REFINEMENT_TOL
    # the first (unrefined) float32 solve is far from float64 accuracy: the refinement did the work
    assert p32.refinement["residual_history"][0] > 1e-8
    # error covariance of another estimator, through the float64 operator: the same as the float64 path's
    Rb = 0.9 * R64
    assert np.allclose(
        p32.error_covariance_dm(Rb), p64.error_covariance_dm(Rb), rtol=1e-6, atol=1e-8 * np.abs(p64.posterior_covariance_dm).max()
    )
    # the condition bound holds: lambda_min >= sigma^2 for the data covariance
    assert p32.condition_bound > 1.0
    assert p32.summary()["precision"] == "float32"


def test_precision_is_checked():
    sysm = _system(8)
    kw = dict(wfs=sysm.wfs(), kernel=sysm.kernel("ff"), noise_variance=sysm.noise_variance)
    with pytest.raises(ValueError, match="precision"):
        Predictor(**kw, precision="float16")
    with pytest.raises(ValueError, match="phase_space"):
        Predictor(**kw, precision="float32", phase_space=True)
    p = Predictor(**kw, precision="float32")
    assert not p.phase_space
    with pytest.raises(ValueError, match="float64"):
        p.whitened_cross_dm
    with pytest.raises(AttributeError):
        p.precision = "float64"


def test_estimate_float32_halves_the_data_covariance():
    e64 = estimate_sizes(4632, 5, 4836, 74112)
    e32 = estimate_sizes(4632, 5, 4836, 74112, precision="float32")
    c64 = next(v for k, v in e64.parts.items() if k.startswith("data covariance"))
    c32 = next(v for k, v in e32.parts.items() if k.startswith("data covariance"))
    assert c32 * 2 == c64
    assert e32.peak_bytes < 20e9 < e64.peak_bytes
    with pytest.raises(ValueError, match="precision"):
        estimate_sizes(10, 5, 10, 10, precision="half")
