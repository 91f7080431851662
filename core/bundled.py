"""The data bundled with atlasseg (package data ``atlasseg.resources``).

Everything is found through :mod:`importlib.resources`, so a wheel installed anywhere finds
the default atlas, the sample patient, the icons and the help text. ``default`` names the
bundled atlas wherever an atlas path is taken.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

#: The word that stands for the bundled atlas on every command line and in the GUI.
DEFAULT_NAME = "default"


def resource_path(name: str) -> Path:
    """Absolute path of a bundled file, e.g. ``resource_path("icons/app.svg")``."""
    root = resources.files("atlasseg.resources")
    return Path(str(root.joinpath(*name.split("/"))))


def default_atlas() -> Path:
    """The bundled labelled skull atlas (``skull_atlas.vtp``, with its ``.ctbl`` beside it)."""
    return resource_path("skull_atlas.vtp")


def sample_patient() -> Path:
    """The bundled sample patient (an unlabelled skull in its own units and pose)."""
    return resource_path("sample_patient.vtp")


def resolve_atlas(path: str | os.PathLike) -> Path:
    """``default`` becomes the bundled atlas; any other path is returned unchanged."""
    return default_atlas() if str(path) == DEFAULT_NAME else Path(path)
