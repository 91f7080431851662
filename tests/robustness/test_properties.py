"""Property-based tests (hypothesis): the readers never crash on random bytes or mutated
files, and fields.check_fields accepts exactly the values inside a field's metadata.

Deterministic (``derandomize=True``, no example database), so a failure reproduces.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from atlasseg.core.errors import AtlassegError, ConfigError
from atlasseg.core.fields import check_fields, param_field
from atlasseg.core.io import read_color_table, read_mesh
from atlasseg.core.io.markups import LandmarkSet, read_landmarks
from atlasseg.core.mesh import LabelledMesh, name_problem
from tests.robustness.corpus import MESH_FORMATS, _write_base, base_mesh

SETTINGS = settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=25,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
#: what a file of each format starts with, so random bytes get past the magic check
MAGIC = {
    ".stl": b"solid x\nfacet normal 0 0 0\n",
    ".ply": b"ply\nformat ascii 1.0\n",
    ".obj": b"v ",
    ".off": b"OFF\n",
    ".vtk": b"# vtk DataFile Version 5.1\nx\nASCII\nDATASET POLYDATA\n",
    ".vtp": b'<?xml version="1.0"?>\n<VTKFile type="PolyData">',
}
_BASES: dict[str, bytes] = {}


def _base_bytes(ext: str) -> bytes:
    if ext not in _BASES:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"base{ext}"
            _write_base(base_mesh(), path)
            _BASES[ext] = path.read_bytes()
    return _BASES[ext]


def _read_or_refuse(path: Path) -> None:
    """read_mesh gives a valid mesh or an AtlassegError with one line naming the file."""
    try:
        mesh = read_mesh(path)
    except AtlassegError as exc:
        text = str(exc)
        assert "\n" not in text and str(path.name) in text, text
        return
    assert isinstance(mesh, LabelledMesh)
    assert np.isfinite(mesh.points).all() and np.abs(mesh.points).max() <= 1e15
    assert mesh.faces.min() >= 0 and mesh.faces.max() < mesh.n_points
    for lab in mesh.table:
        assert name_problem(lab.name) is None


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("ext", MESH_FORMATS)
@SETTINGS
@given(tail=st.binary(max_size=400))
def test_random_bytes_never_crash_a_mesh_reader(tmp_path, ext, tail):
    path = tmp_path / f"r{ext}"
    path.write_bytes(MAGIC[ext] + tail)
    _read_or_refuse(path)


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("ext", MESH_FORMATS)
@SETTINGS
@given(data=st.data())
def test_mutated_valid_files_never_crash_a_mesh_reader(tmp_path, ext, data):
    """Cuts, bit flips and overwritten runs of a valid file: a mesh or one refusal line."""
    raw = bytearray(_base_bytes(ext))
    kind = data.draw(st.sampled_from(["cut", "flip", "overwrite"]))
    if kind == "cut":
        raw = raw[: data.draw(st.integers(1, len(raw) - 1))]
    elif kind == "flip":
        for pos in data.draw(st.lists(st.integers(0, len(raw) - 1), min_size=1, max_size=8)):
            raw[pos] ^= 1 << data.draw(st.integers(0, 7))
    else:
        pos = data.draw(st.integers(0, len(raw) - 1))
        chunk = data.draw(st.binary(min_size=1, max_size=32))
        raw[pos : pos + len(chunk)] = chunk
    path = tmp_path / f"m{ext}"
    path.write_bytes(bytes(raw))
    _read_or_refuse(path)


@SETTINGS
@given(text=st.text(max_size=300))
def test_random_colour_tables_give_a_table_or_one_line(tmp_path, text):
    path = tmp_path / "t.ctbl"
    try:
        path.write_text("0 Background 0 0 0 0\n" + text, encoding="utf-8")
    except UnicodeEncodeError:  # a lone surrogate: not text a file can hold
        return
    try:
        table = read_color_table(path)
    except AtlassegError as exc:
        assert "\n" not in str(exc) and "t.ctbl" in str(exc)
        return
    for lab in table:
        assert name_problem(lab.name) is None and 0 < lab.id < 2**31


@SETTINGS
@given(label=st.text(max_size=300), x=st.floats(allow_nan=True, allow_infinity=True))
def test_landmark_csv_gives_landmarks_or_one_line(tmp_path, label, x):
    import csv
    import io

    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([label, repr(x), "0", "0"])
    path = tmp_path / "l.csv"
    try:
        path.write_text(buf.getvalue(), encoding="utf-8")
    except UnicodeEncodeError:  # a lone surrogate: not text a file can hold
        return
    try:
        lms = read_landmarks(path)
    except AtlassegError as exc:
        assert "\n" not in str(exc) and "l.csv" in str(exc)
        return
    assert isinstance(lms, LandmarkSet) and np.isfinite(lms.points).all()
    assert all(name_problem(name) is None for name in lms.labels)


# ---------------------------------------------------------------------------------------
# fields.check_fields
# ---------------------------------------------------------------------------------------
@dataclass
class _Section:
    count: int = param_field(5, "how many", "points", range=(1, 100))
    scale: float = param_field(0.5, "how far", "mm", range=(0.0, None))
    ratios: tuple[float, ...] = param_field((0.5,), "fractions", range=(0.0, 1.0))
    levels: tuple[int, ...] = param_field((1, 2), "levels", range=(1, 8))
    mode: str = param_field("fast", "how", choices=("fast", "exact"))
    limit: float | None = param_field(None, "optional cap", "mm", range=(0.0, 10.0))
    note: str = param_field("", "free text")


_ANY = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=6),
    st.lists(st.one_of(st.integers(-20, 20), st.floats(-2, 2), st.booleans()), max_size=4),
)


def _valid(name: str, value) -> bool:
    def number(v, lo, hi, integer):
        return (
            isinstance(v, (int, float))
            and not isinstance(v, bool)
            and math.isfinite(v)
            and (not integer or float(v).is_integer())
            and (lo is None or v >= lo)
            and (hi is None or v <= hi)
        )

    if name == "count":
        return number(value, 1, 100, True)
    if name == "scale":
        return number(value, 0.0, None, False)
    if name in ("ratios", "levels"):
        lo, hi, integer = (0.0, 1.0, False) if name == "ratios" else (1, 8, True)
        return isinstance(value, (list, tuple)) and len(value) > 0 and all(number(v, lo, hi, integer) for v in value)
    if name == "mode":
        return value in ("fast", "exact")
    if name == "limit":
        return value is None or number(value, 0.0, 10.0, False)
    return True


@SETTINGS
@given(
    name=st.sampled_from(["count", "scale", "ratios", "levels", "mode", "limit", "note"]),
    value=_ANY,
)
def test_check_fields_accepts_exactly_the_values_in_the_metadata(name, value):
    obj = _Section()
    setattr(obj, name, value)
    if _valid(name, value):
        check_fields(obj, "sec.")
        if name in ("ratios", "levels"):
            assert isinstance(getattr(obj, name), tuple)
    else:
        with pytest.raises(ConfigError, match=rf"^sec\.{name} must be .*, got "):
            check_fields(obj, "sec.")
