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


def test_xao40_smoke(tmp_path: Path) -> None:
    r = _run("bench_xao40", tmp_path)
    for k in ("total_s", "cholesky_floor_s", "peak_gb", "ratio_to_floor"):
        assert k in r["p5"]


def test_realtime_smoke(tmp_path: Path) -> None:
    r = _run("bench_realtime", tmp_path)
    for k in ("frame_ms", "fps", "bandwidth_gbs", "copy_bandwidth_gbs", "fraction"):
        assert k in r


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
