"""The telemetry fit's fast-layer search: a weak fast layer the table residual hides is found by the
DM-space prediction error, nothing is added where there is nothing to find, and a group where the
atmosphere has none is dropped."""

from __future__ import annotations

import numpy as np
import pytest

from stgpao.config import validate_config
from stgpao.estimation import LayerTables, empirical_tables
from stgpao.estimation.criterion import MIN_AUTO_SHARE, DMScore, fast_layer_search
from stgpao.estimation.fit import default_lags
from stgpao.estimation.model import Solution
from stgpao.estimation.problem import Calibration, TableProblem, cropper
from stgpao.telemetry import simulate_telemetry, system_from_telemetry


def _velocity(speed, direction):
    th = np.radians(direction)
    return np.array([speed * np.cos(th), speed * np.sin(th)])


def _search_from(layers, start, seed, shares=None):
    """Simulate 1000 frames of the paper's 16x16 system (S/N 100) through ``layers`` and run the fast-layer
    search on the first half from the layer velocities ``start`` (amplitudes from the tables, or their total
    split as ``shares``)."""
    cfg = validate_config(
        {
            "wfs": {"snr": 100.0},
            "atmosphere": {"preset": "none", "layers": [{"cn2": c, "speed": s, "direction": d} for c, s, d in layers]},
        }
    )
    tel = simulate_telemetry(cfg, 1000, seed=seed, progress=False)
    system = system_from_telemetry(tel)
    wfs = system.wfs()
    lags = default_lags(tel.n_frames, wfs.telescope.pitch, tel.dt)
    use = np.ones(wfs.n_lenslets, dtype=bool)  # as the fit: lenslets with the stationary stencil
    use[np.asarray(getattr(wfs, "edge_lenslets", np.zeros(0, dtype=np.intp)), dtype=np.intp)] = False
    half = empirical_tables(tel.slopes[:500], wfs.telescope, lags, tel.dt, blocks=1, use=use)
    weights = np.asarray(getattr(wfs, "noise_weights", np.ones(wfs.n_slopes)), dtype=float)
    noise_scale = 1.0 / float(np.mean(np.concatenate([weights[: wfs.n_lenslets][use], weights[wfs.n_lenslets :][use]])))
    model = LayerTables(wfs, half.lags, tel.dt, max_displacement=15)
    crop = cropper(wfs.telescope.n_lenslets, model.D)
    meas, counts = crop(half.tables()), crop(half.counts())
    train = TableProblem(model, meas, counts, 0.25 * float(counts.max()))
    vel = np.array([_velocity(s, d) for s, d in start])
    a, r, _ = train.solve(vel, 20.0)
    if shares is not None:
        a = a.sum() * np.asarray(shares, dtype=float)
    selection: list = []
    out = fast_layer_search(
        Calibration(model, meas, counts, half.lags, noise_scale),
        Solution(vel, a, 20.0, 0.0),
        DMScore(system, tel.slopes),
        500,
        1000,
        selection,
    )
    return out, selection


@pytest.mark.slow
def test_fast_layer_search_finds_a_weak_fast_layer():
    """92 % of the Cn² at 8.5 m/s, 8 % at 22 m/s (the paper's fastest layer): started from the slow layer alone,
    the search adds one layer near 22 m/s and the paper's direction, with a few per cent of the Cn², because
    it lowers the held-out DM-space prediction error by more than the required 1 %."""
    out, selection = _search_from([(0.92, 8.5, 80.2), (0.08, 22.0, 177.6)], [(8.5, 80.2)], seed=301)
    assert len(out.vel) >= 2 and selection[0]["kept"]
    v = out.vel[1]
    speed, direction = float(np.hypot(*v)), float(np.degrees(np.arctan2(v[1], v[0])) % 360)
    assert abs(speed - 22.0) < 3.0 and abs(direction - 177.6) < 15.0
    share = out.a[1] / out.a.sum()
    assert MIN_AUTO_SHARE <= share < 0.2
    assert selection[0]["heldout_after"] < 0.99 * selection[0]["heldout_before"]


@pytest.mark.slow
def test_fast_layer_search_adds_nothing_to_one_frozen_layer():
    """One frozen layer, started from the truth: no added velocity lowers the held-out error by 1 %, so the
    fit is returned unchanged (and the round is recorded as not kept)."""
    out, selection = _search_from([(1.0, 8.5, 80.2)], [(8.5, 80.2)], seed=101)
    assert len(out.vel) == 1
    assert len(selection) == 1 and not selection[0]["kept"]


@pytest.mark.slow
def test_fast_layer_search_drops_a_group_where_the_atmosphere_has_none():
    """One frozen layer, started from the truth plus a 20 % group at 29 m/s toward 130 deg (a velocity the
    table fit gave on one record of the paper's profile): removing that group lowers the held-out DM-space
    prediction error by far more than 1 %, so it is dropped and the true layer alone remains."""
    out, selection = _search_from([(1.0, 8.5, 80.2)], [(8.5, 80.2), (29.0, 130.0)], seed=101, shares=[0.8, 0.2])
    dropped = [s for s in selection if "dropped_group" in s]
    assert len(dropped) == 1
    assert abs(dropped[0]["speed_ms"] - 29.0) < 1e-6 and abs(dropped[0]["cn2_fraction"] - 0.2) < 1e-9
    assert dropped[0]["heldout_after"] < 0.99 * dropped[0]["heldout_before"]
    assert len(out.vel) == 1
    speed = float(np.hypot(*out.vel[0]))
    assert abs(speed - 8.5) < 1e-9
