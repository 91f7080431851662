"""Painting on the vertex graph: region growing, brushes, fills (pure functions).

Every function takes arrays (the CSR adjacency from :func:`core.graph.adjacency`, the
per-vertex ``labels``, points, normals) and returns the **indices of the vertices to change**
as a sorted or BFS-ordered ``(k,) int64`` array. Nothing here mutates its inputs: the caller
turns the indices into an undoable :class:`atlasseg.core.labels.history.LabelEdit`.

Stop rules shared by the growing functions
------------------------------------------
``allowed_mask`` (n,) bool
    Vertices that may be entered at all (e.g. visible, front-facing, not hidden).
``locked`` iterable of label ids
    Vertices carrying one of these labels are never entered (nor changed).
``stop_at_labels`` with ``labels``
    Growth does not enter vertices that carry a label other than 0, the seed's own label or
    ``value`` (the label being painted).
``crease_mask`` (nnz,) bool over the CSR entries of ``adj``
    Crease edges (see :func:`crease_mask`): growth stops at sharp creases. Crease edges are
    never crossed, and vertices on a crease are painted but not grown from (a vertex on the
    crease line also touches the faces beyond it).

The seed itself must pass ``allowed_mask`` and ``locked``; otherwise the result is empty.

The paper's paint tool (Algorithm 1) is :func:`grow_region` with ``n_neighbours=N``: the seed
plus exactly the N vertices that come first in breadth-first order from the seed (fewer only
when the stop rules leave fewer reachable vertices).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import breadth_first_order, dijkstra

# vertex_normals is re-exported: the editor computes its normals through paint
from atlasseg.core.geometry import face_normals, vertex_normals

__all__ = [
    "bfs_order",
    "brush",
    "crease_mask",
    "dihedral_angles",
    "enterable_mask",
    "fill_connected",
    "front_facing_mask",
    "grow_region",
    "vertex_normals",
]


# ---------------------------------------------------------------------------------------
# validation helpers
# ---------------------------------------------------------------------------------------
def _check_adj(adj) -> sp.csr_matrix:
    if not sp.issparse(adj) or adj.shape[0] != adj.shape[1]:
        raise ValueError("adj must be a square scipy.sparse matrix (use core.graph.adjacency)")
    if not isinstance(adj, sp.csr_matrix):
        adj = sp.csr_matrix(adj)
    return adj


def _check_seed(seed, n: int) -> int:
    seed = int(seed)
    if seed < 0 or seed >= n:
        raise ValueError(f"seed vertex {seed} out of range 0..{n - 1}")
    return seed


def _check_mask(mask, n: int, name: str) -> np.ndarray | None:
    if mask is None:
        return None
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (n,):
        raise ValueError(f"{name} must be a (n,) bool array with n={n}, got shape {mask.shape}")
    return mask


def enterable_mask(
    n: int,
    *,
    labels: np.ndarray | None = None,
    seed: int | None = None,
    value: int | None = None,
    stop_at_labels: bool = False,
    locked: Iterable[int] = (),
    allowed_mask: np.ndarray | None = None,
) -> np.ndarray | None:
    """Combine the vertex stop rules into one (n,) bool mask (None means "all allowed").

    Parameters
    ----------
    n : int
        Number of vertices.
    labels : (n,) int, optional
        Needed for ``locked`` and ``stop_at_labels``.
    seed : int, optional
        The seed vertex; its label is never a barrier for ``stop_at_labels``.
    value : int, optional
        The label being painted; never a barrier for ``stop_at_labels``.
    stop_at_labels : bool
        Vertices with another non-zero label are not entered.
    locked : iterable of int
        Label ids whose vertices are not entered.
    allowed_mask : (n,) bool, optional

    Returns
    -------
    (n,) bool or None
    """
    mask = _check_mask(allowed_mask, n, "allowed_mask")
    locked = [int(x) for x in locked]
    if labels is None:
        if locked or stop_at_labels:
            raise ValueError("labels are needed for locked labels or stop_at_labels")
        return mask
    labels = np.asarray(labels)
    if labels.shape != (n,):
        raise ValueError(f"labels must have shape ({n},), got {labels.shape}")
    if locked:
        ok = ~np.isin(labels, locked)
        mask = ok if mask is None else (mask & ok)
    if stop_at_labels:
        keep = [0]
        if seed is not None:
            keep.append(int(labels[int(seed)]))
        if value is not None:
            keep.append(int(value))
        ok = np.isin(labels, keep)
        mask = ok if mask is None else (mask & ok)
    return mask


# ---------------------------------------------------------------------------------------
# breadth-first search
# ---------------------------------------------------------------------------------------
def _entries_of(indptr: np.ndarray, frontier: np.ndarray) -> np.ndarray:
    """CSR entry indices of all rows in ``frontier``, row after row in frontier order."""
    starts = indptr[frontier]
    counts = indptr[frontier + 1] - starts
    total = int(counts.sum())
    if total == 0:
        return np.empty(0, dtype=np.int64)
    offsets = np.repeat(starts - np.concatenate(([0], np.cumsum(counts)[:-1])), counts)
    return offsets + np.arange(total, dtype=np.int64)


def bfs_order(
    adj,
    seed: int,
    *,
    max_count: int | None = None,
    max_levels: int | None = None,
    enterable: np.ndarray | None = None,
    crease_mask: np.ndarray | None = None,
    center: np.ndarray | None = None,
    points: np.ndarray | None = None,
    ball_radius: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Vertices in breadth-first (FIFO queue) order from ``seed``, with their BFS level.

    The order is exactly that of a queue BFS that visits neighbours in CSR column order,
    computed a whole level at a time with numpy (fast for small regions on big meshes).

    Parameters
    ----------
    adj : (n, n) CSR adjacency
    seed : int
    max_count : int, optional
        Stop once this many vertices (seed included) are found; the result is cut to it.
    max_levels : int, optional
        Stop after this many rings around the seed (level 0 is the seed).
    enterable : (n,) bool, optional
        Vertices that may be visited.
    crease_mask : (nnz,) bool, optional
        CSR entries (edges) that may not be crossed.
    points, center, ball_radius : optional
        With all three, only vertices within Euclidean ``ball_radius`` of ``center`` are
        visited (points is (n, 3)).

    Returns
    -------
    order : (k,) int64
        Visited vertices, seed first.
    level : (k,) int32
        Ring index of each visited vertex.
    """
    adj = _check_adj(adj)
    n = adj.shape[0]
    seed = _check_seed(seed, n)
    indptr = adj.indptr.astype(np.int64, copy=False)
    indices = adj.indices
    if enterable is not None and not enterable[seed]:
        return np.empty(0, np.int64), np.empty(0, np.int32)
    visited = np.zeros(n, dtype=bool)
    visited[seed] = True
    parts = [np.array([seed], dtype=np.int64)]
    levels = [np.zeros(1, dtype=np.int32)]
    count = 1
    frontier = parts[0]
    level = 0
    stop_at = _crease_vertices(crease_mask, adj) if crease_mask is not None else None
    ball = None
    if points is not None and center is not None and ball_radius is not None:
        ball = (points, center, float(ball_radius) ** 2)
    while frontier.size and (max_count is None or count < max_count):
        if max_levels is not None and level >= max_levels:
            break
        nb = _next_ring(indptr, indices, frontier, visited, enterable, crease_mask, ball)
        if nb.size == 0:
            break
        visited[nb] = True
        level += 1
        parts.append(nb)
        levels.append(np.full(nb.size, level, dtype=np.int32))
        count += nb.size
        frontier = nb if stop_at is None else nb[~stop_at[nb]]
    order = np.concatenate(parts)
    lev = np.concatenate(levels)
    if max_count is not None and order.size > max_count:
        order, lev = order[:max_count], lev[:max_count]
    return order, lev


def _next_ring(indptr, indices, frontier, visited, enterable, crease_mask, ball) -> np.ndarray:
    """The unvisited, enterable neighbours of ``frontier`` in first-seen (queue) order,
    across no crease, inside the Euclidean ball ``(points, center, radius^2)`` if given."""
    ent = _entries_of(indptr, frontier)
    if crease_mask is not None and ent.size:
        ent = ent[~crease_mask[ent]]
    nb = indices[ent].astype(np.int64, copy=False)
    nb = nb[~visited[nb]]
    if enterable is not None:
        nb = nb[enterable[nb]]
    if ball is not None and nb.size:
        points, center, r2 = ball
        d = points[nb] - center
        nb = nb[np.einsum("ij,ij->i", d, d) <= r2]
    if nb.size == 0:
        return nb
    _, first = np.unique(nb, return_index=True)
    return nb[np.sort(first)]


def _crease_vertices(crease_mask: np.ndarray, adj) -> np.ndarray:
    """(n,) bool: endpoints of crease edges."""
    out = np.zeros(adj.shape[0], dtype=bool)
    out[adj.indices[np.flatnonzero(crease_mask)]] = True
    return out


def _geodesic_within(adj, seed: int, radius: float, points: np.ndarray, enterable, crease_mask) -> np.ndarray:
    """Vertices whose graph (edge-length) distance from ``seed`` is <= ``radius``."""
    # a path of length <= r never leaves the Euclidean ball of radius r: search only there
    cand, _ = bfs_order(
        adj,
        seed,
        enterable=enterable,
        crease_mask=crease_mask,
        points=points,
        center=points[seed],
        ball_radius=radius,
    )
    if cand.size <= 1:
        return cand
    n = adj.shape[0]
    local = np.full(n, -1, dtype=np.int64)
    local[cand] = np.arange(cand.size)
    indptr = adj.indptr.astype(np.int64, copy=False)
    ent = _entries_of(indptr, cand)
    rows = np.repeat(np.arange(cand.size), indptr[cand + 1] - indptr[cand])
    cols = local[adj.indices[ent]]
    keep = cols >= 0
    if crease_mask is not None:
        keep &= ~crease_mask[ent]
        stop_at = _crease_vertices(crease_mask, adj)
        stop_at[seed] = False
        keep &= ~stop_at[cand][rows]
    sub = sp.csr_matrix((adj.data[ent][keep], (rows[keep], cols[keep])), shape=(cand.size, cand.size))
    dist = dijkstra(sub, directed=True, indices=0, limit=float(radius) * (1 + 1e-12))
    return cand[np.isfinite(dist) & (dist <= radius)]


# ---------------------------------------------------------------------------------------
# public tools
# ---------------------------------------------------------------------------------------
def grow_region(
    adj,
    seed: int,
    *,
    n_neighbours: int | None = None,
    rings: int | None = None,
    radius: float | None = None,
    points: np.ndarray | None = None,
    labels: np.ndarray | None = None,
    value: int | None = None,
    stop_at_labels: bool = False,
    locked: Iterable[int] = (),
    crease_mask: np.ndarray | None = None,
    allowed_mask: np.ndarray | None = None,
) -> np.ndarray:
    """Region growing from a seed vertex over the mesh graph (the paper's Algorithm 1).

    Exactly one of ``n_neighbours``, ``rings`` or ``radius`` chooses the extent.

    Parameters
    ----------
    adj : (n, n) scipy.sparse.csr_matrix
        Vertex adjacency; for ``radius`` its weights must be edge lengths
        (``core.graph.adjacency(faces, n, points)``).
    seed : int
        The clicked vertex.
    n_neighbours : int, optional
        Paint the seed and the next ``n_neighbours`` vertices in BFS order: exactly
        ``n_neighbours + 1`` vertices unless the stop rules leave fewer reachable.
    rings : int, optional
        Paint every vertex within ``rings`` edges of the seed.
    radius : float, optional
        Paint every vertex within this geodesic (shortest edge path) distance, in mesh units
        (mm). Needs ``points`` (n, 3).
    labels : (n,) int, optional
        Current labels; needed by ``stop_at_labels`` and ``locked``.
    value : int, optional
        The label being painted (not a barrier for ``stop_at_labels``).
    stop_at_labels, locked, crease_mask, allowed_mask
        Stop rules, see the module docstring.

    Returns
    -------
    (k,) int64
        Vertex indices, in BFS order for ``n_neighbours`` / ``rings`` (seed first), sorted for
        ``radius``. Empty if the seed is not enterable.
    """
    adj = _check_adj(adj)
    n = adj.shape[0]
    seed = _check_seed(seed, n)
    chosen = [x is not None for x in (n_neighbours, rings, radius)]
    if sum(chosen) != 1:
        raise ValueError("give exactly one of n_neighbours, rings or radius")
    if crease_mask is not None:
        crease_mask = np.asarray(crease_mask, dtype=bool)
        if crease_mask.shape != (adj.nnz,):
            raise ValueError(f"crease_mask must have one entry per CSR entry ({adj.nnz})")
    enterable = enterable_mask(
        n,
        labels=labels,
        seed=seed,
        value=value,
        stop_at_labels=stop_at_labels,
        locked=locked,
        allowed_mask=allowed_mask,
    )
    if n_neighbours is not None:
        if int(n_neighbours) < 0:
            raise ValueError(f"n_neighbours must be >= 0, got {n_neighbours}")
        order, _ = bfs_order(
            adj,
            seed,
            max_count=int(n_neighbours) + 1,
            enterable=enterable,
            crease_mask=crease_mask,
        )
        return order
    if rings is not None:
        if int(rings) < 0:
            raise ValueError(f"rings must be >= 0, got {rings}")
        order, _ = bfs_order(adj, seed, max_levels=int(rings), enterable=enterable, crease_mask=crease_mask)
        return order
    return _grow_by_radius(adj, seed, radius, points, enterable, crease_mask)


def _grow_by_radius(adj, seed, radius, points, enterable, crease_mask) -> np.ndarray:
    if points is None:
        raise ValueError("radius growth needs the (n, 3) points")
    if not np.isfinite(radius) or radius < 0:
        raise ValueError(f"radius must be a finite value >= 0, got {radius}")
    points = np.asarray(points, dtype=np.float64)
    if enterable is not None and not enterable[seed]:
        return np.empty(0, dtype=np.int64)
    return np.sort(_geodesic_within(adj, seed, float(radius), points, enterable, crease_mask))


#: A brush vertex may be at most this many times the radius away along mesh edges. Edge paths
#: overestimate surface distance by a few percent (more on irregular meshes), so this keeps the
#: dab round while still refusing vertices reached only round a rim or fold.
BRUSH_PATH_SLACK = 1.5


def brush(
    points: np.ndarray,
    adj,
    center_vertex: int,
    radius_mm: float,
    allowed_mask: np.ndarray | None = None,
    *,
    labels: np.ndarray | None = None,
    locked: Iterable[int] = (),
    crease_mask: np.ndarray | None = None,
    center_point: np.ndarray | None = None,
) -> np.ndarray:
    """One brush dab: a round, surface-connected patch around ``center_vertex``.

    A vertex is in the dab when it lies within Euclidean ``radius_mm`` of the centre **and**
    is reachable from it along mesh edges of total length <= ``BRUSH_PATH_SLACK * radius_mm``
    (through allowed vertices only). So the dab is round on the surface but never jumps
    through a thin wall to the far surface the way a Euclidean sphere would; pass a
    front-facing / visible ``allowed_mask`` to also keep it off back faces round a rim.

    Parameters
    ----------
    points : (n, 3) float
    adj : (n, n) CSR with edge-length weights
    center_vertex : int
    radius_mm : float >= 0
    allowed_mask : (n,) bool, optional
    labels, locked, crease_mask : optional stop rules (see the module docstring)
    center_point : (3,) float, optional
        The exact surface point under the cursor; the Euclidean radius is measured from it
        (default: from the centre vertex, whose patch is grown along the surface).

    Returns
    -------
    (k,) int64 sorted vertex indices (the centre included when allowed).
    """
    pts = np.asarray(points, dtype=np.float64)
    idx = grow_region(
        adj,
        center_vertex,
        radius=BRUSH_PATH_SLACK * float(radius_mm),
        points=pts,
        labels=labels,
        locked=locked,
        crease_mask=crease_mask,
        allowed_mask=allowed_mask,
    )
    centre = pts[int(center_vertex)] if center_point is None else np.asarray(center_point, float)
    if centre.shape != (3,) or not np.isfinite(centre).all():
        raise ValueError(f"center_point must be a finite (3,) point, got {center_point!r}")
    d = pts[idx] - centre
    return idx[np.einsum("ij,ij->i", d, d) <= float(radius_mm) ** 2]


def fill_connected(
    adj,
    labels: np.ndarray,
    seed: int,
    *,
    crease_mask: np.ndarray | None = None,
    allowed_mask: np.ndarray | None = None,
) -> np.ndarray:
    """The connected region of vertices sharing the seed's label (a bucket fill).

    Clicking an unlabelled vertex returns its whole unlabelled patch, bounded by labelled
    vertices (and by creases / the allowed mask if given).

    Parameters
    ----------
    adj : (n, n) CSR adjacency
    labels : (n,) int
    seed : int

    Returns
    -------
    (k,) int64 sorted vertex indices.
    """
    adj = _check_adj(adj)
    n = adj.shape[0]
    seed = _check_seed(seed, n)
    labels = np.asarray(labels)
    if labels.shape != (n,):
        raise ValueError(f"labels must have shape ({n},), got {labels.shape}")
    same = labels == labels[seed]
    allowed = _check_mask(allowed_mask, n, "allowed_mask")
    if allowed is not None:
        same &= allowed
        if not same[seed]:
            return np.empty(0, dtype=np.int64)
    indptr = adj.indptr.astype(np.int64, copy=False)
    rows = np.repeat(np.arange(n), np.diff(indptr))
    keep = same[rows] & same[adj.indices]
    if crease_mask is not None:
        crease_mask = np.asarray(crease_mask, dtype=bool)
        stop_at = _crease_vertices(crease_mask, adj)
        stop_at[seed] = False
        keep &= ~crease_mask & ~stop_at[rows]
    new_indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows[keep], minlength=n), out=new_indptr[1:])
    sub = sp.csr_matrix((np.ones(int(keep.sum()), dtype=np.int8), adj.indices[keep], new_indptr), shape=(n, n))
    order = breadth_first_order(sub, seed, directed=True, return_predecessors=False)
    return np.sort(order.astype(np.int64))


# ---------------------------------------------------------------------------------------
# visibility and creases (normals: atlasseg.core.geometry)
# ---------------------------------------------------------------------------------------
def front_facing_mask(
    normals: np.ndarray,
    view_direction: np.ndarray | None = None,
    *,
    points: np.ndarray | None = None,
    camera_position: np.ndarray | None = None,
    indices: np.ndarray | None = None,
) -> np.ndarray:
    """Which vertices face the camera.

    Parameters
    ----------
    normals : (n, 3) float
        Outward unit vertex normals.
    view_direction : (3,) float, optional
        Direction the camera looks in (camera to focal point), for a parallel projection.
    points, camera_position : (n, 3) and (3,) float, optional
        For a perspective camera: the direction is taken per vertex from the camera.
    indices : (k,) int, optional
        Evaluate only these vertices (the result then has shape (k,)).

    Returns
    -------
    (n,) or (k,) bool
        True where ``dot(normal, direction) < 0``.
    """
    normals = np.asarray(normals, dtype=np.float64)
    if indices is not None:
        normals = normals[indices]
    if camera_position is not None and points is not None:
        pts = np.asarray(points, dtype=np.float64)
        if indices is not None:
            pts = pts[indices]
        d = pts - np.asarray(camera_position, dtype=np.float64)
        return np.einsum("ij,ij->i", normals, d) < 0
    if view_direction is None:
        raise ValueError("give view_direction, or points and camera_position")
    return normals @ np.asarray(view_direction, dtype=np.float64) < 0


def dihedral_angles(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angle between the normals of the two faces at each interior edge.

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int

    Returns
    -------
    edges : (e, 2) int64
        Edges shared by at least two faces, ``edges[:, 0] < edges[:, 1]``.
    angles : (e,) float64
        Degrees in [0, 180]: 0 on a flat surface, large at a sharp crease. For an edge with
        more than two faces the largest angle between its first and any other face is used.
    """
    f = np.asarray(faces, dtype=np.int64)
    fn = face_normals(points, f)
    norm = np.linalg.norm(fn, axis=1, keepdims=True)
    fn = np.divide(fn, norm, out=np.zeros_like(fn), where=norm > 0)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e.sort(axis=1)
    face_of = np.tile(np.arange(len(f)), 3)
    n = int(f.max()) + 1
    key = e[:, 0] * n + e[:, 1]
    order = np.argsort(key, kind="stable")
    key, face_of = key[order], face_of[order]
    starts = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    group_len = np.diff(np.r_[starts, key.size])
    first_face = face_of[np.repeat(starts, group_len)]
    cos = np.einsum("ij,ij->i", fn[first_face], fn[face_of])
    cos = np.clip(cos, -1.0, 1.0)
    # min cosine per edge group (largest angle), skipping the face itself
    cos[np.r_[starts]] = 2.0
    min_cos = np.minimum.reduceat(cos, starts)
    interior = group_len >= 2
    k = key[starts][interior]
    return np.stack([k // n, k % n], axis=1), np.degrees(np.arccos(min_cos[interior]))


def crease_mask(adj, points: np.ndarray, faces: np.ndarray, angle_deg: float) -> np.ndarray:
    """CSR-entry mask of crease edges whose dihedral angle exceeds ``angle_deg``.

    Parameters
    ----------
    adj : (n, n) CSR adjacency of the same mesh
    points : (n, 3) float
    faces : (m, 3) int
    angle_deg : float
        Threshold in degrees (e.g. 60); edges bending more than this are creases.

    Returns
    -------
    (nnz,) bool
        True for both CSR entries (i, j) and (j, i) of every crease edge; pass it as
        ``crease_mask`` to the growing functions.
    """
    adj = _check_adj(adj)
    n = adj.shape[0]
    e, ang = dihedral_angles(points, faces)
    m = int(np.asarray(faces).max()) + 1
    ckey = np.sort(e[ang > float(angle_deg), 0] * m + e[ang > float(angle_deg), 1])
    indptr = adj.indptr.astype(np.int64, copy=False)
    rows = np.repeat(np.arange(n, dtype=np.int64), np.diff(indptr))
    cols = adj.indices.astype(np.int64)
    ekey = np.minimum(rows, cols) * m + np.maximum(rows, cols)
    if ckey.size == 0:
        return np.zeros(adj.nnz, dtype=bool)
    pos = np.clip(np.searchsorted(ckey, ekey), 0, ckey.size - 1)
    return ckey[pos] == ekey
