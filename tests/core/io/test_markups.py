"""Landmark files: round trips (.mrk.json LPS/RAS, .fcsv 4.x, CSV) and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from atlasseg.core.io.markups import (
    LandmarkError,
    LandmarkSet,
    landmark_sidecar,
    read_landmarks,
    write_landmarks,
)
from tests.helpers import MOUSE_DIR

MOUSE = MOUSE_DIR


def _set(system="LPS", n=6, seed=0):
    rng = np.random.default_rng(seed)
    return LandmarkSet(
        rng.normal(size=(n, 3)) * 20,
        tuple(f'L{i}, a "b"' if i == 2 else f"L{i}" for i in range(n)),
        tuple(f"id-{i}" for i in range(n)),
        tuple(f"desc {i}" if i % 2 else "" for i in range(n)),
        system,
    )


def _same(a: LandmarkSet, b: LandmarkSet, names=True):
    np.testing.assert_allclose(a.points, b.points, atol=1e-6)
    assert a.labels == b.labels
    if names:
        assert a.ids == b.ids and a.descriptions == b.descriptions


@pytest.mark.parametrize("system", ["LPS", "RAS"])
@pytest.mark.parametrize("ext", [".mrk.json", ".fcsv"])
def test_round_trip_keeps_everything(tmp_path, ext, system):
    s = _set(system)
    path = write_landmarks(s, tmp_path / f"lm{ext}")
    back = read_landmarks(path)
    _same(s, back)
    assert back.coordinate_system == system


def test_csv_round_trip_keeps_labels_and_order(tmp_path):
    s = _set()
    back = read_landmarks(write_landmarks(s, tmp_path / "lm.csv"))
    _same(s, back, names=False)


def test_ras_file_is_flipped_into_the_mesh_frame(tmp_path):
    s = _set("LPS")
    p = write_landmarks(s, tmp_path / "ras.mrk.json", system="RAS")
    doc = json.loads(p.read_text())
    assert doc["markups"][0]["coordinateSystem"] == "RAS"
    pos = np.array([c["position"] for c in doc["markups"][0]["controlPoints"]])
    np.testing.assert_allclose(pos, s.points * [-1, -1, 1], atol=1e-6)
    np.testing.assert_allclose(read_landmarks(p).points, s.points, atol=1e-6)
    f = write_landmarks(s, tmp_path / "ras.fcsv", system="RAS")
    assert "# CoordinateSystem = RAS" in f.read_text()
    np.testing.assert_allclose(read_landmarks(f).points, s.points, atol=1e-6)


@pytest.mark.parametrize("code,flip", [("0", True), ("1", False), ("RAS", True), ("LPS", False)])
def test_fcsv_coordinate_system_codes(tmp_path, code, flip):
    p = tmp_path / "old.fcsv"
    p.write_text(
        "# Markups fiducial file version = 4.6\n"
        f"# CoordinateSystem = {code}\n"
        "# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n"
        "vtkMRMLMarkupsFiducialNode_0,1,2,3,0,0,0,1,1,1,0,nasion,tip of the nose,\n"
        "vtkMRMLMarkupsFiducialNode_1,4,5,6,0,0,0,1,1,1,0,bregma,,\n"
    )
    s = read_landmarks(p)
    expect = np.array([[1, 2, 3], [4, 5, 6.0]]) * ([-1, -1, 1] if flip else 1)
    np.testing.assert_allclose(s.points, expect)
    assert s.labels == ("nasion", "bregma") and s.descriptions[0] == "tip of the nose"
    assert s.ids[1] == "vtkMRMLMarkupsFiducialNode_1"


def test_csv_without_header(tmp_path):
    p = tmp_path / "a.csv"
    p.write_text("a,1,2,3\nb,4,5,6\n")
    s = read_landmarks(p)
    assert s.labels == ("a", "b") and s.points[1, 2] == 6


def test_sidecar(tmp_path):
    mesh = tmp_path / "atlas.vtp"
    mesh.write_text("x")
    assert landmark_sidecar(mesh) is None
    write_landmarks(_set(), tmp_path / "atlas.mrk.json")
    assert landmark_sidecar(mesh) == tmp_path / "atlas.mrk.json"


@pytest.mark.parametrize(
    "name,text,match",
    [
        (
            "a.mrk.json",
            '{"@schema": "https://example.org/other.json", "markups": []}',
            "unknown schema",
        ),
        ("a.mrk.json", '{"markups": "x"}', "unknown schema"),
        ("a.mrk.json", "{not json", "not valid JSON"),
        (
            "a.mrk.json",
            json.dumps(
                {
                    "@schema": "markups-schema-v1.0.3.json#",
                    "markups": [{"type": "Fiducial", "controlPoints": []}],
                }
            ),
            "no landmarks",
        ),
        (
            "a.mrk.json",
            json.dumps(
                {
                    "@schema": "markups-schema-v1.0.3.json#",
                    "markups": [{"type": "Fiducial", "coordinateSystem": "IJK", "controlPoints": []}],
                }
            ),
            "coordinateSystem",
        ),
        (
            "a.mrk.json",
            json.dumps(
                {
                    "@schema": "markups-schema-v1.0.3.json#",
                    "markups": [
                        {
                            "type": "Fiducial",
                            "controlPoints": [{"label": "x", "position": [1, "nan", 2]}],
                        }
                    ],
                }
            ),
            "NaN",
        ),
        ("a.fcsv", "# columns = id,x,y,z\n1,1,2,3\n", "unknown schema"),
        (
            "a.fcsv",
            "# Markups fiducial file version = 4.11\n# CoordinateSystem = 2\n",
            "CoordinateSystem",
        ),
        (
            "a.fcsv",
            "# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n",
            "no landmarks",
        ),
        ("a.csv", "label,x,y,z\na,1,nan,3\n", "NaN"),
        ("a.csv", "label,x,y,z\n", "no landmarks"),
        ("a.csv", "a,1,2\n", "4 columns"),
        ("a.csv", "", "empty"),
        ("a.txt", "a,1,2,3\n", "unknown landmark format"),
    ],
)
def test_bad_files_are_one_line_errors(tmp_path, name, text, match):
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(LandmarkError, match=match) as info:
        read_landmarks(p)
    assert "\n" not in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(LandmarkError, match="no such file"):
        read_landmarks(tmp_path / "none.mrk.json")


def test_nan_set_and_failed_write_leave_nothing(tmp_path):
    with pytest.raises(LandmarkError, match="NaN"):
        LandmarkSet(np.array([[0, 0, np.nan]]), ("a",))
    empty = LandmarkSet(np.zeros((0, 3)), ())
    with pytest.raises(LandmarkError, match="no landmarks"):
        write_landmarks(empty, tmp_path / "e.mrk.json")
    assert list(tmp_path.iterdir()) == []


def test_overwrite_is_atomic(tmp_path, monkeypatch):
    import atlasseg.core.io.markups as markups

    p = write_landmarks(_set(), tmp_path / "keep.mrk.json")
    before = p.read_text()

    def boom(*a, **k):
        raise RuntimeError("writer failed")

    monkeypatch.setattr(markups, "mrk_json_text", boom)
    with pytest.raises(RuntimeError):
        write_landmarks(_set(seed=1), p)
    assert p.read_text() == before
    assert [q.name for q in tmp_path.iterdir()] == ["keep.mrk.json"]


@pytest.mark.shared_data("mouse-ct")
def test_reads_the_mouse_landmarks(tmp_path):
    s = read_landmarks(MOUSE / "A_J.mrk.json")
    assert len(s) == 45 and s.coordinate_system == "LPS" and s.labels[0] == "1"
    back = read_landmarks(write_landmarks(s, tmp_path / "A_J.mrk.json"))
    _same(s, back)
