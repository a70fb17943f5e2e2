"""The tutorials run on quick sizes and tell the physics they claim; the docs hook renders the CLI."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _load(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_paper_system_tutorial_quick(tmp_path: Path, capsys) -> None:
    tut = _load(DOCS / "tutorials" / "paper_system.py", "tutorial_paper_system")
    res = tut.main(["--quick", "--out", str(tmp_path)])
    # FF-GP knows every layer's wind, WAFF-GP only a speed: both beat reconstruct-and-hold, FF-GP most
    assert res["gains"]["ff"] > res["gains"]["waff"] > 1.0
    assert Path(res["figure"]).is_file() and Path(res["figure"]).stat().st_size > 1000
    assert res["greedy"][0] == 0 and len(set(res["greedy"])) == 3
    assert "median gain over S-GP" in capsys.readouterr().out


@pytest.mark.slow
def test_telemetry_to_predictor_tutorial_quick(tmp_path: Path, capsys) -> None:
    tut = _load(DOCS / "tutorials" / "telemetry_to_predictor.py", "tutorial_telemetry_to_predictor")
    res = tut.main(["--quick", "--out", str(tmp_path)])
    ev = res["evaluation"]
    # on frames the fit never saw, FF-GP built from the fitted atmosphere predicts as well as FF-GP built
    # from the true one (measured DM-space residual variances within 10 %) ...
    assert abs(ev["fit"]["ff"]["measured_rad2"] / ev["truth"]["ff"]["measured_rad2"] - 1) < 0.10
    # ... and better than S-GP reconstruct-and-hold from the same fit
    assert res["gain"] > 1.15
    # with the true atmosphere the model's own error is the measured one (200 frames: sampling ~ a few %)
    assert abs(ev["truth"]["ff"]["predicted_rad2"] / ev["truth"]["ff"]["measured_rad2"] - 1) < 0.15
    # the fit recovers the strong layer's wind (9 m/s towards 40 deg)
    strong = max(res["fit"].layers, key=lambda l: l.cn2_fraction)
    assert abs(strong.speed_ms - 9.0) < 1.5 and abs((strong.direction_deg - 40.0 + 180) % 360 - 180) < 10
    assert Path(res["figure"]).is_file() and (tmp_path / "telemetry_to_predictor.json").is_file()
    assert "held-out frames" in capsys.readouterr().out


def test_cli_reference_lists_every_subcommand() -> None:
    pytest.importorskip("mkdocs")
    from stgpao.cli import build_parser

    hook = _load(DOCS / "hooks" / "stgpao_docs.py", "stgpao_docs_hook")
    page = hook._cli_reference()
    parser = build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name in subs.choices:
        assert f"## stgpao {name}" in page


def test_a_tutorial_page_shows_what_its_run_printed_and_drew() -> None:
    pytest.importorskip("mkdocs")
    hook = _load(DOCS / "hooks" / "stgpao_docs.py", "stgpao_docs_hook")
    path = DOCS / "tutorials" / "paper_system.py"
    run = hook.TutorialRun(["--out", "DIR"], "ff    median gain over S-GP 2.50\n", 12.0, {"gains.png": b"\x89PNG"})
    page = hook._tutorial_page(path, run)
    assert page.index("```python") < page.index("## Output") < page.index("median gain over S-GP 2.50")
    assert f"python docs/tutorials/{path.name} --out DIR" in page and "(12 s on the build machine)" in page
    assert "![gains.png](paper_system/gains.png)" in page
    assert "## Output" not in hook._tutorial_page(path, None)


def test_tutorials_can_be_left_out_of_a_quick_docs_build(monkeypatch) -> None:
    pytest.importorskip("mkdocs")
    hook = _load(DOCS / "hooks" / "stgpao_docs.py", "stgpao_docs_hook")
    monkeypatch.setenv(hook.TUTORIALS_ENV, "skip")
    assert hook._run_tutorial(DOCS / "tutorials" / "paper_system.py") is None
    monkeypatch.setenv(hook.TUTORIALS_ENV, "sometimes")
    with pytest.raises(ValueError, match="full, quick or skip"):
        hook._run_tutorial(DOCS / "tutorials" / "paper_system.py")
