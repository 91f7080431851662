"""Shared fixtures: real meshes from the repo (resources/, tests/data/), seeded randomness.

Tests that need ``../shared/data`` (or ``$ATLASSEG_SHARED/data``) are marked ``shared_data``,
by hand or by using one of the fixtures ``shared_parts_dir`` / ``yahoo_dir``; without the data
they skip with a reason naming it, and the end of the run lists every skip reason by count.
"""

from __future__ import annotations

import os
from collections import Counter

import numpy as np
import pytest

from tests.helpers import (  # noqa: F401 - re-exported for tests not yet moved to helpers
    DATA,
    MOUSE_DIR,
    PARTS_DIR,
    RESOURCES,
    ROOT,
    SHARED,
    YAHOO_DIR,
)

os.environ.setdefault("PYVISTA_OFF_SCREEN", "true")

#: fixtures that need the shared data; a test using one is marked shared_data
SHARED_FIXTURES = {"parts_dir": PARTS_DIR, "shared_parts_dir": PARTS_DIR, "yahoo_dir": YAHOO_DIR}


def pytest_configure(config):
    os.environ.setdefault("QT_QPA_PLATFORM", "xcb" if os.environ.get("DISPLAY") else "offscreen")


@pytest.hookimpl(tryfirst=True)  # before -m selects on the markers added here
def pytest_collection_modifyitems(config, items):
    for item in items:
        needs = [SHARED_FIXTURES[f] for f in getattr(item, "fixturenames", ()) if f in SHARED_FIXTURES]
        if needs and item.get_closest_marker("shared_data") is None:
            item.add_marker(pytest.mark.shared_data)
        marker = item.get_closest_marker("shared_data")
        if marker is None:
            continue
        wanted = needs + [SHARED / str(a) for a in marker.args] or [SHARED]
        missing = [p for p in wanted if not p.exists()]
        if missing:
            item.add_marker(pytest.mark.skip(reason=f"shared_data: {missing[0]} not found (set ATLASSEG_SHARED)"))


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """After the run: how many tests were skipped, and why (no silent skips)."""
    skipped = terminalreporter.stats.get("skipped", [])
    if not skipped:
        return
    reasons = Counter()
    for rep in skipped:
        longrepr = rep.longrepr
        reason = longrepr[2] if isinstance(longrepr, tuple) and len(longrepr) == 3 else str(longrepr)
        reasons[reason.removeprefix("Skipped: ")] += 1
    terminalreporter.section(f"{len(skipped)} skipped, by reason")
    for reason, count in reasons.most_common():
        terminalreporter.line(f"{count:5d}  {reason}")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="session")
def bones_dir():
    """tests/data/bodyparts3d: four small real BodyParts3D bones (nasal, lacrimal) and the
    full parts.csv, in the repo. Tests needing the other 47 parts use ``parts_dir``."""
    path = DATA / "bodyparts3d"
    assert (path / "FMA53647.stl").exists(), f"{path} is incomplete"
    return path


@pytest.fixture(scope="session")
def parts_dir():
    """All 51 BodyParts3D parts in ../shared/data (a test using it is marked shared_data)."""
    return PARTS_DIR


@pytest.fixture(scope="session")
def shared_parts_dir():
    """Same as ``parts_dir``."""
    return PARTS_DIR


@pytest.fixture(scope="session")
def yahoo_dir():
    """The Yahoo skull OBJs in ../shared/data (the test is marked shared_data)."""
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
def bundled_atlas():
    """The bundled default atlas (~60k vertices, 24 labels, mm), read once per session."""
    from tests.helpers import bundled_atlas as read

    return read()


@pytest.fixture(scope="session")
def small_atlas(bundled_atlas):
    """A ~6k-vertex labelled skull atlas derived from the bundled default (session cache)."""
    from tests.helpers import decimated_atlas

    return decimated_atlas(bundled_atlas, 6000)


@pytest.fixture(scope="session")
def atlas_skull(bundled_atlas):
    """``(points, is_mandible)``: ~13k vertices of the bundled atlas's cranium and mandible
    (mm); the in-repo stand-in for a skull built from BodyParts3D parts."""
    from tests.helpers import skull_points

    return skull_points(bundled_atlas)


@pytest.fixture(scope="session")
def sample_skull(sample_patient_path):
    """~8k vertices of the sample patient: the Yahoo skull as published (arbitrary units and
    pose), the in-repo stand-in for ``yahoo_dir / "skull.obj"``."""
    from atlasseg.core.io import read_mesh

    p = read_mesh(sample_patient_path).points
    return p[np.random.default_rng(3).choice(len(p), min(8000, len(p)), replace=False)]


@pytest.fixture(scope="session")
def transfer_bones(bundled_atlas):
    """``(atlas_points, atlas_labels, patient_points, patient_faces, truth)``: five bones of
    the bundled atlas (``helpers.TRANSFER_BONES``, labels 1..5), each decimated on its own as
    the atlas, at full resolution and jittered as the patient; the in-repo stand-in for
    test_transfer's BodyParts3D parts (``atlas_and_patient``)."""
    from tests.helpers import transfer_bones as build

    return build(bundled_atlas)


@pytest.fixture(scope="session")
def sample_segmented(bundled_atlas, sample_patient_path):
    """The SegmentResult of the bundled atlas on the sample patient with the default
    parameters (a real run, once per session; tests only read it)."""
    from atlasseg.core.io import read_mesh
    from atlasseg.core.runs.pipeline import segment

    return segment(bundled_atlas, read_mesh(sample_patient_path))


@pytest.fixture(scope="session")
def sample_pair(sample_patient_path):
    """``(low, high)``: two meshings of the same skull, the in-repo stand-in for the Yahoo
    skull's low- and full-resolution OBJs. ``high`` is the sample patient (bit-identical to
    ``yahoo-skull/skull.obj``), ``low`` its quadric decimation to ~5k vertices (the low-
    resolution OBJ has 5154), whose vertices do not coincide with ``high``'s."""
    from atlasseg.core.io import read_mesh
    from atlasseg.core.mesh import LabelledMesh
    from tests.helpers import decimated_atlas

    high = read_mesh(sample_patient_path)
    low = decimated_atlas(high, 5154)
    return LabelledMesh(low.points, low.faces, has_labels=False), high
