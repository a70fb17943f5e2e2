"""EOF predictor, integrators and ``stgpao compare``: known answers from linear algebra and loop theory."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from stgpao.controllers.eof import RecursiveEOF, cv_blocks, regression_data, ridge_cv, train_eof
from stgpao.controllers.integrator import gain_limit, modal_gain_cost, optimal_modal_gains, tune_integrator
from stgpao.controllers.modes import ModalBasis, kl_basis, surface_metric


def _identity_basis(n: int) -> ModalBasis:
    return ModalBasis(np.eye(n), np.eye(n), np.ones(n))


def _ar2(T: int, A1, A2, rng: np.random.Generator, sd: float = 1.0) -> np.ndarray:
    n = A1.shape[0]
    m = np.zeros((T, n))
    for k in range(2, T):
        m[k] = A1 @ m[k - 1] + A2 @ m[k - 2] + sd * rng.standard_normal(n)
    return m


A1 = np.array([[0.6, 0.3, 0.0], [-0.2, 0.5, 0.1], [0.0, 0.2, 0.4]])
A2 = np.array([[0.2, 0.0, 0.1], [0.0, 0.3, 0.0], [-0.1, 0.0, 0.2]])


@pytest.mark.parametrize("delay", [1, 2])
def test_eof_recovers_a_known_autoregressive_predictor(delay):
    # m(k+1) = A1 m(k) + A2 m(k-1) + w: the best one-step predictor is [A1, A2]; two steps ahead
    # m(k+2) = (A1² + A2) m(k) + A1 A2 m(k-1) + noise independent of the past
    rng = np.random.default_rng(1)
    m = _ar2(20_000, A1, A2, rng)
    eof = train_eof(m, np.eye(3), _identity_basis(3), order=2, delay=delay)
    want = np.hstack([A1, A2]) if delay == 1 else np.hstack([A1 @ A1 + A2, A1 @ A2])
    assert np.max(np.abs(eof.filter - want)) < 0.03
    assert eof.info["rho"] < 1e-3  # plenty of data: the cross-validation regularises little


def test_regression_is_the_closed_form_least_squares():
    rng = np.random.default_rng(2)
    m = _ar2(3000, A1, A2, rng)
    eof = train_eof(m, np.eye(3), _identity_basis(3), order=3, delay=2, regularization=1e-12)
    X, Y = regression_data(m, m, 3, 2)
    F_ls = np.linalg.lstsq(X, Y, rcond=None)[0].T
    np.testing.assert_allclose(eof.filter, F_ls, rtol=1e-6, atol=1e-8)


def test_cross_validation_is_deterministic_and_equals_direct_refits():
    rng = np.random.default_rng(3)
    X = rng.standard_normal((400, 12))
    Y = X @ rng.standard_normal((12, 4)) + 2.0 * rng.standard_normal((400, 4))
    a, b = ridge_cv(X, Y, folds=4), ridge_cv(X, Y, folds=4)
    assert a == b
    assert a["rho"] == a["rho_grid"][int(np.argmin(a["cv_error"]))]
    scale = np.trace(X.T @ X) / X.shape[1]
    for i in (0, 7, 14):  # the one-eigendecomposition sums against refitting each fold
        rho, err = a["rho_grid"][i], 0.0
        for blk in cv_blocks(400, 4):
            keep = np.ones(400, bool)
            keep[blk] = False
            G = X[keep].T @ X[keep] + rho * scale * np.eye(12)
            F = np.linalg.solve(G, X[keep].T @ Y[keep])
            err += np.sum((Y[blk] - X[blk] @ F) ** 2)
        assert a["cv_error"][i] == pytest.approx(err / 400, rel=1e-8)


def test_rls_with_forgetting_one_equals_batch_and_forgets_otherwise():
    rng = np.random.default_rng(4)
    m = _ar2(1500, A1, A2, rng)
    basis = _identity_basis(3)
    eof = train_eof(m, np.eye(3), basis, order=2, delay=1, regularization=1e-2)
    rls = RecursiveEOF(basis, np.eye(3), order=2, delay=1, alpha=eof.alpha, forgetting=1.0, scale=eof.info["scale"])
    rls.update_slopes(m)
    np.testing.assert_allclose(rls.F, eof.filter, rtol=1e-7, atol=1e-9)
    # the process changes half-way: a forgetting factor follows it, plain RLS stays in between
    m2 = _ar2(3000, -A1, A2, rng)
    both = np.vstack([m, m2])
    new = np.hstack([-A1, A2])
    err = {}
    for g in (1.0, 0.998):
        r = RecursiveEOF(basis, np.eye(3), order=2, delay=1, alpha=1.0, forgetting=g)
        r.update_slopes(both)
        err[g] = np.max(np.abs(r.F - new))
    assert err[0.998] < 0.15 < err[1.0]


def test_gain_limits_of_the_delayed_integrator():
    assert gain_limit(1) == pytest.approx(2.0, abs=1e-9)  # pole 1 - g
    assert gain_limit(2) == pytest.approx(1.0, abs=1e-9)  # z^2 - z + g: |z|^2 = g


def _random_walk_psd(q: float, dt: float, n: int = 4000):
    f = (np.arange(n) + 0.5) / n * 0.5 / dt  # midpoints: the random walk's PSD diverges at f = 0
    return f, 2 * q * dt / np.abs(1 - np.exp(-2j * np.pi * f * dt)) ** 2


def test_modal_gain_cost_and_optimum_against_the_hand_computed_case():
    # delay 1, random-walk turbulence of step variance q and white noise σ² = s q: the residual is
    # (q/g + g σ²) / (2 − g), smallest where s g² + g − 1 = 0 (s = 1: the golden ratio 0.618)
    dt, q = 1e-3, 1.0
    f, psd = _random_walk_psd(q, dt)
    for g in (0.3, 0.618, 1.2):
        cost = modal_gain_cost(f, psd[:, None], np.array([2 * q * dt]), np.array([g]), 1, dt)[0, 0]
        assert cost == pytest.approx((q / g + g * q) / (2 - g), rel=2e-3)
    for s in (1.0, 10.0, 0.1):
        gains, nv = optimal_modal_gains(f, (psd + 2 * s * q * dt)[:, None], np.array([s * q]), 1, dt, n_gains=500)
        assert gains[0] == pytest.approx((math.sqrt(1 + 4 * s) - 1) / (2 * s), abs=5e-3)
        assert nv[0] == s * q


def test_integrator_best_gain_on_telemetry_is_the_loop_optimum():
    # the same loop run on a recorded random walk plus noise: the tuned gain is the golden ratio
    rng = np.random.default_rng(5)
    T = 8_000
    phi = np.cumsum(rng.standard_normal(T))
    s = (phi + rng.standard_normal(T))[:, None]
    I1 = np.eye(1)
    st = tune_integrator(s, I1, I1, I1, delay=1, leaks=(0.0,))
    assert st.info["gain"] == pytest.approx((math.sqrt(5) - 1) / 2, abs=0.05)
    assert st.info["criterion_rad2"] == pytest.approx(1.0 + (1 / 0.618 + 0.618) / (2 - 0.618), rel=0.08)


SMALL = """
[telescope]
diameter = 1.6
obstruction = 0.0
n_lenslets = 8
[wfs]
S = 2
snr = 50.0
[atmosphere]
preset = "none"
r0 = 0.15
L0 = 20.0
dt = 0.002
[[atmosphere.layers]]
cn2 = 1.0
speed = 10.0
direction = 30.0
"""


@pytest.fixture(scope="module")
def small_telemetry(tmp_path_factory):
    from stgpao.config import validate_config
    import tomllib
    from stgpao.telemetry import simulate_telemetry, write_telemetry

    d = tmp_path_factory.mktemp("compare")
    cfg = validate_config(tomllib.loads(SMALL))
    write_telemetry(d / "train.h5", simulate_telemetry(cfg, frames=1300, seed=11, progress=False))
    write_telemetry(d / "test.h5", simulate_telemetry(cfg, frames=700, seed=12, progress=False))
    return d


def test_kl_basis_is_orthonormal_on_the_dm_surface(small_telemetry):
    from stgpao.telemetry import read_telemetry, system_from_telemetry

    tel = read_telemetry(small_telemetry / "test.h5")
    system = system_from_telemetry(tel, atmosphere=tel.truth["atmosphere"])
    C = system.hold_baseline().spatial.prior_covariance_dm
    fit = system.dm_least_squares()
    b = kl_basis(C, fit)
    W = surface_metric(fit)
    np.testing.assert_allclose(b.projection @ b.modes, np.eye(b.n_modes), atol=1e-8)
    np.testing.assert_allclose(b.modes.T @ W @ b.modes, np.eye(b.n_modes), atol=1e-8)
    np.testing.assert_allclose(b.projection @ C @ b.projection.T, np.diag(b.variance), atol=1e-10 * b.variance[0])
    assert np.all(np.diff(b.variance) <= 0)
    # the modes' variances add up to the DM-space prior variance (node mean of the surface)
    assert b.variance.sum() == pytest.approx(float(np.trace(W @ C)), rel=1e-8)


def _cli(capsys, *args):
    from stgpao.cli import main

    rc = main(list(args))
    return rc, capsys.readouterr().err


@pytest.mark.slow
def test_compare_cli_on_quick_sizes(small_telemetry, tmp_path, capsys):
    d = small_telemetry
    out = tmp_path / "cmp"
    rc, err = _cli(
        capsys,
        "compare",
        "--train",
        str(d / "train.h5"),
        "--test",
        str(d / "test.h5"),
        "--out",
        str(out),
        "--train-seconds",
        "0.3,2.5,5",
        "--fit-seconds",
        "0.6",
        "--fit-layers",
        "1",
        "--no-progress",
    )
    assert rc == 0, err
    res = json.loads((out / "results.json").read_text())
    ol = res["open_loop"]
    for name in ("integrator", "modal_integrator", "sgp", "waff_fit", "ff_fit", "ff_truth"):
        assert ol[name]["residual_nm"] > 0
    eof = ol["eof"]
    assert eof["5"]["residual_nm"] is None and "skipped" in eof["5"]  # longer than the training file
    short, long_ = eof["0.3"]["residual_nm"], eof["2.5"]["residual_nm"]
    # more telemetry helps; the long-trained EOF beats the non-predictive controllers and cannot beat
    # the minimum-variance predictor of the true atmosphere (beyond the sampling of 650 test frames)
    assert long_ < short
    assert long_ < min(ol["sgp"]["residual_nm"], ol["integrator"]["residual_nm"])
    assert long_ > 0.95 * ol["ff_truth"]["residual_nm"]
    assert (out / "residual_vs_training.png").is_file() and (out / "manifest.json").is_file()


def test_compare_cli_refuses_bad_input(small_telemetry, tmp_path, capsys):
    from stgpao.telemetry import Telemetry, read_telemetry, write_telemetry

    d = small_telemetry
    base = ["compare", "--train", str(d / "train.h5"), "--test", str(d / "test.h5"), "--out", str(tmp_path / "o")]
    rc, err = _cli(capsys, *base, "--train-seconds", "1,x")
    assert rc == 2 and "--train-seconds" in err and len(err.strip().splitlines()) == 1
    rc, err = _cli(capsys, *base, "--window", "-1")
    assert rc == 2 and "window" in err
    rc, err = _cli(
        capsys, "compare", "--train", str(tmp_path / "none.h5"), "--test", str(d / "test.h5"), "--out", str(tmp_path / "o2")
    )
    assert rc == 2 and "does not exist" in err
    tel = read_telemetry(d / "test.h5")
    write_telemetry(tmp_path / "real.h5", Telemetry(slopes=tel.slopes, dt=tel.dt, config=tel.config))
    rc, err = _cli(
        capsys, "compare", "--train", str(d / "train.h5"), "--test", str(tmp_path / "real.h5"), "--out", str(tmp_path / "o3")
    )
    assert rc == 2 and "truth" in err


def test_compare_settings_are_checked_before_any_file_is_read(tmp_path):
    from stgpao.experiments.compare import CompareSettings, run_compare

    cs = CompareSettings(train_seconds=(2.0, 0.5), order=3.0, window=1).checked()
    assert cs.train_seconds == (0.5, 2.0) and cs.order == 3 and isinstance(cs.order, int) and cs.window == 1.0
    for bad, name in (
        (dict(order=0), "order"),
        (dict(train_seconds=()), "train_seconds"),
        (dict(regressors="x"), "regressors"),
        (dict(closed_loop_frames=0), "closed_loop_frames"),
        (dict(n_modes=-2), "n_modes"),
    ):
        with pytest.raises(ValueError, match=name):
            CompareSettings(**bad).checked()
    missing = tmp_path / "none.h5"
    with pytest.raises(ValueError, match="unknown compare option"):
        run_compare(missing, missing, tmp_path / "o", colour="blue")
    with pytest.raises(ValueError, match="not both"):
        run_compare(missing, missing, tmp_path / "o", CompareSettings(), order=3)
    assert not (tmp_path / "o").exists()
