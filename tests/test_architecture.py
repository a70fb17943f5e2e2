"""The house rules, read from the source: imports only go down, no circles, no private names across
modules, functions of at most 100 lines and 10 parameters.

``python tests/architecture.py`` prints the numbers behind these tests.
"""

from __future__ import annotations

import fnmatch

import pytest

from architecture import ROOT, analyse, layer, private_imports_in

MAX_LINES = 100
MAX_PARAMS = 10

# ---- today's long or wide functions (module pattern, function): remove an entry when the function is fixed
LONG_FUNCTIONS = {
    ("stgpao.telemetry.simulate", "simulate_telemetry"),  # 163 lines
}
WIDE_FUNCTIONS = {
    ("stgpao.telemetry.simulate", "simulate_telemetry"),  # 14
    ("stgpao.endtoend.closed_loop", "run_closed_loop"),  # 13
    ("stgpao.telemetry.*", "simulate_phase"),  # 13
    ("stgpao.posterior", "__init__"),  # 12
}


@pytest.fixture(scope="module")
def structure():
    return analyse()


def _listed(table: set[tuple[str, str]], module: str, name: str) -> bool:
    return any(fname == name and fnmatch.fnmatch(module, pattern) for pattern, fname in table)


def test_every_module_has_a_floor(structure) -> None:
    assert structure.unplaced() == [], "add these modules to LAYERS in tests/architecture.py"


def test_no_import_circles(structure) -> None:
    assert structure.cycles() == [], "import circles (strongly connected groups of modules)"


def test_imports_only_go_down(structure) -> None:
    up = structure.upward()
    assert up == [], f"imports that run back up (to a package face or a higher floor): {up}"


def test_no_private_names_across_modules(structure) -> None:
    bad = structure.private_imports
    assert bad == [], f"private names imported across modules (importer, source, name): {bad}"


def test_tests_use_the_public_api() -> None:
    bad = private_imports_in(sorted((ROOT / "tests").glob("*.py")))
    assert bad == [], f"private names the tests import (test file, module, name): {bad}"


def test_leaf_modules_import_nothing_above_the_bottom_floor(structure) -> None:
    for leaf in ("stgpao.version", "stgpao.resources", "stgpao.lags", "stgpao.files"):
        if leaf in structure.modules:
            above = [b for a, b in structure.edges if a == leaf and layer(b) > 0]
            assert above == [], f"{leaf} imports {above}"


@pytest.mark.parametrize(
    "size, limit, listed, what",
    [("length", MAX_LINES, LONG_FUNCTIONS, "lines"), ("n_params", MAX_PARAMS, WIDE_FUNCTIONS, "parameters")],
)
def test_functions_are_short_and_narrow(structure, size, limit, listed, what) -> None:
    bad = [
        f"{f.module}.{f.name} ({getattr(f, size)} {what})"
        for f in structure.functions
        if getattr(f, size) > limit and not _listed(listed, f.module, f.name)
    ]
    assert bad == [], f"functions with more than {limit} {what} (split them; settings go in a small dataclass): {bad}"


def test_the_analysis_sees_a_circle_and_an_upward_import(tmp_path) -> None:
    """The checks can fail: a two-module package with a circle, a face import and a private import."""
    pkg = tmp_path / "pkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("from .a import f\n")
    (pkg / "a.py").write_text("from .b import _g\n\ndef f(x, y):\n    return _g(x) + y\n")
    (pkg / "b.py").write_text("def _g(x):\n    from . import a\n    from . import f\n    return x\n")
    s = analyse(tmp_path, "pkg")
    assert [set(c) for c in s.cycles()] == [{"pkg", "pkg.a", "pkg.b"}]
    assert [set(c) for c in s.circles_below_faces()] == [{"pkg.a", "pkg.b"}]
    assert s.private_imports == [("pkg.a", "pkg.b", "_g")]
    assert s.widest().n_params == 2 and s.longest().name in ("f", "_g")
