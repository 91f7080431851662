"""A generated corpus of malformed inputs for the mesh formats, colour tables and markups.

Every case is built from a small valid file by one deterministic mutation: a truncation at
several offsets, seeded bit flips, a huge count in the header, NaN coordinates, or a name
with a control character. :func:`build_corpus` writes them into a folder and says, for
each, the ``atlasseg`` command that reads it and whether it must be refused (``strict``) or
may still be valid (a bit flip in a coordinate is a different, valid mesh).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from atlasseg.core.io import write_color_table, write_mesh
from atlasseg.core.io.markups import LandmarkSet, write_landmarks
from atlasseg.core.mesh import Label, LabelledMesh, LabelTable

MESH_FORMATS = (".stl", ".ply", ".obj", ".off", ".vtk", ".vtp")
MARKUP_FORMATS = (".mrk.json", ".fcsv", ".csv")
#: truncation points, as fractions of the file
CUTS = (0.05, 0.5, 0.97)
#: seeds of the bit-flip cases (each flips 1 to 16 bits)
FLIP_SEEDS = (0, 1, 2)


@dataclass(frozen=True)
class Case:
    """One corpus file: ``args`` of ``atlasseg`` that read it; ``strict``: it must be refused."""

    name: str
    path: Path
    args: tuple[str, ...]
    strict: bool


def base_mesh() -> LabelledMesh:
    """A small labelled icosphere-like surface (162 vertices), the same every time."""
    import pyvista as pv

    s = pv.Icosphere(nsub=2, radius=10.0)
    pts = np.asarray(s.points, dtype=np.float64)
    labels = (pts[:, 2] > 0).astype(np.int32) + 1
    table = LabelTable((Label(1, "lower bone", (200, 10, 10)), Label(2, "upper bone", (10, 200, 10))))
    return LabelledMesh(pts, s.faces.reshape(-1, 4)[:, 1:], labels, table)


def _write_base(mesh: LabelledMesh, path: Path) -> None:
    """Write ``mesh`` in the format of ``path``: our writers, text formats by hand (OBJ)."""
    if path.suffix == ".obj":
        path.write_text(
            "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in mesh.points.tolist())
            + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in mesh.faces.tolist())
        )
    else:
        write_mesh(mesh, path, color_table=False)


def _flip(data: bytes, seed: int) -> bytes:
    rng = np.random.default_rng(seed)
    buf = bytearray(data)
    for _ in range(int(rng.integers(1, 17))):
        pos = int(rng.integers(0, len(buf)))
        buf[pos] ^= 1 << int(rng.integers(0, 8))
    return bytes(buf)


def _huge(ext: str, data: bytes) -> bytes:
    """The file with a count in its header made absurd (10^12 or more)."""
    if ext == ".stl":
        return data[:80] + (2**32 - 1).to_bytes(4, "little") + data[84:]
    subs = {
        ".ply": (rb"element vertex \d+", b"element vertex 1000000000000"),
        ".off": (rb"\n\d+ \d+ 0\n", b"\n1000000000000 1000000000000 0\n"),
        ".obj": (rb"\nf \d+ ", b"\nf 1000000000000000000 "),
        ".vtk": (rb"POINTS \d+", b"POINTS 1000000000000"),
        ".vtp": (rb'NumberOfPoints="\d+"', b'NumberOfPoints="1000000000000"'),
    }
    pattern, repl = subs[ext]
    return re.sub(pattern, repl, data, count=1)


def _nan(ext: str, mesh: LabelledMesh, path: Path) -> None:
    """``path`` holding ``mesh`` with one coordinate NaN (STL/PLY/OFF/VTK/VTP: our writers
    write it, the readers must refuse it)."""
    pts = mesh.points.copy()
    pts[5, 1] = np.nan
    bad = object.__new__(LabelledMesh)  # bypass the NaN check: the writers only read arrays
    for key, value in vars(mesh).items():
        object.__setattr__(bad, key, value)
    object.__setattr__(bad, "points", pts)
    _write_base(bad, path)


def _control_names(ext: str, mesh: LabelledMesh, path: Path) -> None:
    """``path`` with a label name holding NUL and a bell, written past our writers' check."""
    if ext == ".ply":
        write_mesh(mesh, path, color_table=False)
        data = path.read_bytes().replace(b"lower bone", b"low\x00er\x07bone", 1)
        path.write_bytes(data)
    elif ext in (".vtp", ".vtk"):
        from vtkmodules.vtkIOLegacy import vtkPolyDataWriter
        from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

        from atlasseg.core.io.vtk_formats import _labelled_polydata

        poly = _labelled_polydata(mesh)
        poly.GetFieldData().GetAbstractArray("label_names").SetValue(0, "low\x00er\x07bone")
        writer = vtkXMLPolyDataWriter() if ext == ".vtp" else vtkPolyDataWriter()
        if ext == ".vtk":
            writer.SetFileTypeToBinary()  # ASCII legacy cuts a string at its NUL when writing
        writer.SetFileName(str(path))
        writer.SetInputData(poly)
        writer.Write()
    else:
        raise ValueError(ext)


def _mesh_cases(folder: Path, mesh: LabelledMesh) -> list[Case]:
    cases = []
    for ext in MESH_FORMATS:
        base = folder / f"base{ext}"
        _write_base(mesh, base)
        data = base.read_bytes()
        stem = ext[1:]

        def add(name: str, content: bytes | None, strict: bool, stem=stem, ext=ext) -> None:
            path = folder / f"{stem}-{name}{ext}"
            if content is not None:
                path.write_bytes(content)
            cases.append(Case(f"{stem}-{name}", path, ("info", str(path)), strict))

        add("valid", data, False)
        for cut in CUTS:
            add(f"cut{int(cut * 100):02d}", data[: int(len(data) * cut)], ext != ".obj" or cut < 0.1)
        for seed in FLIP_SEEDS:
            add(f"flip{seed}", _flip(data, seed), False)
        add("huge", _huge(ext, data), True)
        if ext != ".obj":
            _nan(ext, mesh, folder / f"{stem}-nan{ext}")
            add("nan", None, True)
        if ext in (".ply", ".vtp", ".vtk"):
            _control_names(ext, mesh, folder / f"{stem}-names{ext}")
            add("names", None, True)
    return cases


def _table_cases(folder: Path, mesh: LabelledMesh) -> list[Case]:
    """Colour tables, read as the sidecar of an OBJ (which has no table of its own)."""
    cases = []
    good = folder / "ctbl-base.ctbl"
    write_color_table(mesh.table, good)
    text = good.read_bytes()
    variants = {
        "valid": (text, False),
        "cut50": (text[: len(text) // 2], False),
        "flip0": (_flip(text, 0), False),
        "nul": (text.replace(b"lower_bone", b"low\x00er"), True),
        "bell": (text.replace(b"upper_bone", b"up\x07per"), True),
        "long": (text.replace(b"upper_bone", b"u" * 300), True),
        "huge-id": (text.replace(b"\n1 lower_bone", b"\n99999999999999999999 lower_bone"), True),
        "not-utf8": (text + b"3 caf\xe9 1 2 3 255\n", True),
    }
    for name, (content, strict) in variants.items():
        obj = folder / f"ctbl-{name}.obj"
        _write_base(mesh, obj)
        obj.with_suffix(".ctbl").write_bytes(content)
        cases.append(Case(f"ctbl-{name}", obj, ("info", str(obj)), strict))
    return cases


def _nan_landmark(ext: str, data: bytes) -> bytes:
    """The landmark file ``data`` with one more point, at NaN."""
    if ext == ".csv":
        return data + b"bad,nan,0,0\n"
    if ext == ".fcsv":
        return data + b"99,nan,0,0,0,0,0,1,1,1,0,bad,,\n"
    doc = json.loads(data)
    doc["markups"][0]["controlPoints"].append({"label": "bad", "position": [float("nan"), 0, 0]})
    return json.dumps(doc).encode()


def _markup_cases(folder: Path, mesh: LabelledMesh) -> list[Case]:
    """Landmark files, read by ``evaluate-landmarks FILE FILE``."""
    cases = []
    lms = LandmarkSet(mesh.points[:6], tuple(f"point {i}" for i in range(6)))
    for ext in MARKUP_FORMATS:
        stem = ext.split(".")[-1] if ext != ".mrk.json" else "mrk"
        base = folder / f"{stem}-base{ext}"
        write_landmarks(lms, base)
        data = base.read_bytes()
        variants = {
            "valid": (data, False),
            "cut50": (data[: len(data) // 2], ext == ".mrk.json"),
            "flip0": (_flip(data, 0), False),
            "flip1": (_flip(data, 1), False),
            "nul": (
                data.replace(b"point 2", b"poi\\u0000nt" if ext == ".mrk.json" else b"poi\x00nt"),
                True,
            ),
            "tab": (
                data.replace(b"point 3", b"poi\\tnt" if ext == ".mrk.json" else b"poi\tnt"),
                True,
            ),
            "nan": (_nan_landmark(ext, data), True),
        }
        if ext == ".mrk.json":
            doc = json.loads(data)
            doc["markups"][0]["controlPoints"][0]["position"] = [1.0, "x", None]
            variants["badpos"] = (json.dumps(doc).encode(), True)
            variants["deep"] = (b"[" * 100000 + b"]" * 100000, True)
        for name, (content, strict) in variants.items():
            path = folder / f"{stem}-{name}{ext}"
            path.write_bytes(content)
            cases.append(Case(f"{stem}-{name}", path, ("evaluate-landmarks", str(path), str(path)), strict))
    return cases


def build_corpus(folder: Path) -> list[Case]:
    """Write the whole corpus into ``folder`` (about 80 files, under a megabyte)."""
    folder.mkdir(parents=True, exist_ok=True)
    mesh = base_mesh()
    return _mesh_cases(folder, mesh) + _table_cases(folder, mesh) + _markup_cases(folder, mesh)
