"""Every paper experiment in quick mode, and the qualitative claims that must hold."""

from __future__ import annotations

import json

import numpy as np
import pytest

from stgpao.experiments.reproduce import run
from stgpao.files import read_hdf5

KEYS = ("S1", "S2+1", "S4", "S6", "S8")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    res = run("all", out, quick=True, progress=False)
    return out, res, read_hdf5(out / "results.h5")


@pytest.mark.slow
def test_files_and_keys(quick):
    out, res, h5 = quick
    on_disk = json.loads((out / "results.json").read_text())
    assert set(on_disk) >= {"variance", "discretization", "history", "greedy", "headline", "meta"}
    for m in ("ff", "waff"):
        for k in ("snr100", "snr4"):
            g = on_disk["variance"]["gain_dm"][m][k]
            assert {"min", "max", "median", "paper"} <= set(g)
            assert g["min"] <= g["median"] <= g["max"]
            assert len(on_disk["history"]["relative"][m][k]) == 16
        assert set(on_disk["discretization"]["rms_nm"][m]) == set(KEYS)
        b = on_disk["greedy"][m]
        assert {"chosen", "relative_error", "equivalent_latest_frames", "improvement_vs_latest_pct", "paper"} <= set(b)
    assert h5["stgpao_version"] and h5["config"]["quick"] is True
    for name in ("fig3_variance.png", "fig4_gain_dm.png", "fig5_discretization.png", "fig6_history.png", "fig7_greedy.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_every_dataset_carries_units_and_a_description(quick):
    from test_result_files import datasets_without_units

    assert datasets_without_units(quick[0] / "results.h5") == []


def test_unknown_experiment_names_the_accepted_ones(tmp_path):
    with pytest.raises(ValueError, match="variance.*discretization.*history.*greedy.*all"):
        run("fig9", tmp_path)


@pytest.mark.slow
def test_variance_ordering_ff_waff_sgp(quick):
    _, res, h5 = quick
    for k in ("snr100", "snr4"):
        dm = h5["variance"][k]["variance_dm_rad2"]
        assert np.all(dm["ff"] < dm["waff"]), "FF-GP must beat WAFF-GP everywhere (DM space)"
        assert np.all(dm["waff"] < dm["sgp"]), "WAFF-GP must beat the S-GP budget everywhere (DM space)"
        # honest comparison under the true (FF) atmosphere: FF-GP is optimal, so it beats the
        # WAFF-GP reconstructor's true error, and the hold estimator's exact error, node by node
        te = h5["variance"][k]["true_error_dm_rad2"]
        assert np.all(dm["ff"] <= te["waff"] * (1 + 1e-9)) and np.all(dm["ff"] <= te["sgp_hold"] * (1 + 1e-9))
        assert np.median(te["waff"]) < np.median(te["sgp_hold"])
        ex = h5["variance"][k]["sgp_terms_rad2"]["exact_dm"]
        np.testing.assert_allclose(te["sgp_hold"], ex, rtol=1e-6)
        ph = h5["variance"][k]["variance_phase_rad2"]
        assert np.median(ph["ff"]) < np.median(ph["waff"]) < np.median(ph["sgp"])


@pytest.mark.slow
def test_gains_smaller_at_high_noise(quick):
    _, res, _ = quick
    for name in ("gain_dm", "gain_dm_scalar_temporal", "gain_dm_exact"):
        for m in ("ff", "waff"):
            g = res["variance"][name][m]
            assert g["snr4"]["median"] < g["snr100"]["median"], (name, m)
        assert res["variance"][name]["ff"]["snr100"]["median"] > res["variance"][name]["waff"]["snr100"]["median"]


@pytest.mark.slow
def test_discretization_monte_carlo(quick):
    _, res, h5 = quick
    d = res["discretization"]
    for m in ("ff", "waff"):
        rms = d["rms_nm"][m]
        assert rms["S1"] == max(rms.values()), "the Fried model (S = 1) must be worst (aliasing)"
        for k in KEYS:
            # Monte Carlo mean square vs the analytic error covariance, within 4 standard errors
            r = np.asarray(h5["discretization"]["rms_per_draw_nm"][m][k])
            ms = r**2
            se = ms.std(ddof=1) / np.sqrt(ms.size)
            assert abs(ms.mean() - d["rms_nm_analytic"][m][k] ** 2) < 4 * se, (m, k)
    # the truth's own model at the truth's discretization is the optimal estimator
    best = d["rms_nm_analytic"]["ff"]["S8"]
    assert best == pytest.approx(d["rms_nm_optimal"], rel=1e-9)
    assert all(best <= v * (1 + 1e-9) for m in ("ff", "waff") for v in d["rms_nm_analytic"][m].values())
    assert d["rms_nm_optimal"] < d["rms_nm_prior"]


@pytest.mark.slow
def test_history_never_worse_and_ff_gains_more(quick):
    _, res, _ = quick
    rel = res["history"]["relative"]
    for m in ("ff", "waff"):
        for k in ("snr100", "snr4"):
            r = np.asarray(rel[m][k])
            assert r[0] == pytest.approx(1.0)
            assert np.all(np.diff(r) <= 1e-12), "more history must never be worse"
            assert r[-1] < r[0]
    for k in ("snr100", "snr4"):
        assert rel["ff"][k][-1] < rel["waff"][k][-1], "FF-GP must gain more from history than WAFF-GP"


@pytest.mark.slow
def test_greedy_beats_latest_frames(quick):
    _, res, _ = quick
    g = res["greedy"]
    for m in ("ff", "waff"):
        b = g[m]
        assert b["chosen"][0] == 0 and len(set(b["chosen"])) == 5 and max(b["chosen"]) < 18
        assert b["relative_error"] <= b["relative_error_latest"] + 1e-12, "greedy must not be worse than the 5 latest"
        assert b["improvement_vs_latest_pct"] >= 0
        assert b["exchange"]["relative_error"] <= b["relative_error"] + 1e-12
        assert b["equivalent_latest_frames"] >= 5
        # every step's chosen candidate is that step's minimum
        for s in b["steps"]:
            assert s["chosen"] == s["candidates"][int(np.argmin(s["relative_target"]))]
        # consistent with the history sweep of the same system
        assert b["relative_error_latest"] == pytest.approx(b["history_relative"][4], rel=1e-9)


@pytest.mark.parametrize("key", ["snr100", "snr4"])
@pytest.mark.slow
def test_full_size_waff_gain_lies_in_the_papers_range(key):
    """Sec. 5.2 at the paper's size (S = 8, 16x16 lenslets, p = 5, delay 2): the WAFF-GP DM-space gain.

    WAFF-GP at the paper's |v_avg|, the magnitude of the Cn²-weighted mean wind velocity.
    """
    from stgpao.experiments.paper_setup import PAPER
    from stgpao.experiments.variance import SNRS
    from stgpao.system import paper_system

    system = paper_system(S=8, snr=SNRS[key], waff_speed="vector_mean")
    hold = system.hold_baseline(delay=2.0, phase_space=False)
    waff = system.predictor("waff", lags=5, delay=2.0, phase_space=False)
    lo, hi = PAPER["variance"]["gain_dm"]["waff"][key]
    assert lo <= np.median(hold.budget_variance_dm / waff.posterior_variance_dm) <= hi
