"""The Qt block of tests/app_model is active, and the whole model imports under it."""

from __future__ import annotations

import importlib
import os
import pkgutil
import sys

import pytest

from tests.app_model.qt_block import BLOCKED, BLOCKER, qt_loaded


def _require_block():
    if BLOCKER not in sys.meta_path:
        if os.environ.get("ATLASSEG_REQUIRE_NO_QT"):
            pytest.fail("the Qt block is not installed although ATLASSEG_REQUIRE_NO_QT is set")
        pytest.skip("Qt already loaded in this process (GUI tests): `make test-model` runs this without Qt")


@pytest.mark.parametrize("name", BLOCKED + ("PySide6.QtCore",))
def test_qt_cannot_be_imported(name):
    _require_block()
    with pytest.raises(ImportError, match="blocked"):
        importlib.import_module(name)
    assert name not in sys.modules


def test_every_model_module_imports_without_qt():
    _require_block()
    import atlasseg.app.model as model

    names = [m.name for m in pkgutil.iter_modules(model.__path__, model.__name__ + ".")]
    assert {
        "atlasseg.app.model.document",
        "atlasseg.app.model.landmarks",
        "atlasseg.app.model.review",
        "atlasseg.app.model.export",
        "atlasseg.app.model.units",
    } <= set(names)
    for name in names:
        importlib.import_module(name)
    assert qt_loaded() == []


def test_a_qt_module_of_the_app_fails_under_the_block():
    """The block is what the model tests rely on: the Qt side of the app cannot load here."""
    _require_block()
    sys.modules.pop("atlasseg.app.landmarks", None)
    with pytest.raises(ImportError, match="blocked"):
        importlib.import_module("atlasseg.app.landmarks")
    sys.modules.pop("atlasseg.app.landmarks", None)
