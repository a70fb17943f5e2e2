"""MkDocs hook: pages generated at build time from the repository, so nothing is copied by hand.

* the home page from ``README.md``, ``REPRODUCTION.md`` and the benchmarks'
  ``benchmarks/README.md`` as pages, their links mapped onto the site;
* the CLI reference rendered from ``stgpao.cli.build_parser()`` and the help
  of every subcommand;
* one API page per module (mkdocstrings), including the optional subpackages
  (``stgpao.telemetry``, ``stgpao.estimation``) when they exist;
* each tutorial script in ``docs/tutorials/`` as a page: its docstring as
  text, the code, then what the script printed and drew when it ran during
  the build (``STGPAO_DOCS_TUTORIALS=quick`` runs it with ``--quick``,
  ``skip`` not at all).

Optional pages (telemetry docs, tutorials) join the navigation only when
their files exist.
"""

from __future__ import annotations

import argparse
import ast
import os
import posixpath
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]

#: Site page → repository file it is made from (pages outside ``docs/``).
COPIED = {"index.md": "README.md", "REPRODUCTION.md": "REPRODUCTION.md", "benchmarks.md": "benchmarks/README.md"}

#: API reference: (module, title), in navigation order; missing modules are skipped.
API_MODULES = [
    ("stgpao", "stgpao (top level)"),
    ("stgpao.system", "system"),
    ("stgpao.config", "config"),
    ("stgpao.atmosphere", "atmosphere"),
    ("stgpao.kernels", "kernels"),
    ("stgpao.geometry", "geometry"),
    ("stgpao.wfs", "wfs"),
    ("stgpao.dm", "dm"),
    ("stgpao.registration", "registration"),
    ("stgpao.covariance", "covariance"),
    ("stgpao.projection", "projection"),
    ("stgpao.posterior", "posterior"),
    ("stgpao.lags", "lags"),
    ("stgpao.baseline", "baseline"),
    ("stgpao.expected", "expected"),
    ("stgpao.design", "design"),
    ("stgpao.sampling", "sampling"),
    ("stgpao.linalg", "linalg"),
    ("stgpao.files", "files"),
    ("stgpao.resources", "resources"),
    ("stgpao.blas", "blas"),
    ("stgpao.telemetry", "telemetry"),
    ("stgpao.estimation", "estimation"),
    ("stgpao.controllers", "controllers"),
    ("stgpao.bank", "bank"),
    ("stgpao.endtoend", "endtoend"),
    ("stgpao.endtoend.validation", "endtoend.validation"),
]

#: Environment variable: how the tutorials run while the site builds ("full", the default; "quick"; "skip").
TUTORIALS_ENV = "STGPAO_DOCS_TUTORIALS"

#: Optional hand-written pages: (title, file under docs/).
OPTIONAL_PAGES = [("Telemetry files", "telemetry.md"), ("Fitting telemetry", "telemetry-fit.md")]


def _module_exists(name: str) -> bool:
    rel = Path("src", *name.split("."))
    return (ROOT / rel.with_suffix(".py")).is_file() or (ROOT / rel / "__init__.py").is_file()


def _tutorials() -> list[Path]:
    return sorted(p for p in (ROOT / "docs" / "tutorials").glob("*.py") if not p.name.startswith("_"))


def _tutorial_title(path: Path) -> str:
    doc = ast.get_docstring(ast.parse(path.read_text(encoding="utf-8"))) or path.stem
    return doc.strip().splitlines()[0].rstrip(".")


# ------------------------------------------------------------------ navigation
def on_config(config, **kwargs):
    nav = config["nav"]
    extra = [{title: name} for title, name in OPTIONAL_PAGES if (ROOT / "docs" / name).is_file()]
    tutorials = [{_tutorial_title(p): f"tutorials/{p.stem}.md"} for p in _tutorials()]
    api = [{title: f"api/{mod}.md"} for mod, title in API_MODULES if _module_exists(mod)]
    for i, entry in enumerate(nav):
        key = next(iter(entry)) if isinstance(entry, dict) else None
        if key == "Tutorials":
            nav[i] = {"Tutorials": tutorials}
        elif key == "API reference":
            nav[i] = {"API reference": api}
        elif key == "Telemetry":
            nav[i] = {"Telemetry": extra} if extra else None
    config["nav"] = [e for e in nav if e is not None and not (isinstance(e, dict) and not next(iter(e.values())))]
    return config


# ------------------------------------------------------------------- generated
def _sentence(text: str) -> str:
    return text[:1].upper() + text[1:] + ("." if text and not text.endswith(".") else "")


def _cli_reference() -> str:
    os.environ["COLUMNS"] = "100"  # argparse wraps to the terminal width: make the page reproducible
    from stgpao.cli import build_parser

    parser = build_parser()
    parts = [
        "# Command line",
        "",
        "Generated from the `stgpao` argument parser at build time (`stgpao --help`, `stgpao COMMAND --help`).",
        "Errors in the input are reported on one line and the command exits with status 2.",
        "",
        "```text",
        parser.format_help().rstrip(),
        "```",
    ]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, sub in action.choices.items():
                parts += ["", f"## stgpao {name}", "", _sentence(helps.get(name) or ""), ""]
                parts += ["```text", sub.format_help().rstrip(), "```"]
    return "\n".join(parts) + "\n"


def _api_page(module: str, title: str) -> str:
    return f"# {title}\n\n::: {module}\n"


def _tutorial_page(path: Path, run: TutorialRun | None = None) -> str:
    text = path.read_text(encoding="utf-8")
    tree = ast.parse(text)
    doc = ast.get_docstring(tree) or ""
    code = text
    if doc and tree.body and isinstance(tree.body[0], ast.Expr):
        code = "\n".join(text.splitlines()[tree.body[0].end_lineno :]).lstrip("\n")
    lines = doc.strip().splitlines()
    head = f"# {lines[0].rstrip('.')}" if lines else f"# {path.stem}"
    body = "\n".join(lines[1:]).strip()
    src = f"docs/tutorials/{path.name}"
    page = f"{head}\n\n{body}\n\nThe script is `{src}` in the repository:\n\n```python\n{code.rstrip()}\n```\n"
    if run is not None:
        page += (
            f"\n## Output\n\nPrinted by `python {src} {' '.join(run.args)}` when this site was built "
            f"({run.seconds:.0f} s on the build machine):\n\n```text\n{run.stdout.rstrip()}\n```\n"
        )
        for name in run.figures:
            page += f"\n![{name}]({path.stem}/{name})\n"
    return page


@dataclass
class TutorialRun:
    """What one tutorial printed and drew when the site was built."""

    args: list[str]
    stdout: str
    seconds: float
    figures: dict[str, bytes] = field(default_factory=dict)


def _run_tutorial(path: Path) -> TutorialRun | None:
    """Run a tutorial script in a fresh process: its full size, ``--quick`` or not at all (:data:`TUTORIALS_ENV`)."""
    mode = os.environ.get(TUTORIALS_ENV, "full")
    if mode not in ("full", "quick", "skip"):
        raise ValueError(f"{TUTORIALS_ENV} must be full, quick or skip, got {mode!r}")
    if mode == "skip":
        return None
    with tempfile.TemporaryDirectory() as tmp:
        args = ["--out", "DIR"] + (["--quick"] if mode == "quick" else [])
        cmd = [sys.executable, str(path), *[tmp if a == "DIR" else a for a in args]]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env={**os.environ, "MPLBACKEND": "Agg"})
        seconds = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"tutorial {path.name} failed ({' '.join(cmd)}):\n{proc.stderr[-3000:]}")
        figures = {p.name: p.read_bytes() for p in sorted(Path(tmp).rglob("*.png"))}
        return TutorialRun(args, proc.stdout.replace(tmp, "DIR"), seconds, figures)


def on_files(files, config, **kwargs):
    def add(uri: str, content: str | bytes) -> None:
        if files.get_file_from_path(uri) is not None:
            files.remove(files.get_file_from_path(uri))
        files.append(File.generated(config, uri, content=content))

    for page, source in COPIED.items():
        add(page, (ROOT / source).read_text(encoding="utf-8"))
    add("cli.md", _cli_reference())
    for mod, title in API_MODULES:
        if _module_exists(mod):
            add(f"api/{mod}.md", _api_page(mod, title))
    for path in _tutorials():
        run = _run_tutorial(path)
        add(f"tutorials/{path.stem}.md", _tutorial_page(path, run))
        for name, data in (run.figures if run else {}).items():
            add(f"tutorials/{path.stem}/{name}", data)
    return files


# ----------------------------------------------------------------------- links
_LINK = re.compile(r"(\]\()([^)\s]+)(\))")


def _repository_path(page_uri: str) -> str:
    """Where the page's markdown lives in the repository."""
    if page_uri in COPIED:
        return COPIED[page_uri]
    if page_uri.startswith("tutorials/"):
        return "docs/" + page_uri[:-3] + ".py"
    return "docs/" + page_uri


def _site_page(repo_path: str) -> str | None:
    for page, source in COPIED.items():
        if source == repo_path:
            return page
    if repo_path.startswith("docs/"):
        rest = repo_path[len("docs/") :]
        if rest.startswith("tutorials/") and rest.endswith(".py"):
            return rest[:-3] + ".md"
        return rest
    return None


def on_page_markdown(markdown, page, config, files, **kwargs):
    """Rewrite repository-relative links (as GitHub shows them) into links between site pages."""
    here_repo = posixpath.dirname(_repository_path(page.file.src_uri))
    here_site = posixpath.dirname(page.file.src_uri)

    def fix(m: re.Match) -> str:
        target = m.group(2)
        if re.match(r"^[a-z]+:", target) or target.startswith(("#", "/")):
            return m.group(0)
        path, _, anchor = target.partition("#")
        repo = posixpath.normpath(posixpath.join(here_repo, path))
        site = _site_page(repo)
        if site is None:
            return m.group(0)
        rel = posixpath.relpath(site, here_site or ".")
        return f"{m.group(1)}{rel}{'#' + anchor if anchor else ''}{m.group(3)}"

    return _LINK.sub(fix, markdown)


# ------------------------------------------------------------ docstring roles
#: Sphinx cross-reference roles as mkdocstrings leaves them in the HTML: ``:class:<code>~stgpao.x.Y</code>``.
_ROLE = re.compile(r":(?:class|func|meth|mod|data|attr|obj|exc|const):<code>(~?)([^<]+)</code>")


def on_page_content(html, page, config, files, **kwargs):
    """Turn the docstrings' Sphinx roles into links to the API pages (or plain code where there is none)."""
    here = page.url if page.url.endswith("/") else posixpath.dirname(page.url)  # the folder links start from
    pages = {mod: files.get_file_from_path(f"api/{mod}.md") for mod, _ in API_MODULES}

    def link(m: re.Match) -> str:
        short, target = m.group(1) == "~", m.group(2).strip().rstrip("()")
        label = target.rsplit(".", 1)[-1] if short else target
        parts = target.split(".")
        for k in range(len(parts), 0, -1):
            f = pages.get(".".join(parts[:k]))
            if f is not None:
                url = posixpath.relpath(f.url or ".", here or ".") + ("/" if f.url.endswith("/") else "")
                anchor = "" if k == len(parts) else f"#{target}"
                return f'<a href="{url}{anchor}"><code>{label}</code></a>'
        return f"<code>{label}</code>"

    return _ROLE.sub(link, html)
