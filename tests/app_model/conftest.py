"""tests/app_model runs without Qt: importing PySide6, shiboken6 or pyvistaqt raises.

A :data:`sys.meta_path` finder (:mod:`tests.app_model.qt_block`) is installed before any
test module here is imported, so a model module that reaches for Qt, even lazily, fails
its tests. ``make test-model`` runs
this folder in its own process with the pytest-qt plugin disabled (the plugin imports Qt
itself) and ``ATLASSEG_REQUIRE_NO_QT=1``, which makes a process with Qt already loaded an
error instead of a run without the block. In the whole suite (one process, Qt loaded by
the GUI tests) the model tests still run; only the proof that the block is active skips.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

from atlasseg.core.mesh import Label, LabelledMesh, LabelTable
from tests.app_model.qt_block import BLOCKER, qt_loaded

#: the pytest-qt plugin (loaded before any conftest unless ``-p no:pytest-qt``) imports Qt
#: when pytest configures: then this process has Qt and its GUI tests need it
_QT_WANTED = qt_loaded() or "pytestqt.plugin" in sys.modules
if not _QT_WANTED:
    sys.meta_path.insert(0, BLOCKER)
elif os.environ.get("ATLASSEG_REQUIRE_NO_QT"):
    raise RuntimeError(
        "Qt (or the pytest-qt plugin) was loaded before tests/app_model could block it: "
        "run them with -p no:pytest-qt, in a process of their own"
    )


@pytest.fixture
def grid_mesh() -> LabelledMesh:
    """A 9 x 9 vertex planar grid (81 points, 128 triangles) in 1-unit steps; x < 4 is
    label 1 ("left"), x >= 4 label 2 ("right")."""
    n = 9
    xs, ys = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float), indexing="ij")
    points = np.c_[xs.ravel(), ys.ravel(), np.zeros(n * n)]
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            faces += [(a, b, c), (a, c, d)]
    labels = np.where(points[:, 0] < 4, 1, 2).astype(np.int32)
    table = LabelTable((Label(1, "left", (200, 30, 30)), Label(2, "right", (30, 30, 200))))
    return LabelledMesh(points, np.array(faces, dtype=np.int64), labels, table)
