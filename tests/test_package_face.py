"""The package face loads its public names on first use: `import stgpao` and `stgpao --help` stay light."""

from __future__ import annotations

import subprocess
import sys

import pytest

import stgpao


def _modules_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "\nimport sys; print(' '.join(sorted(sys.modules)))"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return set(out.split())


@pytest.mark.parametrize("name", stgpao.__all__)
def test_every_public_name_is_importable_from_the_package(name: str) -> None:
    assert getattr(stgpao, name) is not None
    assert name in dir(stgpao)


def test_subpackages_are_reachable_as_attributes() -> None:
    assert stgpao.telemetry.simulate_telemetry is not None
    with pytest.raises(AttributeError, match="no attribute 'no_such_thing'"):
        stgpao.no_such_thing  # noqa: B018


def test_importing_the_package_loads_neither_numpy_nor_the_models() -> None:
    loaded = _modules_after("import stgpao")
    assert "numpy" not in loaded and "stgpao.system" not in loaded


def test_the_cli_parser_is_built_without_the_science_modules() -> None:
    loaded = _modules_after("from stgpao.cli import build_parser\nbuild_parser()")
    assert "numpy" not in loaded and "scipy" not in loaded
    assert {m for m in loaded if m.startswith("stgpao")} <= {"stgpao", "stgpao.blas", "stgpao.cli", "stgpao.version"}


def test_the_remainder_features_default_in_the_help_is_the_simulators() -> None:
    from stgpao.cli import build_parser
    from stgpao.telemetry.screens import N_FEATURES

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    text = sub.choices["simulate"].format_help()
    assert f"(default {N_FEATURES};" in " ".join(text.split())


def test_every_no_progress_flag_says_what_it_does() -> None:
    from stgpao.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name, parser in sub.choices.items():
        for action in parser._actions:
            if "--no-progress" in action.option_strings:
                assert action.help, f"stgpao {name} --no-progress has no help text"
