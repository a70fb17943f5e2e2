"""DM registration and sensor gain against the model; pseudo-open-loop slopes with a measured interaction matrix."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from stgpao.config import build_system, validate_config
from stgpao.geometry import Telescope
from stgpao.registration import (
    Registration,
    fit_registration,
    model_interaction_matrix,
    registered_dm,
    transform_actuators,
)
from stgpao.system import AOSystem
from stgpao.telemetry import Telemetry, interaction_matrix, pseudo_open_loop_slopes, simulate_telemetry


def small_system(n: int = 8, S=4) -> AOSystem:
    return AOSystem(telescope=Telescope(diameter=0.2 * n, obstruction=0.0, n_lenslets=n), S=S)


def small_config(n: int = 6) -> dict:
    return validate_config(
        {
            "telescope": {"diameter": 0.2 * n, "obstruction": 0.0, "n_lenslets": n},
            "wfs": {"S": 4, "snr": 50.0},
            "atmosphere": {"preset": "none", "layers": [{"cn2": 1.0, "speed": 8.0, "direction": 30.0}]},
        }
    )


# --------------------------------------------------------------------------- the transform
def test_transform_actuators_hand_values():
    xy = np.array([[1.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    out = transform_actuators(xy, shift_x_m=0.1, shift_y_m=-0.2, rotation_deg=90.0, magnification=2.0)
    # (1, 0) -> rotated (0, 1), doubled (0, 2), shifted (0.1, 1.8); the centre goes to the shift alone
    np.testing.assert_allclose(out, [[0.1, 1.8], [0.1, -0.2], [-1.9, 1.8]], atol=1e-15)
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    np.testing.assert_allclose(transform_actuators(xy[2:], rotation_deg=30.0), [[c - s, s + c]], atol=1e-15)
    np.testing.assert_array_equal(transform_actuators(xy), xy)


@pytest.mark.parametrize(
    "kw",
    [{"magnification": 0.0}, {"magnification": -1.0}, {"rotation_deg": math.nan}, {"shift_x_m": math.inf}, {"shift_y_m": "0.1"}],
)
def test_registration_refuses_bad_values(kw):
    with pytest.raises(ValueError, match="registration"):
        Registration(**kw)


def test_transform_refuses_bad_shape():
    with pytest.raises(ValueError, match=r"\(n_act, 2\)"):
        transform_actuators(np.zeros((3, 3)))


def test_registered_dm_moves_and_magnifies_the_influence_functions():
    sysm = small_system(6)
    dm = sysm.nominal_dm
    assert registered_dm(dm, Registration()) is dm
    d = sysm.telescope.pitch
    reg = Registration(0.3 * d, -0.1 * d, 2.0, 1.05)
    moved = registered_dm(dm, reg)
    np.testing.assert_allclose(moved.actuator_xy, reg.apply(dm.actuator_xy))
    grid = sysm.wfs().grid
    H = moved.influence_matrix(grid).toarray()
    a = moved.n_actuators // 2
    r = np.hypot(*(grid.xy - moved.actuator_xy[a]).T)
    near = r < 2 * d
    # the magnified DM: coupling 0.4 at 1.05 nominal pitches
    np.testing.assert_allclose(H[near, a], 0.4 ** ((r[near] / (1.05 * d)) ** 2), rtol=1e-12)


# --------------------------------------------------------------------------- the model matrix
def test_identity_registration_gives_the_system_interaction_matrix():
    sysm = small_system(6)
    D = interaction_matrix(sysm)
    np.testing.assert_array_equal(model_interaction_matrix(sysm, Registration()), D)
    Dg = model_interaction_matrix(sysm, Registration(), gain=(1.1, 0.9))
    h = D.shape[0] // 2
    np.testing.assert_allclose(Dg[:h], 1.1 * D[:h])
    np.testing.assert_allclose(Dg[h:], 0.9 * D[h:])


def test_interaction_matrix_is_per_rad_of_phase_command():
    # a command of 1 rad on actuator a is a phase H[:, a] rad at the sensor: no factor of reflection
    sysm = small_system(6)
    D = interaction_matrix(sysm)
    H = sysm.dm_least_squares().H.toarray()
    for a in (0, 17, sysm.dm.n_actuators - 1):
        np.testing.assert_allclose(D[:, a], sysm.wfs().slopes(H[:, a]), rtol=1e-12, atol=1e-12)


# --------------------------------------------------------------------------- the fit
def test_fit_recovers_a_known_registration_and_gain():
    sysm = small_system(10)
    d = sysm.telescope.pitch
    true = Registration(0.3 * d, -0.2 * d, 1.5, 1.02)
    D = model_interaction_matrix(sysm, true, gain=(1.05, 0.97))
    rng = np.random.default_rng(3)
    noise = 0.01 * float(np.sqrt(np.mean(D**2)))
    fit = fit_registration(D + noise * rng.standard_normal(D.shape), sysm)
    assert abs(fit.shift_x_m - true.shift_x_m) < 0.05 * d
    assert abs(fit.shift_y_m - true.shift_y_m) < 0.05 * d
    assert abs(fit.rotation_deg - 1.5) < 0.2
    assert abs(fit.magnification - 1.02) < 0.005
    assert abs(fit.gain_x - 1.05) < 0.005 and abs(fit.gain_y - 0.97) < 0.005
    # white noise of 1 % of the rms element: the relative residual is that 1 %, and the errors lie within 5 σ
    assert 0.008 < fit.relative_residual < 0.012
    for est, truth, sig in [
        (fit.shift_x_m, true.shift_x_m, fit.shift_x_sigma_m),
        (fit.shift_y_m, true.shift_y_m, fit.shift_y_sigma_m),
        (fit.rotation_deg, 1.5, fit.rotation_sigma_deg),
        (fit.magnification, 1.02, fit.magnification_sigma),
        (fit.gain_x, 1.05, fit.gain_x_sigma),
        (fit.gain_y, 0.97, fit.gain_y_sigma),
    ]:
        assert 0 < sig and abs(est - truth) < 5 * sig
    rec = fit.to_json_dict()
    assert set(rec["dm_misregistration"]) >= {
        "shift_x_m",
        "shift_y_m",
        "rotation_deg",
        "magnification",
        "shift_x_m_sigma",
        "shift_y_m_sigma",
        "rotation_deg_sigma",
        "magnification_sigma",
    }
    assert set(rec["wfs_gain"]) == {"x", "y", "x_sigma", "y_sigma"}


def test_fit_starts_from_the_coarse_shift_search():
    sysm = small_system(8)
    d = sysm.telescope.pitch
    true = Registration(-0.45 * d, 0.4 * d, 0.0, 1.0)
    fit = fit_registration(model_interaction_matrix(sysm, true), sysm)
    assert abs(fit.shift_x_m - true.shift_x_m) < 1e-3 * d and abs(fit.shift_y_m - true.shift_y_m) < 1e-3 * d
    assert fit.relative_residual < 1e-4


def test_fit_refuses_bad_matrices():
    sysm = small_system(6)
    D = interaction_matrix(sysm)
    with pytest.raises(ValueError, match="measured_im must be"):
        fit_registration(D[:, :-1], sysm)
    with pytest.raises(ValueError, match="measured_im must be"):
        fit_registration(D.T, sysm)
    bad = D.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        fit_registration(bad, sysm)
    with pytest.raises(ValueError, match="all zero"):
        fit_registration(np.zeros_like(D), sysm)


# --------------------------------------------------------------------------- the system and its config
def test_config_registration_reaches_every_model_operator():
    d = 0.2
    cfg = validate_config({**small_config(6), "dm": {"shift_x": 0.3 * d, "rotation": 1.5, "magnification": 1.02}})
    sysm = build_system(cfg)
    assert sysm.dm_registration == Registration(0.3 * d, 0.0, 1.5, 1.02)
    np.testing.assert_allclose(sysm.dm.actuator_xy, sysm.dm_registration.apply(sysm.nominal_dm.actuator_xy))
    np.testing.assert_array_equal(interaction_matrix(sysm), model_interaction_matrix(sysm, sysm.dm_registration))
    with pytest.raises(ValueError, match="dm.magnification"):
        validate_config({"dm": {"magnification": 0.0}})


# --------------------------------------------------------------------------- pseudo-open-loop slopes
def test_pol_slopes_sign_and_alignment_with_the_file_matrix():
    """s_t = A (φ_t − H' c_t) with c_t the command in force at frame t: s_t + D' c_t = A φ_t exactly."""
    cfg = small_config(4)
    sysm = build_system(cfg)
    d = sysm.telescope.pitch
    true_dm = registered_dm(sysm.nominal_dm, Registration(0.2 * d, 0.1 * d, 1.0, 1.01))
    A = sysm.wfs().operator
    H = true_dm.influence_matrix(sysm.wfs().grid)
    rng = np.random.default_rng(0)
    phase = rng.standard_normal((7, A.shape[1]))
    c = rng.standard_normal((7, H.shape[1]))
    slopes = (A @ (phase.T - H @ c.T)).T
    Dt = (A @ H).toarray()
    tel = Telemetry(
        slopes=slopes,
        dt=0.002,
        config={k: cfg[k] for k in ("telescope", "wfs", "dm")},
        loop="closed",
        dm_commands=c,
        delay_frames=2.0,
        interaction_matrix=Dt,
    )
    np.testing.assert_allclose(pseudo_open_loop_slopes(tel, sysm), (A @ phase.T).T, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(pseudo_open_loop_slopes(tel, sysm, matrix="file"), (A @ phase.T).T, rtol=1e-10, atol=1e-10)
    model = pseudo_open_loop_slopes(tel, sysm, matrix="model")
    np.testing.assert_allclose(model, slopes + c @ interaction_matrix(sysm).T)
    assert not np.allclose(model, (A @ phase.T).T)
    with pytest.raises(ValueError, match="matrix"):
        pseudo_open_loop_slopes(tel, sysm, matrix="measured")


def test_pol_slopes_of_a_misregistered_closed_loop_are_the_open_loop_slopes():
    cfg = small_config(6)
    d = 0.2
    reg = Registration(0.3 * d, 0.0, 1.5, 1.02)
    closed = simulate_telemetry(
        cfg, 40, seed=5, loop="closed", gain=0.5, delay=2, progress=False, dm_registration=reg, remainder="none"
    )
    opened = simulate_telemetry(cfg, 40, seed=5, progress=False, remainder="none")
    sysm = build_system(cfg)
    assert closed.interaction_matrix is not None
    np.testing.assert_allclose(pseudo_open_loop_slopes(closed, sysm), opened.slopes, rtol=1e-9, atol=1e-9)
    # the loop is closed on the true DM: later residual slopes are well below the open-loop ones
    assert np.std(closed.slopes[20:]) < 0.7 * np.std(opened.slopes[20:])
    # the model's (unregistered) matrix gives other slopes
    model = pseudo_open_loop_slopes(closed, sysm, matrix="model")
    assert np.sqrt(np.mean((model - opened.slopes) ** 2)) > 1e-3 * np.std(opened.slopes)
    fit = fit_registration(closed.interaction_matrix, sysm)
    assert abs(fit.rotation_deg - 1.5) < 0.01 and abs(fit.magnification - 1.02) < 1e-3


@pytest.mark.slow
def test_fit_telemetry_fits_the_registration_first_and_records_it():
    from stgpao.estimation import fit_telemetry

    cfg = small_config(6)
    d = 0.2
    reg = Registration(0.3 * d, -0.2 * d, 1.5, 1.02)
    tel = simulate_telemetry(cfg, 400, seed=2, loop="closed", gain=0.5, delay=2, progress=False, dm_registration=reg)
    fit = fit_telemetry(tel, layers=1, progress=False)
    rec = fit.to_json_dict()
    m, g = rec["dm_misregistration"], rec["wfs_gain"]
    assert abs(m["shift_x_m"] - reg.shift_x_m) < 0.05 * d and abs(m["shift_y_m"] - reg.shift_y_m) < 0.05 * d
    assert abs(m["rotation_deg"] - 1.5) < 0.2 and abs(m["magnification"] - 1.02) < 0.005
    assert abs(g["x"] - 1) < 0.005 and abs(g["y"] - 1) < 0.005
    # the fitted registration is in the fit's configuration: the system built from it has the registered DM
    assert build_system(fit.to_config()).dm_registration == fit.registration.registration
    # without a matrix in the file: nothing fitted, nothing recorded
    plain = fit_telemetry(dataclasses.replace(tel, interaction_matrix=None), layers=1, progress=False)
    assert plain.registration is None and "dm_misregistration" not in plain.to_json_dict()
