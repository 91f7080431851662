"""The import contracts of pyproject.toml hold, and they can fail; the package has no cycle.

``lint-imports`` (import-linter) checks the contracts on the real package, then on copies of
``core/`` and ``app/`` with one planted violation each: every copy must break the contract
that names it. The cycle check runs Tarjan's algorithm on grimp's module graph.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import ROOT

pytest.importorskip("importlinter", reason="import-linter not installed (pip install -e '.[test]')")

LINT = Path(sys.executable).with_name("lint-imports")
PYPROJECT = ROOT / "pyproject.toml"

CYCLES = r"""
import json, sys
import grimp

sys.setrecursionlimit(10000)
graph = grimp.build_graph("atlasseg", cache_dir=None)
mods = sorted(m for m in graph.modules
              if m.startswith(("atlasseg.core", "atlasseg.app")) or m == "atlasseg.__main__")
edges = {m: sorted(i for i in graph.find_modules_directly_imported_by(m) if i in mods) for m in mods}
index, low, stack, on, cycles = {}, {}, [], set(), []

def visit(v):
    index[v] = low[v] = len(index)
    stack.append(v)
    on.add(v)
    for w in edges[v]:
        if w not in index:
            visit(w)
            low[v] = min(low[v], low[w])
        elif w in on:
            low[v] = min(low[v], index[w])
    if low[v] == index[v]:
        comp = []
        while True:
            w = stack.pop()
            on.discard(w)
            comp.append(w)
            if w == v:
                break
        if len(comp) > 1 or v in edges[v]:
            cycles.append(sorted(comp))

for m in mods:
    if m not in index:
        visit(m)
print(json.dumps({"modules": len(mods), "cycles": cycles}))
"""


def _env(pythonpath: Path | None) -> dict[str, str]:
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    return env


def lint_imports(pythonpath: Path | None = None) -> subprocess.CompletedProcess:
    """Run lint-imports with the repo's contracts; ``pythonpath`` holds a copy of atlasseg."""
    return subprocess.run(
        [str(LINT), "--no-cache", str(PYPROJECT)],
        capture_output=True,
        encoding="utf-8",
        errors="replace",
        cwd=pythonpath or ROOT,
        env=_env(pythonpath),
        timeout=120,
    )


def import_cycles(pythonpath: Path | None = None) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CYCLES],
        capture_output=True,
        encoding="utf-8",
        errors="replace",
        cwd=pythonpath or ROOT,
        env=_env(pythonpath),
        timeout=120,
        check=True,
    )
    return json.loads(out.stdout)


@pytest.fixture
def package_copy(tmp_path):
    """A regular package ``atlasseg`` (core/ and app/ copied) found first on PYTHONPATH."""
    pkg = tmp_path / "atlasseg"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for sub in ("core", "app"):
        shutil.copytree(ROOT / sub, pkg / sub, ignore=ignore)
    (pkg / "__init__.py").write_text('"""copy of atlasseg for a planted import violation"""\n')
    return tmp_path


def plant(root: Path, module: str, line: str) -> None:
    path = root / Path(*module.split(".")).with_suffix(".py")
    path.write_text(path.read_text(encoding="utf-8") + f"\n{line}\n", encoding="utf-8")


def contract_lines(result: subprocess.CompletedProcess) -> dict[str, str]:
    """``{contract name: "KEPT" | "BROKEN"}`` from lint-imports' summary."""
    status = {}
    for line in result.stdout.splitlines():
        line = re.sub(r" \(\d+ ignored imports?(, \d+ warnings?)?\)$", "", line)
        for word in ("KEPT", "BROKEN"):
            if line.endswith(" " + word):
                status[line[: -len(word) - 1]] = word
    return status


@pytest.mark.slow
def test_contracts_hold_on_the_package():
    result = lint_imports()
    assert result.returncode == 0, result.stdout + result.stderr
    status = contract_lines(result)
    assert len(status) >= 5 and set(status.values()) == {"KEPT"}, result.stdout


def test_unchanged_copy_keeps_every_contract(package_copy):
    """The copy itself is clean, so the failures below come from the planted lines only."""
    result = lint_imports(package_copy)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "BROKEN" not in result.stdout


@pytest.mark.parametrize(
    ("plants", "contract"),
    [
        ([("core.mesh", "import PySide6.QtCore")], "atlasseg.core never imports Qt"),
        (
            [("core.runs.evaluate", "import atlasseg.app.viewport")],
            "atlasseg.core never imports Qt",
        ),
        ([("core.graph", "import atlasseg.core.io")], "core layers"),
        ([("core.io.ply", "from atlasseg.core.runs import pipeline")], "core layers"),
        ([("core.io.ply", "import atlasseg.core.volumes.reading")], "core layers"),
        (
            [("core.registration.rigid.icp", "from atlasseg.core.cli import main")],
            "the algorithms import no front end",
        ),
        (
            [("core.labels.paint", "import atlasseg.core.runs.render")],
            "the algorithms import no front end",
        ),
        (
            [("core.volumes.surface", "import atlasseg.core.runs.render")],
            "the algorithms import no front end",
        ),
        ([("core.landmarks.transfer", "import atlasseg.core.registration.elastic")], "core layers"),
        ([("core.runs.pipeline", "import atlasseg.core.cli.main")], "core layers"),
        ([("app.model.review", "from PySide6 import QtCore")], "the GUI's model"),
        ([("app.model.document", "import pyvistaqt")], "the GUI's model"),
        ([("app.model.export", "import atlasseg.app.viewport")], "the GUI's model"),
        (
            [
                ("core.labels.paint", "import atlasseg.core.labels.history"),
                ("core.labels.history", "import atlasseg.core.labels.paint"),
            ],
            "no import cycle",
        ),
    ],
    ids=[
        "core-qt",
        "core-app",
        "foundation-io",
        "io-runs",
        "io-volumes",
        "algorithm-cli",
        "algorithm-render",
        "volumes-runs",
        "landmarks-registration",
        "runs-cli",
        "review-qt",
        "document-pyvistaqt",
        "model-viewport",
        "sibling-cycle",
    ],
)
def test_planted_violation_is_caught(package_copy, plants, contract):
    for module, line in plants:
        plant(package_copy / "atlasseg", module, line)
    result = lint_imports(package_copy)
    assert result.returncode != 0, result.stdout
    broken = [name for name, word in contract_lines(result).items() if word == "BROKEN"]
    assert any(name.startswith(contract) for name in broken), result.stdout


def test_new_core_module_must_be_placed_in_a_layer(package_copy):
    (package_copy / "atlasseg" / "core" / "unplaced.py").write_text('"""not in any layer"""\n')
    result = lint_imports(package_copy)
    assert result.returncode != 0
    assert "unplaced" in result.stdout


@pytest.mark.slow
def test_no_import_cycle_in_the_package():
    found = import_cycles()
    assert found["modules"] > 40
    assert found["cycles"] == [], found["cycles"]


def test_cycle_check_finds_a_planted_cycle(package_copy):
    plant(package_copy / "atlasseg", "core.labels.paint", "import atlasseg.core.labels.history")
    plant(package_copy / "atlasseg", "core.labels.history", "import atlasseg.core.labels.paint")
    found = import_cycles(package_copy)
    assert ["atlasseg.core.labels.history", "atlasseg.core.labels.paint"] in found["cycles"]


def test_gui_model_imports_without_qt_at_run_time():
    """The static contract, checked by importing: the package ``__init__`` files run too."""
    code = (
        "import sys, pkgutil, importlib, atlasseg.app.model as m; "
        "[importlib.import_module(i.name) for i in pkgutil.iter_modules(m.__path__, m.__name__ + '.')]; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('PySide6', 'pyvistaqt', 'shiboken6', 'vtk', 'pyvista')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        encoding="utf-8",
        errors="replace",
        cwd=ROOT,
        env=_env(None),
        timeout=120,
        check=True,
    )
    assert out.stdout.strip() == "[]"


def test_tests_import_no_other_test_module():
    """Shared test code lives in tests/helpers.py (and tests/app/gui_helpers.py), not in a
    test module or a conftest: importing those runs their collection-time code twice."""
    import ast

    bad = []
    for path in sorted((ROOT / "tests").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = (
                [node.module or ""]
                if isinstance(node, ast.ImportFrom)
                else [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else []
            )
            for name in names:
                last = name.rsplit(".", 1)[-1]
                if name.startswith("tests.") and (last.startswith("test_") or last == "conftest"):
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {name}")
    assert bad == [], "\n".join(bad)
