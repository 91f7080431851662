"""Where the elastic stage samples: farthest-point control points and the patient's side.

Neither depends on the atlas's pose or on the other mesh, so the pipeline makes both while
the rigid stage runs: :func:`control_points` (a farthest-point order on the atlas in its
own frame, cached per atlas) and :func:`prepare_target` (the patient's smoothed normals,
subset and KD-tree, an :class:`ElasticTarget`).
"""

from __future__ import annotations

import hashlib
import threading
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.errors import RegistrationError
from atlasseg.core.geometry import (
    check_faces,
    check_normals,
    check_points,
    smooth_normals,
    surface_tree,
    vertex_normals,
)
from atlasseg.core.registration.elastic.params import ElasticParams
from atlasseg.core.registration.elastic.tps import guard_control

_CONTROL_CACHE: dict[tuple, np.ndarray] = {}  # control_points of the last few atlases
_CONTROL_CACHE_SIZE = 4
_CONTROL_LOCK = threading.Lock()


def _check_points(points, name: str) -> np.ndarray:
    return check_points(points, name, error=RegistrationError)


def checked_faces(faces, n: int, name: str = "faces") -> np.ndarray | None:
    """``faces`` as (m, 3) int64 indices into ``n`` points, None for None; a bad or empty
    array raises :class:`atlasseg.core.errors.RegistrationError`
    (:func:`atlasseg.core.geometry.check_faces`)."""
    if faces is None:
        return None
    return check_faces(faces, n, name, allow_empty=False, error=RegistrationError)


def farthest_point_sampling(points, k: int, *, seed: int = 0) -> np.ndarray:
    """Indices of ``k`` well-spread points, greedy farthest-point order.

    Parameters
    ----------
    points : (n, 3) float
    k : int
    seed : int
        Picks the first point and, for large inputs, the candidate subset.

    Returns
    -------
    (min(k, n_distinct),) int64
        Indices into ``points``, in sampling order: every prefix is itself well spread.
        Fewer than ``k`` only when there are fewer distinct points.

    For speed the greedy search runs over at most ``max(5 k, 10000)`` random candidates
    (all points when there are fewer); the spacing is then within a few percent of exact.
    """
    pts = _check_points(points, "points")
    n = len(pts)
    k = int(k)
    if k <= 0 or n == 0:
        return np.zeros(0, dtype=np.int64)
    rng = np.random.default_rng(seed)
    cap = max(5 * k, 10000)
    cand = np.sort(rng.choice(n, cap, replace=False)) if n > cap else np.arange(n)
    cp = pts[cand] - pts[cand].mean(axis=0)
    m = len(cand)
    k = min(k, m)
    out = np.empty(k, dtype=np.int64)
    first = int(rng.integers(m))
    out[0] = first
    # one contiguous array per axis: three subtract-square-adds per step are ~3x faster
    # than an (m, 3) difference and einsum (same arithmetic, so the same order)
    axes = [np.ascontiguousarray(cp[:, a]) for a in range(3)]
    mind = np.zeros(m)
    for x in axes:
        mind += (x - x[first]) ** 2
    d = np.empty(m)
    t = np.empty(m)
    count = 1
    for i in range(1, k):
        j = int(np.argmax(mind))
        if mind[j] <= 0.0:
            break
        out[i] = j
        count += 1
        for a, x in enumerate(axes):
            np.subtract(x, x[j], out=t if a else d)
            if a:
                np.multiply(t, t, out=t)
                np.add(d, t, out=d)
            else:
                np.multiply(d, d, out=d)
        np.minimum(mind, d, out=mind)
    return cand[out[:count]]


def subsample(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    """(min(n, m),) int sorted indices: all of ``range(n)``, or ``m`` of them drawn by ``rng``."""
    return np.arange(n) if n <= m else np.sort(rng.choice(n, m, replace=False))


@dataclass(frozen=True, eq=False)
class ElasticTarget:
    """The patient's side of an elastic registration (:func:`prepare_target`).

    None of it depends on the atlas or its pose, so the pipeline makes it while the rigid
    stage runs. ``points`` (t, 3) are the vertices matched against (all of the patient's,
    or a seeded subset of ``matching.max_target_points``), ``normals`` (t, 3) their
    smoothed unit normals (None without faces), ``tree`` a KD-tree of ``points``;
    ``n_input`` is the patient's vertex count and ``message`` says when a subset is used.
    """

    points: np.ndarray
    normals: np.ndarray | None
    tree: cKDTree
    n_input: int
    message: str = ""


def prepare_target(
    target_points,
    target_faces=None,
    target_normals=None,
    *,
    params: ElasticParams = ElasticParams(),
) -> ElasticTarget:
    """The patient's normals (smoothed over ``matching.normal_passes`` one-rings for the
    point-to-plane fit), subset and KD-tree, for :func:`iter_register_elastic`'s ``target``.

    Parameters
    ----------
    target_points : (p, 3) float
    target_faces : (m, 3) int, optional
    target_normals : (p, 3) float, optional
        Unit vertex normals when already known (else from the faces).
    params : ElasticParams
    """
    p = params
    tgt = _check_points(target_points, "target points")
    n_input = len(tgt)
    tf = checked_faces(target_faces, n_input, "target faces")
    tgt_n = None
    if tf is not None:
        tgt_n = (
            vertex_normals(tgt, tf)
            if target_normals is None
            else check_normals(target_normals, tgt, "target normals", "target point", error=RegistrationError)
        )
        if int(p.solver_iterations) > 0:
            # the patient is noisy: one-ring vertex normals tilt by its noise, and the
            # point-to-plane metric trusts them, so average them over their neighbourhood
            tgt_n = smooth_normals(tgt_n, tf, p.matching.normal_passes)
    message = ""
    if n_input > int(p.matching.max_target_points):
        keep = subsample(n_input, int(p.matching.max_target_points), np.random.default_rng(p.seed + 1))
        message = f"matched on {len(keep)} of the patient's {n_input} vertices"
        tgt = tgt[keep]
        tgt_n = tgt_n[keep] if tgt_n is not None else None
    return ElasticTarget(tgt, tgt_n, surface_tree(tgt), n_input, message)


def control_points(source_points, params: ElasticParams = ElasticParams()) -> np.ndarray:
    """(k,) int64 indices of the control points: a farthest-point order on the atlas.

    The order depends only on distance ratios, so it is the same for the atlas in its own
    frame and after any rotation, translation and uniform scale (up to rounding ties): the
    pipeline picks them while the rigid stage runs. ``k`` is ``n_control``, reduced to fit
    ``memory_limit_mb``.

    The last few atlases' orders are kept (by a digest of the points, ``k`` and the seed):
    a batch, the validation cases and the GUI's re-runs pick them once per atlas (0.12 s
    for 2000 of 60k vertices). The returned array is read-only."""
    src = _check_points(source_points, "source points")
    k, _, _ = guard_control(min(int(params.n_control), len(src)), params.chunk_size, params.memory_limit_mb)
    key = (hashlib.blake2b(src.tobytes(), digest_size=16).digest(), src.shape, k, int(params.seed))
    with _CONTROL_LOCK:
        idx = _CONTROL_CACHE.get(key)
    if idx is None:
        idx = farthest_point_sampling(src, k, seed=params.seed)
        idx.setflags(write=False)
        with _CONTROL_LOCK:
            _CONTROL_CACHE[key] = idx
            while len(_CONTROL_CACHE) > _CONTROL_CACHE_SIZE:
                _CONTROL_CACHE.pop(next(iter(_CONTROL_CACHE)))
    return idx


def checked_control(ctrl_idx, n: int, k: int) -> np.ndarray:
    """``ctrl_idx`` as (k',) int64, or :class:`atlasseg.core.errors.RegistrationError` unless
    it holds 1..k distinct integer indices into ``n`` source points."""
    idx = np.asarray(ctrl_idx)
    if (
        idx.ndim != 1
        or idx.dtype.kind not in "iu"
        or not 0 < len(idx) <= k
        or int(idx.min()) < 0
        or int(idx.max()) >= n
        or len(np.unique(idx)) != len(idx)
    ):
        raise RegistrationError(f"control point indices must be up to {k} distinct indices into the {n} source points")
    return idx.astype(np.int64)
