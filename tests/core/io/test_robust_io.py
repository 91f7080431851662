"""Issue 20 in core/io: no short write under a real name, corrupt files refused, names are data."""

from __future__ import annotations

import errno
import json
import os
import re
import time
from pathlib import Path

import numpy as np
import pytest

from atlasseg.core.errors import AtlassegError, MeshReadError, MeshWriteError
from atlasseg.core.io import read_color_table, read_mesh, write_color_table, write_mesh
from atlasseg.core.io.atomic import PROCESS_START, remove_stale_temporaries
from atlasseg.core.io.markups import LandmarkError, LandmarkSet, read_landmarks, write_landmarks
from atlasseg.core.mesh import Label, LabelledMesh, LabelTable

OUTPUTS = (".vtp", ".vtk", ".ply", ".stl", ".off", ".ctbl", ".mrk.json", ".fcsv", ".csv")


@pytest.fixture
def mesh(rng):
    import pyvista as pv

    s = pv.Sphere(theta_resolution=24, phi_resolution=24)
    faces = s.faces.reshape(-1, 4)[:, 1:]
    pts = np.asarray(s.points, dtype=np.float64) + rng.normal(scale=1e-3, size=(s.n_points, 3))
    table = LabelTable((Label(1, "left bone", (1, 2, 3)), Label(2, "right bone", (4, 5, 6))))
    return LabelledMesh(pts, faces, (np.arange(len(pts)) % 3).astype(np.int32), table)


def _write(mesh: LabelledMesh, path: Path) -> None:
    name = path.name
    if name.endswith(".ctbl"):
        write_color_table(mesh.table, path)
    elif name.endswith((".mrk.json", ".fcsv", ".csv")):
        write_landmarks(LandmarkSet(mesh.points[:5], tuple(f"L{i}" for i in range(5))), path)
    else:
        write_mesh(mesh, path, color_table=False)


def _only(folder: Path, name: str) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name != name)


# ---------------------------------------------------------------------------------------
# short writes
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("ext", [e for e in OUTPUTS if e not in (".vtp", ".vtk")])
@pytest.mark.parametrize("after", [0, 7, 50])
def test_full_disk_after_n_bytes_keeps_old_file(mesh, tmp_path, monkeypatch, ext, after):
    """os.write raises ENOSPC once ``after`` bytes are on disk: the old file stays, no temp."""
    target = tmp_path / f"out{ext}"
    target.write_bytes(b"old content")
    real_write = os.write
    budget = [after]

    def filling(fd, data):
        if budget[0] <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = real_write(fd, bytes(data[: budget[0]]))
        budget[0] -= n
        return n

    monkeypatch.setattr(os, "write", filling)
    with pytest.raises(MeshWriteError, match="No space left on device") as info:
        _write(mesh, target)
    monkeypatch.undo()
    assert str(target) in str(info.value) and "\n" not in str(info.value)
    assert target.read_bytes() == b"old content"
    assert _only(tmp_path, target.name) == []


@pytest.mark.parametrize("ext", [e for e in OUTPUTS if e not in (".vtp", ".vtk")])
def test_write_that_returns_zero_bytes_is_a_full_disk(mesh, tmp_path, monkeypatch, ext):
    target = tmp_path / f"out{ext}"
    target.write_bytes(b"old content")
    monkeypatch.setattr(os, "write", lambda fd, data: 0)
    with pytest.raises(MeshWriteError, match="No space left"):
        _write(mesh, target)
    monkeypatch.undo()
    assert target.read_bytes() == b"old content"
    assert _only(tmp_path, target.name) == []


@pytest.mark.parametrize("ext", [".vtp", ".vtk"])
def test_vtk_writer_writing_half_a_file_keeps_old_file(mesh, tmp_path, monkeypatch, ext):
    """A VTK writer that reports success but leaves half its file (a full disk VTK did not
    notice) is caught by the read-back before the rename."""
    import vtkmodules.vtkIOLegacy as legacy
    import vtkmodules.vtkIOXML as xml

    target = tmp_path / f"out{ext}"
    target.write_bytes(b"old content")
    module, name = (xml, "vtkXMLPolyDataWriter") if ext == ".vtp" else (legacy, "vtkPolyDataWriter")
    real = getattr(module, name)

    class HalfWriter(real):
        def Write(self):  # noqa: N802 - overrides VTK's method
            ok = super().Write()
            path = Path(self.GetFileName())
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
            return ok

    monkeypatch.setattr(module, name, HalfWriter)
    with pytest.raises(MeshWriteError, match="does not read back"):
        write_mesh(mesh, target)
    monkeypatch.undo()
    assert target.read_bytes() == b"old content"
    assert _only(tmp_path, target.name) == []


@pytest.mark.parametrize("ext", [".ply", ".stl", ".off"])
def test_python_writer_producing_a_short_file_is_caught_by_its_read_back(mesh, tmp_path, monkeypatch, ext):
    """The format's own check refuses a file whose header does not match the mesh."""
    import atlasseg.core.io.meshes as meshes

    target = tmp_path / f"out{ext}"
    target.write_bytes(b"old content")
    other = LabelledMesh(mesh.points[:3], [[0, 1, 2]])
    producer = {".ply": "ply_bytes", ".stl": "stl_bytes", ".off": "off_text"}[ext]
    real = getattr(meshes, producer)
    monkeypatch.setattr(meshes, producer, lambda m: real(other))  # a writer out of step
    with pytest.raises(MeshWriteError, match=f"cannot write {target}"):
        write_mesh(mesh, target, color_table=False)
    assert target.read_bytes() == b"old content"
    assert _only(tmp_path, target.name) == []


@pytest.mark.parametrize("ext", OUTPUTS)
def test_every_writer_round_trips_and_leaves_no_temporary(mesh, tmp_path, ext):
    target = tmp_path / f"out{ext}"
    _write(mesh, target)
    assert target.stat().st_size > 0
    assert _only(tmp_path, target.name) == []


# ---------------------------------------------------------------------------------------
# stale temporaries
# ---------------------------------------------------------------------------------------
def _dead_pid() -> int:
    pid = 2**22 - 1  # above the usual pid_max of 2^22: never a live process
    return pid


def test_stale_temporaries_of_killed_runs_are_removed_and_nothing_else(tmp_path):
    old = PROCESS_START - 3600
    stale = [
        f".out.vtp.{_dead_pid()}-abc12345.tmp.vtp",
        ".out.ply.k2j3h4g5.tmp.ply",
        ".x.vtp.a1b2c3d4.probe",
    ]
    alive = f".out.vtp.{os.getpid()}-zzz12345.tmp.vtp"  # this process: never stale
    keep = [
        ".hidden.vtp",
        "out.vtp",
        ".out.vtp.tmp",
        "notes.tmp.txt",
        ".out.vtp.abc.tmp.vtp",
        alive,
    ]
    for name in stale + keep:
        (tmp_path / name).write_bytes(b"x")
        os.utime(tmp_path / name, (old, old))
    (tmp_path / "recent").mkdir()
    fresh = tmp_path / f".new.vtp.{_dead_pid()}-qqq12345.tmp.vtp"  # written after we started
    fresh.write_bytes(b"x")
    gone = remove_stale_temporaries(tmp_path)
    assert sorted(p.name for p in gone) == sorted(stale)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(keep + ["recent", fresh.name])


def test_first_write_into_a_folder_removes_stale_temporaries(mesh, tmp_path):
    old = time.time() - 3600
    left = tmp_path / f".case.vtp.{_dead_pid()}-abcdefgh.tmp.vtp"
    left.write_bytes(b"half a file")
    os.utime(left, (old, old))
    write_mesh(mesh, tmp_path / "other.ply", color_table=False)
    assert not left.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.ply"]


# ---------------------------------------------------------------------------------------
# corrupt meshes
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("ext", [".vtk", ".vtp"])
@pytest.mark.parametrize("frac", [0.1, 0.5, 0.9, 0.999])
def test_truncated_vtk_files_are_refused(mesh, tmp_path, ext, frac, capfd):
    """A half binary .vtk read 'fine' before: VTK's complaint was a generic warning."""
    write_mesh(mesh, tmp_path / f"a{ext}")
    data = (tmp_path / f"a{ext}").read_bytes()
    bad = tmp_path / f"half{ext}"
    bad.write_bytes(data[: int(len(data) * frac)])
    with pytest.raises(MeshReadError, match=f"{bad}: corrupt"):
        read_mesh(bad)
    _, err = capfd.readouterr()
    assert err == ""  # captured, not printed


def test_vtk_messages_are_captured_per_call_not_muted(mesh, tmp_path):
    from vtkmodules.vtkCommonCore import vtkLogger, vtkObject, vtkOutputWindow

    before = (
        vtkObject.GetGlobalWarningDisplay(),
        vtkOutputWindow.GetInstance(),
        vtkLogger.GetCurrentVerbosityCutoff(),
    )
    write_mesh(mesh, tmp_path / "a.vtk")
    (tmp_path / "b.vtk").write_bytes((tmp_path / "a.vtk").read_bytes()[:-100])
    with pytest.raises(MeshReadError):
        read_mesh(tmp_path / "b.vtk")
    after = (
        vtkObject.GetGlobalWarningDisplay(),
        vtkOutputWindow.GetInstance(),
        vtkLogger.GetCurrentVerbosityCutoff(),
    )
    assert after == before


def _ascii_vtk(mesh: LabelledMesh) -> str:
    lines = [
        "# vtk DataFile Version 3.0",
        "t",
        "ASCII",
        "DATASET POLYDATA",
        f"POINTS {mesh.n_points} double",
    ]
    lines += [" ".join(repr(float(c)) for c in p) for p in mesh.points]
    lines.append(f"POLYGONS {mesh.n_faces} {4 * mesh.n_faces}")
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
    return "\n".join(lines) + "\n"


def test_bit_flipped_face_index_in_ascii_vtk_is_refused(mesh, tmp_path):
    """VTK 5.1 ASCII (64-bit connectivity): an index of 1.4e14 reached the mesh before."""
    import pyvista as pv

    path = tmp_path / "flip.vtk"
    pv.PolyData(mesh.points, np.hstack([np.full((mesh.n_faces, 1), 3), mesh.faces]).ravel()).save(path, binary=False)
    text = path.read_text()
    assert "CONNECTIVITY vtktypeint64\n" in text
    text = re.sub(r"(CONNECTIVITY vtktypeint64\n)\d+", r"\g<1>140737488355328", text, count=1)
    path.write_text(text)
    with pytest.raises(MeshReadError, match=r"refers to point 140737488355328, outside 0..529"):
        read_mesh(path)


def test_vtp_whose_data_lacks_what_its_header_declares_is_refused(mesh, tmp_path):
    import pyvista as pv

    path = tmp_path / "a.vtp"
    pv.wrap(mesh.to_pyvista()).save(path, binary=False)
    text = path.read_text()
    text = text.replace(f'NumberOfPolys="{mesh.n_faces}"', f'NumberOfPolys="{mesh.n_faces + 5}"')
    path.write_text(text)
    with pytest.raises(MeshReadError, match=f"{path}"):
        read_mesh(path)


def _mesh_file(tmp_path: Path, ext: str, points: np.ndarray, faces) -> Path:
    path = tmp_path / f"m{ext}"
    points = [[float(c) for c in p] for p in points]
    if ext == ".vtk":
        path.write_text(
            f"# vtk DataFile Version 3.0\nt\nASCII\nDATASET POLYDATA\nPOINTS {len(points)} double\n"
            + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points)
            + f"POLYGONS {len(faces)} {4 * len(faces)}\n"
            + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)
        )
        return path
    if ext == ".vtp":
        from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

        from atlasseg.core.polydata import triangles_polydata

        writer = vtkXMLPolyDataWriter()
        writer.SetFileName(str(path))
        writer.SetInputData(triangles_polydata(np.array(points), np.array(faces)))
        writer.Write()
        return path
    if ext == ".obj":
        path.write_text(
            "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in points)
            + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in faces)
        )
    elif ext == ".off":
        path.write_text(
            f"OFF\n{len(points)} {len(faces)} 0\n"
            + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points)
            + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)
        )
    elif ext == ".stl":
        from atlasseg.core.io.stl import _RECORD

        rec = np.zeros(len(faces), dtype=_RECORD)
        rec["v"] = np.asarray(points)[np.asarray(faces)]
        path.write_bytes(b" " * 80 + np.uint32(len(faces)).tobytes() + rec.tobytes())
    elif ext == ".ply":
        head = (
            f"ply\nformat ascii 1.0\nelement vertex {len(points)}\nproperty double x\n"
            f"property double y\nproperty double z\nelement face {len(faces)}\n"
            "property list uchar int vertex_indices\nend_header\n"
        )
        path.write_text(
            head
            + "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in points)
            + "".join(f"3 {a} {b} {c}\n" for a, b, c in faces)
        )
    return path


TRI = [[0, 1, 2], [0, 2, 3]]
QUAD = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])


@pytest.mark.parametrize("ext", [".stl", ".ply", ".obj", ".off", ".vtk", ".vtp"])
@pytest.mark.parametrize("value", [np.nan, 2e15, -1e20])
def test_nan_and_huge_coordinates_are_refused_by_every_reader(tmp_path, ext, value):
    pts = QUAD.copy()
    pts[2, 1] = value
    if ext == ".stl" and abs(value) > 3e38:
        pytest.skip("float32")
    path = _mesh_file(tmp_path, ext, pts, TRI)
    with pytest.raises(AtlassegError, match=r"NaN|beyond \+-1e\+15") as info:
        read_mesh(path)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("ext", [".ply", ".obj", ".off", ".vtk", ".vtp"])
@pytest.mark.parametrize("index", [4, 140737488355328, -7])
def test_face_indices_outside_the_vertices_are_refused_by_every_reader(tmp_path, ext, index):
    path = _mesh_file(tmp_path, ext, QUAD, [[0, 1, 2], [0, 2, index]])
    with pytest.raises(AtlassegError) as info:
        read_mesh(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_huge_ply_counts_are_refused_before_allocating(tmp_path):
    path = tmp_path / "huge.ply"
    path.write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 999999999999\n"
        b"property float x\nproperty float y\nproperty float z\nend_header\n" + b"\0" * 64
    )
    with pytest.raises(MeshReadError, match="declares 999999999999 vertex elements"):
        read_mesh(path)


# ---------------------------------------------------------------------------------------
# names are data
# ---------------------------------------------------------------------------------------
BAD_NAMES = ["nul\x00byte", "bell\x07", "unit\x1fsep", "del\x7f", "x" * 257]


@pytest.mark.parametrize("name", BAD_NAMES)
def test_colour_table_with_a_bad_name_is_refused_naming_file_and_entry(tmp_path, name):
    path = tmp_path / "t.ctbl"
    path.write_text(f"0 Background 0 0 0 0\n7 {name} 1 2 3 255\n", encoding="utf-8")
    with pytest.raises(MeshReadError, match=r"t\.ctbl:2: label 7: name") as info:
        read_color_table(path)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("name", BAD_NAMES)
def test_vtp_label_names_with_a_bad_name_are_refused(mesh, tmp_path, name):
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    from atlasseg.core.io.vtk_formats import _labelled_polydata

    good = mesh.with_labels(mesh.labels, LabelTable((Label(1, "placeholder", (1, 2, 3)), Label(2, "right", (4, 5, 6)))))
    poly = _labelled_polydata(good)
    poly.GetFieldData().GetAbstractArray("label_names").SetValue(0, name)
    path = tmp_path / "bad.vtp"
    writer = vtkXMLPolyDataWriter()
    writer.SetFileName(str(path))
    writer.SetInputData(poly)
    writer.Write()
    # a NUL is caught by the string count (VTK would crash), the others by the name check
    with pytest.raises(MeshReadError, match=r"label_names entry of label 1: name|'label_names' holds 3"):
        read_mesh(path)


@pytest.mark.parametrize("name", BAD_NAMES)
def test_ply_header_comment_with_a_bad_name_is_refused(tmp_path, name):
    path = _mesh_file(tmp_path, ".ply", QUAD, TRI)
    data = path.read_bytes().replace(
        b"format ascii 1.0\n", b"format ascii 1.0\ncomment label 3 1 2 3 " + name.encode() + b"\n"
    )
    path.write_bytes(data)
    with pytest.raises(MeshReadError, match="header comment of label 3: name"):
        read_mesh(path)


@pytest.mark.parametrize("ext", [".vtp", ".vtk", ".ply", ".ctbl"])
@pytest.mark.parametrize("name", BAD_NAMES + ["tab\tname", "line\nbreak"])
def test_no_writer_emits_a_bad_label_name(mesh, tmp_path, ext, name):
    bad = mesh.with_labels(mesh.labels, LabelTable((Label(1, name, (1, 2, 3)), Label(2, "b", (4, 5, 6)))))
    target = tmp_path / f"out{ext}"
    with pytest.raises(MeshWriteError, match="label 1: name"):
        _write(bad, target)
    assert list(tmp_path.iterdir()) == []


def _markup_file(tmp_path: Path, ext: str, label: str) -> Path:
    path = tmp_path / f"lm{ext}"
    if ext == ".mrk.json":
        doc = {
            "@schema": "markups-schema-v1.0.3.json#",
            "markups": [
                {
                    "controlPoints": [
                        {"label": "ok", "position": [1, 2, 3]},
                        {"label": label, "position": [4, 5, 6]},
                    ]
                }
            ],
        }
        path.write_text(json.dumps(doc))
    elif ext == ".fcsv":
        path.write_text(
            "# Markups fiducial file version = 4.11\n# CoordinateSystem = LPS\n"
            f'1,1,2,3,0,0,0,1,1,1,0,ok,,\n2,4,5,6,0,0,0,1,1,1,0,"{label}",,\n'
        )
    else:
        path.write_text(f'ok,1,2,3\n"{label}",4,5,6\n')
    return path


@pytest.mark.parametrize("ext", [".mrk.json", ".fcsv", ".csv"])
@pytest.mark.parametrize("name", BAD_NAMES)
def test_landmark_names_with_control_characters_are_refused(tmp_path, ext, name):
    path = _markup_file(tmp_path, ext, name)
    with pytest.raises(LandmarkError, match="landmark 2 label: name") as info:
        read_landmarks(path)
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    good = LandmarkSet(np.zeros((1, 3)), (name,))
    with pytest.raises(LandmarkError, match="cannot write"):
        write_landmarks(good, tmp_path / f"out{ext}")
    assert not (tmp_path / f"out{ext}").exists()


@pytest.mark.parametrize("mode", ["ascii", "binary", "appended-base64", "appended-raw"])
@pytest.mark.parametrize("compressor", ["None", "ZLib", "LZ4", "LZMA"])
@pytest.mark.parametrize("header", ["UInt32", "UInt64"])
def test_vtp_string_arrays_are_checked_in_every_encoding(tmp_path, mode, compressor, header):
    """A NUL inside a name made VTK's XML reader segfault: the string count is checked
    first, in every layout VTK writes; the clean file still reads."""
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    from atlasseg.core.io.vtk_formats import _labelled_polydata

    good = LabelledMesh(
        np.eye(3),
        [[0, 1, 2]],
        [1, 2, 1],
        LabelTable((Label(1, "ab", (1, 2, 3)), Label(2, "xyz", (4, 5, 6)))),
    )
    for name, bad in (("ok.vtp", None), ("nul.vtp", "a\x00b")):
        poly = _labelled_polydata(good)
        if bad is not None:
            poly.GetFieldData().GetAbstractArray("label_names").SetValue(0, bad)
        writer = vtkXMLPolyDataWriter()
        writer.SetFileName(str(tmp_path / name))
        writer.SetInputData(poly)
        if mode == "ascii":
            writer.SetDataModeToAscii()
        elif mode == "binary":
            writer.SetDataModeToBinary()
        else:
            writer.SetDataModeToAppended()
            writer.SetEncodeAppendedData(mode == "appended-base64")
        getattr(writer, f"SetCompressorTypeTo{compressor}")()
        getattr(writer, f"SetHeaderTypeTo{header}")()
        assert writer.Write() == 1
    assert read_mesh(tmp_path / "ok.vtp").table.names == ["ab", "xyz"]
    with pytest.raises(MeshReadError, match="'label_names' holds 3 strings for 2 values"):
        read_mesh(tmp_path / "nul.vtp")
