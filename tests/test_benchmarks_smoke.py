"""Smoke test: every benchmark script starts and writes its JSON on a tiny size (no timing asserts)."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _run(name: str, tmp_path: Path, *extra: str) -> dict:
    sys.path.insert(0, str(BENCH))
    try:
        mod = importlib.import_module(name)
        out = tmp_path / f"{name}.json"
        assert mod.main(["--tiny", "--json", str(out), *extra]) == 0
    finally:
        sys.path.remove(str(BENCH))
    data = json.loads(out.read_text())
    for key in ("machine", "commit", "versions", "results"):
        assert key in data
    assert "loadavg_at_start" in data["machine"]
    return data["results"]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_vs_paper_smoke(tmp_path: Path) -> None:
    r = _run("bench_vs_paper", tmp_path)
    for k in ("baseline_s", "stgpao_s", "ratio", "max_rel_diff_R", "baseline_peak_gb", "stgpao_peak_gb", "cholesky_floor_s"):
        assert k in r
    assert r["max_rel_diff_R"] < 1e-6  # the paper's formula and stgpao agree


@pytest.mark.slow
def test_xao40_smoke(tmp_path: Path) -> None:
    r = _run("bench_xao40", tmp_path)
    for k in ("total_s", "cholesky_floor_s", "peak_gb", "ratio_to_floor"):
        assert k in r["p5"]


def test_realtime_smoke(tmp_path: Path) -> None:
    r = _run("bench_realtime", tmp_path)
    for k in ("frame_ms", "fps", "bandwidth_gbs", "copy_bandwidth_gbs", "fraction"):
        assert k in r


@pytest.mark.slow
def test_scaling_smoke(tmp_path: Path) -> None:
    r = _run("bench_scaling", tmp_path)
    assert len(r["N_sweep"]["points"]) == 3 and len(r["p_sweep"]["points"]) == 3
    assert Path(r["plot"]).is_file()


def test_elt_smoke(tmp_path: Path) -> None:
    r = _run("bench_elt", tmp_path)
    assert r["accuracy"]["posterior_variance_max_rel"] < 1e-3 and r["accuracy"]["R_telemetry_max_rel"] < 1e-3
    for k in ("total_s", "peak_gb", "estimate", "peak_over_estimate", "refinement", "condition_bound"):
        assert k in r["run"]
    assert r["floor"]["cholesky_s"] > 0


@pytest.mark.slow
def test_noise_limit_smoke(tmp_path: Path) -> None:
    """The noise information bound obeys what a Cramér–Rao bound must: freeing nuisance parameters
    (Cn², then the velocities) never lowers it, a longer window never raises it, and the turbulence
    can only take information away from white noise alone (``sqrt(2 / (slopes · frames))``)."""
    r = _run("noise_limit", tmp_path)
    b = r["information_bound"]
    short, long_ = b["A/n=2"], b["A/n=4"]
    assert long_["least_turbulence_over_noise"] <= short["least_turbulence_over_noise"] * (
        1 + 1e-9
    )  # a longer window holds the shorter one
    for x in (short, long_):
        assert x["known"] <= x["cn2_free"] * (1 + 1e-9) and x["cn2_free"] <= x["cn2_velocity_free"] * (1 + 1e-9)
        assert x["known"] >= (2 / (x["n_slopes"] * x["frames"])) ** 0.5
    assert long_["known"] < short["known"]
    rows = r["known_bound_long_windows"]["A"]["rows"]  # the same bound from the eigenvalues alone
    assert abs(rows[0]["independent_windows"] / short["known"] - 1) < 1e-6
    assert abs(rows[1]["independent_windows"] / long_["known"] - 1) < 1e-6
    for v in r["known_turbulence_ml"].values():
        assert all(0 < q < 10 for q in v["ratios"])
    assert set(r["predictor_noise_sensitivity"]["A"]) == {"x1", "x0.25", "x4", "x16"}


def test_geometry_smoke(tmp_path: Path) -> None:
    r = _run("bench_geometry", tmp_path, "--p", "1")
    for name in ("square", "eris", "eris_rowmajor"):
        for k in ("total_s", "peak_gb", "n_slopes", "stages"):
            assert k in r[name]
    assert r["eris"]["n_slopes"] == r["square"]["n_slopes"]  # the tiny map is the square's, renumbered


@pytest.mark.slow
def test_waff_readings_smoke(tmp_path: Path) -> None:
    r = _run("waff_readings", tmp_path)
    case = r["cases"]["crossing_8_15_25/snr100"]
    assert set(case["readings"]) == {"vector_mean", "mean_speed", "moment_53", "optimal"}
    best = min(x["expected_nm"] for x in case["readings"].values())
    assert case["readings"]["optimal"]["expected_nm"] <= best * (1 + 1e-9)
