"""The package's import structure and function sizes, read from the source with ``ast``.

Used by ``test_architecture.py``; run as a script (``python tests/architecture.py``) it prints the
numbers: import circles, imports that run back up (to a package face or a higher layer), private names
imported across modules, the longest function and the widest signature.

Every ``import`` statement counts, at module level or inside a function: a deferred import is still a
dependency of the design.  ``if TYPE_CHECKING:`` imports are ignored (they never run).
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import csr_array
from scipy.sparse.csgraph import connected_components

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "src"
PACKAGE = "stgpao"

# The pipeline's floors, from the bottom (0) up: a module may import its own floor or lower ones.
# A name resolves to the longest prefix listed here.  From the design: linalg/checks/blas under
# atmosphere/geometry, under kernels/wfs/dm, under covariance, projection, posterior, the S-GP baseline and
# sampling, the system, then the floors that read telemetry, fit, build banks and run experiments, the CLI on top.
LAYERS: dict[str, int] = {
    "stgpao.version": 0,
    "stgpao.blas": 0,
    "stgpao.checks": 0,
    "stgpao.linalg": 0,
    "stgpao.lags": 0,
    "stgpao.resources": 0,
    "stgpao.files": 0,
    "stgpao.atmosphere": 1,
    "stgpao.geometry": 1,
    "stgpao.wfs": 2,
    "stgpao.dm": 2,
    "stgpao.kernels": 2,
    "stgpao.registration": 3,
    "stgpao.covariance": 3,
    "stgpao.projection": 4,
    "stgpao.posterior": 5,
    "stgpao.baseline": 6,
    "stgpao.simulate": 6,
    "stgpao.sampling": 6,
    "stgpao.controllers": 7,
    "stgpao.system": 7,
    "stgpao.design": 8,
    "stgpao.config": 8,
    "stgpao.expected": 8,
    "stgpao.system_match": 8,
    "stgpao.plotting": 8,
    "stgpao.telemetry": 9,
    "stgpao.endtoend": 9,
    "stgpao.estimation": 10,
    "stgpao.bank": 10,
    "stgpao.bank.grid": 10,
    "stgpao.bank.store": 10,
    "stgpao.bank.build": 10,
    "stgpao.bank.select": 10,
    "stgpao.controller_file": 10,
    "stgpao.experiments": 11,
    "stgpao.cli": 12,
    "stgpao": 13,  # the package face: nothing inside imports it
}


@dataclass
class Function:
    module: str
    name: str
    line: int
    length: int  # lines, decorators excluded
    n_params: int  # self/cls excluded, *args/**kwargs counted


@dataclass
class Structure:
    modules: dict[str, Path]
    edges: set[tuple[str, str]] = field(default_factory=set)
    private_imports: list[tuple[str, str, str]] = field(default_factory=list)  # (importer, source, name)
    functions: list[Function] = field(default_factory=list)

    def cycles(self) -> list[list[str]]:
        """The import circles: the strongly connected groups of more than one module, sorted."""
        names = sorted(self.modules)
        index = {n: i for i, n in enumerate(names)}
        rows = [index[a] for a, b in self.edges]
        cols = [index[b] for a, b in self.edges]
        graph = csr_array((np.ones(len(rows)), (rows, cols)), shape=(len(names), len(names)))
        _, labels = connected_components(graph, directed=True, connection="strong")
        groups: dict[int, list[str]] = {}
        for n, lab in zip(names, labels):
            groups.setdefault(int(lab), []).append(n)
        return sorted(g for g in groups.values() if len(g) > 1)

    def faces(self) -> set[str]:
        """Packages whose ``__init__`` imports from inside the package (a face that re-exports)."""
        return {
            b for b, p in self.modules.items() if is_package(p) and any(x == b and y.startswith(b + ".") for x, y in self.edges)
        }

    def upward(self) -> list[tuple[str, str]]:
        """Imports that run back up: to a package face above the importer, or to a higher floor."""
        faces = self.faces()
        out = []
        floors = {m: layer(m) for m in self.modules if m not in self.unplaced()}
        for a, b in sorted(self.edges):
            if (b in faces and a.startswith(b + ".")) or (a in floors and b in floors and floors[a] < floors[b]):
                out.append((a, b))
        return out

    def unplaced(self) -> list[str]:
        """Modules with no floor in :data:`LAYERS`."""
        out = []
        for m in sorted(self.modules):
            try:
                layer(m)
            except KeyError:
                out.append(m)
        return out

    def circles_below_faces(self) -> list[list[str]]:
        """The circles left when the imports of package faces from inside are taken away."""
        faces = self.faces()
        rest = Structure(self.modules, {(a, b) for a, b in self.edges if not (b in faces and a.startswith(b + "."))})
        return rest.cycles()

    def longest(self) -> Function:
        return max(self.functions, key=lambda f: f.length)

    def widest(self) -> Function:
        return max(self.functions, key=lambda f: f.n_params)


def is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def layer(module: str) -> int:
    """The floor of a module (KeyError for a module missing from :data:`LAYERS`)."""
    if module == PACKAGE:
        return LAYERS[PACKAGE]
    parts = module.split(".")
    for k in range(len(parts), 1, -1):
        key = ".".join(parts[:k])
        if key in LAYERS:
            return LAYERS[key]
    raise KeyError(f"{module} has no floor in tests/architecture.py LAYERS: add it")


def find_modules(src: Path = SRC, package: str = PACKAGE) -> dict[str, Path]:
    out = {}
    for path in sorted((src / package).rglob("*.py")):
        rel = path.relative_to(src).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(module: str, path: Path, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".") if is_package(path) else module.split(".")[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _type_checking_nodes(tree: ast.AST) -> set[int]:
    skip: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If):
            t = node.test
            name = t.id if isinstance(t, ast.Name) else t.attr if isinstance(t, ast.Attribute) else ""
            if name == "TYPE_CHECKING":
                for sub in node.body:
                    skip.update(id(n) for n in ast.walk(sub))
    return skip


def _functions(module: str, tree: ast.AST) -> list[Function]:
    out = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            a = node.args
            params = [p.arg for p in a.posonlyargs + a.args + a.kwonlyargs]
            if params and params[0] in ("self", "cls"):
                params = params[1:]
            n = len(params) + (a.vararg is not None) + (a.kwarg is not None)
            length = (node.end_lineno or node.lineno) - node.lineno + 1
            out.append(Function(module, node.name, node.lineno, length, n))
    return out


def analyse(src: Path = SRC, package: str = PACKAGE) -> Structure:
    modules = find_modules(src, package)
    s = Structure(modules)
    for module, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        skip = _type_checking_nodes(tree)
        s.functions.extend(_functions(module, tree))
        for node in ast.walk(tree):
            if id(node) in skip:
                continue
            if isinstance(node, ast.Import):
                for alias in node.names:
                    target = _longest_known(alias.name, modules)
                    if target and target != module:
                        s.edges.add((module, target))
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(module, path, node)
                if not (base == package or base.startswith(package + ".")):
                    continue
                for alias in node.names:
                    sub = f"{base}.{alias.name}"
                    if sub in modules:  # `from . import submodule`
                        target = sub
                    else:
                        target = base if base in modules else None  # None: a module that does not exist (yet)
                        if alias.name.startswith("_") and not alias.name.startswith("__"):
                            s.private_imports.append((module, target or base, alias.name))
                    if target and target != module:
                        s.edges.add((module, target))
    return s


def _longest_known(name: str, modules: dict[str, Path]) -> str | None:
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        key = ".".join(parts[:k])
        if key in modules:
            return key
    return None


def private_imports_in(paths: list[Path], package: str = PACKAGE) -> list[tuple[str, str, str]]:
    """Private names (``_x``) that files outside the package (tests) import from it."""
    out = []
    for path in paths:
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith(package):
                for alias in node.names:
                    if alias.name.startswith("_") and not alias.name.startswith("__"):
                        out.append((path.name, node.module or "", alias.name))
    return out


def report(s: Structure) -> str:
    lines = []
    cyc = s.cycles()
    lines.append(f"modules: {len(s.modules)}, imports between them: {len(s.edges)}")
    if s.unplaced():
        lines.append(f"modules with no floor in LAYERS (add them): {s.unplaced()}")
    lines.append(f"import circles (strongly connected groups of modules): {len(cyc)}")
    lines += [f"  {len(g)} modules: {' <-> '.join(g)}" for g in cyc]
    below = s.circles_below_faces()
    lines.append(f"circles without the imports of package faces: {len(below)}")
    lines += [f"  {' <-> '.join(g)}" for g in below]
    up = s.upward()
    lines.append(f"imports that run back up: {len(up)}")
    lines += [f"  {a} -> {b}" for a, b in up]
    lines.append(f"private names imported across modules (src): {len(s.private_imports)}")
    lines += [f"  {a} <- {b}.{n}" for a, b, n in s.private_imports]
    tests = private_imports_in(sorted((ROOT / "tests").glob("*.py")))
    lines.append(f"private names imported by tests: {len(tests)}")
    lines += [f"  {a} <- {b}.{n}" for a, b, n in tests]
    f = s.longest()
    lines.append(f"longest function: {f.module}.{f.name} ({f.length} lines)")
    w = s.widest()
    lines.append(f"widest signature: {w.module}.{w.name} ({w.n_params} parameters)")
    over = sorted((x for x in s.functions if x.length > 100), key=lambda x: -x.length)
    lines.append(f"functions over 100 lines: {len(over)}")
    lines += [f"  {x.module}.{x.name}: {x.length}" for x in over]
    wide = sorted((x for x in s.functions if x.n_params > 10), key=lambda x: -x.n_params)
    lines.append(f"functions with more than 10 parameters: {len(wide)}")
    lines += [f"  {x.module}.{x.name}: {x.n_params}" for x in wide]
    return "\n".join(lines)


if __name__ == "__main__":
    print(report(analyse()))
    sys.exit(0)
