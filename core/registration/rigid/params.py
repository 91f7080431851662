"""The rigid stage's parameter sections and its result record.

:class:`atlasseg.core.registration.rigid.RigidParams` is the ``rigid`` section of a config,
with the nested sections :class:`atlasseg.core.registration.rigid.RigidSearch`
(``rigid.search``), :class:`atlasseg.core.registration.rigid.RigidTrim` (``rigid.trim``) and
:class:`atlasseg.core.registration.rigid.RigidCheck` (``rigid.check``). Every field's help,
unit and range live in its :func:`atlasseg.core.fields.param_field` metadata and are checked
from there by :func:`atlasseg.core.fields.check_fields`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from atlasseg.core.errors import ConfigError, RegistrationError
from atlasseg.core.fields import check_fields, check_number
from atlasseg.core.fields import param_field as _p
from atlasseg.core.geometry import check_points

STAGE = "rigid"

#: largest sample count of any level (points per cloud)
MAX_SAMPLES = 10_000_000
#: largest iteration count of any ICP run
MAX_ITERATIONS = 100_000
#: largest number of poses or rotations tried or kept
MAX_POSES = 10_000


@dataclass(frozen=True)
class RigidSearch:
    """The global search (the ``rigid.search`` section): sample sizes, runs, fallbacks."""

    coarse_samples: int = _p(
        500,
        "points per cloud in the short ICP run from every initial pose",
        "points",
        range=(10, MAX_SAMPLES),
    )
    coarse_iterations: int = _p(
        10,
        "iterations of the short run from every initial pose",
        "iterations",
        range=(1, MAX_ITERATIONS),
    )
    coarse_eps: float = _p(
        1.0,
        "the short runs take a match within (1 + this) times the "
        "nearest distance (approximate search: far queries of wrong poses "
        "are much cheaper); 0 = exact",
        "relative",
        range=(0.0, 100.0),
    )
    medium_samples: int = _p(
        1500,
        "points per cloud in the longer run of the best initial poses",
        "points",
        range=(10, MAX_SAMPLES),
    )
    medium_keep: int = _p(
        3,
        "best initial poses that get the longer run (the first that is clearly right ends it)",
        "poses",
        range=(1, MAX_POSES),
    )
    accept_fraction: float = _p(
        0.45,
        "a longer run that passes the pose check with at least this inlier fraction ends the search early",
        "fraction",
        range=(0.0, 1.0),
    )
    medium_iterations: int = _p(15, "iterations of the longer run", "iterations", range=(1, MAX_ITERATIONS))
    spread_rotations: int = _p(
        48,
        "rotations spread evenly over SO(3) tried when no principal-axis pose passes the pose check",
        "rotations",
        range=(1, MAX_POSES),
    )
    part_scales: tuple[float, ...] = _p(
        (1.0, 1.45, 2.1),
        "multiples of the scale "
        "pre-estimate tried first, matching from the target "
        "only (the target taken as a part of the source)",
        "x pre-estimate",
        range=(0.01, 100.0),
    )
    spread_scales: tuple[float, ...] = _p(
        (0.7, 1.0, 1.4),
        "multiples of the scale pre-estimate tried with both directions when the part search fails too",
        "x pre-estimate",
        range=(0.01, 100.0),
    )
    spread_keep: int = _p(6, "best spread poses (part search) that get the longer run", "poses", range=(1, MAX_POSES))
    part_anchors: int = _p(
        6,
        "the part search also places the target's centroid at this many points of the source "
        "(its farthest-point samples, halfway to its centroid: a part's centroid is not the "
        "whole's) besides the source's centroid; 0 = the centroid only",
        "points",
        range=(0, 100),
    )
    whole_shape: float = _p(
        0.2,
        "the part search is skipped for a target that looks whole: its shape (the quantiles "
        "of the distance from its centroid and its principal extents, in units of its RMS "
        "radius) within this of the source's ...; 0 = never skipped",
        "x RMS radius",
        range=(0.0, 10.0),
    )
    whole_coverage: float = _p(
        0.25,
        "... and at least this fraction of its sampled points inliers of the best "
        "principal-axis pose (the centroids together at the pre-estimated scale)",
        "fraction",
        range=(0.0, 1.0),
    )
    piece_fraction: float = _p(
        0.9,
        "when no pose passes the pose check and the target's largest connected piece holds "
        "under this fraction of its vertices (the rest: a head holder, a table), the search "
        "is also run on that piece alone; 0 = never",
        "fraction",
        range=(0.0, 1.0),
    )
    accel_cos: float = _p(
        0.9,
        "successive ICP steps whose directions have a cosine above this are stretched (extrapolated)",
        "cosine",
        range=(-1.0, 1.0),
    )
    accel_max: float = _p(16.0, "largest stretch of an ICP step", "x step", range=(1.0, 1000.0))

    def __post_init__(self) -> None:
        check_fields(self, "rigid search.")


@dataclass(frozen=True)
class RigidTrim:
    """Which correspondences the fit uses (the ``rigid.trim`` section)."""

    median_cutoff: float = _p(
        4.0,
        "matches farther than this times the smaller of the two "
        "directions' median distances (at least this many vertex "
        "spacings) are dropped",
        "x median",
        range=(1e-9, 1000.0),
    )
    score_power: float = _p(2.0, "poses are ranked by rms / inlier_fraction ** this", "power", range=(0.0, 100.0))
    speck_fraction: float = _p(
        0.002,
        "connected components with fewer than this fraction of "
        "a mesh's vertices are left out of the matching (they still "
        "move with the transform); 0 keeps all",
        "fraction",
        range=(0.0, 0.5),
    )
    part_ratio: float = _p(
        1.2,
        "the target is taken as a part of the source when the "
        "source->target median distance is over this times the other",
        "ratio",
        range=(1.0, 1000.0),
    )
    min_overlap: float = _p(
        0.3,
        "... and at least this fraction of the source points still have a match",
        "fraction",
        range=(0.0, 1.0),
    )

    def __post_init__(self) -> None:
        check_fields(self, "rigid trim.")


@dataclass(frozen=True)
class RigidCheck:
    """When a pose counts as right or failed (the ``rigid.check`` section)."""

    inlier_radius: float = _p(
        0.03,
        "a sampled point is an inlier within this fraction of the target's RMS radius of the other surface ...",
        "x RMS radius",
        range=(1e-9, 10.0),
    )
    inlier_spacings: float = _p(
        2.0, "... but never less than this many vertex spacings", "spacings", range=(0.0, 1000.0)
    )
    normal_cos: float = _p(
        0.7,
        "... and with normals agreeing to this cosine (either orientation)",
        "cosine",
        range=(0.0, 1.0),
    )
    min_inlier_fraction: float = _p(
        0.38,
        "a pose is right when at least this fraction of one direction's points are inliers ...",
        "fraction",
        range=(0.0, 1.0),
    )
    min_octant_rate: float = _p(
        0.22,
        "... and in all but its poorest octant (its own principal frame) at least this fraction",
        "fraction",
        range=(0.0, 1.0),
    )
    normal_passes: int = _p(
        0,
        "one-ring smoothing passes over the vertex normals of a mesh "
        "(CT isosurfaces and decimated meshes have noisy normals)",
        "passes",
        range=(0, 1000),
    )
    normal_neighbours: int = _p(
        10,
        "neighbours of the principal-component normals of a cloud given without faces",
        "points",
        range=(3, 1000),
    )
    verdict_radius: float = _p(
        1.5,
        "the verdict's inliers lie within this many inlier radii "
        "of the other surface (different people's skulls differ by "
        "more than the search's radius)",
        "x inlier radius",
        range=(0.1, 100.0),
    )
    verdict_near: float = _p(
        3.0,
        "... and it judges the sampled points within this many of "
        "its radii of the other surface (where the two come close)",
        "x verdict radius",
        range=(1.0, 100.0),
    )
    min_agreement: float = _p(
        0.27,
        "a fit is failed when, in one direction, under this "
        "fraction of the points where the surfaces come close are "
        "inliers in some octant of the cloud's own principal frame "
        "(octants with under 3% of its points, or under 2% close to the "
        "other surface, left out)",
        "fraction",
        range=(0.0, 1.0),
    )
    min_coverage: float = _p(
        0.3,
        "... or when under this fraction of the points of either cloud are inliers",
        "fraction",
        range=(0.0, 1.0),
    )
    min_orientation: float = _p(
        0.35,
        "... or, both clouds being meshes, when under this "
        "share of the inliers have normals that point the same way "
        "(the target's normals taken outward by its own signed sum, "
        "the source's as given: a mirrored atlas has them opposite)",
        "fraction",
        range=(0.0, 1.0),
    )
    fail_rms_fraction: float = _p(
        0.1,
        "a fit whose trimmed RMS exceeds this fraction of the target's RMS radius is failed",
        "fraction",
        range=(1e-9, 100.0),
    )
    fail_inlier_fraction: float = _p(
        0.25,
        "a fit that keeps fewer than this fraction of the sampled correspondences is failed",
        "fraction",
        range=(0.0, 1.0),
    )
    auto_scale_tolerance: float = _p(
        0.01,
        "scale 'auto': a fitted scale within this relative distance of 1 is replaced by exactly 1",
        "relative",
        range=(0.0, 1.0),
    )

    def __post_init__(self) -> None:
        check_fields(self, "rigid check.")


@dataclass(frozen=True)
class RigidParams:
    """Options of :func:`atlasseg.core.registration.rigid.iter_register_rigid` (the ``rigid``
    section of a config).

    The scale bounds are relative to the RMS-radius pre-estimate ``s0 = rms_radius(target)
    / rms_radius(source)``, so they hold whatever the units of the two meshes (mm against
    metres, say); a fit that ends on a bound is failed. The results are deterministic for a
    given seed. The nested sections hold the tuning of the global search, the trimming and
    the pose check.
    """

    scale: bool | str = _p(
        "auto",
        "true: similarity (uniform scale); false: rigid; auto: similarity, scale 1 when within the tolerance of 1",
        choices=(True, False, "auto"),
    )
    scale_bounds: tuple[float, float] = _p(
        (0.2, 5.0),
        "allowed scale relative to the RMS-radius pre-estimate (lo <= 1 <= hi)",
        "x pre-estimate",
        range=(1e-6, 1e6),
    )
    max_iterations: int = _p(60, "iterations (kmax) of the final refinement", "iterations", range=(1, MAX_ITERATIONS))
    tolerance: float = _p(
        1e-5,
        "stop when the relative change of the trimmed RMS is smaller",
        "relative",
        range=(0.0, 1.0),
    )
    trim_fraction: float = _p(
        0.9,
        "fraction of the closest correspondences kept in each direction",
        "fraction",
        range=(0.01, 1.0),
    )
    max_distance: float | None = _p(
        None,
        "correspondences farther than this are dropped; empty = no limit",
        "target units",
        range=(1e-12, 1e12),
    )
    n_samples: int = _p(
        4000,
        "points subsampled (spatially even) from each cloud for the iterations",
        "points",
        range=(10, MAX_SAMPLES),
    )
    global_init: bool = _p(True, "try the principal-axis poses (else start from the centroid alignment)")
    n_candidates: int = _p(24, "principal-axis poses tried (1..24)", "poses", range=(1, 24))
    symmetric: bool = _p(True, "match in both directions (source->target and target->source)")
    seed: int = _p(0, "seeds the subsampling (overridden by the general seed)", range=(0, 2**63 - 1))
    search: RigidSearch = field(default_factory=RigidSearch, metadata={"help": "global search tuning", "unit": ""})
    trim: RigidTrim = field(default_factory=RigidTrim, metadata={"help": "correspondence trimming", "unit": ""})
    check: RigidCheck = field(default_factory=RigidCheck, metadata={"help": "pose check and failure rules", "unit": ""})

    def __post_init__(self) -> None:
        if not isinstance(self.scale_bounds, (list, tuple)) or len(self.scale_bounds) != 2:
            raise ConfigError(f"rigid scale_bounds must be two numbers (lo, hi), got {self.scale_bounds!r}")
        check_fields(self, "rigid ")
        lo, hi = self.scale_bounds
        check_number(lo, "rigid scale_bounds lo", hi=1.0)
        check_number(hi, "rigid scale_bounds hi", lo=1.0)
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
