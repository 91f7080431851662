"""The tree as the docs describe it: every package is in docs/ARCHITECTURE.md, every module
and function stays small, and every cross-reference in a docstring or doc names a module (and
attribute) that exists.

All checks are static (ast on the source files): nothing is imported, so the GUI modules are
checked without Qt.
"""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path

import pytest

from tests.helpers import ROOT

#: top-level folders that are parts of the atlasseg package
PACKAGE_DIRS = ("core", "app", "resources")
#: where references are looked for
SCANNED = ("core", "app", "benchmarks", "scripts", "tests")
DOCS = ("README.md", "DEVELOPERS.md", "docs/ARCHITECTURE.md")

#: a dotted reference: atlasseg.core.x.y, or core.x.y / app.x.y inside :role:`...` or ``...``
FULL_REF = re.compile(r"\batlasseg(?:\.[A-Za-z_][A-Za-z0-9_]*)+")
ROLE_REF = re.compile(r":(?:mod|func|class|meth|attr|data|obj):`~?((?:core|app)(?:\.[A-Za-z_]\w*)+)`")
LITERAL_REF = re.compile(r"``((?:core|app)\.[a-z_]\w*(?:\.[A-Za-z_]\w*)*)``")

#: largest module and function sizes in core/ (lines of code, docstrings and comments excluded)
MAX_MODULE_LINES = 600
MAX_FUNCTION_CODE_LINES = 60


def package_dirs() -> list[str]:
    """Dotted names of every package (folder with __init__.py) of atlasseg.core and .app."""
    out = []
    for top in ("core", "app"):
        for init in sorted((ROOT / top).rglob("__init__.py")):
            rel = init.parent.relative_to(ROOT)
            out.append("atlasseg." + ".".join(rel.parts))
    return out


def module_file(dotted: str) -> Path | None:
    """The source file of the module ``dotted`` (atlasseg.x.y), or None."""
    parts = dotted.split(".")[1:]
    if not parts:
        return ROOT / "__main__.py"
    base = ROOT.joinpath(*parts)
    if (base / "__init__.py").is_file():
        return base / "__init__.py"
    if base.with_suffix(".py").is_file():
        return base.with_suffix(".py")
    return None


def _targets(node):
    """Names bound by an assignment target."""
    if isinstance(node, ast.Name):
        yield node.id
    elif isinstance(node, (ast.Tuple, ast.List)):
        for elt in node.elts:
            yield from _targets(elt)


def _self_attributes(func: ast.FunctionDef):
    """``x`` of every ``self.x = ...`` in a method."""
    for sub in ast.walk(func):
        if (
            isinstance(sub, ast.Attribute)
            and isinstance(sub.ctx, ast.Store)
            and isinstance(sub.value, ast.Name)
            and sub.value.id == "self"
        ):
            yield sub.attr


def _bound(node, prefix: str) -> list[str]:
    """Names one statement of a module or class body binds (``Class.x`` inside a class)."""
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        out = [prefix + node.name]
        if prefix and node.name == "__init__":
            out += [prefix + a for a in _self_attributes(node)]
        return out
    if isinstance(node, ast.Assign):
        return [prefix + n for t in node.targets for n in _targets(t)]
    if isinstance(node, ast.AnnAssign):
        return [prefix + n for n in _targets(node.target)]
    if isinstance(node, (ast.Import, ast.ImportFrom)) and not prefix:
        return [(a.asname or a.name).split(".")[0] for a in node.names]
    return []


def _visit(body, prefix: str, names: set[str]) -> None:
    for node in body:
        names.update(_bound(node, prefix))
        if isinstance(node, ast.ClassDef):
            _visit(node.body, prefix + node.name + ".", names)
        elif isinstance(node, (ast.If, ast.Try)) and not prefix:
            _visit(node.body, prefix, names)
            for h in getattr(node, "handlers", []):
                _visit(h.body, prefix, names)
            _visit(getattr(node, "orelse", []), prefix, names)


@cache
def defined_names(path: Path) -> frozenset[str]:
    """Names a module defines or imports at top level, plus ``Class.attr`` for class bodies."""
    names: set[str] = set()
    _visit(ast.parse(path.read_text(encoding="utf-8")).body, "", names)
    return frozenset(names)


@cache
def imported_from(path: Path) -> dict[str, str]:
    """Name -> the module it is imported from, for a module's top-level ``from x import y``."""
    out = {}
    for node in ast.parse(path.read_text(encoding="utf-8")).body:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                out[a.asname or a.name] = f"{node.module}.{a.name}"
    return out


def resolves(ref: str) -> bool:
    """True when ``ref`` (atlasseg.pkg.module[.attr[.attr]]) names something that exists;
    a name a module imports (a package's re-export) is followed to where it is defined."""
    parts = ref.split(".")
    for cut in range(len(parts), 0, -1):
        path = module_file(".".join(parts[:cut]))
        if path is None:
            continue
        rest = parts[cut:]
        if not rest:
            return True
        names = defined_names(path)
        if (len(rest) == 1 and rest[0] in names) or ".".join(rest[:2]) in names:
            return True
        source = imported_from(path).get(rest[0])
        if source and source.startswith("atlasseg.") and source != ref:
            return resolves(".".join([source, *rest[1:]]))
        return False
    return False


def references(text: str) -> set[str]:
    refs = {m.group(0).rstrip(".") for m in FULL_REF.finditer(text)}
    refs |= {"atlasseg." + m.group(1) for m in ROLE_REF.finditer(text)}
    refs |= {"atlasseg." + m.group(1) for m in LITERAL_REF.finditer(text)}
    # a file name (atlasseg.core.x.py) or a distribution name is not a module reference
    return {r for r in refs if not r.endswith((".py", ".toml", ".md"))}


def docstrings_and_comments(path: Path) -> str:
    """The docstrings and comments of a Python file (where cross-references are written)."""
    src = path.read_text(encoding="utf-8")
    out = [line.split("#", 1)[1] for line in src.splitlines() if "#" in line]
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                out.append(doc)
    return "\n".join(out)


@pytest.mark.slow
def test_every_cross_reference_names_a_module_that_exists():
    bad = []
    files = [p for top in SCANNED for p in sorted((ROOT / top).rglob("*.py")) if p != Path(__file__).resolve()]
    for path in files:
        for ref in sorted(references(docstrings_and_comments(path))):
            if not resolves(ref):
                bad.append(f"{path.relative_to(ROOT)}: {ref}")
    for doc in DOCS:
        for ref in sorted(references((ROOT / doc).read_text(encoding="utf-8"))):
            if not resolves(ref):
                bad.append(f"{doc}: {ref}")
    assert bad == [], "references to modules or names that do not exist:\n" + "\n".join(bad)


def test_the_reference_check_catches_a_stale_path():
    """The check above can fail: old flat paths and a missing attribute are reported."""
    text = (
        "See :func:`core.pipeline.iter_segment`, ``core.rigid.register_rigid`` and "
        "atlasseg.core.labels.transfer.no_such_function."
    )
    refs = references(text)
    assert refs == {
        "atlasseg.core.pipeline.iter_segment",
        "atlasseg.core.rigid.register_rigid",
        "atlasseg.core.labels.transfer.no_such_function",
    }
    assert not any(resolves(r) for r in refs)
    assert resolves("atlasseg.core.runs.pipeline.iter_segment")
    assert resolves("atlasseg.core.labels.transfer")


def test_architecture_page_lists_every_package():
    """docs/ARCHITECTURE.md names each package of core/ and app/, and no package that is gone."""
    page = (ROOT / "docs" / "ARCHITECTURE.md").read_text(encoding="utf-8")
    listed = set(re.findall(r"`((?:core|app)(?:/[a-z_]+)*)/`", page))
    actual = {"/".join(p.split(".")[1:]) for p in package_dirs()}
    assert actual - listed == set(), f"packages missing from docs/ARCHITECTURE.md: {sorted(actual - listed)}"
    assert listed - actual == set(), f"docs/ARCHITECTURE.md lists packages that do not exist: {sorted(listed - actual)}"


def test_every_package_is_installed():
    """pyproject's package list holds every package folder (a wheel would miss the others)."""
    text = (ROOT / "pyproject.toml").read_text(encoding="utf-8")
    for pkg in package_dirs():
        assert f'"{pkg}"' in text, f"{pkg} is not in [tool.setuptools] packages"


def code_lines(node: ast.AST, lines: list[str]) -> int:
    """Lines of code of a function: its body without the docstring, blank and comment lines."""
    body = node.body
    if (
        body
        and isinstance(body[0], ast.Expr)
        and isinstance(getattr(body[0], "value", None), ast.Constant)
        and isinstance(body[0].value.value, str)
    ):
        body = body[1:]
    if not body:
        return 0
    start, end = body[0].lineno, max(getattr(n, "end_lineno", n.lineno) for n in body)
    doc_lines = set()
    for sub in ast.walk(node):
        if (
            isinstance(sub, ast.Expr)
            and isinstance(getattr(sub, "value", None), ast.Constant)
            and isinstance(sub.value.value, str)
        ):
            doc_lines.update(range(sub.lineno, sub.end_lineno + 1))
    return sum(
        1
        for i in range(start, end + 1)
        if i not in doc_lines and lines[i - 1].strip() and not lines[i - 1].strip().startswith("#")
    )


def core_files() -> list[Path]:
    return sorted((ROOT / "core").rglob("*.py"))


@pytest.mark.parametrize("path", core_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_core_module_and_functions_stay_small(path):
    lines = path.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= MAX_MODULE_LINES + 50, f"{len(lines)} lines"
    long = []
    for node in ast.walk(ast.parse("\n".join(lines))):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            n = code_lines(node, lines)
            if n > MAX_FUNCTION_CODE_LINES:
                long.append(f"{node.name} ({n} lines of code, line {node.lineno})")
    assert long == [], "functions over 60 lines of code: " + ", ".join(long)
