"""Rigid and similarity registration: robust ICP with a unit-quaternion closed form.

The stage follows the paper ("Automatic mesh segmentation using atlas projection and thin
plate spline"): iterate closest-point matching and the closed-form absolute-orientation step
of Horn (1987) / Besl & McKay (1992), with a unit quaternion for the rotation, until the
relative change of the RMS distance falls under a tolerance or ``kmax`` iterations are done.

Additions that make it work on real skulls from any start:

* **Global start.** The scale is pre-estimated as the ratio of the RMS radii about the
  centroids. Up to 24 initial poses are built in the principal-axis frames of the two clouds
  (the 24 proper rotations of the octahedral group, so every candidate is a rotation with
  det = +1, never a reflection). Each candidate gets a short ICP on a small subsample; the
  best few get a longer one, and the best by trimmed RMS is refined fully.
* **Trimming.** In each direction only ``trim_fraction`` of the closest correspondences
  are used, and only those within ``max_distance`` and within ``MEDIAN_CUTOFF`` times the
  smaller of the two directions' median distances.
* **Symmetric matching.** With ``symmetric=True`` both source->target and target->source
  matches enter the closed form, each trimmed independently. When one cloud is a part of
  the other (a cranium without mandible, a skull with its top cropped), the direction from
  the part to the whole is always reliable, and trimming removes the unmatched remainder
  from the other direction.
* **Ranking.** Poses are compared by ``rms / inlier_fraction**2`` (as in Chetverikov's
  trimmed ICP) so that matching a small part well does not win.
* **Fallback search.** The principal axes of a partial cloud can be far from those of the
  whole. When the best principal-axis pose still looks wrong (the two directions' median
  distances disagree, both are many vertex spacings, or the better one has a long tail),
  48 rotations spread evenly over SO(3) are tried the same way, first as if the target
  were a part of the source: matching from the target only (so that the unmatched rest of
  the source cannot shrink the source into the part while the pose is far off), at 1, 1.2
  and 1.45 times the pre-estimated scale (a part's RMS radius is the smaller), ranked by
  the score of both directions. Only if that pose still looks wrong are the same rotations
  tried with both directions at 0.7, 1 and 1.4 times the scale.
* **Part polish.** When the final pose says that the target is a part of the source (the
  source->target median distance is over 1.2 times the other, and at least 30% of the
  source is matched), the source points next to the part's rim still pull the source into
  it; a last one-way refinement from the target removes that bias of the scale.
* **Failure.** A final pose that still looks wrong is reported as ``failed``; directions
  that disagree are accepted only as a target that is a part of the source (as above).
* **Acceleration.** Point-to-point ICP creeps along sliding directions; while successive
  steps point the same way they are stretched (Besl & McKay's idea), falling back to the
  plain step when that raises the RMS.
* **Speed.** The KD-trees of both full clouds are built once (``cKDTree``, all cores); the
  iterations use spatially even subsamples (one random point per occupied voxel, seeded).

The transform maps source to target: ``x' = s R x + t``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Generator
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.errors import ConfigError, RegistrationError
from atlasseg.core.progress import Progress, run_to_end

__all__ = [
    "RigidParams",
    "RigidResult",
    "iter_register_rigid",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "register_rigid",
    "similarity_from_correspondences",
]

STAGE = "rigid"

# ``scale="auto"``: a fitted scale within this relative distance of 1 is replaced by exactly 1.
AUTO_SCALE_TOLERANCE = 0.01
# Correspondences farther than this many times the smaller of the two directional median
# distances (but at least this many vertex spacings) are outliers.
MEDIAN_CUTOFF = 4.0
# A fit is marked failed when its RMS exceeds this fraction of the target's RMS radius ...
FAIL_RMS_FRACTION = 0.1
# ... or when fewer than this fraction of the sampled points found a correspondence.
FAIL_INLIER_FRACTION = 0.25
# Global search: sample size and iterations of the short ICP run from every candidate, and
# how many of the best candidates get a longer run before the final refinement.
COARSE_SAMPLES = 500
COARSE_ITERATIONS = 10
MEDIUM_SAMPLES = 1500
MEDIUM_KEEP = 3
MEDIUM_ITERATIONS = 15
# Fallback search when the best principal-axis pose looks wrong (see _Problem.loose):
# this many rotations evenly spread over SO(3) ...
EXPLORE_TRIGGER = 6.0
EXPLORE_RATIO = 1.5
EXPLORE_CANDIDATES = 48
# ... each at these multiples of the pre-estimated scale (which a partial cloud biases).
EXPLORE_SCALES = (0.7, 1.0, 1.4)
# The spread search first assumes that the target is a part of the source: the part's RMS
# radius is the smaller, so the scale is at least the pre-estimate. It refines more of its
# best candidates, since the one-way ranking of the short runs is less sharp.
PART_SCALES = (1.0, 1.2, 1.45)
EXPLORE_KEEP = 6
# A final pose whose target is a part of the source must still match this fraction of the
# source points (see _Problem.loose).
MIN_OVERLAP = 0.3
# ... and such a pose is polished matching from the target only when the source->target
# median distance is over PART_RATIO times the target->source one.
PART_RATIO = 1.2
# A pose also looks wrong when, in each direction, the TAIL_QUANTILE of the distances is over
# TAIL_RATIO times their median and TAIL_TRIGGER vertex spacings of the searched cloud (the
# direction from a part to the whole of a right pose gives about 2-2.7 times the median,
# also across subjects; surface noise alone 2.4).
TAIL_QUANTILE = 0.9
TAIL_RATIO = 3.0
TAIL_TRIGGER = 4.5
# Extrapolation of the ICP steps: successive steps whose directions have a cosine above
# ACCEL_COS are stretched, by up to ACCEL_MAX times.
ACCEL_COS = 0.9
ACCEL_MAX = 16.0
# Candidate poses are ranked by rms / inlier_fraction ** SCORE_POWER.
SCORE_POWER = 2.0
# Queries smaller than this run on one thread (starting threads costs more than it saves).
PARALLEL_QUERY_MIN = 2000


# ---------------------------------------------------------------------------------------
# parameters and result
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RigidParams:
    """Options of :func:`iter_register_rigid`.

    Attributes
    ----------
    scale : bool or "auto"
        ``True`` fits a similarity (uniform scale), ``False`` a rigid motion (scale 1).
        ``"auto"`` fits a similarity and falls back to scale 1 when the fitted scale is
        within 1% (``AUTO_SCALE_TOLERANCE``) of 1.
    scale_bounds : (float, float)
        Allowed scale, **relative to the RMS-radius pre-estimate** ``s0 = rms_radius(target)
        / rms_radius(source)``: the fitted scale is kept within ``[lo * s0, hi * s0]``. A fit
        that ends on a bound is marked failed. Relative bounds work whatever the units of the
        two meshes (mm against metres, say).
    max_iterations : int
        ``kmax`` of the final refinement.
    tolerance : float
        Stop when the relative change of the trimmed RMS between two iterations is smaller.
    trim_fraction : float in (0, 1]
        Fraction of the closest correspondences kept in each direction.
    max_distance : float or None
        Correspondences farther than this (target units) are dropped.
    n_samples : int
        Points subsampled (spatially even, seeded) from each cloud for the iterations.
    global_init : bool
        Try principal-axis poses (proper rotations only); otherwise start from the centroid
        alignment with the identity rotation (and the pre-estimated scale).
    n_candidates : int
        Number of principal-axis poses tried, 1..24 (the 4 axis-sign flips come first).
    symmetric : bool
        Match in both directions (source->target and target->source).
    seed : int
        Seed of the subsampling; results are deterministic for a given seed.
    """

    scale: bool | str = "auto"
    scale_bounds: tuple[float, float] = (0.2, 5.0)
    max_iterations: int = 60
    tolerance: float = 1e-5
    trim_fraction: float = 0.9
    max_distance: float | None = None
    n_samples: int = 4000
    global_init: bool = True
    n_candidates: int = 24
    symmetric: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if self.scale not in (True, False, "auto"):
            raise ConfigError(f"rigid scale must be true, false or 'auto', got {self.scale!r}")
        lo, hi = (float(v) for v in self.scale_bounds)
        if not (0.0 < lo <= 1.0 <= hi) or not math.isfinite(hi):
            raise ConfigError(
                f"rigid scale_bounds must satisfy 0 < lo <= 1 <= hi, got {self.scale_bounds}"
            )
        object.__setattr__(self, "scale_bounds", (lo, hi))
        if int(self.max_iterations) < 1:
            raise ConfigError(f"rigid max_iterations must be >= 1, got {self.max_iterations}")
        if not (float(self.tolerance) >= 0.0):
            raise ConfigError(f"rigid tolerance must be >= 0, got {self.tolerance}")
        if not (0.0 < float(self.trim_fraction) <= 1.0):
            raise ConfigError(f"rigid trim_fraction must be in (0, 1], got {self.trim_fraction}")
        if self.max_distance is not None and not (float(self.max_distance) > 0.0):
            raise ConfigError(f"rigid max_distance must be > 0 or None, got {self.max_distance}")
        if int(self.n_samples) < 10:
            raise ConfigError(f"rigid n_samples must be >= 10, got {self.n_samples}")
        if not (1 <= int(self.n_candidates) <= 24):
            raise ConfigError(f"rigid n_candidates must be in 1..24, got {self.n_candidates}")


@dataclass(frozen=True, eq=False)
class RigidResult:
    """The fitted transform ``x' = s R x + t`` (source -> target) and how well it fits.

    Attributes
    ----------
    matrix : (4, 4) float64
        Homogeneous matrix ``[[s R, t], [0, 1]]``.
    rotation : (3, 3) float64
        Proper rotation, det = +1.
    quaternion : (4,) float64
        Unit quaternion ``[q0, q1, q2, q3]`` of ``rotation``, scalar part ``q0 >= 0``.
    translation : (3,) float64
        ``t = [q4, q5, q6]``.
    scale : float
        ``s`` (1.0 for a rigid fit).
    rms : float
        RMS of the trimmed inlier distances at the end (target units).
    inlier_fraction : float
        Fraction of the sampled correspondences kept by the trimming at the end.
    iterations : int
        Iterations of the final refinement.
    converged : bool
        The relative RMS change fell below ``tolerance`` before ``max_iterations``.
    failed : bool
        The fit is poor; ``message`` says why.
    message : str
    """

    matrix: np.ndarray
    rotation: np.ndarray
    quaternion: np.ndarray
    translation: np.ndarray
    scale: float
    rms: float
    inlier_fraction: float
    iterations: int
    converged: bool
    failed: bool
    message: str
    extra: dict = field(default_factory=dict, repr=False)

    def __repr__(self) -> str:
        q = ", ".join(f"{v:.4f}" for v in self.quaternion)
        t = ", ".join(f"{v:.4g}" for v in self.translation)
        return (
            f"RigidResult(scale={self.scale:.5g}, quaternion=[{q}], translation=[{t}], "
            f"rms={self.rms:.4g}, inlier_fraction={self.inlier_fraction:.3f}, "
            f"iterations={self.iterations}, converged={self.converged}, failed={self.failed}, "
            f"message={self.message!r})"
        )

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Map (n, 3) source-space points to target space; returns (n, 3) float64."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise RegistrationError(f"points must be (n, 3), got shape {pts.shape}")
        return pts @ (self.scale * self.rotation).T + self.translation

    def to_dict(self) -> dict:
        """A JSON-serialisable summary (lists, floats, ints, bools, str)."""
        out = {
            "matrix": [[float(v) for v in row] for row in self.matrix],
            "quaternion": [float(v) for v in self.quaternion],
            "translation": [float(v) for v in self.translation],
            "scale": float(self.scale),
            "rms": float(self.rms),
            "inlier_fraction": float(self.inlier_fraction),
            "iterations": int(self.iterations),
            "converged": bool(self.converged),
            "failed": bool(self.failed),
            "message": str(self.message),
        }
        for key, val in self.extra.items():
            out[key] = val
        return out


# ---------------------------------------------------------------------------------------
# quaternion helpers and the closed form
# ---------------------------------------------------------------------------------------
def quaternion_to_matrix(q) -> np.ndarray:
    """(3, 3) rotation of the quaternion ``q = [q0, q1, q2, q3]`` (scalar first).

    ``q`` is normalised first; a zero quaternion raises :class:`RegistrationError`.
    """
    q = np.asarray(q, dtype=np.float64).reshape(-1)
    if q.shape != (4,):
        raise RegistrationError(f"a quaternion has 4 components, got shape {q.shape}")
    norm = float(np.linalg.norm(q))
    if not math.isfinite(norm) or norm == 0.0:
        raise RegistrationError("quaternion must be finite and non-zero")
    w, x, y, z = q / norm
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def matrix_to_quaternion(R) -> np.ndarray:
    """(4,) unit quaternion ``[q0, q1, q2, q3]`` with ``q0 >= 0`` of a (3, 3) rotation.

    Uses the eigenvector of Bar-Itzhack's symmetric 4x4 matrix, which also gives the nearest
    rotation's quaternion when ``R`` is slightly non-orthogonal. A matrix with det <= 0 (a
    reflection) raises :class:`RegistrationError`.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise RegistrationError(f"rotation must be a finite (3, 3) matrix, got shape {R.shape}")
    if np.linalg.det(R) <= 0:
        raise RegistrationError("matrix is not a proper rotation (det <= 0: a reflection)")
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = R
    K = np.array(
        [
            [xx + yy + zz, zy - yz, xz - zx, yx - xy],
            [zy - yz, xx - yy - zz, xy + yx, xz + zx],
            [xz - zx, xy + yx, yy - xx - zz, yz + zy],
            [yx - xy, xz + zx, yz + zy, zz - xx - yy],
        ]
    ) / 3.0
    _, vecs = np.linalg.eigh(K)
    q = vecs[:, -1]
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def _horn(src_c: np.ndarray, dst_c: np.ndarray, w: np.ndarray | None) -> tuple[np.ndarray, float]:
    """Rotation (3, 3) and ``sum w dst.(R src)`` for centred correspondences (Horn 1987)."""
    S = (src_c * w[:, None]).T @ dst_c if w is not None else src_c.T @ dst_c
    (sxx, sxy, sxz), (syx, syy, syz), (szx, szy, szz) = S
    N = np.array(
        [
            [sxx + syy + szz, syz - szy, szx - sxz, sxy - syx],
            [syz - szy, sxx - syy - szz, sxy + syx, szx + sxz],
            [szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy],
            [sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz],
        ]
    )
    vals, vecs = np.linalg.eigh(N)
    return quaternion_to_matrix(vecs[:, -1]), float(vals[-1])


def similarity_from_correspondences(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, *, with_scale: bool
) -> tuple[np.ndarray, np.ndarray, float]:
    """Closed-form least-squares ``dst ~ s R src + t`` from paired points.

    The rotation is the unit quaternion that is the eigenvector of the largest eigenvalue
    of Horn's symmetric 4x4 matrix ``N`` (Horn 1987; Besl & McKay 1992), so it is always a
    proper rotation. With ``with_scale`` the scale is Umeyama's
    ``s = sum w dst'.(R src') / sum w |src'|^2`` (primes: centred on the weighted
    centroids), which is the least-squares scale for that rotation.

    Parameters
    ----------
    src, dst : (n, 3) float
        Paired points, n >= 3.
    weights : (n,) float >= 0, optional
    with_scale : bool

    Returns
    -------
    R : (3, 3) float64, det = +1
    t : (3,) float64
    s : float (1.0 when ``with_scale`` is False)
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or dst.shape != src.shape:
        raise RegistrationError(
            f"src and dst must both be (n, 3) with the same n, got {src.shape} and {dst.shape}"
        )
    if len(src) < 3:
        raise RegistrationError(f"need at least 3 correspondences, got {len(src)}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise RegistrationError("correspondences contain NaN or infinite coordinates")
    if weights is None:
        w = None
        mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    else:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(src),) or not np.isfinite(w).all() or (w < 0).any():
            raise RegistrationError("weights must be (n,) finite and >= 0")
        total = float(w.sum())
        if total <= 0:
            raise RegistrationError("weights sum to zero")
        w = w / total
        mu_s, mu_d = w @ src, w @ dst
    src_c = src - mu_s
    dst_c = dst - mu_d
    R, corr = _horn(src_c, dst_c, w)
    s = 1.0
    if with_scale:
        var = float(((src_c**2).sum(axis=1) * w).sum() if w is not None else (src_c**2).sum())
        if var <= 0:
            raise RegistrationError("source correspondences are all at one point: no scale")
        s = corr / var
        if not s > 0:
            raise RegistrationError("correspondences give a non-positive scale")
    t = mu_d - s * (R @ mu_s)
    return R, t, float(s)


# ---------------------------------------------------------------------------------------
# input checks, sampling, initial poses
# ---------------------------------------------------------------------------------------
def _validate_cloud(points, name: str) -> np.ndarray:
    try:
        pts = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RegistrationError(f"{name} points are not numeric: {exc}") from None
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise RegistrationError(f"{name} points must be an (n, 3) array, got shape {pts.shape}")
    if len(pts) < 4:
        raise RegistrationError(f"{name} has {len(pts)} points; rigid registration needs >= 4")
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        raise RegistrationError(
            f"{name} has {int((~finite).sum())} points with NaN or infinite coordinates "
            f"(first at index {int(np.flatnonzero(~finite)[0])})"
        )
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred[:: max(1, len(pts) // 20000)], compute_uv=False)
    if sv[0] <= 1e-12 * max(1.0, float(np.abs(pts).max())):
        raise RegistrationError(f"{name} points all coincide: nothing to register")
    if sv[1] <= 1e-6 * sv[0]:
        raise RegistrationError(f"{name} points are (nearly) collinear: the rotation is undefined")
    return np.ascontiguousarray(pts)


def _subsample(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of about ``n`` spatially even points: one random point per occupied voxel."""
    total = len(points)
    if total <= n:
        return np.arange(total)
    pool = rng.permutation(total)[: min(total, 8 * n)]
    p = points[pool]
    lo = p.min(axis=0)
    ext = np.maximum(p.max(axis=0) - lo, 1e-12)
    # surfaces fill voxels ~ area / h^2: start from the bounding-box area guess
    area = 2.0 * (ext[0] * ext[1] + ext[1] * ext[2] + ext[0] * ext[2])
    h = math.sqrt(area / n) * 0.5
    first = np.arange(len(p))
    for _ in range(10):
        cells = np.floor((p - lo) / h).astype(np.int64)
        dims = cells.max(axis=0) + 1
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        _, first = np.unique(keys, return_index=True)
        m = len(first)
        if n <= m <= 1.25 * n:
            break
        h *= math.sqrt(m / (1.1 * n)) if m > 0 else 0.5
    chosen = pool[first]
    if len(chosen) > n:
        chosen = rng.choice(chosen, n, replace=False)
    elif len(chosen) < n:
        rest = np.setdiff1d(pool, chosen, assume_unique=True)
        chosen = np.concatenate([chosen, rng.choice(rest, n - len(chosen), replace=False)])
    return np.sort(chosen)


def _octahedral_rotations() -> list[np.ndarray]:
    """The 24 proper rotations that map coordinate axes to coordinate axes.

    Ordered: the 4 sign flips of the axes in place first (the poses that match principal
    axes of equal rank), then the permutations.
    """
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            G = np.zeros((3, 3))
            G[np.arange(3), perm] = signs
            if np.linalg.det(G) > 0:
                out.append(G)
    return out


def _spread_quaternions(n: int) -> np.ndarray:
    """(n, 4) unit quaternions evenly spread over SO(3) (super-Fibonacci, Alexa 2022)."""
    phi = math.sqrt(2.0)
    psi = 1.533751168755204288118041
    i = np.arange(n) + 0.5
    r = np.sqrt(i / n)
    big = np.sqrt(1.0 - i / n)
    alpha = 2.0 * np.pi * i / phi
    beta = 2.0 * np.pi * i / psi
    q = np.stack([big * np.cos(beta), r * np.sin(alpha), r * np.cos(alpha), big * np.sin(beta)], 1)
    return q


def _principal_frame(points: np.ndarray) -> np.ndarray:
    """(3, 3) columns = principal axes (largest variance first), det = +1."""
    c = points - points.mean(axis=0)
    _, vecs = np.linalg.eigh(c.T @ c)
    E = vecs[:, ::-1].copy()
    if np.linalg.det(E) < 0:
        E[:, 2] *= -1
    return E


# ---------------------------------------------------------------------------------------
# ICP
# ---------------------------------------------------------------------------------------
@dataclass
class _State:
    R: np.ndarray
    t: np.ndarray
    s: float
    rms: float = math.inf
    score: float = math.inf
    inlier_fraction: float = 0.0
    iterations: int = 0
    converged: bool = False
    at_bound: bool = False


def _spacing(tree: cKDTree, rng: np.random.Generator, n: int = 500) -> float:
    """Median distance from a vertex to its nearest other vertex (on a random subset)."""
    data = tree.data
    idx = rng.choice(len(data), min(n, len(data)), replace=False)
    d, _ = tree.query(data[idx], k=2)
    gaps = d[:, 1]
    gaps = gaps[gaps > 0]
    return float(np.median(gaps)) if len(gaps) else 0.0


def _workers(n_queries: int) -> int:
    return -1 if n_queries >= PARALLEL_QUERY_MIN else 1


class _Problem:
    """The two clouds, their trees and samples, and the trimming rules."""

    def __init__(self, src, tgt, params: RigidParams, rng: np.random.Generator):
        self.src, self.tgt, self.params = src, tgt, params
        self.s_idx = _subsample(src, int(params.n_samples), rng)
        self.t_idx = _subsample(tgt, int(params.n_samples), rng)
        # trees of the full clouds for accurate matches, and of the samples for the coarse
        # level (queries far from a big cloud are slow, and wrong poses put them far)
        self.trees = {
            "full": (cKDTree(tgt), cKDTree(src) if params.symmetric else None),
            "sample": (
                cKDTree(tgt[self.t_idx]),
                cKDTree(src[self.s_idx]) if params.symmetric else None,
            ),
        }
        self.tree_index = {"full": (None, None), "sample": (self.t_idx, self.s_idx)}
        self.c_s = src[self.s_idx].mean(axis=0)
        c_t = tgt[self.t_idx].mean(axis=0)
        self.r_t = math.sqrt(float(((tgt[self.t_idx] - c_t) ** 2).sum(axis=1).mean()))
        # typical vertex spacing of each tree: the floor of the outlier cutoff
        self.spacing = {
            key: tuple(_spacing(tree, rng) if tree is not None else 0.0 for tree in pair)
            for key, pair in self.trees.items()
        }
        # coarser levels: spatially even subsets of the samples
        self.levels = {"full": (self.s_idx, self.t_idx)}
        for name, size in (("medium", MEDIUM_SAMPLES), ("coarse", COARSE_SAMPLES)):
            n_l = min(size, int(params.n_samples))
            self.levels[name] = (
                self.s_idx[_subsample(src[self.s_idx], n_l, rng)],
                self.t_idx[_subsample(tgt[self.t_idx], n_l, rng)],
            )

    def _keep(self, d: np.ndarray, fraction: float, cutoff: float | None) -> np.ndarray:
        n = len(d)
        k = max(3, math.ceil(fraction * n))
        keep = np.ones(n, dtype=bool)
        if k < n:
            thr = np.partition(d, k - 1)[k - 1]
            keep &= d <= thr
        if cutoff is not None:
            keep &= d <= cutoff
        if self.params.max_distance is not None:
            keep &= d <= float(self.params.max_distance)
        return keep

    def match(self, st: _State, level: str, only: str | None = None):
        """Correspondence pairs (src_pts, dst_pts, distances, spacing), one per direction.

        ``only="target"`` matches target->source only (the target is taken to be a part of
        the source), ``only="source"`` source->target only; ``None`` both (if symmetric).
        """
        s_idx, t_idx = self.levels[level]
        which = "sample" if level == "coarse" else "full"
        tree_t, tree_s = self.trees[which]
        map_t, map_s = self.tree_index[which]
        gap_t, gap_s = self.spacing[which]
        s_pts = self.src[s_idx]
        pairs = []
        if only != "target":
            x = s_pts @ (st.s * st.R).T + st.t
            d1, i1 = tree_t.query(x, workers=_workers(len(x)))
            if map_t is not None:
                i1 = map_t[i1]
            pairs.append((s_pts, self.tgt[i1], d1, gap_t))
        if only != "source" and tree_s is not None:
            t_pts = self.tgt[t_idx]
            y = ((t_pts - st.t) @ st.R) / st.s
            d2, i2 = tree_s.query(y, workers=_workers(len(y)))
            if map_s is not None:
                i2 = map_s[i2]
            pairs.append((self.src[i2], t_pts, d2 * st.s, gap_s * st.s))
        return pairs

    def evaluate(self, pairs) -> tuple[list[np.ndarray], float, float, float]:
        """Masks used by the update, the RMS over them, the inlier fraction, and the score.

        Each direction keeps its ``trim_fraction`` closest correspondences that are within
        ``max_distance`` and within ``MEDIAN_CUTOFF`` times the smaller of the two median
        distances (but never less than that many vertex spacings of the searched cloud).
        When one cloud is a part of the other, the direction from the part to the whole has
        the small median, and the cutoff then drops the unmatched remainder from the other.

        The score (used to rank candidate poses) is ``rms / inlier_fraction**SCORE_POWER``,
        so that a pose does not win by matching only a small part well (as in Chetverikov's
        trimmed ICP).
        """
        frac = float(self.params.trim_fraction)
        ref = min(float(np.median(p[2])) for p in pairs)
        masks, sq, cnt, total = [], 0.0, 0, 0
        for _, _, d, gap in pairs:
            m = self._keep(d, frac, MEDIAN_CUTOFF * max(ref, gap))
            masks.append(m)
            sq += float((d[m] ** 2).sum())
            cnt += int(m.sum())
            total += len(d)
        rms = math.sqrt(sq / cnt) if cnt else math.inf
        fraction = cnt / max(total, 1)
        score = rms / max(fraction, 1e-9) ** SCORE_POWER
        return masks, rms, fraction, score

    def update(self, st: _State, pairs, masks, with_scale: bool, bounds) -> _State:
        if sum(int(m.sum()) for m in masks) < 3:
            return st
        src = np.concatenate([p[0][m] for p, m in zip(pairs, masks)])
        dst = np.concatenate([p[1][m] for p, m in zip(pairs, masks)])
        # each direction weighs the same, whatever its number of kept pairs
        w = np.concatenate([np.full(int(m.sum()), 1.0 / max(int(m.sum()), 1)) for m in masks])
        if len(src) < 3:
            return st
        R, t, s = similarity_from_correspondences(src, dst, w, with_scale=with_scale)
        at_bound = False
        if with_scale:
            lo, hi = bounds
            if s < lo or s > hi:
                s = float(min(max(s, lo), hi))
                at_bound = True
                wn = w / w.sum()
                t = wn @ dst - s * (R @ (wn @ src))
        return _State(R=R, t=t, s=s, iterations=st.iterations, at_bound=at_bound)

    def target_is_part(self, st: _State, level: str = "full") -> bool:
        """The target->source median distance is under 1 / ``PART_RATIO`` of the other's
        and at least ``MIN_OVERLAP`` of the source points have a match."""
        pairs = self.match(st, level)
        if len(pairs) != 2:
            return False
        m_src, m_tgt = (float(np.median(p[2])) for p in pairs)
        cutoff = MEDIAN_CUTOFF * max(m_tgt, pairs[0][3])
        overlap = float((pairs[0][2] <= cutoff).mean())
        return m_src > PART_RATIO * m_tgt and overlap >= MIN_OVERLAP

    def loose(self, st: _State, level: str = "medium", *, final: bool = False) -> str:
        """Why the pose looks wrong, or "" if it does not.

        * The two directions disagree: one median distance is over ``EXPLORE_RATIO`` times
          the other plus two vertex spacings. With ``final`` this is accepted when the
          target->source direction is the better one and at least ``MIN_OVERLAP`` of the
          source points still have a match: the target is then a (possibly deep) part of
          the source, such as a patient with the top of the skull cropped away.
        * Even the better direction has a median distance of more than ``EXPLORE_TRIGGER``
          vertex spacings, or both have a long tail (``TAIL_QUANTILE``, ``TAIL_RATIO``).
        """
        pairs = self.match(st, level)
        meds = sorted((float(np.median(p[2])), p[3]) for p in pairs)
        if len(meds) == 2 and meds[1][0] > EXPLORE_RATIO * meds[0][0] + 2.0 * meds[1][1]:
            d_src, d_tgt = pairs[0][2], pairs[1][2]
            cutoff = MEDIAN_CUTOFF * max(meds[0][0], pairs[0][3])
            overlap = float((d_src <= cutoff).mean())
            part_of_source = float(np.median(d_tgt)) < float(np.median(d_src))
            if not (final and part_of_source and overlap >= MIN_OVERLAP):
                return (f"the two matching directions disagree (median distances "
                        f"{meds[0][0]:.3g} and {meds[1][0]:.3g}; {overlap:.0%} of the source "
                        f"matched)")
        gap = max(p[3] for p in pairs)
        if meds[0][0] > EXPLORE_TRIGGER * gap:
            return (f"median distance {meds[0][0]:.3g} is over {EXPLORE_TRIGGER:g} vertex "
                    f"spacings ({gap:.3g})")
        # at least one direction (from the part to the whole, if one cloud is a part of the
        # other) must match nearly everywhere: a wrong pose that overlaps the clouds in one
        # region leaves a tail of far points in both
        tails = []
        for _, _, d, gap in pairs:
            med = float(np.median(d))
            tail = float(np.quantile(d, TAIL_QUANTILE))
            if tail <= max(TAIL_TRIGGER * gap, TAIL_RATIO * med):
                return ""
            tails.append(f"{tail:.3g} (median {med:.3g})")
        return (f"{TAIL_QUANTILE:.0%} of the distances reach {' and '.join(tails)} in both "
                f"directions: over {TAIL_RATIO:g} times the median and {TAIL_TRIGGER:g} "
                f"vertex spacings")

    # -- registration state as a vector, for the extrapolation --------------------------
    def _vec(self, st: _State, ref: np.ndarray | None) -> np.ndarray:
        """[q (4), log s, image of the source centroid / target radius (3)]."""
        q = matrix_to_quaternion(st.R)
        if ref is not None and q @ ref[:4] < 0:
            q = -q
        m = st.s * (st.R @ self.c_s) + st.t
        return np.concatenate([q, [math.log(st.s)], m / self.r_t])

    def _from_vec(self, v: np.ndarray) -> _State:
        R = quaternion_to_matrix(v[:4])
        s = math.exp(float(v[4]))
        t = v[5:] * self.r_t - s * (R @ self.c_s)
        return _State(R=R, t=t, s=s)

    def icp(self, st: _State, n_iter: int, *, level: str, with_scale: bool, bounds, tol: float,
            only: str | None = None):
        """Run up to ``n_iter`` updates from ``st``; a generator yielding after each, returns
        the final state (whose rms/score describe its own transform).

        Accelerated as Besl & McKay suggest: while successive steps point the same way, the
        step is stretched (doubling, up to ``ACCEL_MAX`` times); an extrapolated pose that
        raises the RMS is replaced by the plain ICP step. Point-to-point ICP otherwise creeps
        along sliding directions (a cropped skull slides in its own bowl).
        """
        prev = math.inf
        alpha, prev_delta, fallback = 1.0, None, None
        for k in range(n_iter + 1):
            pairs = self.match(st, level, only)
            masks, rms, frac, score = self.evaluate(pairs)
            if fallback is not None:
                if rms > prev:
                    st, alpha, prev_delta = fallback, 1.0, None
                    pairs = self.match(st, level, only)
                    masks, rms, frac, score = self.evaluate(pairs)
                fallback = None
            st.rms, st.score, st.inlier_fraction = rms, score, frac
            exact = rms <= 1e-12 * self.r_t  # noise-free data: the RMS only jitters at 0
            if exact or (prev < math.inf and abs(prev - rms) <= tol * max(prev, 1e-300)):
                st.converged = True
                return st
            if k == n_iter:
                return st
            prev = rms
            new = self.update(st, pairs, masks, with_scale, bounds)
            new.iterations = st.iterations + 1
            v0 = self._vec(st, None)
            delta = self._vec(new, v0) - v0
            norm = float(np.linalg.norm(delta))
            if (
                prev_delta is not None
                and norm > 0
                and delta @ prev_delta > ACCEL_COS * norm * float(np.linalg.norm(prev_delta))
            ):
                alpha = min(2.0 * alpha, ACCEL_MAX)
            else:
                alpha = 1.0
            prev_delta = delta
            if alpha > 1.0 and not new.at_bound:
                trial = self._from_vec(v0 + alpha * delta)
                if with_scale and not (bounds[0] <= trial.s <= bounds[1]):
                    st = new
                else:
                    trial.iterations = new.iterations
                    fallback, st = new, trial
            else:
                st = new
            yield k


def iter_register_rigid(
    source: np.ndarray, target: np.ndarray, *, params: RigidParams = RigidParams()
) -> Generator[Progress, None, RigidResult]:
    """Fit ``target ~ s R source + t`` by robust ICP.

    Parameters
    ----------
    source : (n, 3) float
        Points to move (e.g. the atlas vertices); n >= 4, finite, not collinear.
    target : (m, 3) float
        Fixed points (e.g. the patient vertices).
    params : RigidParams

    Yields
    ------
    core.progress.Progress
        ``stage="rigid"``, fraction in [0, 1].

    Returns
    -------
    RigidResult

    Raises
    ------
    RegistrationError
        On degenerate input (wrong shape, NaN, fewer than 4 points, collinear points).
    """
    if not isinstance(params, RigidParams):
        raise ConfigError(f"params must be a RigidParams, got {type(params).__name__}")
    src = _validate_cloud(source, "source")
    tgt = _validate_cloud(target, "target")
    rng = np.random.default_rng(int(params.seed))
    yield Progress(STAGE, 0.0, "building search trees and samples")
    prob = _Problem(src, tgt, params, rng)

    c_s, c_t = src[prob.s_idx].mean(axis=0), tgt[prob.t_idx].mean(axis=0)
    r_s = math.sqrt(float(((src[prob.s_idx] - c_s) ** 2).sum(axis=1).mean()))
    r_t = math.sqrt(float(((tgt[prob.t_idx] - c_t) ** 2).sum(axis=1).mean()))
    with_scale = params.scale is not False
    s0 = r_t / r_s if with_scale else 1.0
    bounds = (params.scale_bounds[0] * s0, params.scale_bounds[1] * s0)

    def start(pose) -> _State:
        R, f = pose if isinstance(pose, tuple) else (pose, 1.0)
        s = min(max(f * s0, bounds[0]), bounds[1]) if with_scale else 1.0
        return _State(R=R, t=c_t - s * (R @ c_s), s=s)

    tol = float(params.tolerance)
    n_cand = int(params.n_candidates) if params.global_init else 1
    if params.global_init:
        E_s, E_t = _principal_frame(src[prob.s_idx]), _principal_frame(tgt[prob.t_idx])
        rotations = [E_t @ G @ E_s.T for G in _octahedral_rotations()[:n_cand]]
    else:
        rotations = [np.eye(3)]

    def search(rotations, f0: float, f1: float, label: str, only: str | None = None,
               keep: int = MEDIUM_KEEP):
        """Short ICP from every rotation, longer from the best few; the best state.

        With ``only``, the ICP runs match in that one direction (see ``_Problem.match``),
        and the results are ranked by the score of both directions."""
        coarse = []
        f_mid = f0 + 0.75 * (f1 - f0)
        for i, R0 in enumerate(rotations):
            st = yield from _drain(
                prob.icp(start(R0), COARSE_ITERATIONS, level="coarse", with_scale=with_scale,
                         bounds=bounds, tol=tol, only=only)
            )
            coarse.append(st)
            yield Progress(STAGE, f0 + (f_mid - f0) * (i + 1) / len(rotations),
                           f"{label} {i + 1}/{len(rotations)}: rms {st.rms:.4g}")
        order = sorted(range(len(coarse)), key=lambda j: coarse[j].score)[:keep]
        medium = []
        for rank, j in enumerate(order):
            st = _State(R=coarse[j].R, t=coarse[j].t, s=coarse[j].s)
            st = yield from _drain(
                prob.icp(st, MEDIUM_ITERATIONS, level="medium", with_scale=with_scale,
                         bounds=bounds, tol=tol, only=only)
            )
            if only is not None:
                _, st.rms, st.inlier_fraction, st.score = prob.evaluate(prob.match(st, "medium"))
            medium.append(st)
            yield Progress(STAGE, f_mid + (f1 - f_mid) * (rank + 1) / len(order),
                           f"{label}: refining the best {rank + 1}/{len(order)}")
        return min(medium, key=lambda st: st.score)

    best = start(rotations[0])
    explored = False
    if len(rotations) > 1:
        best = yield from search(rotations, 0.0, 0.45, "principal-axis pose")
        # The principal axes of a partial cloud (a cropped skull) can be far from those of
        # the whole, so that no principal-axis pose is within ICP's reach (~30 degrees).
        # When the best pose still leaves the clouds apart, try evenly spread rotations.
        if prob.loose(best):
            explored = True
            rots = [quaternion_to_matrix(q) for q in _spread_quaternions(EXPLORE_CANDIDATES)]
            factors = EXPLORE_SCALES if with_scale else (1.0,)
            poses = [(R0, f) for f in factors for R0 in rots]
            if params.symmetric:
                # first as if the target were a part of the source (a cropped patient
                # against a whole atlas): matching only from the target, the unmatched rest
                # of the source cannot pull the scale down while the pose is still far off
                part_poses = [(R0, f) for f in PART_SCALES for R0 in rots]
                other = yield from search(part_poses, 0.45, 0.6, "spread pose (part)",
                                          only="target", keep=EXPLORE_KEEP)
                if other.score < best.score:
                    best = other
            if not params.symmetric or prob.loose(best, final=True):
                other = yield from search(poses, 0.6, 0.7, "spread pose")
                if other.score < best.score:
                    best = other
    yield Progress(STAGE, 0.7, f"best initial pose: rms {best.rms:.4g}")

    # full refinement
    st = _State(R=best.R, t=best.t, s=best.s)
    gen = prob.icp(st, int(params.max_iterations), level="full", with_scale=with_scale,
                   bounds=bounds, tol=tol)
    st = yield from _drain(gen, lambda k: Progress(
        STAGE, 0.7 + 0.28 * min(1.0, (k + 1) / params.max_iterations), f"refining: step {k + 1}"))
    part_note = ""
    if params.symmetric and prob.target_is_part(st):
        # The target is a part of the source (a cropped patient): the source->target pairs
        # near the rim of the part pull the source into it (the scale shrinks). Matching
        # only from the part to the whole has no such bias; polish the pose that way.
        polished = _State(R=st.R, t=st.t, s=st.s, iterations=st.iterations)
        polished = yield from _drain(prob.icp(polished, int(params.max_iterations), level="full",
                                              with_scale=with_scale, bounds=bounds, tol=tol,
                                              only="target"))
        if not prob.loose(polished, "full", final=True):
            st, part_note = polished, "; target is a part of the source, polished one-way"
    scale_note = ""
    if params.scale == "auto" and abs(st.s - 1.0) <= AUTO_SCALE_TOLERANCE:
        fixed = _State(R=st.R, t=st.t + (st.s - 1.0) * (st.R @ c_s), s=1.0)
        fixed = yield from _drain(prob.icp(fixed, int(params.max_iterations), level="full",
                                           with_scale=False, bounds=bounds, tol=tol))
        fixed.iterations += st.iterations
        scale_note = f"; scale {st.s:.4f} ~ 1, fixed to 1"
        st = fixed

    failed, why = False, []
    suspicious = prob.loose(st, "full", final=True) if params.symmetric else ""
    if suspicious:
        failed = True
        why.append(suspicious)
    if st.at_bound:
        failed = True
        why.append(f"scale hit its bound ({st.s:.4g}; allowed {bounds[0]:.4g}..{bounds[1]:.4g})")
    if not math.isfinite(st.rms) or st.rms > FAIL_RMS_FRACTION * r_t:
        failed = True
        why.append(f"rms {st.rms:.4g} exceeds {FAIL_RMS_FRACTION:.0%} of the target radius "
                   f"{r_t:.4g}")
    if st.inlier_fraction < FAIL_INLIER_FRACTION:
        failed = True
        why.append(f"only {st.inlier_fraction:.1%} of the sampled points have a correspondence")
    status = "converged" if st.converged else f"stopped at kmax={params.max_iterations}"
    message = (f"failed: {'; '.join(why)}" if failed else
               f"{status} after {st.iterations} iterations, rms {st.rms:.4g}{part_note}{scale_note}")
    yield Progress(STAGE, 1.0, message)
    return _make_result(st, failed, message, n_candidates=len(rotations), initial_scale=s0,
                        explored=explored)


def _drain(gen, make_event=None):
    """``yield from`` an ICP run, turning its step numbers into Progress events (or none)."""
    while True:
        try:
            k = next(gen)
        except StopIteration as stop:
            return stop.value
        if make_event is not None:
            yield make_event(k)


def _make_result(st: _State, failed: bool, message: str, **extra) -> RigidResult:
    R = st.R
    # re-orthonormalise (it already is, to rounding) so that det = +1 exactly to ~1e-15
    q = matrix_to_quaternion(R)
    R = quaternion_to_matrix(q)
    M = np.eye(4)
    M[:3, :3] = st.s * R
    M[:3, 3] = st.t
    return RigidResult(
        matrix=M,
        rotation=R,
        quaternion=q,
        translation=np.asarray(st.t, dtype=np.float64).copy(),
        scale=float(st.s),
        rms=float(st.rms),
        inlier_fraction=float(st.inlier_fraction),
        iterations=int(st.iterations),
        converged=bool(st.converged),
        failed=bool(failed),
        message=message,
        extra={k: (float(v) if isinstance(v, float) else v) for k, v in extra.items()},
    )


def register_rigid(
    source: np.ndarray, target: np.ndarray, *, params: RigidParams = RigidParams()
) -> RigidResult:
    """Blocking :func:`iter_register_rigid`: the same fit without progress events."""
    return run_to_end(iter_register_rigid(source, target, params=params))
