"""Shared fixtures: small real meshes derived from ../shared/data, seeded randomness."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ATLASSEG_SHARED", ROOT.parent / "shared")) / "data"
PARTS_DIR = SHARED / "bodyparts3d-skull"
YAHOO_DIR = SHARED / "yahoo-skull"
RESOURCES = ROOT / "resources"

os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")


def pytest_configure(config):
    os.environ.setdefault("QT_QPA_PLATFORM", "xcb" if os.environ.get("DISPLAY") else "offscreen")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def parts_dir():
    if not PARTS_DIR.exists():
        pytest.skip(f"shared data not found at {PARTS_DIR}")
    return PARTS_DIR


@pytest.fixture(scope="session")
def yahoo_dir():
    if not YAHOO_DIR.exists():
        pytest.skip(f"shared data not found at {YAHOO_DIR}")
    return YAHOO_DIR


@pytest.fixture(scope="session")
def default_atlas_path():
    path = RESOURCES / "skull_atlas.vtp"
    assert path.exists(), "resources/skull_atlas.vtp missing: run make resources"
    return path


@pytest.fixture(scope="session")
def sample_patient_path():
    path = RESOURCES / "sample_patient.vtp"
    assert path.exists(), "resources/sample_patient.vtp missing: run make resources"
    return path


@pytest.fixture(scope="session")
def small_atlas():
    """A ~6k-vertex labelled skull atlas derived from the bundled default (session cache)."""
    from atlasseg.core.io import read_mesh
    from tests.helpers import decimated_atlas

    return decimated_atlas(read_mesh(RESOURCES / "skull_atlas.vtp", require_labels=True), 6000)
