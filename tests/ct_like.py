"""CT-like bone surfaces for the rigid-stage tests, built from the bundled atlas.

A surface thresholded from a head CT holds more than the outer cortex that an atlas
describes: the inner cortex (an inward copy of the outer surface, facing the other way),
ossicles, hundreds of specks, a cervical vertebra, the scanner's table and streak
artefacts. :func:`ct_like` adds any of these to a mesh; every extra is seeded and sized
relative to the skull, and the original vertices come first, so ``points[:n]`` is the
skull. :func:`mouse_surface` makes the real thing from the mouse micro-CT scans in
``../shared/data/mouse-ct`` when they are present.

Shapes: points (n, 3) float64, faces (m, 3) int64.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from atlasseg.core.geometry import vertex_normals

Mesh = tuple[np.ndarray, np.ndarray]


def atlas_surface() -> Mesh:
    """(points, faces) of the bundled atlas (mm, +z superior)."""
    from atlasseg.core.bundled import default_atlas
    from atlasseg.core.io import read_mesh

    mesh = read_mesh(default_atlas())
    return mesh.points, mesh.faces


def combine(*meshes: Mesh) -> Mesh:
    """One mesh of several; the vertices of the first come first."""
    pts, faces, offset = [], [], 0
    for p, f in meshes:
        pts.append(np.asarray(p, dtype=np.float64))
        faces.append(np.asarray(f, dtype=np.int64).reshape(-1, 3) + offset)
        offset += len(p)
    return np.concatenate(pts), np.concatenate(faces)


def _size(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0)))


def inner_shell(points: np.ndarray, faces: np.ndarray, depth: float) -> Mesh:
    """An inward copy of the surface ``depth`` away along the normals, facing the other way
    (the inner cortex). Normals are turned to point away from the centroid first, since an
    atlas built from separate bones need not be consistently oriented."""
    n = vertex_normals(points, faces)
    outward = np.einsum("ij,ij->i", n, points - points.mean(axis=0)) >= 0
    n = np.where(outward[:, None], n, -n)
    return points - depth * n, faces[:, ::-1].copy()


def _sphere(center, radii, n_lat: int = 6, n_lon: int = 8) -> Mesh:
    """A closed UV ellipsoid: poles plus ``n_lat - 1`` rings of ``n_lon`` vertices."""
    rings = []
    for i in range(1, n_lat):
        th = math.pi * i / n_lat
        ph = 2 * math.pi * np.arange(n_lon) / n_lon
        rings.append(np.c_[np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(n_lon, math.cos(th))])
    unit = np.concatenate([[[0.0, 0.0, 1.0]], *rings, [[0.0, 0.0, -1.0]]])
    faces = []
    last = len(unit) - 1
    for j in range(n_lon):
        faces.append((0, 1 + j, 1 + (j + 1) % n_lon))
        base = 1 + (n_lat - 2) * n_lon
        faces.append((last, base + (j + 1) % n_lon, base + j))
    for i in range(n_lat - 2):
        a, b = 1 + i * n_lon, 1 + (i + 1) * n_lon
        for j in range(n_lon):
            k = (j + 1) % n_lon
            faces += [(a + j, b + j, b + k), (a + j, b + k, a + k)]
    return np.asarray(center) + unit * np.asarray(radii), np.array(faces, dtype=np.int64)


def specks(points: np.ndarray, rng: np.random.Generator, count: int = 300) -> Mesh:
    """``count`` tiny closed blobs (20 vertices each, 0.2-0.6% of the skull's size across)
    scattered through and around the skull's bounding box."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    pad = 0.1 * (hi - lo)
    size = _size(points)
    parts = [
        _sphere(rng.uniform(lo - pad, hi + pad), rng.uniform(0.001, 0.003, 3) * size, n_lat=4, n_lon=6)
        for _ in range(count)
    ]
    return combine(*parts)


def ossicles(points: np.ndarray, rng: np.random.Generator, count: int = 4) -> Mesh:
    """``count`` small closed bodies (about 1-2% of the skull's size) inside the skull."""
    c = points.mean(axis=0)
    half = 0.25 * np.ptp(points, axis=0)
    size = _size(points)
    parts = [
        _sphere(c + rng.uniform(-half, half), rng.uniform(0.006, 0.012, 3) * size, n_lat=8, n_lon=12)
        for _ in range(count)
    ]
    return combine(*parts)


def vertebra(points: np.ndarray, n_ring: int = 48, n_tube: int = 12) -> Mesh:
    """A ring (a torus, like the atlas vertebra C1) under the middle of the skull."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    size = _size(points)
    center = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] - 0.04 * size])
    big, small = 0.08 * size, 0.015 * size
    u = 2 * np.pi * np.arange(n_ring) / n_ring
    v = 2 * np.pi * np.arange(n_tube) / n_tube
    U, V = np.meshgrid(u, v, indexing="ij")
    pts = (
        np.stack(
            [
                (big + small * np.cos(V)) * np.cos(U),
                (big + small * np.cos(V)) * np.sin(U),
                small * np.sin(V),
            ],
            axis=-1,
        ).reshape(-1, 3)
        + center
    )
    idx = np.arange(n_ring * n_tube).reshape(n_ring, n_tube)
    a, b = idx, np.roll(idx, -1, axis=0)
    c, d = np.roll(b, -1, axis=1), np.roll(a, -1, axis=1)
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return pts, faces


def _grid(origin, du, dv, nu: int, nv: int) -> Mesh:
    """A triangulated planar grid of nu x nv vertices."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    pts = (
        np.asarray(origin) + i.reshape(-1, 1) * np.asarray(du) / (nu - 1) + j.reshape(-1, 1) * np.asarray(dv) / (nv - 1)
    )
    idx = np.arange(nu * nv).reshape(nu, nv)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return pts, faces


def table_slab(points: np.ndarray, n: int = 50) -> Mesh:
    """A CT table: a flat plate (top and bottom faces, n x n vertices each) behind the
    skull (below it in the usual supine scan: the -y side), 1.4 times its extent."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    ext = hi - lo
    size = _size(points)
    y0 = lo[1] - 0.05 * size
    origin = np.array([lo[0] - 0.2 * ext[0], y0, lo[2] - 0.2 * ext[2]])
    du, dv = np.array([1.4 * ext[0], 0, 0]), np.array([0, 0, 1.4 * ext[2]])
    top = _grid(origin, du, dv, n, n)
    bottom = _grid(origin - [0, 0.02 * size, 0], du, dv, n, n)
    return combine(top, (bottom[0], bottom[1][:, ::-1]))


def streaks(points: np.ndarray, rng: np.random.Generator, count: int = 6) -> Mesh:
    """Streak artefacts: thin ribbons (2 x 40 vertices) radiating through the skull from a
    point near its base, as beam hardening by a dental filling leaves them."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    size = _size(points)
    c = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2] + 0.3 * (hi[2] - lo[2])])
    parts = []
    for _ in range(count):
        d = rng.normal(size=3)
        d[2] *= 0.2
        d /= np.linalg.norm(d)
        w = np.cross(d, [0.0, 0.0, 1.0])
        w /= np.linalg.norm(w)
        parts.append(_grid(c, 0.6 * size * d, 0.004 * size * w, 40, 2))
    return combine(*parts)


EXTRAS = ("shell", "specks", "ossicles", "vertebra", "slab", "streaks")


def ct_like(
    points: np.ndarray,
    faces: np.ndarray,
    rng: np.random.Generator,
    extras=EXTRAS,
    shell_depth: float = 0.012,
) -> Mesh:
    """The mesh with the chosen CT extras added (its own vertices first).

    ``shell_depth`` is the cortex thickness as a fraction of the skull's diagonal (0.012 is
    about 3.5 mm on the bundled atlas)."""
    parts = [(points, faces)]
    makers = {
        "shell": lambda: inner_shell(points, faces, shell_depth * _size(points)),
        "specks": lambda: specks(points, rng),
        "ossicles": lambda: ossicles(points, rng),
        "vertebra": lambda: vertebra(points),
        "slab": lambda: table_slab(points),
        "streaks": lambda: streaks(points, rng),
    }
    for name in extras:
        parts.append(makers[name]())
    return combine(*parts)


def moved(points: np.ndarray, R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    """``s R p + t`` for each row."""
    return s * points @ R.T + t


# ---------------------------------------------------------------------------------------
# the mouse micro-CT scans (../shared/data/mouse-ct)
# ---------------------------------------------------------------------------------------
def mouse_dir() -> Path:
    from tests.helpers import SHARED

    return SHARED / "mouse-ct"


def mouse_surface(name: str, threshold: float = 40.0) -> Mesh:
    """The bone surface of a mouse scan at ``threshold`` (all components, ~120k vertices),
    in the frame of its landmarks (the volume's index-to-world of VTK's reader, mm)."""
    import pyvista as pv

    volume = pv.read(mouse_dir() / f"{name}.nii.gz")
    surf = volume.contour([threshold]).triangulate().clean()
    return np.asarray(surf.points, dtype=np.float64), surf.faces.reshape(-1, 4)[:, 1:].astype(np.int64)


def mouse_landmarks(name: str) -> np.ndarray:
    """(45, 3) manual landmarks of a mouse scan, in the frame of :func:`mouse_surface`."""
    data = json.loads((mouse_dir() / f"{name}.mrk.json").read_text())
    return np.array([p["position"] for p in data["markups"][0]["controlPoints"]], dtype=np.float64)
