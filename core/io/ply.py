"""PLY (ASCII and binary) reader in named steps, and the binary PLY writer.

The label contract: an integer vertex property ``label``, ``red green blue`` colours from the
table, and the table in header comments ``comment label <id> <r> <g> <b> <name>``; the
length unit, when known, in ``comment units <name>``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from atlasseg.core.errors import MeshReadError, MeshValidationError, MeshWriteError
from atlasseg.core.io.polygons import triangulate_polys
from atlasseg.core.mesh import (
    Label,
    LabelledMesh,
    LabelTable,
    check_name,
    check_table_names,
    normalize_units,
)

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass(frozen=True)
class _Element:
    """One ``element`` of a PLY header: its properties as (name, kind, count type, item type),
    kind being a numpy type code, or ``"list"`` with the two list types."""

    name: str
    count: int
    props: tuple[tuple[str, str, str | None, str | None], ...]

    @property
    def has_lists(self) -> bool:
        return any(p[1] == "list" for p in self.props)


@dataclass(frozen=True)
class _Header:
    fmt: str | None
    elements: tuple[_Element, ...]
    comments: tuple[str, ...]
    body: bytes


def read_ply(path: Path):
    """Read an ASCII or binary PLY: ``(points, faces, labels, table, point_data, units)``
    (``units`` from a ``comment units <name>`` header line, else "")."""
    header = _parse_header(path, path.read_bytes())
    if header.fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshReadError(f"{path}: unsupported PLY format {header.fmt!r}")
    if header.fmt == "ascii":
        values = _read_ascii_body(path, header)
    else:
        values = _read_binary_body(path, header, ">" if header.fmt == "binary_big_endian" else "<")
    return _mesh_arrays(path, values, list(header.comments))


def _parse_header(path: Path, data: bytes) -> _Header:
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshReadError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    nl = data.find(b"\n", end)
    body = data[nl + 1 :] if nl >= 0 else b""
    fmt = None
    elements: list[tuple[str, int, list]] = []
    comments: list[str] = []
    # split on newlines only: str.splitlines would also split a name at \x1c..\x1e
    for line in data[:end].decode("utf-8", errors="replace").split("\n")[1:]:
        line = line.rstrip("\r")
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "comment":
            comments.append(line.strip(" \t")[len("comment") :].strip(" \t"))
        elif tok[0] == "element":
            count = int(tok[2])
            if count < 0 or count > len(data):  # every vertex and face takes a byte at least
                raise MeshReadError(
                    f"{path}: PLY header declares {count} {tok[1]} elements in a file of {len(data)} bytes"
                )
            elements.append((tok[1], count, []))
        elif tok[0] == "property":
            if not elements:
                raise MeshReadError(f"{path}: PLY property before any element")
            if tok[1] == "list":
                elements[-1][2].append((tok[4], "list", _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            else:
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]], None, None))
    els = tuple(_Element(name, count, tuple(props)) for name, count, props in elements)
    return _Header(fmt, els, tuple(comments), body)


def _read_ascii_body(path: Path, header: _Header) -> dict[str, dict]:
    tokens = header.body.split()
    pos = 0
    values: dict[str, dict] = {}
    for el in header.elements:
        short = f"{path}: truncated PLY ({el.name} data ends early)"
        if not el.has_lists:
            k = len(el.props)
            need = k * el.count
            if pos + need > len(tokens):
                raise MeshReadError(short)
            block = np.array(tokens[pos : pos + need], dtype=np.float64).reshape(el.count, k)
            pos += need
            values[el.name] = {p[0]: block[:, i] for i, p in enumerate(el.props)}
            continue
        cols: dict[str, list] = {p[0]: [] for p in el.props}
        for _ in range(el.count):
            for name, kind, _cnt_t, _item_t in el.props:
                if pos >= len(tokens):
                    raise MeshReadError(short)
                if kind == "list":
                    cnt = int(tokens[pos])
                    cols[name].append([float(t) for t in tokens[pos + 1 : pos + 1 + cnt]])
                    if pos + 1 + cnt > len(tokens):
                        raise MeshReadError(f"{path}: truncated PLY")
                    pos += 1 + cnt
                else:
                    cols[name].append(float(tokens[pos]))
                    pos += 1
        values[el.name] = {k: (v if isinstance(v[0] if v else 0, list) else np.array(v)) for k, v in cols.items()}
    return values


def _read_binary_body(path: Path, header: _Header, endian: str) -> dict[str, dict]:
    body = header.body
    offset = 0
    values: dict[str, dict] = {}
    for el in header.elements:
        if not el.has_lists:
            dt = np.dtype([(p[0], endian + p[1]) for p in el.props])
            need = dt.itemsize * el.count
            if offset + need > len(body):
                raise MeshReadError(f"{path}: truncated PLY ({el.name} data ends early)")
            arr = np.frombuffer(body, dtype=dt, count=el.count, offset=offset)
            offset += need
            values[el.name] = {p[0]: arr[p[0]] for p in el.props}
        elif len(el.props) == 1 and el.name == "face":
            values["face"], offset = _read_binary_faces(path, body, offset, el, endian)
        else:  # any other layout (e.g. faces with colours): one record at a time
            values[el.name], offset = _read_binary_records(path, body, offset, el, endian)
    return values


def _read_binary_faces(path: Path, body: bytes, offset: int, el: _Element, endian: str):
    """A face element holding only its index list: all triangles in one read if it can."""
    name, _, cnt_t, item_t = el.props[0]
    cnt_dt = np.dtype(endian + cnt_t)
    item_dt = np.dtype(endian + item_t)
    rec = np.dtype([("c", cnt_dt), ("v", item_dt, 3)])
    need = rec.itemsize * el.count
    if offset + need <= len(body):
        cand = np.frombuffer(body, dtype=rec, count=el.count, offset=offset)
        if np.all(cand["c"] == 3):
            return {name: cand["v"].astype(np.int64)}, offset + need
    faces_list = []
    for _ in range(el.count):
        if offset + cnt_dt.itemsize > len(body):
            raise MeshReadError(f"{path}: truncated PLY (face data ends early)")
        cnt = int(np.frombuffer(body, cnt_dt, 1, offset)[0])
        offset += cnt_dt.itemsize
        if offset + cnt * item_dt.itemsize > len(body):
            raise MeshReadError(f"{path}: truncated PLY (face data ends early)")
        faces_list.append(np.frombuffer(body, item_dt, cnt, offset).astype(np.int64))
        offset += cnt * item_dt.itemsize
    return {name: faces_list}, offset


def _read_binary_records(path: Path, body: bytes, offset: int, el: _Element, endian: str):
    cols: dict[str, list] = {p[0]: [] for p in el.props}
    short = f"{path}: truncated PLY ({el.name} data ends early)"
    for _ in range(el.count):
        for name, kind, cnt_t, item_t in el.props:
            if kind == "list":
                cnt_dt, item_dt = np.dtype(endian + cnt_t), np.dtype(endian + item_t)
                if offset + cnt_dt.itemsize > len(body):
                    raise MeshReadError(short)
                cnt = int(np.frombuffer(body, cnt_dt, 1, offset)[0])
                offset += cnt_dt.itemsize
                if offset + cnt * item_dt.itemsize > len(body):
                    raise MeshReadError(short)
                item = np.frombuffer(body, item_dt, cnt, offset)
                cols[name].append(item.astype(np.int64))
                offset += cnt * item_dt.itemsize
            else:
                dt = np.dtype(endian + kind)
                if offset + dt.itemsize > len(body):
                    raise MeshReadError(short)
                cols[name].append(np.frombuffer(body, dt, 1, offset)[0])
                offset += dt.itemsize
    lists = {p[0] for p in el.props if p[1] == "list"}
    return {k: (v if k in lists else np.array(v)) for k, v in cols.items()}, offset


def _mesh_arrays(path: Path, values: dict[str, dict], comments: list[str]):
    """The parsed elements as ``(points, faces, labels, table, point_data)``."""
    vert = values.get("vertex")
    if vert is None or not all(k in vert for k in "xyz"):
        raise MeshReadError(f"{path}: PLY has no vertex x/y/z")
    points = np.stack([np.asarray(vert[k], dtype=np.float64) for k in "xyz"], axis=1)
    face_el = values.get("face", {})
    polys = None
    for key in ("vertex_indices", "vertex_index"):
        if key in face_el:
            polys = face_el[key]
    if polys is None:
        raise MeshValidationError(f"{path}: PLY has no faces (a point cloud?); a triangle surface is needed")
    faces = triangulate_polys(polys)
    # no cast here: LabelledMesh rejects non-integral values (an ASCII "1.5")
    labels = np.asarray(vert["label"]) if "label" in vert else None
    pdata = {k: np.asarray(vert[k], dtype=np.float32) for k in ("confidence", "distance") if k in vert}
    return (
        points,
        faces,
        labels,
        _table_from_comments(comments, path),
        pdata,
        _units_from_comments(comments),
    )


def _units_from_comments(comments: list[str]) -> str:
    """The length unit of the first ``comment units <name>`` header line ("" if none)."""
    for c in comments:
        tok = c.split()
        if len(tok) == 2 and tok[0] == "units":
            return normalize_units(tok[1])
    return ""


_LABEL_COMMENT = re.compile(r"label[ \t]+(-?\d+)[ \t]+(\d+)[ \t]+(\d+)[ \t]+(\d+)[ \t]+(.*)$", re.S)


def _table_from_comments(comments: list[str], path: Path) -> LabelTable | None:
    """The label table of the ``comment label <id> <r> <g> <b> <name>`` header lines;
    malformed ones are skipped, a name with control characters refuses the file."""
    labels = []
    for c in comments:
        m = _LABEL_COMMENT.match(c)
        if m is None:
            continue
        label_id = int(m.group(1))
        name = check_name(m.group(5), f"{path}: header comment of label {label_id}", error=MeshReadError)
        try:
            labels.append(Label(label_id, " ".join(name.split()), tuple(int(m.group(k)) for k in (2, 3, 4))))
        except MeshValidationError:
            continue
    try:
        return LabelTable(tuple(labels)) if labels else None
    except MeshValidationError as exc:
        raise MeshReadError(f"{path}: header comments: {exc}") from None


def ply_bytes(mesh: LabelledMesh) -> bytes:
    """Binary little-endian PLY with ``label`` and RGB vertex properties."""
    check_table_names(mesh.table, "cannot write PLY", error=MeshWriteError)
    n = mesh.n_points
    rgb = mesh.vertex_colors()
    extra = [k for k in ("confidence", "distance") if k in mesh.point_data]
    with_labels = mesh.has_labels
    header = ["ply", "format binary_little_endian 1.0", "comment written by atlasseg"]
    if mesh.units and len(mesh.units.split()) == 1:
        header.append(f"comment units {mesh.units}")
    for lab in mesh.table.entries:  # entry 0 ("other") of a result first
        r, g, b = lab.color
        name = " ".join(lab.name.split()) or f"label {lab.id}"  # one header line per label
        header.append(f"comment label {lab.id} {r} {g} {b} {name}")
    header += [
        f"element vertex {n}",
        "property double x",
        "property double y",
        "property double z",
        *(["property int label"] if with_labels else []),
        "property uchar red",
        "property uchar green",
        "property uchar blue",
    ]
    header += [f"property float {k}" for k in extra]
    header += [
        f"element face {mesh.n_faces}",
        "property list uchar int vertex_indices",
        "end_header",
    ]
    vdt = np.dtype(
        [("p", "<f8", 3)]
        + ([("label", "<i4")] if with_labels else [])
        + [("rgb", "u1", 3)]
        + [(k, "<f4") for k in extra]
    )
    vert = np.empty(n, dtype=vdt)
    vert["p"] = mesh.points
    if with_labels:
        vert["label"] = mesh.labels
    vert["rgb"] = rgb
    for k in extra:
        vert[k] = np.asarray(mesh.point_data[k], dtype=np.float32).ravel()
    fdt = np.dtype([("c", "u1"), ("v", "<i4", 3)])
    face = np.empty(mesh.n_faces, dtype=fdt)
    face["c"] = 3
    face["v"] = mesh.faces
    return ("\n".join(header) + "\n").encode("utf-8") + vert.tobytes() + face.tobytes()


def check_ply_written(tmp: Path, mesh: LabelledMesh) -> None:
    """Read back the header of the PLY at ``tmp``: :class:`MeshWriteError` unless it declares
    ``mesh``'s vertex and face counts and the file holds exactly the data they need."""
    with open(tmp, "rb") as fh:
        head = fh.read(1 << 20)
    end = head.find(b"end_header\n")
    if not head.startswith(b"ply\n") or end < 0:
        raise MeshWriteError("the written PLY has no complete header")
    text = head[:end].decode("utf-8", errors="replace")
    counts = {k: int(v) for k, v in re.findall(r"^element (\w+) (\d+)$", text, re.M)}
    if counts.get("vertex") != mesh.n_points or counts.get("face") != mesh.n_faces:
        raise MeshWriteError(
            f"the written PLY declares {counts} instead of {mesh.n_points} vertices and {mesh.n_faces} faces"
        )
    vertex_props = re.findall(r"^property (\w+) \w+$", text.split("element face")[0], re.M)
    record = sum(np.dtype(_PLY_TYPES[t]).itemsize for t in vertex_props)
    need = end + len(b"end_header\n") + record * mesh.n_points + 13 * mesh.n_faces
    size = os.path.getsize(tmp)
    if size != need:
        raise MeshWriteError(f"the written PLY holds {size} bytes instead of {need}")
