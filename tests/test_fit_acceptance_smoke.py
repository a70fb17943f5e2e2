"""Smoke test of benchmarks/acceptance_fit.py: simulate, fit and evaluate one tiny profile (no timing asserts)."""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.slow
def test_acceptance_fit_smoke(tmp_path: Path) -> None:
    sys.path.insert(0, str(BENCH))
    try:
        mod = importlib.import_module("acceptance_fit")
        out, md = tmp_path / "acc.json", tmp_path / "acc.md"
        assert mod.main(["--tiny", "--json", str(out), "--md", str(md)]) == 0
    finally:
        sys.path.remove(str(BENCH))
    data = json.loads(out.read_text())
    for key in ("machine", "commit", "versions", "results"):
        assert key in data
    res = data["results"]
    run = next(v for k, v in res.items() if k.startswith("A/"))
    ratios = run["evaluate"]["ratio_fit_over_truth"]
    assert set(ratios) == {"ff", "waff", "sgp"} and all(r > 0 for r in ratios.values())
    # every true layer is matched to a fitted group; coverage counts what it checked
    assert len(run["compare"]["layers"]) == 2
    cov = res["coverage_2sigma"]
    assert 0 <= cov["covered"] <= cov["estimates"] and cov["estimates"] > 0
    assert "| ratio fit / truth |" in md.read_text()
