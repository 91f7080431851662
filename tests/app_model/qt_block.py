"""The Qt block of tests/app_model: a meta-path finder refusing PySide6, shiboken6, pyvistaqt.

``conftest.py`` installs :data:`BLOCKER`; ``test_qt_blocked.py`` checks that it is active.
"""

from __future__ import annotations

import sys

BLOCKED = ("PySide6", "shiboken6", "pyvistaqt")


class QtBlocker:
    """Meta-path finder refusing the Qt bindings (and pyvistaqt) by top-level name."""

    def find_spec(self, fullname, path=None, target=None):
        if fullname.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"{fullname} is blocked: tests/app_model runs without Qt")
        return None


def qt_loaded() -> list[str]:
    """The blocked modules already imported in this process."""
    return sorted(m for m in sys.modules if m.split(".")[0] in BLOCKED)


BLOCKER = QtBlocker()
