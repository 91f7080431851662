"""Reading and writing labelled meshes, and Slicer colour tables.

Formats
-------
Read: STL (binary/ASCII), PLY (ASCII/binary), OBJ, VTK (legacy), VTP, OFF.
Write: VTP, VTK, PLY, STL (geometry only), OFF (geometry only).

Label contract (public: other tools read it)
--------------------------------------------
* VTP/VTK: point array ``label`` (int32); field data ``label_ids`` (int32), ``label_names``
  (strings) and ``label_colors`` (uint8, k x 3). Extra point arrays (``confidence``,
  ``distance``) are kept.
* PLY: integer vertex property ``label`` plus ``red green blue`` (uchar) colours from the
  table, so viewers without label support still show the regions; the table is also kept in
  header comments (``comment label <id> <r> <g> <b> <name>``) and a ``.ctbl`` sidecar.
* Slicer colour table (``.ctbl``/``.txt``): lines ``id name R G B A``; spaces in names are
  written as ``_`` and read back as spaces.

Vertex order: every reader keeps the file's vertex order, except STL, which stores three
corners per triangle: loading an STL merges exactly coincident corners into shared vertices,
numbered in order of first appearance. Every writer keeps the vertex order of the mesh.

All writes are atomic: the data goes to a temporary file in the target directory which is
renamed over the target only when complete.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import tempfile
import warnings
from pathlib import Path
from typing import Iterator

import numpy as np

from atlasseg.core.errors import MeshReadError, MeshValidationError, MeshWriteError, MissingLabelsError
from atlasseg.core.mesh import Label, LabelledMesh, LabelTable

READ_FORMATS = (".stl", ".ply", ".obj", ".vtk", ".vtp", ".off")
WRITE_FORMATS = (".vtp", ".vtk", ".ply", ".stl", ".off")
COLOR_TABLE_FORMATS = (".ctbl", ".txt")


# ---------------------------------------------------------------------------------------
# atomic writes
# ---------------------------------------------------------------------------------------
def check_writable(path: str | os.PathLike) -> Path:
    """Raise :class:`MeshWriteError` unless ``path`` can be created or replaced."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.exists():
        raise MeshWriteError(f"cannot write {path}: directory {parent} does not exist")
    if not parent.is_dir():
        raise MeshWriteError(f"cannot write {path}: {parent} is not a directory")
    if path.is_dir():
        raise MeshWriteError(f"cannot write {path}: it is a directory")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise MeshWriteError(f"cannot write {path}: directory {parent} is not writable")
    # os.access says yes to root everywhere (read-only mounts, /proc): try for real, so a
    # long computation does not run only to fail at the end
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".probe", dir=parent)
    except OSError as exc:
        raise MeshWriteError(
            f"cannot write {path}: cannot create files in {parent} ({exc.strerror or exc})"
        ) from None
    os.close(fd)
    with contextlib.suppress(OSError):
        os.unlink(probe)
    if path.exists() and not os.access(path, os.W_OK):
        raise MeshWriteError(f"cannot write {path}: the file is read-only")
    return path


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it over ``path`` on success.

    The temporary name keeps the suffix, so extension-driven writers work. On any
    exception (including KeyboardInterrupt) the temporary file is removed and ``path`` is
    untouched.
    """
    path = check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if not tmp_path.exists() or tmp_path.stat().st_size == 0:
            raise MeshWriteError(f"cannot write {path}: the writer produced no data")
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        try:
            mode = path.stat().st_mode & 0o777 if path.exists() else 0o666 & ~_umask()
            os.chmod(tmp_path, mode)
        except OSError:
            pass
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    try:
        with atomic_write(path) as tmp:
            tmp.write_bytes(data)
    except OSError as exc:
        raise MeshWriteError(f"cannot write {path}: {exc.strerror or exc}") from None


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    write_bytes_atomic(path, text.encode("utf-8"))


# ---------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------
def _check_readable(path: Path) -> None:
    if not path.exists():
        raise MeshReadError(f"{path}: no such file")
    if path.is_dir():
        raise MeshReadError(f"{path}: is a directory, not a mesh file")
    if path.stat().st_size == 0:
        raise MeshReadError(f"{path}: file is empty")
    if not os.access(path, os.R_OK):
        raise MeshReadError(f"{path}: permission denied")


def read_mesh(path: str | os.PathLike, *, require_labels: bool = False) -> LabelledMesh:
    """Read a triangle surface with its labels, if it has any.

    Parameters
    ----------
    path : path to an STL, PLY, OBJ, VTK, VTP or OFF file.
    require_labels : bool
        Raise :class:`MissingLabelsError` if the file has no ``label`` array (atlases).

    Returns
    -------
    LabelledMesh
        ``has_labels`` tells whether the file carried labels.

    Raises
    ------
    MeshReadError, MeshValidationError, MissingLabelsError
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in READ_FORMATS:
        raise MeshReadError(
            f"{path}: unknown mesh format {suffix or '(no extension)'!r}; "
            f"supported: {', '.join(READ_FORMATS)}"
        )
    _check_readable(path)
    reader = {
        ".stl": _read_stl,
        ".ply": _read_ply,
        ".off": _read_off,
        ".obj": _read_obj,
        ".vtk": _read_vtk_file,
        ".vtp": _read_vtk_file,
    }[suffix]
    try:
        points, faces, labels, table, pdata = reader(path)
    except MeshReadError:
        raise
    except MeshValidationError as exc:
        if str(exc).startswith(str(path)):
            raise
        raise MeshValidationError(f"{path}: {exc}") from None
    except OSError as exc:
        raise MeshReadError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except (ValueError, LookupError, TypeError, OverflowError, UnicodeDecodeError, EOFError) as exc:
        raise MeshReadError(f"{path}: corrupt or unreadable {suffix[1:].upper()} file ({exc})") from None
    if table is None:
        sidecar = color_table_sidecar(path)
        try:
            table = read_color_table(sidecar) if sidecar is not None else LabelTable()
        except MeshReadError as exc:
            if sidecar is None or sidecar.suffix.lower() == ".ctbl":
                raise
            # a .txt beside the mesh may be any note (README, licence): not a colour table
            warnings.warn(f"ignored {sidecar}: not a colour table ({exc})", UserWarning, stacklevel=2)
            table = LabelTable()
    has_labels = labels is not None
    if require_labels and not has_labels:
        raise MissingLabelsError(
            f"{path}: no per-vertex 'label' array, so it cannot serve as an atlas; paint one "
            "in atlasseg-gui or build one with 'atlasseg atlas-from-parts'"
        )
    try:
        mesh = LabelledMesh(points, faces, labels, table, pdata, has_labels=has_labels)
    except MeshValidationError as exc:
        raise MeshValidationError(f"{path}: {exc}") from None
    return mesh


def color_table_sidecar(path: Path) -> Path | None:
    """The ``.ctbl`` (or ``.txt``) colour table beside ``path``, if one exists."""
    for ext in COLOR_TABLE_FORMATS:
        cand = path.with_suffix(ext)
        if cand.exists() and cand != path:
            return cand
    return None


def _read_stl(path: Path):
    data = path.read_bytes()
    head = data[:512].lstrip().lower()
    n_bin = int.from_bytes(data[80:84], "little") if len(data) >= 84 else -1
    if len(data) >= 84 and 84 + 50 * n_bin == len(data):
        tris = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]),
                             count=n_bin, offset=84)["v"]
    elif head.startswith(b"solid") and b"facet" in data[:4096].lower():
        text = data.decode("ascii", errors="strict")
        nums = re.findall(r"^\s*vertex\s+(\S+)\s+(\S+)\s+(\S+)", text, flags=re.M | re.I)
        if not nums or len(nums) % 3:
            raise MeshReadError(f"{path}: truncated or corrupt ASCII STL")
        if "endsolid" not in text[-512:].lower():
            raise MeshReadError(f"{path}: truncated ASCII STL (no 'endsolid')")
        tris = np.array(nums, dtype=np.float64).reshape(-1, 3, 3)
    elif n_bin > 0 and len(data) > 84 + 50 * n_bin:
        # some exporters pad binary STLs; VTK reads them too: ignore the trailing bytes
        tris = np.frombuffer(data, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]),
                             count=n_bin, offset=84)["v"]
    else:
        if len(data) < 84:
            raise MeshReadError(f"{path}: truncated STL ({len(data)} bytes)")
        raise MeshReadError(
            f"{path}: truncated or corrupt binary STL (header says {n_bin} triangles = "
            f"{84 + 50 * n_bin} bytes, file has {len(data)})"
        )
    if len(tris) == 0:
        raise MeshValidationError(f"{path}: STL has no triangles")
    corners = np.ascontiguousarray(tris.reshape(-1, 3), dtype=np.float64)
    points, faces = merge_corners(corners)
    return points, faces, None, None, {}


def merge_corners(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge exactly coincident triangle corners.

    Parameters
    ----------
    corners : (3m, 3) float
        Triangle corners, three per face.

    Returns
    -------
    points : (n, 3) float64 in order of first appearance
    faces : (m, 3) int64
    """
    # Sort-based row unique: np.unique(axis=0) took 12 s on 3.9M corners. Rows are sorted
    # by a 64-bit hash of their bits (a stable integer sort is fast); equal rows then sit
    # together. A hash collision between different rows is detected and falls back to an
    # exact lexicographic sort.
    corners = np.ascontiguousarray(corners, dtype=np.float64) + 0.0  # -0.0 == 0.0
    bits = corners.view(np.uint64)
    with np.errstate(over="ignore"):
        h = (bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)) ^ (bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F))
        h ^= bits[:, 2] * np.uint64(0x165667B19E3779F9)
        h ^= h >> np.uint64(29)
    order = np.argsort(h, kind="stable")  # stable: equal rows keep their file order
    hs = h[order]
    srt = corners[order]
    same_row = np.all(srt[1:] == srt[:-1], axis=1)
    if np.any((hs[1:] == hs[:-1]) & ~same_row):
        order = np.lexsort(corners.T[::-1])
        srt = corners[order]
        same_row = np.all(srt[1:] == srt[:-1], axis=1)
    new = np.empty(len(srt), dtype=bool)
    new[0] = True
    np.logical_not(same_row, out=new[1:])
    group = np.cumsum(new) - 1  # group id of each sorted corner
    first = order[new]  # first appearance of each distinct point
    rank = np.empty(len(first), dtype=np.int64)  # distinct points numbered by first appearance
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    inverse = np.empty(len(corners), dtype=np.int64)
    inverse[order] = rank[group]
    points = np.empty((len(first), 3))
    points[rank] = corners[first]
    return points, inverse.reshape(-1, 3)


_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def _read_ply(path: Path):
    data = path.read_bytes()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise MeshReadError(f"{path}: not a PLY file (no 'ply' magic or 'end_header')")
    nl = data.find(b"\n", end)
    body = data[nl + 1 :] if nl >= 0 else b""
    header = data[:end].decode("utf-8", errors="replace").splitlines()
    fmt = None
    elements: list[dict] = []
    comments: list[str] = []
    for line in header[1:]:
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "format":
            fmt = tok[1]
        elif tok[0] == "comment":
            comments.append(line.strip()[len("comment") :].strip())
        elif tok[0] == "element":
            elements.append({"name": tok[1], "count": int(tok[2]), "props": []})
        elif tok[0] == "property":
            if not elements:
                raise MeshReadError(f"{path}: PLY property before any element")
            if tok[1] == "list":
                elements[-1]["props"].append((tok[4], "list", _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            else:
                elements[-1]["props"].append((tok[2], _PLY_TYPES[tok[1]], None, None))
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshReadError(f"{path}: unsupported PLY format {fmt!r}")
    endian = ">" if fmt == "binary_big_endian" else "<"
    values: dict[str, dict[str, np.ndarray]] = {}
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for el in elements:
            cols: dict[str, list] = {p[0]: [] for p in el["props"]}
            simple = all(p[1] != "list" for p in el["props"])
            if simple:
                k = len(el["props"])
                need = k * el["count"]
                if pos + need > len(tokens):
                    raise MeshReadError(f"{path}: truncated PLY ({el['name']} data ends early)")
                block = np.array(tokens[pos : pos + need], dtype=np.float64).reshape(el["count"], k)
                pos += need
                values[el["name"]] = {p[0]: block[:, i] for i, p in enumerate(el["props"])}
                continue
            for _ in range(el["count"]):
                for name, kind, cnt_t, item_t in el["props"]:
                    if pos >= len(tokens):
                        raise MeshReadError(f"{path}: truncated PLY ({el['name']} data ends early)")
                    if kind == "list":
                        cnt = int(tokens[pos])
                        cols[name].append([float(t) for t in tokens[pos + 1 : pos + 1 + cnt]])
                        if pos + 1 + cnt > len(tokens):
                            raise MeshReadError(f"{path}: truncated PLY")
                        pos += 1 + cnt
                    else:
                        cols[name].append(float(tokens[pos]))
                        pos += 1
            values[el["name"]] = {k: (v if isinstance(v[0] if v else 0, list) else np.array(v))
                                  for k, v in cols.items()}
    else:
        offset = 0
        for el in elements:
            props = el["props"]
            if all(p[1] != "list" for p in props):
                dt = np.dtype([(p[0], endian + p[1]) for p in props])
                need = dt.itemsize * el["count"]
                if offset + need > len(body):
                    raise MeshReadError(f"{path}: truncated PLY ({el['name']} data ends early)")
                arr = np.frombuffer(body, dtype=dt, count=el["count"], offset=offset)
                offset += need
                values[el["name"]] = {p[0]: arr[p[0]] for p in props}
            elif len(props) == 1 and el["name"] == "face":
                name, _, cnt_t, item_t = props[0]
                cnt_dt = np.dtype(endian + cnt_t)
                item_dt = np.dtype(endian + item_t)
                # fast path: all triangles
                rec = np.dtype([("c", cnt_dt), ("v", item_dt, 3)])
                need = rec.itemsize * el["count"]
                fast = None
                if offset + need <= len(body):
                    cand = np.frombuffer(body, dtype=rec, count=el["count"], offset=offset)
                    if np.all(cand["c"] == 3):
                        fast = cand["v"]
                        offset += need
                if fast is not None:
                    values["face"] = {name: fast.astype(np.int64)}
                else:
                    faces_list = []
                    for _ in range(el["count"]):
                        if offset + cnt_dt.itemsize > len(body):
                            raise MeshReadError(f"{path}: truncated PLY (face data ends early)")
                        cnt = int(np.frombuffer(body, cnt_dt, 1, offset)[0])
                        offset += cnt_dt.itemsize
                        if offset + cnt * item_dt.itemsize > len(body):
                            raise MeshReadError(f"{path}: truncated PLY (face data ends early)")
                        faces_list.append(np.frombuffer(body, item_dt, cnt, offset).astype(np.int64))
                        offset += cnt * item_dt.itemsize
                    values["face"] = {name: faces_list}
            else:  # any other layout (e.g. faces with colours): one record at a time
                cols: dict[str, list] = {p[0]: [] for p in props}
                short = f"{path}: truncated PLY ({el['name']} data ends early)"
                for _ in range(el["count"]):
                    for name, kind, cnt_t, item_t in props:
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
                values[el["name"]] = {
                    k: (v if any(p[0] == k and p[1] == "list" for p in props) else np.array(v))
                    for k, v in cols.items()
                }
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
    faces = _triangulate_polys(polys)
    # no cast here: LabelledMesh rejects non-integral values (an ASCII "1.5")
    labels = np.asarray(vert["label"]) if "label" in vert else None
    pdata = {k: np.asarray(vert[k], dtype=np.float32) for k in ("confidence", "distance") if k in vert}
    table = _table_from_comments(comments)
    return points, faces, labels, table, pdata


def _triangulate_polys(polys) -> np.ndarray:
    """Fan-triangulate polygons given as (m, k) array or list of index arrays."""
    if isinstance(polys, np.ndarray) and polys.ndim == 2:
        polys = polys.astype(np.int64)
        if polys.shape[1] == 3:
            return polys
        return np.concatenate([polys[:, [0, i, i + 1]] for i in range(1, polys.shape[1] - 1)])
    tris = []
    for poly in polys:
        poly = np.asarray(poly, dtype=np.int64)
        if len(poly) < 3:
            continue
        for i in range(1, len(poly) - 1):
            tris.append((poly[0], poly[i], poly[i + 1]))
    if not tris:
        raise MeshValidationError(
            "mesh has no faces with three or more corners (a point cloud?); a triangle "
            "surface is needed"
        )
    return np.array(tris, dtype=np.int64)


def _table_from_comments(comments: list[str]) -> LabelTable | None:
    labels = []
    for c in comments:
        tok = c.split()
        if len(tok) >= 6 and tok[0] == "label":
            try:
                labels.append(Label(int(tok[1]), " ".join(tok[5:]), (int(tok[2]), int(tok[3]), int(tok[4]))))
            except (ValueError, MeshValidationError):
                continue
    return LabelTable(tuple(labels)) if labels else None


def _read_off(path: Path):
    text = path.read_text(encoding="ascii", errors="strict")
    # line by line: vertex lines may carry colours or normals (COFF, NOFF) and face lines a
    # colour after the indices; only the first 3 / k + 1 numbers of a line are geometry
    lines = [ln.split("#", 1)[0].split() for ln in text.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines or not lines[0][0].upper().endswith("OFF"):
        raise MeshReadError(f"{path}: not an OFF file (no 'OFF' header)")
    counts = lines[0][1:] or (lines[1] if len(lines) > 1 else [])
    body = lines[1:] if lines[0][1:] else lines[2:]
    if len(counts) < 2:
        raise MeshReadError(f"{path}: truncated OFF file (no vertex and face counts)")
    nv, nf = int(counts[0]), int(counts[1])
    if nv < 0 or nf < 0 or len(body) < nv + nf:
        raise MeshReadError(f"{path}: truncated OFF file")
    vlines = body[:nv]
    if any(len(ln) < 3 for ln in vlines):
        raise MeshReadError(f"{path}: truncated OFF file (a vertex has fewer than 3 coordinates)")
    points = np.array([ln[:3] for ln in vlines], dtype=np.float64).reshape(nv, 3)
    polys = []
    for ln in body[nv : nv + nf]:
        k = int(ln[0])
        if len(ln) < k + 1:
            raise MeshReadError(f"{path}: truncated OFF file")
        polys.append([int(t) for t in ln[1 : k + 1]])
    if nf == 0:
        raise MeshValidationError(f"{path}: OFF has no faces (a point cloud?); a triangle surface is needed")
    return points, _triangulate_polys(polys), None, None, {}


def _read_obj(path: Path):
    """Wavefront OBJ: ``v`` and ``f`` records only, keeping the file's vertex order.

    VTK's OBJ reader splits vertices whose faces carry normal or texture indices
    (``f 1//1 2//1 3//1``), which turns a closed surface into a triangle soup.
    """
    text = path.read_text(encoding="utf-8", errors="replace")
    verts: list[list[str]] = []
    polys: list[list[int]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        tok = line.split("#", 1)[0].split()
        if not tok:
            continue
        if tok[0] == "v":
            if len(tok) < 4:
                raise MeshReadError(f"{path}:{lineno}: a vertex needs three coordinates")
            verts.append(tok[1:4])
        elif tok[0] == "f":
            idx = []
            for t in tok[1:]:
                i = int(t.split("/", 1)[0])
                idx.append(i - 1 if i > 0 else len(verts) + i)
            polys.append(idx)
    if not verts:
        raise MeshReadError(f"{path}: OBJ has no vertices (corrupt or not an OBJ file)")
    points = np.array(verts, dtype=np.float64)
    if not polys:
        raise MeshValidationError(
            f"{path}: OBJ has no faces (a point cloud?); a triangle surface is needed"
        )
    return points, _triangulate_polys(polys), None, None, {}


class _VTKErrors:
    """Collects ErrorEvents from a VTK algorithm instead of printing them."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def __call__(self, obj, event, *args) -> None:  # VTK observer signature
        self.messages.append(event)

    def attach(self, algo) -> None:
        algo.AddObserver("ErrorEvent", self)
        algo.AddObserver("WarningEvent", lambda *a: None)


def _read_vtk_file(path: Path):
    from vtkmodules.vtkIOGeometry import vtkOBJReader
    from vtkmodules.vtkIOLegacy import vtkGenericDataObjectReader
    from vtkmodules.vtkIOXML import vtkXMLPolyDataReader
    import pyvista as pv

    suffix = path.suffix.lower()
    if suffix == ".vtp":
        with open(path, "rb") as fh:
            head = fh.read(256)
        if b"<VTKFile" not in head and b"<?xml" not in head:
            raise MeshReadError(f"{path}: not a VTP (XML) file")
        reader = vtkXMLPolyDataReader()
    elif suffix == ".vtk":
        with open(path, "rb") as fh:
            head = fh.read(64)
        if not head.startswith(b"# vtk DataFile"):
            raise MeshReadError(f"{path}: not a legacy VTK file (no '# vtk DataFile' header)")
        reader = vtkGenericDataObjectReader()
    else:
        reader = vtkOBJReader()
    errors = _VTKErrors()
    errors.attach(reader)
    reader.SetFileName(str(path))
    from vtkmodules.vtkCommonCore import vtkObject

    prev = vtkObject.GetGlobalWarningDisplay()
    vtkObject.GlobalWarningDisplayOff()
    try:
        reader.Update()
    finally:
        vtkObject.SetGlobalWarningDisplay(prev)
    output = reader.GetOutputDataObject(0)
    if errors.messages or output is None:
        raise MeshReadError(f"{path}: corrupt or unreadable {suffix[1:].upper()} file")
    poly = pv.wrap(output)
    if poly is None or poly.n_points == 0:
        raise MeshReadError(f"{path}: file holds no points (corrupt or empty {suffix[1:].upper()})")
    if not isinstance(poly, pv.PolyData):
        if isinstance(poly, pv.UnstructuredGrid):
            from vtkmodules import vtkCommonDataModel as _dm

            # vtkCellTypes.GetDimension is deprecated since VTK 9.6
            utils = getattr(_dm, "vtkCellTypeUtilities", _dm.vtkCellTypes)
            dims = {utils.GetDimension(int(t)) for t in np.unique(poly.celltypes)}
            if 3 in dims:
                raise MeshValidationError(
                    f"{path}: holds a volume mesh (3-D cells), not a surface; extract its "
                    "boundary surface first"
                )
            # extract_surface renumbers the points: map its triangles back onto the file's
            # points so the vertex order (and every point array) stays as in the file
            from vtkmodules.vtkFiltersGeometry import vtkDataSetSurfaceFilter

            extract = vtkDataSetSurfaceFilter()  # not pyvista's: it warns about a changing default
            extract.SetInputData(poly)
            extract.PassThroughPointIdsOn()
            extract.Update()
            surf = pv.wrap(extract.GetOutput()).triangulate()
            orig = np.asarray(surf.point_data[extract.GetOriginalPointIdsName()], dtype=np.int64)
            if surf.GetNumberOfPolys():
                tri = orig[surf.faces.reshape(-1, 4)[:, 1:]]
                cells = np.hstack([np.full((len(tri), 1), 3, dtype=np.int64), tri]).ravel()
                out = pv.PolyData(np.asarray(poly.points), cells)
            else:  # no 2-D cells: a point cloud (or lines), reported below
                out = pv.PolyData(np.asarray(poly.points))
            out.GetPointData().ShallowCopy(poly.GetPointData())
            out.GetFieldData().ShallowCopy(poly.GetFieldData())
            poly = out
        else:
            raise MeshValidationError(
                f"{path}: holds a {type(poly).__name__}, not a triangle surface (PolyData)"
            )
    return _from_polydata(poly, path)




def _from_polydata(poly, path: Path):
    if poly.n_cells == 0 or poly.GetNumberOfPolys() + poly.GetNumberOfStrips() == 0:
        raise MeshValidationError(
            f"{path}: mesh has no faces (a point cloud or lines?); a triangle surface is needed"
        )
    if poly.GetNumberOfLines() or poly.GetNumberOfVerts():
        # keep only the surface cells; the point set (and order) is unchanged
        from vtkmodules.vtkCommonDataModel import vtkPolyData

        clean = vtkPolyData()
        clean.SetPoints(poly.GetPoints())
        clean.SetPolys(poly.GetPolys())
        clean.SetStrips(poly.GetStrips())
        clean.GetPointData().ShallowCopy(poly.GetPointData())
        clean.GetFieldData().ShallowCopy(poly.GetFieldData())
        import pyvista as pv

        poly = pv.wrap(clean)
    if not poly.is_all_triangles:
        poly = poly.triangulate()
    faces = poly.faces.reshape(-1, 4)[:, 1:].astype(np.int64)
    points = np.asarray(poly.points, dtype=np.float64)
    labels = None
    if "label" in poly.point_data:
        labels = np.asarray(poly.point_data["label"])
        if labels.ndim != 1:
            raise MeshValidationError(f"{path}: 'label' array must have one component")
    pdata = {}
    for key in poly.point_data.keys():
        if key in ("label",) or key.startswith("vtk") or key == "Normals":
            continue
        arr = np.asarray(poly.point_data[key])
        if arr.dtype.kind in "fiub":
            pdata[key] = arr.copy()
    table = None
    fd = poly.field_data
    if "label_ids" in fd:
        ids = np.asarray(fd["label_ids"]).astype(np.int64).ravel()
        names = [str(s) for s in np.asarray(fd["label_names"]).ravel()] if "label_names" in fd else [
            f"label {i}" for i in ids
        ]
        colors = np.asarray(fd["label_colors"]).reshape(-1, 3) if "label_colors" in fd else None
        table = LabelTable.from_arrays(ids, names, colors)
    return points, faces, labels, table, pdata


# ---------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------
def write_mesh(mesh: LabelledMesh, path: str | os.PathLike, *, color_table: bool | None = None) -> Path:
    """Write ``mesh`` atomically; the format comes from the extension.

    Parameters
    ----------
    mesh : LabelledMesh
    path : target path ending in .vtp, .vtk, .ply, .stl or .off
    color_table : bool, optional
        Also write a Slicer ``.ctbl`` sidecar. Default: True for PLY (whose label names
        would otherwise live only in header comments), False otherwise.

    Returns
    -------
    Path of the written file.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_FORMATS:
        raise MeshWriteError(
            f"cannot write {path}: unknown output format {suffix or '(no extension)'!r}; "
            f"supported: {', '.join(WRITE_FORMATS)}"
        )
    check_writable(path)
    if color_table is None:
        color_table = suffix == ".ply"
    try:
        if suffix in (".vtp", ".vtk"):
            _write_vtk(mesh, path)
        elif suffix == ".ply":
            write_bytes_atomic(path, ply_bytes(mesh))
        elif suffix == ".stl":
            write_bytes_atomic(path, stl_bytes(mesh))
        else:
            write_text_atomic(path, off_text(mesh))
    except OSError as exc:
        raise MeshWriteError(f"cannot write {path}: {exc.strerror or exc}") from None
    if color_table and len(mesh.table):
        write_color_table(mesh.table, path.with_suffix(".ctbl"))
    return path


def _labelled_polydata(mesh: LabelledMesh):
    import pyvista as pv

    poly = mesh.to_pyvista()
    if not mesh.has_labels:
        del poly.point_data["label"]
    table = mesh.table
    if len(table):
        poly.field_data["label_ids"] = table.ids.astype(np.int32)
        # a vtkStringArray built by hand: pyvista refuses non-ASCII strings; VTK stores UTF-8
        from vtkmodules.vtkCommonCore import vtkStringArray

        names = vtkStringArray()
        names.SetName("label_names")
        names.SetNumberOfValues(len(table))
        for i, name in enumerate(table.names):
            names.SetValue(i, name)
        poly.GetFieldData().AddArray(names)
        poly.field_data["label_colors"] = table.colors.astype(np.uint8)
    assert isinstance(poly, pv.PolyData)
    return poly


def _write_vtk(mesh: LabelledMesh, path: Path) -> None:
    from vtkmodules.vtkIOLegacy import vtkPolyDataWriter
    from vtkmodules.vtkIOXML import vtkXMLPolyDataWriter

    poly = _labelled_polydata(mesh)
    with atomic_write(path) as tmp:
        if path.suffix.lower() == ".vtp":
            writer = vtkXMLPolyDataWriter()
            writer.SetDataModeToAppended()
            writer.SetCompressorTypeToZLib()
        else:
            writer = vtkPolyDataWriter()
            writer.SetFileTypeToBinary()
        writer.SetFileName(str(tmp))
        writer.SetInputData(poly)
        errors = _VTKErrors()
        errors.attach(writer)
        from vtkmodules.vtkCommonCore import vtkObject

        prev = vtkObject.GetGlobalWarningDisplay()
        vtkObject.GlobalWarningDisplayOff()  # the error becomes our one-line message instead
        try:
            ok = writer.Write() == 1
        finally:
            vtkObject.SetGlobalWarningDisplay(prev)
        if not ok or errors.messages:
            raise MeshWriteError(f"cannot write {path}: VTK writer failed (disk full?)")


def ply_bytes(mesh: LabelledMesh) -> bytes:
    """Binary little-endian PLY with ``label`` and RGB vertex properties."""
    n = mesh.n_points
    lut = mesh.table.color_lut()
    rgb = lut[np.clip(mesh.labels, 0, len(lut) - 1)]
    extra = [k for k in ("confidence", "distance") if k in mesh.point_data]
    with_labels = mesh.has_labels
    header = ["ply", "format binary_little_endian 1.0", "comment written by atlasseg"]
    for lab in mesh.table:
        r, g, b = lab.color
        name = " ".join(lab.name.split()) or f"label {lab.id}"  # one header line per label
        header.append(f"comment label {lab.id} {r} {g} {b} {name}")
    header += [f"element vertex {n}", "property double x", "property double y", "property double z",
               *(["property int label"] if with_labels else []),
               "property uchar red", "property uchar green", "property uchar blue"]
    header += [f"property float {k}" for k in extra]
    header += [f"element face {mesh.n_faces}", "property list uchar int vertex_indices", "end_header"]
    vdt = np.dtype([("p", "<f8", 3)] + ([("label", "<i4")] if with_labels else [])
                   + [("rgb", "u1", 3)] + [(k, "<f4") for k in extra])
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


def stl_bytes(mesh: LabelledMesh) -> bytes:
    """Binary STL (geometry only)."""
    tri = mesh.points[mesh.faces].astype(np.float32)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)
    rec = np.zeros(mesh.n_faces, dtype=np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]))
    rec["n"] = normals
    rec["v"] = tri
    head = b"binary STL written by atlasseg".ljust(80, b" ")
    return head + np.uint32(mesh.n_faces).tobytes() + rec.tobytes()


def off_text(mesh: LabelledMesh) -> str:
    lines = ["OFF", f"{mesh.n_points} {mesh.n_faces} 0"]
    lines += [" ".join(repr(float(c)) for c in p) for p in mesh.points]
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------
# Slicer colour tables
# ---------------------------------------------------------------------------------------
def read_color_table(path: str | os.PathLike) -> LabelTable:
    """Read a 3D Slicer colour table (``id name R G B A`` per line; ``#`` comments).

    Id 0 (background) is skipped: atlasseg reserves 0 for *unlabelled*.
    """
    path = Path(path)
    _check_readable(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise MeshReadError(f"{path}: colour table is not UTF-8 text") from None
    labels = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        try:
            if len(tok) < 5:
                raise ValueError
            label_id = int(tok[0])
            if len(tok) >= 6:
                rgb = tuple(int(t) for t in tok[-4:-1])
                name = " ".join(tok[1:-4])
            else:
                rgb = tuple(int(t) for t in tok[-3:])
                name = " ".join(tok[1:-3])
        except ValueError:
            raise MeshReadError(f"{path}:{lineno}: expected 'id name R G B A', got {line!r}") from None
        if label_id == 0:
            continue
        try:
            labels.append(Label(label_id, name.replace("_", " "), rgb))
        except MeshValidationError as exc:
            raise MeshReadError(f"{path}:{lineno}: {exc}") from None
    try:
        return LabelTable(tuple(labels))
    except MeshValidationError as exc:
        raise MeshReadError(f"{path}: {exc}") from None


def color_table_text(table: LabelTable) -> str:
    lines = ["# Color table written by atlasseg", "# id name R G B A", "0 Background 0 0 0 0"]
    for lab in table:
        r, g, b = lab.color
        name = re.sub(r"\s+", "_", lab.name.strip()) or f"label_{lab.id}"
        lines.append(f"{lab.id} {name} {r} {g} {b} 255")
    return "\n".join(lines) + "\n"


def write_color_table(table: LabelTable, path: str | os.PathLike) -> Path:
    """Write ``table`` as a Slicer colour table, atomically."""
    path = Path(path)
    write_text_atomic(path, color_table_text(table))
    return path


def describe_format_support() -> str:  # used by `atlasseg info --formats`
    return (
        "read: " + ", ".join(READ_FORMATS) + "; write: " + ", ".join(WRITE_FORMATS)
        + "; colour tables: " + ", ".join(COLOR_TABLE_FORMATS)
    )


if __name__ == "__main__":  # pragma: no cover
    print(describe_format_support(), file=sys.stderr)
