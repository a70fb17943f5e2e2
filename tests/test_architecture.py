"""The house rules, read from the source: imports only go down, no circles, no private names across
modules, functions of at most 100 lines and 10 parameters.

``python tests/architecture.py`` prints the numbers behind these tests.
"""

from __future__ import annotations

import fnmatch

import pytest

from architecture import analyse, layer

MAX_LINES = 100
MAX_PARAMS = 10

# ---- temporary allowances, only for stgpao.estimation (its split by job is under way): shrink, never grow
ESTIMATION = "stgpao.estimation"
#: circles inside the estimation package (the fit and its uncertainty replicas)
ESTIMATION_CIRCLES = [{"stgpao.estimation.fit", "stgpao.estimation.uncertainty"}]
#: upward imports from estimation: the criterion's frame-window helpers (now in stgpao.lags)
ESTIMATION_UPWARD = {("stgpao.estimation.criterion", "stgpao.experiments.evaluate")}
#: private names imported between estimation modules
ESTIMATION_PRIVATE = {
    "_Solution", "_summarise", "_HELDOUT_DELAY", "_HELDOUT_PAST", "_DM_DELAY", "_DM_LAGS", "_FAST_GAIN",
    "_FAST_ROUNDS", "_DMScore", "_fast_layer_search", "_heldout_error", "_prediction_errors", "_GREEDY_NFEV",
    "_Calibration", "_Problem", "_refine", "_refine_slow",
}

# ---- today's long or wide functions (module pattern, function): remove an entry when the function is fixed
LONG_FUNCTIONS = {
    ("stgpao.telemetry.simulate", "simulate_telemetry"),  # 163 lines
    ("stgpao.estimation.*", "fit_slopes"),  # 133
    ("stgpao.estimation.*", "fit_telemetry"),  # 104
    ("stgpao.experiments.compare", "run_compare"),  # 119
    ("stgpao.bank*", "build_bank"),  # 108
}
WIDE_FUNCTIONS = {
    ("stgpao.estimation.*", "_uncertainty_replicas"),  # 20 parameters
    ("stgpao.experiments.compare", "_open_loop"),  # 20
    ("stgpao.estimation.*", "_choose_layers"),  # 19
    ("stgpao.estimation.*", "fit_slopes"),  # 18
    ("stgpao.experiments.compare", "run_compare"),  # 17
    ("stgpao.estimation.*", "_heldout_candidates"),  # 15
    ("stgpao.estimation.*", "fit_telemetry"),  # 14
    ("stgpao.experiments.compare", "_sliding"),  # 14
    ("stgpao.telemetry.simulate", "simulate_telemetry"),  # 14
    ("stgpao.endtoend.closed_loop", "run_closed_loop"),  # 13
    ("stgpao.estimation.*", "bootstrap"),  # 13
    ("stgpao.estimation.*", "run_fit"),  # 13
    ("stgpao.telemetry.*", "simulate_phase"),  # 13
    ("stgpao.posterior", "__init__"),  # 12
    ("stgpao.experiments.compare", "_closed_loop"),  # 11
}


@pytest.fixture(scope="module")
def structure():
    return analyse()


def _listed(table: set[tuple[str, str]], module: str, name: str) -> bool:
    return any(fname == name and fnmatch.fnmatch(module, pattern) for pattern, fname in table)


def test_every_module_has_a_floor(structure) -> None:
    assert structure.unplaced() == [], "add these modules to LAYERS in tests/architecture.py"


def test_no_import_circles(structure) -> None:
    circles = [set(g) for g in structure.cycles()]
    left = [g for g in circles if not any(g <= allowed for allowed in ESTIMATION_CIRCLES)]
    assert left == [], f"import circles: {left}"


def test_imports_only_go_down(structure) -> None:
    up = [e for e in structure.upward() if e not in ESTIMATION_UPWARD]
    assert up == [], f"imports that run back up (to a package face or a higher floor): {up}"


def test_no_private_names_across_modules(structure) -> None:
    bad = [
        (a, b, n)
        for a, b, n in structure.private_imports
        if not (a.startswith(ESTIMATION) and b.startswith(ESTIMATION) and n in ESTIMATION_PRIVATE)
    ]
    assert bad == [], f"private names imported across modules (importer, source, name): {bad}"


def test_leaf_modules_import_nothing_above_the_bottom_floor(structure) -> None:
    for leaf in ("stgpao.version", "stgpao.resources", "stgpao.lags", "stgpao.files"):
        if leaf in structure.modules:
            above = [b for a, b in structure.edges if a == leaf and layer(b) > 0]
            assert above == [], f"{leaf} imports {above}"


def test_functions_are_short(structure) -> None:
    bad = []
    for f in structure.functions:
        if f.length > MAX_LINES and not _listed(LONG_FUNCTIONS, f.module, f.name):
            bad.append(f"{f.module}.{f.name} ({f.length} lines)")
    assert bad == [], f"functions over {MAX_LINES} lines: {bad}"


def test_signatures_are_narrow(structure) -> None:
    bad = []
    for f in structure.functions:
        if f.n_params > MAX_PARAMS and not _listed(WIDE_FUNCTIONS, f.module, f.name):
            bad.append(f"{f.module}.{f.name} ({f.n_params} parameters)")
    assert bad == [], f"functions with more than {MAX_PARAMS} parameters (use a settings dataclass): {bad}"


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
