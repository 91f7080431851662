"""STL (binary and ASCII): corners merged into shared vertices; binary STL writer."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from atlasseg.core.errors import MeshReadError, MeshValidationError, MeshWriteError
from atlasseg.core.mesh import LabelledMesh

_RECORD = np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])  # one binary triangle


def read_stl(path: Path):
    """Read a binary or ASCII STL: ``(points, faces, None, None, {})``."""
    data = path.read_bytes()
    head = data[:512].lstrip().lower()
    n_bin = int.from_bytes(data[80:84], "little") if len(data) >= 84 else -1
    if len(data) >= 84 and 84 + 50 * n_bin == len(data):
        tris = np.frombuffer(data, dtype=_RECORD, count=n_bin, offset=84)["v"]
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
        tris = np.frombuffer(data, dtype=_RECORD, count=n_bin, offset=84)["v"]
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


def stl_bytes(mesh: LabelledMesh) -> bytes:
    """Binary STL (geometry only)."""
    tri = mesh.points[mesh.faces].astype(np.float32)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    normals = np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)
    rec = np.zeros(mesh.n_faces, dtype=_RECORD)
    rec["n"] = normals
    rec["v"] = tri
    head = b"binary STL written by atlasseg".ljust(80, b" ")
    return head + np.uint32(mesh.n_faces).tobytes() + rec.tobytes()


def check_stl_written(tmp: Path, mesh: LabelledMesh) -> None:
    """:class:`MeshWriteError` unless the binary STL at ``tmp`` declares ``mesh``'s triangle
    count and holds exactly ``84 + 50 m`` bytes."""
    with open(tmp, "rb") as fh:
        head = fh.read(84)
    count = int.from_bytes(head[80:84], "little") if len(head) == 84 else -1
    size = os.path.getsize(tmp)
    if count != mesh.n_faces or size != 84 + 50 * mesh.n_faces:
        raise MeshWriteError(
            f"the written STL declares {count} triangles in {size} bytes instead "
            f"of {mesh.n_faces} in {84 + 50 * mesh.n_faces}"
        )
