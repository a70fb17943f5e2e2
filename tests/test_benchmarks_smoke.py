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


# --- the fast paths added to the core for these benchmarks agree with the direct ones ---------------
import numpy as np  # noqa: E402

from stgpao.atmosphere import paper_atmosphere  # noqa: E402
from stgpao.covariance import _fast_lattice  # noqa: E402
from stgpao.geometry import Telescope  # noqa: E402
from stgpao.linalg import cholesky_inplace  # noqa: E402
from stgpao.system import AOSystem  # noqa: E402


@pytest.mark.parametrize("tau", [2e-3, -7e-3, 3.1e-2])
def test_tabulated_von_karman_lattice_matches_direct(tau: float) -> None:
    s = AOSystem(telescope=Telescope(1.6, 0.14, 8), atmosphere=paper_atmosphere(), S=4)
    t = s.tables("mix")
    for k in (s.kernel("ff"), s.kernel("mix"), 2.0 * s.kernel("ff")):
        fast, direct = _fast_lattice(k, t.grid.h, t.half, tau), k.lattice(t.grid.h, t.half, tau)
        assert np.max(np.abs(fast - direct) / np.abs(direct)) < 1e-12


@pytest.mark.parametrize("S", [1, "2+1", 4])
def test_cross_covariance_products_match_gather(S) -> None:
    s = AOSystem(telescope=Telescope(1.2, 0.14, 6), atmosphere=paper_atmosphere(), S=S, exposure_time=1e-3,
                 exposure_substeps=2)
    t = s.tables("ff")
    rng = np.random.default_rng(3)
    V = rng.standard_normal((t.grid.n_nodes, 5))
    taus = [4e-3, 1.1e-2]
    for tau, P in zip(taus, t.cross_covariance_products(taus, V, chunk=2)):
        ref = V.T @ t.cross_covariance_frame(tau)
        assert np.max(np.abs(P - ref)) < 1e-10 * np.max(np.abs(ref))


def test_blocked_cholesky_block_widths() -> None:
    rng = np.random.default_rng(0)
    X = rng.standard_normal((300, 300))
    A = X @ X.T + 300 * np.eye(300)
    L = np.linalg.cholesky(A)
    for block in (1, 37, 128, 300):
        a = np.tril(A).copy()
        assert cholesky_inplace(a, tile=100, block=block) == 0
        assert np.allclose(np.tril(a), L, rtol=0, atol=1e-12 * np.abs(L).max())
