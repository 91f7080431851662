"""Build a labelled atlas from one closed surface per structure (BodyParts3D, Slicer exports).

Two ways to combine the parts:

* ``concat``: the parts side by side in one mesh, each vertex labelled by its part. Exact,
  but touching bones stay separate, overlapping shells (like the per-bone STLs).
* ``union``: one surface like a CT isosurface. Each closed part is voxelised into a shared
  grid, the union is taken, marching cubes extracts the boundary, which is smoothed and
  decimated, and each vertex takes the label of the nearest part.

Parts with the same name share one label (so the teeth of a jaw can become one region).
"""

from __future__ import annotations

import csv
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.errors import AtlassegError, MeshReadError
from atlasseg.core.mesh import Label, LabelledMesh, LabelTable, palette_color
from atlasseg.core.progress import Progress, run_to_end
from atlasseg.core.threads import vtk_smp


@dataclass(frozen=True)
class Part:
    """One structure: its surface, the region name and an optional colour."""

    mesh: LabelledMesh
    name: str
    color: tuple[int, int, int] | None = None


def parse_color(text: str) -> tuple[int, int, int] | None:
    """Parse ``#rrggbb``, ``r g b``, ``r;g;b`` or ``r,g,b`` (0-255); empty gives None."""
    text = (text or "").strip()
    if not text:
        return None
    if text.startswith("#") and len(text) == 7:
        try:
            return tuple(int(text[i : i + 2], 16) for i in (1, 3, 5))  # type: ignore[return-value]
        except ValueError:
            raise ValueError(f"cannot read colour {text!r}; use #rrggbb or 'r g b'") from None
    tok = text.replace(";", " ").replace(",", " ").split()
    if len(tok) == 3:
        rgb = tuple(int(t) for t in tok)
        if all(0 <= c <= 255 for c in rgb):
            return rgb  # type: ignore[return-value]
    raise ValueError(f"cannot read colour {text!r}; use #rrggbb or 'r g b'")


def read_names_csv(path: str | os.PathLike) -> dict[str, tuple[str, tuple[int, int, int] | None]]:
    """Read a ``file,name[,colour]`` CSV (a header row is optional; extra columns ignored).

    Returns
    -------
    dict mapping the file's base name to (region name, colour or None).
    """
    path = Path(path)
    if not path.exists():
        raise MeshReadError(f"{path}: no such file")
    try:
        # utf-8-sig: spreadsheet programs often start a CSV with a byte-order mark
        rows = list(csv.reader(path.read_text(encoding="utf-8-sig").splitlines()))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise MeshReadError(f"{path}: not a readable CSV ({exc})") from None
    rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
    if not rows:
        raise MeshReadError(f"{path}: names CSV is empty")
    header = [c.strip().lower() for c in rows[0]]
    if "file" in header and "name" in header:
        fi, ni = header.index("file"), header.index("name")
        ci = next((header.index(c) for c in ("colour", "color", "rgb") if c in header), None)
        body = rows[1:]
    else:
        fi, ni, ci = 0, 1, 2
        body = rows
    out = {}
    for lineno, row in enumerate(body, 2 if body is not rows else 1):
        if len(row) <= max(fi, ni):
            raise MeshReadError(f"{path}:{lineno}: expected file,name[,colour]")
        try:
            color = parse_color(row[ci]) if ci is not None and ci < len(row) else None
        except ValueError as exc:
            raise MeshReadError(f"{path}:{lineno}: {exc}") from None
        out[Path(row[fi].strip().replace("\\", "/")).name] = (row[ni].strip(), color)
    return out


def _label_table(parts: Sequence[Part]) -> tuple[LabelTable, np.ndarray]:
    """One label per distinct name, in order of first appearance; part -> label id."""
    names: dict[str, int] = {}
    labels = []
    part_ids = np.zeros(len(parts), dtype=np.int32)
    for i, part in enumerate(parts):
        if part.name not in names:
            lid = len(names) + 1
            names[part.name] = lid
            labels.append(Label(lid, part.name, part.color or palette_color(lid)))
        part_ids[i] = names[part.name]
    return LabelTable(tuple(labels)), part_ids


def iter_atlas_from_parts(
    parts: Sequence[Part],
    *,
    surface: str = "union",
    target_points: int | None = None,
    voxel_size: float | None = None,
    smoothing_iterations: int = 20,
) -> Iterator[Progress]:
    """Generator building the atlas; yields Progress and returns the LabelledMesh.

    Parameters
    ----------
    parts : sequence of Part
        Closed triangle surfaces in one shared frame.
    surface : "concat" or "union"
    target_points : int, optional
        Approximate vertex count of the result (decimation). For ``concat`` each part is
        decimated by the same ratio.
    voxel_size : float, optional
        Grid spacing for ``union`` (same units as the parts). Default: chosen so the grid
        has about 20 million voxels, capped to [0.4, 2] mm-scale of the part extent / 400.
    """
    if not parts:
        raise AtlassegError("no parts given")
    if surface not in ("concat", "union"):
        raise AtlassegError(f"unknown surface mode {surface!r}; use 'concat' or 'union'")
    if voxel_size is not None and not (np.isfinite(voxel_size) and voxel_size > 0):
        raise AtlassegError(f"voxel size must be a positive number, got {voxel_size}")
    if target_points is not None and target_points < 1:
        raise AtlassegError(f"target points must be a positive number, got {target_points}")
    table, part_ids = _label_table(parts)
    if surface == "concat":
        return (yield from _concat(parts, part_ids, table, target_points))
    return (yield from _union(parts, part_ids, table, target_points, voxel_size, smoothing_iterations))


def atlas_from_parts(parts: Sequence[Part], **kwargs) -> LabelledMesh:
    """Blocking wrapper of :func:`iter_atlas_from_parts`."""
    return run_to_end(iter_atlas_from_parts(parts, **kwargs))


def _poly(points: np.ndarray, faces: np.ndarray):
    import pyvista as pv

    cells = np.hstack([np.full((len(faces), 1), 3, dtype=np.int64), faces]).ravel()
    return pv.PolyData(np.asarray(points, dtype=np.float64), cells)


def _faces_of(poly) -> np.ndarray:
    return poly.faces.reshape(-1, 4)[:, 1:].astype(np.int64)


def _concat(parts, part_ids, table, target_points):
    total = sum(p.mesh.n_points for p in parts)
    ratio = 1.0 if not target_points else min(1.0, target_points / total)
    pts, fcs, labs = [], [], []
    offset = 0
    for i, part in enumerate(parts):
        yield Progress("parts", i / len(parts), f"adding {part.name}")
        p, f = part.mesh.points, part.mesh.faces
        if ratio < 0.999 and part.mesh.n_points > 50:
            small = _poly(p, f).decimate(1.0 - ratio)
            p, f = np.asarray(small.points, dtype=np.float64), _faces_of(small)
        pts.append(p)
        fcs.append(f + offset)
        labs.append(np.full(len(p), part_ids[i], dtype=np.int32))
        offset += len(p)
    yield Progress("parts", 1.0, "done")
    return LabelledMesh(np.concatenate(pts), np.concatenate(fcs), np.concatenate(labs), table)


_MAX_VOXELS = 400e6


def _union_grid(all_pts: np.ndarray, voxel_size: float | None) -> tuple[np.ndarray, np.ndarray, float]:
    """The voxel grid around ``all_pts`` (p, 3): (origin (3,), dims (3,) int, voxel size).

    Refuses a grid too large for memory with the smallest voxel size that fits."""
    lo, hi = all_pts.min(axis=0), all_pts.max(axis=0)
    extent = hi - lo
    if voxel_size is None:
        voxel_size = float(np.cbrt(np.prod(extent) / 20e6))
        voxel_size = float(np.clip(voxel_size, extent.max() / 1000, extent.max() / 150))
    pad = 3 * voxel_size
    origin = lo - pad
    dims = np.ceil((extent + 2 * pad) / voxel_size).astype(int) + 1
    n_voxels = float(np.prod(dims.astype(float)))
    if n_voxels > _MAX_VOXELS:  # about 10 bytes per voxel: refuse before running out of memory
        suggest = voxel_size * float(np.cbrt(n_voxels / _MAX_VOXELS)) * 1.01
        raise AtlassegError(
            f"voxel size {voxel_size:g} gives a grid of {n_voxels:.3g} voxels, too large; "
            f"use a voxel size of at least {suggest:.3g}"
        )
    return origin, dims, voxel_size


def _union(parts, part_ids, table, target_points, voxel_size, smoothing_iterations):
    from vtkmodules.vtkImagingStencil import vtkPolyDataToImageStencil

    origin, dims, voxel_size = _union_grid(np.concatenate([p.mesh.points for p in parts]), voxel_size)
    mask = np.zeros(dims[::-1], dtype=np.uint8)  # (z, y, x) as VTK's x-fastest order
    for i, part in enumerate(parts):
        yield Progress("voxelise", i / len(parts), f"voxelising {part.name}")
        poly = _poly(part.mesh.points, part.mesh.faces)
        stencil = vtkPolyDataToImageStencil()
        stencil.SetInputData(poly)
        stencil.SetOutputOrigin(*origin)
        stencil.SetOutputSpacing(voxel_size, voxel_size, voxel_size)
        plo = np.floor((part.mesh.points.min(axis=0) - origin) / voxel_size).astype(int) - 1
        phi = np.ceil((part.mesh.points.max(axis=0) - origin) / voxel_size).astype(int) + 1
        plo, phi = np.maximum(plo, 0), np.minimum(phi, dims - 1)
        stencil.SetOutputWholeExtent(plo[0], phi[0], plo[1], phi[1], plo[2], phi[2])
        stencil.Update()
        _stencil_into(stencil.GetOutput(), mask, dims)
    if not mask.any():
        raise AtlassegError("the parts enclose no volume at this voxel size (are they closed?)")
    yield Progress("surface", 0.0, "extracting the union surface")
    surf = yield from _mask_surface(mask, dims, origin, voxel_size, smoothing_iterations, target_points)
    pts = np.asarray(surf.points, dtype=np.float64)
    faces = _faces_of(surf)
    yield Progress("surface", 0.8, "labelling vertices by nearest part")
    labels = part_ids[nearest_part(pts, [p.mesh for p in parts])]
    yield Progress("surface", 1.0, "done")
    return LabelledMesh(pts, faces, labels, table)


def _mask_surface(mask, dims, origin, voxel_size, smoothing_iterations, target_points):
    """Generator: the smoothed, decimated isosurface of the (z, y, x) ``mask`` on the grid;
    returns a triangulated pyvista PolyData."""
    import pyvista as pv
    from scipy.ndimage import gaussian_filter
    from vtkmodules.vtkFiltersCore import vtkFlyingEdges3D

    # a light blur gives a sub-voxel isosurface instead of staircase steps
    field = gaussian_filter(mask.astype(np.float32), sigma=0.7)
    image = pv.ImageData(dimensions=tuple(int(d) for d in dims), spacing=(voxel_size,) * 3, origin=origin)
    image.point_data["v"] = field.ravel()  # C order of (z, y, x) == VTK x-fastest
    vtk_smp()
    mc = vtkFlyingEdges3D()
    mc.SetInputData(image)
    mc.SetValue(0, 0.5)
    mc.ComputeNormalsOff()
    mc.ComputeGradientsOff()
    mc.Update()
    surf = pv.wrap(mc.GetOutput()).clean()
    yield Progress("surface", 0.4, f"smoothing {surf.n_points} vertices")
    if smoothing_iterations > 0:
        surf = surf.smooth_taubin(n_iter=smoothing_iterations, pass_band=0.1)
    if target_points and surf.n_points > target_points:
        yield Progress("surface", 0.6, f"decimating to about {target_points} vertices")
        surf = surf.decimate(1.0 - target_points / surf.n_points)
        surf = surf.clean()
    return surf.triangulate()


def nearest_part(points: np.ndarray, meshes: Sequence[LabelledMesh]) -> np.ndarray:
    """Index of the mesh whose *surface* is nearest to each point.

    The nearest vertex is not enough: a bone meshed with large triangles loses its
    boundary to a finely meshed neighbour. Every point of a triangle lies within
    ``reach(v)`` (the longest edge at v) of each of its corners v, so mesh j can beat the
    nearest vertex overall (distance d0) only if ``|x - v| - reach(v) <= d0`` for some
    vertex v of j (tested with one bound for the short-edged 95 % of its vertices and one
    for the rest). Exact point-surface distances are computed only where two or more
    meshes pass this test; the result is exact.

    Parameters
    ----------
    points : (n, 3) float
    meshes : sequence of LabelledMesh

    Returns
    -------
    (n,) int64
    """
    from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
    from vtkmodules.vtkCommonCore import vtkDoubleArray
    from vtkmodules.vtkFiltersCore import vtkImplicitPolyDataDistance

    points = np.ascontiguousarray(points, dtype=np.float64)
    n = len(points)
    all_pts = np.concatenate([m.points for m in meshes])
    owner = np.repeat(np.arange(len(meshes)), [m.n_points for m in meshes])
    d0, idx = cKDTree(all_pts).query(points, workers=-1)
    best = owner[idx].astype(np.int64)
    # candidates per mesh: the rows that mesh j might win
    cands: list[np.ndarray] = []
    n_cand = np.zeros(n, dtype=np.int32)
    for mesh in meshes:
        reach = _vertex_reach(mesh)
        # two vertex groups, each with its own bound: most vertices have short edges, and
        # the few at long slivers must not widen the search for all of them
        short = float(np.percentile(reach, 95))
        hit = np.zeros(n, dtype=bool)
        for group, r in ((reach <= short, short), (reach > short, float(reach.max()))):
            verts = mesh.points[group]
            if len(verts) == 0:
                continue
            lo, hi = verts.min(axis=0), verts.max(axis=0)
            pad = d0 + r
            near = np.flatnonzero(((points >= lo - pad[:, None]) & (points <= hi + pad[:, None])).all(axis=1))
            if near.size == 0:
                continue
            dj, _ = cKDTree(verts).query(points[near], distance_upper_bound=float(pad[near].max()) + 1e-9, workers=-1)
            hit[near[dj <= pad[near] + 1e-9]] = True
        rows = np.flatnonzero(hit)
        cands.append(rows)
        n_cand[rows] += 1
    contested = n_cand >= 2
    best_d = np.full(n, np.inf)
    for j, mesh in enumerate(meshes):
        rows = cands[j][contested[cands[j]]]
        if rows.size == 0:
            continue
        implicit = vtkImplicitPolyDataDistance()
        implicit.SetInput(mesh.to_pyvista())
        out = vtkDoubleArray()
        implicit.FunctionValue(numpy_to_vtk(points[rows], deep=1), out)
        ds = np.abs(vtk_to_numpy(out))
        better = ds < best_d[rows]
        best[rows[better]] = j
        best_d[rows[better]] = ds[better]
    return best


def _vertex_reach(mesh: LabelledMesh) -> np.ndarray:
    """(n,) longest edge at each vertex (0 for unused vertices)."""
    f = mesh.faces
    edge = np.linalg.norm(mesh.points[f] - mesh.points[f[:, [1, 2, 0]]], axis=2)  # (m, 3)
    reach = np.zeros(mesh.n_points)
    for c in range(3):  # edge c joins corners c and c + 1
        np.maximum.at(reach, f[:, c], edge[:, c])
        np.maximum.at(reach, f[:, (c + 1) % 3], edge[:, c])
    return reach


def _stencil_into(stencil, mask: np.ndarray, dims: np.ndarray) -> None:
    """OR the x-runs of a vtkImageStencilData into ``mask`` (z, y, x)."""
    from vtkmodules.vtkImagingStencil import vtkImageStencilToImage

    to_image = vtkImageStencilToImage()
    to_image.SetInputData(stencil)
    to_image.SetInsideValue(1)
    to_image.SetOutsideValue(0)
    to_image.SetOutputScalarTypeToUnsignedChar()
    to_image.Update()
    from vtkmodules.util.numpy_support import vtk_to_numpy

    img = to_image.GetOutput()
    arr = vtk_to_numpy(img.GetPointData().GetScalars())
    ext = img.GetExtent()
    sub = arr.reshape(ext[5] - ext[4] + 1, ext[3] - ext[2] + 1, ext[1] - ext[0] + 1)
    mask[ext[4] : ext[5] + 1, ext[2] : ext[3] + 1, ext[0] : ext[1] + 1] |= sub


def load_parts(
    paths: Sequence[str | os.PathLike],
    names: dict[str, tuple[str, tuple[int, int, int] | None]] | None = None,
) -> list[Part]:
    """Read each part file; its region name comes from ``names`` or the file stem."""
    from atlasseg.core.io import read_mesh

    parts = []
    for path in paths:
        path = Path(path)
        if names and path.name not in names:
            warnings.warn(
                f"{path.name} is not in the names CSV; its region is named {path.stem!r}",
                UserWarning,
                stacklevel=2,
            )
        name, color = (names or {}).get(path.name, (path.stem, None))
        parts.append(Part(read_mesh(path), name, color))
    return parts
