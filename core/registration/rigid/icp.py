"""Rigid and similarity registration: robust ICP with a unit-quaternion closed form.

The stage follows the paper ("Automatic mesh segmentation using atlas projection and thin
plate spline"): iterate closest-point matching and the closed-form absolute-orientation step
of Horn (1987) / Besl & McKay (1992), with a unit quaternion for the rotation, until the
relative change of the RMS distance falls under a tolerance or ``kmax`` iterations are done.

Additions that make it work on real skulls and CT surfaces from any start (the tuning of
each is a documented field of :class:`RigidSearch`, :class:`RigidTrim` or
:class:`RigidCheck`, reachable from a JSON config as ``rigid.search.*`` and so on):

* **Specks.** Given the faces, connected components with fewer than
  ``trim.speck_fraction`` of a mesh's vertices (CT specks, loose fragments) are left out of
  the matching. The transform still applies to every vertex.
* **Global start.** The scale is pre-estimated as the ratio of the RMS radii about the
  centroids. Up to 24 initial poses are built in the principal-axis frames of the two clouds
  (the 24 proper rotations of the octahedral group, so every candidate is a rotation with
  det = +1, never a reflection). All candidates get a short ICP together (one KD-tree query
  per iteration for all of them, the closed form solved as a batch); the best few get a
  longer one, and the best by score is refined fully. When the best of those is already
  clearly right (it passes the pose check with ``search.accept_fraction`` inliers) the
  others are skipped. The result's ``ranking_margin`` says how clear the ranking of the
  short runs was (the best score in another basin over the best score).
* **Trimming.** In each direction only ``trim_fraction`` of the closest correspondences
  are used, and only those within ``max_distance`` and within ``trim.median_cutoff`` times
  the smaller of the two directions' median distances.
* **Symmetric matching.** With ``symmetric=True`` both source->target and target->source
  matches enter the closed form, each trimmed independently. When one cloud is a part of
  the other (a cranium without mandible, a skull with its top cropped), the direction from
  the part to the whole is always reliable, and trimming removes the unmatched remainder
  from the other direction.
* **Ranking.** Poses are compared by ``rms / inlier_fraction**trim.score_power`` (as in
  Chetverikov's trimmed ICP) so that matching a small part well does not win.
* **Pose check.** A pose is taken to be right when, in at least one direction, at least
  ``check.min_inlier_fraction`` of the sampled points lie within ``check.inlier_radius``
  of the target's RMS radius of the other surface *and* their normals agree there
  (``check.normal_cos``, orientation-free). Structures found in one mesh only (an inner
  cortex, ossicles, a vertebra, a CT table, streaks) lower the fraction of one direction
  only, while a wrong pose (flipped, mirrored front to back, 90 degrees off) matches a
  small part of the surfaces in both (measured: right poses 0.45-0.74 in the better
  direction, on the mouse CT pairs and the validation cases; wrong ones at most 0.30).
* **Fallback search.** The principal axes of a partial cloud can be far from those of the
  whole. When the best principal-axis pose fails the pose check, ``search.spread_rotations``
  rotations spread evenly over SO(3) are tried the same way, first as if the target were a
  part of the source: matching from the target only (so that the unmatched rest of the
  source cannot shrink the source into the part while the pose is far off), at
  ``search.part_scales`` times the pre-estimated scale (a part's RMS radius is the
  smaller), ranked by the score of both directions. Only if that pose still fails the
  check are the same rotations tried with both directions at ``search.spread_scales``.
* **Part polish.** When the final pose says that the target is a part of the source (the
  source->target median distance is over ``trim.part_ratio`` times the other, and at least
  ``trim.min_overlap`` of the source is matched), the source points next to the part's rim
  still pull the source into it; a last one-way refinement from the target removes that
  bias of the scale.
* **Failure.** A final pose that fails the pose check, a scale on its bound, an RMS over
  ``check.fail_rms_fraction`` of the target radius or too few correspondences is reported
  as ``failed``.
* **Acceleration.** Point-to-point ICP creeps along sliding directions; while successive
  steps point the same way they are stretched (Besl & McKay's idea), falling back to the
  plain step when that raises the RMS.
* **Speed.** The KD-trees of both clouds and of their samples are built once and shared by
  every start; queries use the thread setting (:mod:`atlasseg.core.threads`); the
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
from atlasseg.core.fields import check_ranges
from atlasseg.core.fields import param_field as _p
from atlasseg.core.geometry import (
    check_normals,
    check_points,
    smooth_normals,
    surface_tree,
    vertex_normals,
)
from atlasseg.core.graph import component_sizes
from atlasseg.core.progress import Progress, run_to_end
from atlasseg.core.threads import kdtree_workers

__all__ = [
    "RigidCheck",
    "RigidParams",
    "RigidResult",
    "RigidSearch",
    "RigidTrim",
    "assess_pose",
    "iter_register_rigid",
    "matching_vertices",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "register_rigid",
    "similarity_from_correspondences",
]

STAGE = "rigid"


# ---------------------------------------------------------------------------------------
# parameters and result
# ---------------------------------------------------------------------------------------


def _bad(key: str, rule: str, value) -> ConfigError:
    return ConfigError(f"rigid {key} must be {rule}, got {value!r}")


def _check_ranges(obj, prefix: str, rules: dict) -> None:
    """``rules``: field name -> (low, high, integer); None bounds are open."""
    check_ranges(obj, f"rigid {prefix}", rules)


@dataclass(frozen=True)
class RigidSearch:
    """The global search (the ``rigid.search`` section): sample sizes, runs, fallbacks.

    Each field's ``help`` and ``unit`` are in its metadata (:func:`dataclasses.fields`).
    """

    coarse_samples: int = _p(500, "points per cloud in the short ICP run from every initial "
                             "pose", "points")
    coarse_iterations: int = _p(10, "iterations of the short run from every initial pose",
                                "iterations")
    coarse_eps: float = _p(1.0, "the short runs take a match within (1 + this) times the "
                           "nearest distance (approximate search: far queries of wrong poses "
                           "are much cheaper); 0 = exact", "relative")
    medium_samples: int = _p(1500, "points per cloud in the longer run of the best initial "
                             "poses", "points")
    medium_keep: int = _p(3, "best initial poses that get the longer run (the first that "
                          "is clearly right ends it)", "poses")
    accept_fraction: float = _p(0.45, "a longer run that passes the pose check with at least "
                                "this inlier fraction ends the search early", "fraction")
    medium_iterations: int = _p(15, "iterations of the longer run", "iterations")
    spread_rotations: int = _p(48, "rotations spread evenly over SO(3) tried when no "
                               "principal-axis pose passes the pose check", "rotations")
    part_scales: tuple[float, ...] = _p((1.0, 1.2, 1.45), "multiples of the scale "
                                        "pre-estimate tried first, matching from the target "
                                        "only (the target taken as a part of the source)",
                                        "x pre-estimate")
    spread_scales: tuple[float, ...] = _p((0.7, 1.0, 1.4), "multiples of the scale "
                                          "pre-estimate tried with both directions when the "
                                          "part search fails too", "x pre-estimate")
    spread_keep: int = _p(6, "best spread poses (part search) that get the longer run",
                          "poses")
    accel_cos: float = _p(0.9, "successive ICP steps whose directions have a cosine above "
                          "this are stretched (extrapolated)", "cosine")
    accel_max: float = _p(16.0, "largest stretch of an ICP step", "x step")

    def __post_init__(self) -> None:
        _check_ranges(self, "search.", {
            "coarse_samples": (10, None, True), "coarse_iterations": (1, None, True),
            "coarse_eps": (0.0, None, False),
            "medium_samples": (10, None, True), "medium_keep": (1, None, True),
            "medium_iterations": (1, None, True), "spread_rotations": (1, None, True),
            "spread_keep": (1, None, True), "accel_cos": (-1.0, 1.0, False),
            "accept_fraction": (0.0, 1.0, False),
            "accel_max": (1.0, None, False)})
        for key in ("part_scales", "spread_scales"):
            vals = tuple(getattr(self, key))
            if not vals or not all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0
                                   for v in vals):
                raise _bad(f"search.{key}", "a non-empty list of numbers > 0", vals)
            object.__setattr__(self, key, tuple(float(v) for v in vals))


@dataclass(frozen=True)
class RigidTrim:
    """Which correspondences the fit uses (the ``rigid.trim`` section)."""

    median_cutoff: float = _p(4.0, "matches farther than this times the smaller of the two "
                              "directions' median distances (at least this many vertex "
                              "spacings) are dropped", "x median")
    score_power: float = _p(2.0, "poses are ranked by rms / inlier_fraction ** this", "power")
    speck_fraction: float = _p(0.002, "connected components with fewer than this fraction of "
                               "a mesh's vertices are left out of the matching (they still "
                               "move with the transform); 0 keeps all", "fraction")
    part_ratio: float = _p(1.2, "the target is taken as a part of the source when the "
                           "source->target median distance is over this times the other", "ratio")
    min_overlap: float = _p(0.3, "... and at least this fraction of the source points still "
                            "have a match", "fraction")

    def __post_init__(self) -> None:
        _check_ranges(self, "trim.", {
            "median_cutoff": (1e-9, None, False), "score_power": (0.0, None, False),
            "speck_fraction": (0.0, 0.5, False), "part_ratio": (1.0, None, False),
            "min_overlap": (0.0, 1.0, False)})


@dataclass(frozen=True)
class RigidCheck:
    """When a pose counts as right or failed (the ``rigid.check`` section)."""

    inlier_radius: float = _p(0.03, "a sampled point is an inlier within this fraction of the "
                              "target's RMS radius of the other surface ...", "x RMS radius")
    inlier_spacings: float = _p(2.0, "... but never less than this many vertex spacings",
                                "spacings")
    normal_cos: float = _p(0.7, "... and with normals agreeing to this cosine (either "
                           "orientation)", "cosine")
    min_inlier_fraction: float = _p(0.38, "a pose is right when at least this fraction of one "
                                    "direction's points are inliers ...", "fraction")
    min_octant_rate: float = _p(0.22, "... and in all but its poorest octant (its own principal "
                                "frame) at least this fraction", "fraction")
    normal_passes: int = _p(0, "one-ring smoothing passes over the vertex normals of a mesh "
                            "(CT isosurfaces and decimated meshes have noisy normals)", "passes")
    normal_neighbours: int = _p(10, "neighbours of the principal-component normals of a "
                                "cloud given without faces", "points")
    fail_rms_fraction: float = _p(0.1, "a fit whose trimmed RMS exceeds this fraction of the "
                                  "target's RMS radius is failed", "fraction")
    fail_inlier_fraction: float = _p(0.25, "a fit that keeps fewer than this fraction of the "
                                     "sampled correspondences is failed", "fraction")
    auto_scale_tolerance: float = _p(0.01, "scale 'auto': a fitted scale within this relative "
                                     "distance of 1 is replaced by exactly 1", "relative")

    def __post_init__(self) -> None:
        _check_ranges(self, "check.", {
            "inlier_radius": (1e-9, None, False), "inlier_spacings": (0.0, None, False),
            "normal_cos": (0.0, 1.0, False), "min_inlier_fraction": (0.0, 1.0, False),
            "min_octant_rate": (0.0, 1.0, False),
            "normal_neighbours": (3, None, True),
            "normal_passes": (0, None, True), "fail_rms_fraction": (1e-9, None, False),
            "fail_inlier_fraction": (0.0, 1.0, False),
            "auto_scale_tolerance": (0.0, 1.0, False)})


@dataclass(frozen=True)
class RigidParams:
    """Options of :func:`iter_register_rigid` (the ``rigid`` section of a config).

    Every field's ``help`` and ``unit`` are in its metadata; the nested sections hold the
    tuning of the global search, the trimming and the pose check.

    Attributes
    ----------
    scale : bool or "auto"
        ``True`` fits a similarity (uniform scale), ``False`` a rigid motion (scale 1).
        ``"auto"`` fits a similarity and falls back to scale 1 when the fitted scale is
        within ``check.auto_scale_tolerance`` of 1.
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
    search, trim, check : RigidSearch, RigidTrim, RigidCheck
        Tuning of the global search, the trimming and the pose check.
    """

    scale: bool | str = _p("auto", "true: similarity (uniform scale); false: rigid; auto: "
                           "similarity, scale 1 when within the tolerance of 1",
                           choices=(True, False, "auto"))
    scale_bounds: tuple[float, float] = _p((0.2, 5.0), "allowed scale relative to the "
                                           "RMS-radius pre-estimate (lo <= 1 <= hi)",
                                           "x pre-estimate")
    max_iterations: int = _p(60, "iterations (kmax) of the final refinement", "iterations")
    tolerance: float = _p(1e-5, "stop when the relative change of the trimmed RMS is smaller",
                          "relative")
    trim_fraction: float = _p(0.9, "fraction of the closest correspondences kept in each "
                              "direction", "fraction")
    max_distance: float | None = _p(None, "correspondences farther than this are dropped; "
                                    "empty = no limit", "target units")
    n_samples: int = _p(4000, "points subsampled (spatially even) from each cloud for the "
                        "iterations", "points")
    global_init: bool = _p(True, "try the principal-axis poses (else start from the centroid "
                           "alignment)")
    n_candidates: int = _p(24, "principal-axis poses tried (1..24)", "poses")
    symmetric: bool = _p(True, "match in both directions (source->target and target->source)")
    seed: int = _p(0, "seeds the subsampling (overridden by the general seed)")
    search: RigidSearch = field(default_factory=RigidSearch,
                                metadata={"help": "global search tuning", "unit": ""})
    trim: RigidTrim = field(default_factory=RigidTrim,
                            metadata={"help": "correspondence trimming", "unit": ""})
    check: RigidCheck = field(default_factory=RigidCheck,
                              metadata={"help": "pose check and failure rules", "unit": ""})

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
        for key, cls in (("search", RigidSearch), ("trim", RigidTrim), ("check", RigidCheck)):
            if not isinstance(getattr(self, key), cls):
                raise ConfigError(f"rigid {key} must be a {cls.__name__}")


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
        pts = check_points(points, "points", error=RegistrationError)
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
    src = check_points(src, "src", error=RegistrationError)
    dst = check_points(dst, "dst", error=RegistrationError)
    if dst.shape != src.shape:
        raise RegistrationError(
            f"src and dst must both be (n, 3) with the same n, got {src.shape} and {dst.shape}"
        )
    if len(src) < 3:
        raise RegistrationError(f"need at least 3 correspondences, got {len(src)}")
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
    pts = check_points(points, f"{name} points", error=RegistrationError)
    if len(pts) < 4:
        raise RegistrationError(f"{name} has {len(pts)} points; rigid registration needs >= 4")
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
# matching subsets and normals
# ---------------------------------------------------------------------------------------
def _validate_faces(faces, n_points: int, name: str) -> np.ndarray | None:
    """``faces`` as (m, 3) int64 indices into ``n_points`` vertices, or None."""
    if faces is None:
        return None
    try:
        f = np.asarray(faces, dtype=np.int64)
    except (TypeError, ValueError) as exc:
        raise RegistrationError(f"{name} faces are not integer indices: {exc}") from None
    if f.ndim != 2 or f.shape[1] != 3:
        raise RegistrationError(f"{name} faces must be an (m, 3) array, got shape {f.shape}")
    if len(f) and (int(f.min()) < 0 or int(f.max()) >= n_points):
        raise RegistrationError(f"{name} faces index vertices outside 0..{n_points - 1}")
    return f


def matching_vertices(points: np.ndarray, faces: np.ndarray | None, fraction: float) -> np.ndarray:
    """(n,) bool: the vertices used for matching, those of connected components with at
    least ``fraction`` of the ``n`` vertices (specks and loose fragments are left out).

    Without faces, or with ``fraction`` 0, every vertex is used. A mesh that falls apart
    into small pieces only (under half of its vertices would be kept) keeps all of them.

    Parameters
    ----------
    points : (n, 3) float
    faces : (m, 3) int or None
    fraction : float in [0, 0.5]
    """
    n = len(points)
    if faces is None or fraction <= 0 or not len(faces):
        return np.ones(n, dtype=bool)
    keep = component_sizes(faces, n) >= fraction * n
    return keep if keep.sum() >= 0.5 * n else np.ones(n, dtype=bool)


def _pca_normals(points: np.ndarray, tree: cKDTree, idx: np.ndarray, k: int) -> np.ndarray:
    """(len(idx), 3) unit normals: the least-variance axis of each point's k neighbours."""
    _, nb = tree.query(points[idx], k=min(k, len(points)), workers=kdtree_workers(len(idx)))
    c = points[nb] - points[nb].mean(axis=1, keepdims=True)
    _, vecs = np.linalg.eigh(np.einsum("mki,mkj->mij", c, c))
    return vecs[:, :, 0]


class _Normals:
    """Unit normals of a cloud: its vertex normals (given faces), or principal-component
    normals of the nearest neighbours, computed when first needed. Orientation is ignored."""

    def __init__(self, points: np.ndarray, tree: cKDTree, normals: np.ndarray | None, k: int):
        self.points, self.tree, self.k = points, tree, k
        self.values = normals if normals is not None else np.full(points.shape, np.nan)

    def at(self, idx: np.ndarray) -> np.ndarray:
        out = self.values[idx]
        missing = np.isnan(out[:, 0])
        if missing.any():
            todo = np.unique(idx[missing])
            self.values[todo] = _pca_normals(self.points, self.tree, todo, self.k)
            out = self.values[idx]
        return out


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
    checked: dict = field(default_factory=dict, repr=False)  # level -> pose-check stats

    def copy(self, iterations: int = 0) -> "_State":
        """The same pose, with fresh statistics."""
        return _State(R=self.R, t=self.t, s=self.s, iterations=iterations)


@dataclass
class _Pairs:
    """One matching direction: paired points, distances (target units), the searched
    cloud's vertex spacing, and the vertex indices of both ends (for their normals)."""

    src: np.ndarray
    dst: np.ndarray
    d: np.ndarray
    gap: float
    i_src: np.ndarray
    i_dst: np.ndarray


def _spacing(tree: cKDTree, rng: np.random.Generator, n: int = 500) -> float:
    """Median distance from a vertex to its nearest other vertex (on a random subset)."""
    data = tree.data
    idx = rng.choice(len(data), min(n, len(data)), replace=False)
    d, _ = tree.query(data[idx], k=2)
    gaps = d[:, 1]
    gaps = gaps[gaps > 0]
    return float(np.median(gaps)) if len(gaps) else 0.0


def _keep_batch(d: np.ndarray, fraction: float, cutoff: np.ndarray,
                max_distance: float | None) -> np.ndarray:
    """(K, n) bool: per row, the ``fraction`` closest distances that are within ``cutoff``
    (K,) and ``max_distance``."""
    n = d.shape[1]
    k = max(3, math.ceil(fraction * n))
    keep = d <= cutoff[:, None]
    if k < n:
        keep &= d <= np.partition(d, k - 1, axis=1)[:, k - 1 : k]
    if max_distance is not None:
        keep &= d <= float(max_distance)
    return keep


def _quaternions_to_matrices(q: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotations of (K, 4) quaternions (scalar first, normalised here)."""
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], axis=1)


def _similarity_batch(src: np.ndarray, dst: np.ndarray, w: np.ndarray, with_scale: bool):
    """Weighted closed form (Horn's quaternion, Umeyama's scale) for K problems at once.

    src, dst : (K, n, 3); w : (K, n) >= 0 with positive row sums.
    Returns R (K, 3, 3), centroids mu_s, mu_d (K, 3) and s (K,).
    """
    w = w / w.sum(axis=1, keepdims=True)
    mu_s = np.einsum("kn,kni->ki", w, src)
    mu_d = np.einsum("kn,kni->ki", w, dst)
    src_c = src - mu_s[:, None]
    S = np.einsum("kn,kni,knj->kij", w, src_c, dst - mu_d[:, None])
    sxx, sxy, sxz = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    syx, syy, syz = S[:, 1, 0], S[:, 1, 1], S[:, 1, 2]
    szx, szy, szz = S[:, 2, 0], S[:, 2, 1], S[:, 2, 2]
    N = np.stack([
        np.stack([sxx + syy + szz, syz - szy, szx - sxz, sxy - syx], -1),
        np.stack([syz - szy, sxx - syy - szz, sxy + syx, szx + sxz], -1),
        np.stack([szx - sxz, sxy + syx, -sxx + syy - szz, syz + szy], -1),
        np.stack([sxy - syx, szx + sxz, syz + szy, -sxx - syy + szz], -1),
    ], axis=1)
    vals, vecs = np.linalg.eigh(N)
    R = _quaternions_to_matrices(vecs[:, :, -1])
    s = np.ones(len(w))
    if with_scale:
        var = np.einsum("kn,kn->k", w, (src_c**2).sum(axis=2))
        s = np.where(var > 0, vals[:, -1] / np.maximum(var, 1e-300), 1.0)
        s = np.where(s > 0, s, 1.0)
    return R, mu_s, mu_d, s


class _Problem:
    """The two clouds (specks left out), their trees, samples and normals, the scale
    pre-estimate, the trimming rules and the pose check."""

    def __init__(self, src, tgt, params: RigidParams, rng: np.random.Generator,
                 normals: tuple[np.ndarray | None, np.ndarray | None] = (None, None)):
        self.src, self.tgt, self.params, self.rng = src, tgt, params, rng
        self.s_idx = _subsample(src, int(params.n_samples), rng)
        self.t_idx = _subsample(tgt, int(params.n_samples), rng)
        # trees of the full clouds for accurate matches, and of the samples for the coarse
        # level (queries far from a big cloud are slow, and wrong poses put them far; the
        # balanced default tree answers such far queries faster)
        full_s = surface_tree(src) if params.symmetric else None
        self.trees = {
            "full": (surface_tree(tgt), full_s),
            "sample": (
                cKDTree(tgt[self.t_idx]),
                cKDTree(src[self.s_idx]) if params.symmetric else None,
            ),
        }
        self.tree_index = {"full": (None, None), "sample": (self.t_idx, self.s_idx)}
        self.c_s = src[self.s_idx].mean(axis=0)
        self.c_t = tgt[self.t_idx].mean(axis=0)
        self.r_s = math.sqrt(float(((src[self.s_idx] - self.c_s) ** 2).sum(axis=1).mean()))
        self.r_t = math.sqrt(float(((tgt[self.t_idx] - self.c_t) ** 2).sum(axis=1).mean()))
        self.with_scale = params.scale is not False
        self.s0 = self.r_t / self.r_s if self.with_scale else 1.0
        self.bounds = (params.scale_bounds[0] * self.s0, params.scale_bounds[1] * self.s0)
        # typical vertex spacing of each tree: the floor of the outlier cutoff
        self.spacing = {
            key: tuple(_spacing(tree, rng) if tree is not None else 0.0 for tree in pair)
            for key, pair in self.trees.items()
        }
        self._octant_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        k = int(params.check.normal_neighbours)
        self.normals = (_Normals(src, full_s if full_s is not None else surface_tree(src),
                                 normals[0], k),
                        _Normals(tgt, self.trees["full"][0], normals[1], k))
        # coarser levels: spatially even subsets of the samples
        self.levels = {"full": (self.s_idx, self.t_idx)}
        search = params.search
        for name, size in (("medium", search.medium_samples), ("coarse", search.coarse_samples)):
            n_l = min(int(size), int(params.n_samples))
            self.levels[name] = (
                self.s_idx[_subsample(src[self.s_idx], n_l, rng)],
                self.t_idx[_subsample(tgt[self.t_idx], n_l, rng)],
            )

    def start(self, R: np.ndarray, factor: float = 1.0) -> _State:
        """The pose with rotation ``R`` and ``factor`` times the pre-estimated scale that
        maps the source centroid onto the target's."""
        lo, hi = self.bounds
        s = min(max(factor * self.s0, lo), hi) if self.with_scale else 1.0
        return _State(R=R, t=self.c_t - s * (R @ self.c_s), s=s)

    # -- correspondences ----------------------------------------------------------------
    def match(self, st: _State, level: str, only: str | None = None) -> list[_Pairs]:
        """Correspondences in each direction (source->target first).

        ``only="target"`` matches target->source only (the target is taken to be a part of
        the source), ``only="source"`` source->target only; ``None`` both (if symmetric).
        """
        s_idx, t_idx = self.levels[level]
        which = "sample" if level == "coarse" else "full"
        tree_t, tree_s = self.trees[which]
        map_t, map_s = self.tree_index[which]
        gap_t, gap_s = self.spacing[which]
        pairs = []
        if only != "target":
            s_pts = self.src[s_idx]
            d1, i1 = tree_t.query(s_pts @ (st.s * st.R).T + st.t, workers=kdtree_workers(len(s_idx)))
            i1 = map_t[i1] if map_t is not None else i1
            pairs.append(_Pairs(s_pts, self.tgt[i1], d1, gap_t, s_idx, i1))
        if only != "source" and tree_s is not None:
            t_pts = self.tgt[t_idx]
            d2, i2 = tree_s.query(((t_pts - st.t) @ st.R) / st.s, workers=kdtree_workers(len(t_idx)))
            i2 = map_s[i2] if map_s is not None else i2
            pairs.append(_Pairs(self.src[i2], t_pts, d2 * st.s, gap_s * st.s, i2, t_idx))
        return pairs

    def evaluate(self, pairs: list[_Pairs]) -> tuple[list[np.ndarray], float, float, float]:
        """Masks used by the update, the RMS over them, the inlier fraction, and the score.

        Each direction keeps its ``trim_fraction`` closest correspondences that are within
        ``max_distance`` and within ``trim.median_cutoff`` times the smaller of the two
        median distances (but never less than that many vertex spacings of the searched
        cloud). When one cloud is a part of the other, the direction from the part to the
        whole has the small median, and the cutoff then drops the unmatched remainder from
        the other.

        The score (used to rank candidate poses) is ``rms / inlier_fraction**score_power``,
        so that a pose does not win by matching only a small part well (as in Chetverikov's
        trimmed ICP).
        """
        trim = self.params.trim
        ref = min(float(np.median(p.d)) for p in pairs)
        masks, sq, cnt, total = [], 0.0, 0, 0
        for p in pairs:
            cutoff = np.array([trim.median_cutoff * max(ref, p.gap)])
            m = _keep_batch(p.d[None], float(self.params.trim_fraction), cutoff,
                            self.params.max_distance)[0]
            masks.append(m)
            sq += float((p.d[m] ** 2).sum())
            cnt += int(m.sum())
            total += len(p.d)
        rms = math.sqrt(sq / cnt) if cnt else math.inf
        fraction = cnt / max(total, 1)
        score = rms / max(fraction, 1e-9) ** trim.score_power
        return masks, rms, fraction, score

    def update(self, st: _State, pairs: list[_Pairs], masks, with_scale: bool) -> _State:
        """The closed-form pose of the kept pairs (each direction weighs the same)."""
        if sum(int(m.sum()) for m in masks) < 3:
            return st
        src = np.concatenate([p.src[m] for p, m in zip(pairs, masks)])
        dst = np.concatenate([p.dst[m] for p, m in zip(pairs, masks)])
        w = np.concatenate([np.full(int(m.sum()), 1.0 / max(int(m.sum()), 1)) for m in masks])
        R, t, s = similarity_from_correspondences(src, dst, w, with_scale=with_scale)
        at_bound = False
        if with_scale:
            lo, hi = self.bounds
            if s < lo or s > hi:
                s = float(min(max(s, lo), hi))
                at_bound = True
                wn = w / w.sum()
                t = wn @ dst - s * (R @ (wn @ src))
        return _State(R=R, t=t, s=s, iterations=st.iterations, at_bound=at_bound)

    # -- the pose check -----------------------------------------------------------------
    def _octants(self, level: str) -> tuple[np.ndarray, np.ndarray]:
        """Per cloud, the octant (0..7, about its centroid in its principal frame) of each
        sampled point of ``level``: regions fixed to each cloud, whatever the pose."""
        if level not in self._octant_cache:
            keys = []
            for pts in (self.src[self.levels[level][0]], self.tgt[self.levels[level][1]]):
                y = (pts - pts.mean(axis=0)) @ _principal_frame(pts)
                keys.append((y[:, 0] > 0) * 4 + (y[:, 1] > 0) * 2 + (y[:, 2] > 0))
            self._octant_cache[level] = (keys[0], keys[1])
        return self._octant_cache[level]

    def inlier_fractions(self, st: _State, level: str = "full") -> list[tuple[float, float]]:
        """Per direction, (inlier fraction, second-lowest octant rate).

        An inlier is a sampled point within ``check.inlier_radius`` of the target's RMS
        radius (at least ``check.inlier_spacings`` vertex spacings) of the other cloud whose
        normals agree to ``check.normal_cos`` (either orientation). The octant rate is the
        inlier fraction within one octant of the cloud's own principal frame (octants with
        under 3% of the points are left out): a right pose has inliers all over one of the
        clouds, a wrong pose that overlaps them in places leaves octants nearly empty."""
        if level in st.checked:
            return st.checked[level]
        chk = self.params.check
        out = []
        octants = self._octants(level)
        for p in self.match(st, level):
            tau = max(chk.inlier_radius * self.r_t, chk.inlier_spacings * p.gap)
            near = np.flatnonzero(p.d <= tau)
            n_src = self.normals[0].at(p.i_src[near]) @ st.R.T
            cos = np.abs(np.einsum("ij,ij->i", n_src, self.normals[1].at(p.i_dst[near])))
            inlier = np.zeros(len(p.d), dtype=bool)
            inlier[near[cos >= chk.normal_cos]] = True
            key = octants[0] if p.i_src is self.levels[level][0] else octants[1]
            count = np.bincount(key, minlength=8)
            rate = np.bincount(key, weights=inlier, minlength=8) / np.maximum(count, 1)
            rates = np.sort(rate[count >= 0.03 * len(key)])
            out.append((float(inlier.mean()), float(rates[min(1, len(rates) - 1)])))
        st.checked[level] = out
        return out

    def loose(self, st: _State, level: str = "medium") -> str:
        """Why the pose looks wrong, or "" if it does not: no direction has both
        ``check.min_inlier_fraction`` of its points as inliers and an inlier rate of
        ``check.min_octant_rate`` in all but its poorest octant (:meth:`inlier_fractions`)."""
        chk = self.params.check
        stats = self.inlier_fractions(st, level)
        if any(f >= chk.min_inlier_fraction and r >= chk.min_octant_rate for f, r in stats):
            return ""
        names = " and ".join(f"{f:.0%}, octants down to {r:.0%} ({name})"
                             for (f, r), name in zip(stats, ("source", "target")))
        return (f"too few sampled points lie near the other surface with agreeing normals: "
                f"{names}; a right pose has {chk.min_inlier_fraction:.0%}, octants down to "
                f"{chk.min_octant_rate:.0%}, in one direction")

    def target_is_part(self, st: _State, level: str = "full") -> bool:
        """The target->source median distance is under 1 / ``trim.part_ratio`` of the
        other's and at least ``trim.min_overlap`` of the source points have a match."""
        pairs = self.match(st, level)
        if len(pairs) != 2:
            return False
        trim = self.params.trim
        m_src, m_tgt = (float(np.median(p.d)) for p in pairs)
        cutoff = trim.median_cutoff * max(m_tgt, pairs[0].gap)
        overlap = float((pairs[0].d <= cutoff).mean())
        return m_src > trim.part_ratio * m_tgt and overlap >= trim.min_overlap

    # -- every start at once ------------------------------------------------------------
    def coarse_batch(self, starts: list[_State], n_iter: int, only: str | None = None):
        """Plain ICP from every start together on the coarse samples: one KD-tree query per
        direction and iteration for all starts, the closed form as a batch. Returns the
        states, each with the rms/score of its own final transform."""
        s_idx, t_idx = self.levels["coarse"]
        tree_t, tree_s = self.trees["sample"]
        map_t, map_s = self.tree_index["sample"]
        gap_t, gap_s = self.spacing["sample"]
        S, T = self.src[s_idx], self.tgt[t_idx]
        R = np.stack([st.R for st in starts])
        t = np.stack([st.t for st in starts])
        s = np.array([st.s for st in starts], dtype=np.float64)
        K, tol = len(starts), float(self.params.tolerance)
        eps = float(self.params.search.coarse_eps)
        active, converged, bound = np.ones(K, bool), np.zeros(K, bool), np.zeros(K, bool)
        prev, iters = np.full(K, np.inf), np.zeros(K, dtype=np.int64)
        rms = frac = score = np.full(K, np.inf)
        for k in range(n_iter + 1):
            src, dst, dist, gaps = [], [], [], []
            if only != "target":
                X = np.einsum("kij,nj->kni", s[:, None, None] * R, S) + t[:, None]
                d1, i1 = tree_t.query(X.reshape(-1, 3), eps=eps, workers=kdtree_workers(X.size // 3))
                src.append(np.broadcast_to(S, X.shape))
                dst.append(self.tgt[map_t[i1]].reshape(X.shape))
                dist.append(d1.reshape(K, -1))
                gaps.append(np.full(K, gap_t))
            if only != "source" and tree_s is not None:
                Y = np.einsum("kmj,kji->kmi", T[None] - t[:, None], R) / s[:, None, None]
                d2, i2 = tree_s.query(Y.reshape(-1, 3), eps=eps, workers=kdtree_workers(Y.size // 3))
                src.append(self.src[map_s[i2]].reshape(Y.shape))
                dst.append(np.broadcast_to(T, Y.shape))
                dist.append(d2.reshape(K, -1) * s[:, None])
                gaps.append(gap_s * s)
            masks, r_k, f_k, sc_k = self._evaluate_batch(dist, gaps)
            rms, frac, score = (np.where(active, new, old) for new, old in
                                ((r_k, rms), (f_k, frac), (sc_k, score)))
            done = active & ((r_k <= 1e-12 * self.r_t)
                             | (np.isfinite(prev) & (np.abs(prev - r_k) <= tol * np.maximum(prev, 1e-300))))
            converged |= done
            active &= ~done
            if k == n_iter or not active.any():
                break
            prev = np.where(active, r_k, prev)
            R, t, s, bound, iters = self._update_batch(src, dst, masks, (R, t, s, bound, iters), active)
        return [_State(R=R[j], t=t[j], s=float(s[j]), rms=float(rms[j]), score=float(score[j]),
                       inlier_fraction=float(frac[j]), iterations=int(iters[j]),
                       converged=bool(converged[j]), at_bound=bool(bound[j])) for j in range(K)]

    def _evaluate_batch(self, dist, gaps):
        """:meth:`evaluate` for K poses at once: masks, rms, fraction and score, each (K,)."""
        trim = self.params.trim
        ref = np.min(np.stack([np.median(d, axis=1) for d in dist]), axis=0)
        masks, sq, cnt, total = [], 0.0, 0, 0
        for d, gap in zip(dist, gaps):
            m = _keep_batch(d, float(self.params.trim_fraction),
                            trim.median_cutoff * np.maximum(ref, gap), self.params.max_distance)
            masks.append(m)
            sq = sq + (d**2 * m).sum(axis=1)
            cnt = cnt + m.sum(axis=1)
            total += d.shape[1]
        rms = np.where(cnt > 0, np.sqrt(sq / np.maximum(cnt, 1)), np.inf)
        fraction = cnt / max(total, 1)
        return masks, rms, fraction, rms / np.maximum(fraction, 1e-9) ** trim.score_power

    def _update_batch(self, src, dst, masks, state, active):
        """One closed-form step for the ``active`` poses of ``state = (R, t, s, bound, it)``."""
        R, t, s, bound, iters = (np.array(v, copy=True) for v in state)
        counts = [m.sum(axis=1) for m in masks]
        w = np.concatenate([m / np.maximum(c, 1)[:, None] for m, c in zip(masks, counts)], axis=1)
        ok = active & (sum(counts) >= 3)
        if not ok.any():
            return R, t, s, bound, iters
        R_n, mu_s, mu_d, s_n = _similarity_batch(np.concatenate(src, axis=1)[ok],
                                                 np.concatenate(dst, axis=1)[ok], w[ok],
                                                 self.with_scale)
        if self.with_scale:
            lo, hi = self.bounds
            bound[ok] = (s_n < lo) | (s_n > hi)
            s_n = np.clip(s_n, lo, hi)
        R[ok], s[ok] = R_n, s_n
        t[ok] = mu_d - s_n[:, None] * np.einsum("kij,kj->ki", R_n, mu_s)
        iters[ok] += 1
        return R, t, s, bound, iters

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

    def _stretch(self, st: _State, new: _State, prev_delta, alpha: float):
        """Besl & McKay's extrapolation: (next state, fallback or None, delta, alpha)."""
        search = self.params.search
        v0 = self._vec(st, None)
        delta = self._vec(new, v0) - v0
        norm = float(np.linalg.norm(delta))
        if (prev_delta is not None and norm > 0
                and delta @ prev_delta > search.accel_cos * norm * float(np.linalg.norm(prev_delta))):
            alpha = min(2.0 * alpha, search.accel_max)
        else:
            alpha = 1.0
        if alpha > 1.0 and not new.at_bound:
            trial = self._from_vec(v0 + alpha * delta)
            lo, hi = self.bounds
            if not (self.with_scale and not (lo <= trial.s <= hi)):
                trial.iterations = new.iterations
                return trial, new, delta, alpha
        return new, None, delta, alpha

    def icp(self, st: _State, n_iter: int, *, level: str, with_scale: bool | None = None,
            only: str | None = None):
        """Run up to ``n_iter`` updates from ``st``; a generator yielding after each, returns
        the final state (whose rms/score describe its own transform).

        Accelerated as Besl & McKay suggest: while successive steps point the same way, the
        step is stretched (doubling, up to ``search.accel_max`` times); an extrapolated pose
        that raises the RMS is replaced by the plain ICP step. Point-to-point ICP otherwise
        creeps along sliding directions (a cropped skull slides in its own bowl).
        """
        with_scale = self.with_scale if with_scale is None else with_scale
        tol = float(self.params.tolerance)
        prev, alpha, prev_delta, fallback = math.inf, 1.0, None, None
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
            new = self.update(st, pairs, masks, with_scale)
            new.iterations = st.iterations + 1
            st, fallback, prev_delta, alpha = self._stretch(st, new, prev_delta, alpha)
            yield k


# ---------------------------------------------------------------------------------------
# the stage, step by step
# ---------------------------------------------------------------------------------------
def _prepare(source, target, params: RigidParams, source_faces, target_faces, target_normals=None):
    """Checked clouds without their specks, as a :class:`_Problem`; also the kept counts."""
    src = _validate_cloud(source, "source")
    tgt = _validate_cloud(target, "target")
    faces = (_validate_faces(source_faces, len(src), "source"),
             _validate_faces(target_faces, len(tgt), "target"))
    if target_normals is not None:
        target_normals = check_normals(target_normals, tgt, "target normals", "target point",
                                       error=RegistrationError)
    kept, clouds, normals = [], [], []
    for pts, f, given in zip((src, tgt), faces, (None, target_normals)):
        keep = matching_vertices(pts, f, float(params.trim.speck_fraction))
        kept.append(int(keep.sum()))
        clouds.append(pts if keep.all() else np.ascontiguousarray(pts[keep]))
        if f is not None:
            n = vertex_normals(pts, f) if given is None else given
            n = smooth_normals(n, f, int(params.check.normal_passes))
            normals.append(n[keep])
        else:
            normals.append(None)
    rng = np.random.default_rng(int(params.seed))
    return _Problem(clouds[0], clouds[1], params, rng, (normals[0], normals[1])), kept


def _principal_rotations(prob: _Problem) -> list[np.ndarray]:
    """The initial rotations: principal-axis frames matched by the octahedral group (the 4
    axis-sign flips first), or the identity without ``global_init``."""
    params = prob.params
    if not params.global_init:
        return [np.eye(3)]
    E_s = _principal_frame(prob.src[prob.s_idx])
    E_t = _principal_frame(prob.tgt[prob.t_idx])
    return [E_t @ G @ E_s.T for G in _octahedral_rotations()[: int(params.n_candidates)]]


def _rotation_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (float(np.trace(Ra @ Rb.T)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def _search(prob: _Problem, poses, f0: float, f1: float, label: str, *,
            only: str | None = None, keep: int | None = None):
    """Short ICP from every (rotation, scale factor) together, then longer runs from the
    best few until one is clearly right; returns (best state, ranking margin: the best
    short-run score in another basin, over 20 degrees away, over the best short-run score).

    With ``only``, the ICP runs match in that one direction (see ``_Problem.match``),
    and the results are ranked by the score of both directions."""
    search = prob.params.search
    keep = int(search.medium_keep) if keep is None else keep
    f_mid = f0 + 0.75 * (f1 - f0)
    coarse = prob.coarse_batch([prob.start(R, f) for R, f in poses],
                               int(search.coarse_iterations), only)
    order = sorted(range(len(coarse)), key=lambda j: coarse[j].score)[:keep]
    yield Progress(STAGE, f_mid, f"{label}: {len(coarse)} short runs, best rms "
                                 f"{coarse[order[0]].rms:.4g}")
    medium = []
    for rank, j in enumerate(order):
        st = yield from _drain(prob.icp(coarse[j].copy(), int(search.medium_iterations),
                                        level="medium", only=only))
        if only is not None:
            _, st.rms, st.inlier_fraction, st.score = prob.evaluate(prob.match(st, "medium"))
        medium.append(st)
        yield Progress(STAGE, f_mid + (f1 - f_mid) * (rank + 1) / len(order),
                       f"{label}: refining the best {rank + 1}/{len(order)}")
        if _clearly_right(prob, st):  # early exit: this start is clearly the one
            break
    best = min(medium, key=lambda st: st.score)
    # how clear the ranking of the short runs was: the best score of a run that ended in
    # another basin (over 20 degrees away) over the best score of all
    others = [c.score for c in coarse if _rotation_deg(c.R, best.R) > 20.0]
    margin = min(others) / max(min(c.score for c in coarse), 1e-300) if others else math.inf
    return best, margin


def _clearly_right(prob: _Problem, st: _State) -> bool:
    """The pose passes the check with at least ``search.accept_fraction`` inliers."""
    if prob.loose(st):
        return False
    return max(f for f, _ in prob.inlier_fractions(st, "medium")) >= prob.params.search.accept_fraction


def _better(prob: _Problem, a: _State, b: _State) -> _State:
    """The pose that passes the check if only one does, else the lower score."""
    la, lb = bool(prob.loose(a)), bool(prob.loose(b))
    if la != lb:
        return b if la else a
    return b if b.score < a.score else a


def _global_search(prob: _Problem):
    """The best initial pose: principal-axis starts, then spread rotations if none passes
    the pose check. Returns (state, starts tried, ranking margin of the principal-axis
    starts (see :func:`_search`), explored)."""
    params, search = prob.params, prob.params.search
    rotations = _principal_rotations(prob)
    if len(rotations) == 1:
        return prob.start(rotations[0]), 1, math.inf, False
    best, margin = yield from _search(prob, [(R, 1.0) for R in rotations], 0.0, 0.45,
                                     "principal-axis pose")
    # The principal axes of a partial cloud (a cropped skull) can be far from those of
    # the whole, so that no principal-axis pose is within ICP's reach (~30 degrees).
    # When the best pose still fails the check, try evenly spread rotations.
    if not prob.loose(best):
        return best, len(rotations), margin, False
    rots = [quaternion_to_matrix(q) for q in _spread_quaternions(int(search.spread_rotations))]
    if params.symmetric:
        # first as if the target were a part of the source (a cropped patient against a
        # whole atlas): matching only from the target, the unmatched rest of the source
        # cannot pull the scale down while the pose is still far off
        poses = [(R0, f) for f in search.part_scales for R0 in rots]
        other, _ = yield from _search(prob, poses, 0.45, 0.6, "spread pose (part)",
                                      only="target", keep=int(search.spread_keep))
        best = _better(prob, best, other)
    if not params.symmetric or prob.loose(best):
        factors = search.spread_scales if prob.with_scale else (1.0,)
        other, _ = yield from _search(prob, [(R0, f) for f in factors for R0 in rots],
                                      0.6, 0.7, "spread pose")
        best = _better(prob, best, other)
    return best, len(rotations), margin, True


def _refine(prob: _Problem, best: _State):
    """Full refinement, the one-way polish of a target that is a part of the source, and
    the scale set to 1 under ``scale="auto"``; returns (state, notes for the message)."""
    params, notes = prob.params, []
    kmax = int(params.max_iterations)
    st = yield from _drain(prob.icp(best.copy(), kmax, level="full"), lambda k: Progress(
        STAGE, 0.7 + 0.28 * min(1.0, (k + 1) / kmax), f"refining: step {k + 1}"))
    if params.symmetric and prob.target_is_part(st):
        # The target is a part of the source (a cropped patient): the source->target pairs
        # near the rim of the part pull the source into it (the scale shrinks). Matching
        # only from the part to the whole has no such bias; polish the pose that way.
        polished = yield from _drain(prob.icp(st.copy(st.iterations), kmax, level="full",
                                              only="target"))
        if not prob.loose(polished, "full"):
            st = polished
            notes.append("target is a part of the source, polished one-way")
    if params.scale == "auto" and abs(st.s - 1.0) <= params.check.auto_scale_tolerance:
        fixed = _State(R=st.R, t=st.t + (st.s - 1.0) * (st.R @ prob.c_s), s=1.0)
        fixed = yield from _drain(prob.icp(fixed, kmax, level="full", with_scale=False))
        fixed.iterations += st.iterations
        notes.append(f"scale {st.s:.4f} ~ 1, fixed to 1")
        st = fixed
    return st, notes


def _verdict(prob: _Problem, st: _State, notes: list[str]):
    """(failed, message, (inlier fractions, octant rates) of the pose check per direction)."""
    params, chk = prob.params, prob.params.check
    stats = prob.inlier_fractions(st, "full")
    fractions = [f for f, _ in stats]
    why = []
    suspicious = prob.loose(st, "full") if params.symmetric else ""
    if suspicious:
        why.append(suspicious)
    if st.at_bound:
        lo, hi = prob.bounds
        why.append(f"scale hit its bound ({st.s:.4g}; allowed {lo:.4g}..{hi:.4g})")
    if not math.isfinite(st.rms) or st.rms > chk.fail_rms_fraction * prob.r_t:
        why.append(f"rms {st.rms:.4g} exceeds {chk.fail_rms_fraction:.0%} of the target "
                   f"radius {prob.r_t:.4g}")
    if st.inlier_fraction < chk.fail_inlier_fraction:
        why.append(f"only {st.inlier_fraction:.1%} of the sampled points have a correspondence")
    rates = [r for _, r in stats]
    if why:
        return True, f"failed: {'; '.join(why)}", (fractions, rates)
    status = "converged" if st.converged else f"stopped at kmax={params.max_iterations}"
    tail = "".join(f"; {n}" for n in notes)
    return False, (f"{status} after {st.iterations} iterations, rms {st.rms:.4g}, "
                   f"{max(fractions):.0%} inliers{tail}"), (fractions, rates)


def iter_register_rigid(
    source: np.ndarray, target: np.ndarray, *, params: RigidParams = RigidParams(),
    source_faces: np.ndarray | None = None, target_faces: np.ndarray | None = None,
    target_normals: np.ndarray | None = None,
) -> Generator[Progress, None, RigidResult]:
    """Fit ``target ~ s R source + t`` by robust ICP.

    Parameters
    ----------
    source : (n, 3) float
        Points to move (e.g. the atlas vertices); n >= 4, finite, not collinear.
    target : (m, 3) float
        Fixed points (e.g. the patient vertices).
    params : RigidParams
    source_faces, target_faces : (f, 3) int, optional
        Triangles of the two meshes. With them, components smaller than
        ``trim.speck_fraction`` are left out of the matching and the pose check uses the
        vertex normals (else principal-component normals of the nearest points).
    target_normals : (m, 3) float, optional
        The target's unit vertex normals when already known (else from its faces).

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
        On degenerate input (wrong shape, NaN, fewer than 4 points, collinear points, faces
        out of range).
    """
    if not isinstance(params, RigidParams):
        raise ConfigError(f"params must be a RigidParams, got {type(params).__name__}")
    prob, kept = _prepare(source, target, params, source_faces, target_faces, target_normals)
    yield Progress(STAGE, 0.0, "search trees and samples built")
    best, n_starts, margin, explored = yield from _global_search(prob)
    yield Progress(STAGE, 0.7, f"best initial pose: rms {best.rms:.4g}")
    st, notes = yield from _refine(prob, best)
    failed, message, fractions = _verdict(prob, st, notes)
    yield Progress(STAGE, 1.0, message)
    return _make_result(st, failed, message, n_candidates=n_starts, initial_scale=prob.s0,
                        explored=explored,
                        ranking_margin=round(margin, 3) if math.isfinite(margin) else None,
                        pose_inliers=[round(f, 4) for f in fractions[0]],
                        octant_rates=[round(f, 4) for f in fractions[1]],
                        matched_points=kept)


def assess_pose(source, target, matrix, *, params: RigidParams = RigidParams(),
                source_faces=None, target_faces=None) -> str | list[str]:
    """Why the pose ``matrix`` (4, 4), source -> target, looks wrong, or "" if it passes
    the pose check of :func:`iter_register_rigid` (see :class:`RigidCheck`).

    The linear part may be any similarity, reflections included (a mirrored pose). Given
    a stack of poses (k, 4, 4), returns one reason per pose (the clouds are prepared once)."""
    prob, _ = _prepare(source, target, params, source_faces, target_faces)
    M = np.asarray(matrix, dtype=np.float64)
    if M.shape[-2:] != (4, 4) or M.ndim not in (2, 3) or not np.isfinite(M).all():
        raise RegistrationError(f"pose must be a finite (4, 4) matrix, got shape {M.shape}")
    reasons = []
    for one in M.reshape(-1, 4, 4):
        A = one[:3, :3]
        det = float(np.linalg.det(A))
        if abs(det) <= 1e-300:
            raise RegistrationError("pose matrix is singular")
        s = abs(det) ** (1.0 / 3.0)
        reasons.append(prob.loose(_State(R=A / s, t=one[:3, 3].copy(), s=s), "full"))
    return reasons[0] if M.ndim == 2 else reasons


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
    source: np.ndarray, target: np.ndarray, *, params: RigidParams = RigidParams(),
    source_faces: np.ndarray | None = None, target_faces: np.ndarray | None = None,
) -> RigidResult:
    """Blocking :func:`iter_register_rigid`: the same fit without progress events."""
    return run_to_end(iter_register_rigid(source, target, params=params,
                                          source_faces=source_faces, target_faces=target_faces))
