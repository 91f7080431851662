"""OFF and Wavefront OBJ (geometry only), read in the file's vertex order; OFF writer."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from atlasseg.core.errors import MeshReadError, MeshValidationError, MeshWriteError
from atlasseg.core.io.polygons import triangulate_polys
from atlasseg.core.mesh import LabelledMesh


def read_off(path: Path):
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
    return points, triangulate_polys(polys), None, None, {}


def read_obj(path: Path):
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
        raise MeshValidationError(f"{path}: OBJ has no faces (a point cloud?); a triangle surface is needed")
    return points, triangulate_polys(polys), None, None, {}


def off_text(mesh: LabelledMesh) -> str:
    lines = ["OFF", f"{mesh.n_points} {mesh.n_faces} 0"]
    lines += [" ".join(repr(float(c)) for c in p) for p in mesh.points]
    lines += [f"3 {a} {b} {c}" for a, b, c in mesh.faces]
    return "\n".join(lines) + "\n"


def check_off_written(tmp: Path, mesh: LabelledMesh) -> None:
    """:class:`MeshWriteError` unless the OFF at ``tmp`` declares ``mesh``'s counts and ends
    with its last face line."""
    with open(tmp, "rb") as fh:
        head = fh.read(256).split(b"\n")[:2]
        fh.seek(max(0, fh.seek(0, 2) - 256))
        tail = fh.read()
    a, b, c = mesh.faces[-1]
    if head[:2] != [b"OFF", f"{mesh.n_points} {mesh.n_faces} 0".encode()] or not tail.endswith(
        f"\n3 {a} {b} {c}\n".encode()
    ):
        raise MeshWriteError("the written OFF file is incomplete")
