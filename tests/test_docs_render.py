"""The documentation renders: tables stay tables, parameters are documented one by one, roles become links."""

from __future__ import annotations

import importlib.util
import inspect
import re
import sys
from pathlib import Path

import pytest

import stgpao

ROOT = Path(__file__).resolve().parents[1]
PAGES = [
    "README.md",
    "REPRODUCTION.md",
    "benchmarks/README.md",
    *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md")),
]


def _hook():
    pytest.importorskip("mkdocs")
    spec = importlib.util.spec_from_file_location("stgpao_docs_hook", ROOT / "docs" / "hooks" / "stgpao_docs.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["stgpao_docs_hook"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("page", PAGES)
def test_no_table_row_prints_as_raw_text(page: str) -> None:
    markdown = pytest.importorskip("markdown")
    html = markdown.markdown((ROOT / page).read_text(encoding="utf-8"), extensions=["tables", "fenced_code"])
    html = re.sub(r"<table>.*?</table>|<pre>.*?</pre>", "", html, flags=re.S)
    raw = re.findall(r"(?:^|\n)\s*(\|[^\n]*\|)\s*(?=\n|$)", html)
    assert raw == [], f"{page}: table rows outside a table (text between the rows?): {raw[:3]}"


@pytest.mark.parametrize(
    "name", [n for n in stgpao.__all__ if inspect.isclass(getattr(stgpao, n)) or inspect.isfunction(getattr(stgpao, n))]
)
def test_public_parameters_are_documented_one_per_entry(name: str) -> None:
    """``a, b : type`` shows the first one's type and default on the API pages for all of them: split it."""
    doc = inspect.getdoc(getattr(stgpao, name)) or ""
    section = doc.split("Parameters\n----------", 1)[1] if "Parameters\n----------" in doc else ""
    section = re.split(r"\n\n[A-Z][a-z]+\n-+\n", section)[0]
    grouped = re.findall(r"^(\w+(?:, \w+)+) :", section, re.M)
    assert grouped == [], f"{name}: grouped parameter entries {grouped}"


class _File:
    def __init__(self, url: str) -> None:
        self.url = url


class _Files:
    def get_file_from_path(self, path: str):
        return _File(path[: -len(".md")] + "/") if path.startswith("api/") else None


class _Page:
    url = "api/stgpao.telemetry/"


def test_sphinx_roles_become_links_to_the_api_pages() -> None:
    hook = _hook()
    html = (
        "see :class:<code>~stgpao.wfs.ShackHartmann</code>, :func:<code>stgpao.config.load_config()</code>, "
        ":mod:<code>stgpao.wfs</code> and :class:<code>PhysicalAO</code>"
    )
    out = hook.on_page_content(html, page=_Page(), config={}, files=_Files())
    assert ":class:" not in out and ":func:" not in out and ":mod:" not in out
    assert '<a href="../stgpao.wfs/#stgpao.wfs.ShackHartmann"><code>ShackHartmann</code></a>' in out
    assert '<a href="../stgpao.config/#stgpao.config.load_config"><code>stgpao.config.load_config</code></a>' in out
    assert '<a href="../stgpao.wfs/"><code>stgpao.wfs</code></a>' in out
    assert "<code>PhysicalAO</code>" in out and "PhysicalAO</code></a>" not in out
