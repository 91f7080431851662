"""The options of the elastic stage: the ``elastic`` section and its ``elastic.matching``.

Every field's help, unit, range and choices live in its :func:`atlasseg.core.fields.param_field`
metadata; ``__post_init__`` checks the values against it
(:func:`atlasseg.core.fields.check_fields`), so a bad value raises
:class:`atlasseg.core.errors.ConfigError` naming its key.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from atlasseg.core.errors import ConfigError
from atlasseg.core.fields import check_fields
from atlasseg.core.fields import param_field as _p

#: the radial bases a spline can use: ``U(r) = r`` (3-D biharmonic) or ``r**2 log r``
KERNELS = ("r", "r2logr")
#: fewest control points a spline of the registration is fitted on
MIN_CONTROL = 8


@dataclass(frozen=True)
class ElasticMatching:
    """Tuning of the elastic stage's correspondences (the ``elastic.matching`` section).

    The reverse-match sampling, the extra coarse iterations, the normal smoothing, the
    robust trim, the inward-normal vote and the conjugate-gradient tolerance of
    :mod:`atlasseg.core.registration.elastic.matching`. Each field's help, unit and range
    are in its metadata (:func:`atlasseg.core.fields.field_meta`).
    """

    samples: int = _p(
        8000,
        "atlas and patient vertices sampled for the reverse (patient -> atlas) correspondences",
        "vertices",
        range=(MIN_CONTROL, 1_000_000),
    )
    extra_coarse_iterations: int = _p(
        4,
        "extra correspondence iterations per coarser round (12, 8, 4 with 3 rounds of 4)",
        "iterations",
        range=(0, 50),
    )
    normal_passes: int = _p(
        2,
        "one-ring smoothing passes over the patient's vertex normals before point-to-plane matching",
        "passes",
        range=(0, 50),
    )
    mad_factor: float = _p(
        4.0,
        "a correspondence longer than median + this x 1.4826 x MAD of all distances is trimmed",
        "robust sigmas",
        range=(0.1, 100.0),
    )
    flip_vote: float = _p(
        0.35,
        "if fewer than this fraction of the first matches have agreeing "
        "normals, the patient's normals are taken to point inward",
        "fraction",
        range=(0.0, 1.0),
    )
    cg_tolerance: float = _p(
        3e-3,
        "relative residual at which the point-to-plane conjugate-gradient solve stops",
        "relative",
        range=(1e-12, 1.0),
    )
    max_target_points: int = _p(
        600_000,
        "a larger patient is matched on this many of its "
        "vertices (a seeded random subset; its normals from the whole "
        "mesh); the labels still go to every vertex",
        "vertices",
        range=(MIN_CONTROL, 100_000_000),
    )

    def __post_init__(self) -> None:
        check_fields(self, "elastic matching.")
        if self.max_target_points < self.samples:
            raise ConfigError(
                f"elastic matching.max_target_points must be >= matching.samples "
                f"({self.samples}), got {self.max_target_points!r}"
            )


@dataclass(frozen=True)
class ElasticParams:
    """Options of the elastic stage (the ``elastic`` section of a config).

    What the stage does with them is in :mod:`atlasseg.core.registration.elastic.register`
    (rounds, smoothing schedule, point-to-plane fit) and
    :mod:`atlasseg.core.registration.elastic.tps` (the spline, its smoothing and memory
    guard). Each field's help, unit, range and choices are in its metadata
    (:func:`atlasseg.core.fields.field_meta`); :class:`ElasticMatching` holds the
    correspondence tuning.
    """

    kernel: str = _p(
        "r",
        "radial basis U: r (3-D biharmonic) or r2logr (the paper's 2-D kernel)",
        choices=KERNELS,
    )
    n_control: int = _p(
        2000,
        "control points, by farthest-point sampling on the aligned atlas (reduced to fit memory_limit_mb)",
        "points",
        range=(MIN_CONTROL, 10**9),
    )
    smoothing: float = _p(
        1e-4,
        "final dimensionless stiffness of Rohr's spline: 0 interpolates, "
        "1e2 and above is affine only; earlier rounds 10x stiffer each",
        range=(0.0, 1e6),
    )
    rounds: int = _p(
        3,
        "coarse-to-fine rounds (a quarter, a half, then all control points)",
        "rounds",
        range=(1, 10),
    )
    iterations: int = _p(4, "correspondence updates in the last round", "iterations", range=(1, 100))
    symmetric: bool = _p(True, "use patient -> atlas correspondences as well as atlas -> patient")
    trim_fraction: float = _p(
        0.9,
        "keep at most this fraction of the correspondences (the closest)",
        "fraction",
        range=(0.01, 1.0),
    )
    max_distance: float | None = _p(
        None,
        "drop correspondences longer than this; empty = robust automatic",
        "patient units",
        range=(1e-9, 1e9),
    )
    chunk_size: int = _p(
        20000,
        "upper bound on the rows of one kernel-evaluation block",
        "rows",
        range=(1, 10_000_000),
    )
    memory_limit_mb: float = _p(
        1500.0,
        "budget for the spline system plus one evaluation block; control points are reduced to fit",
        "MB",
        range=(1e-6, 1e7),
    )
    seed: int = _p(0, "seeds the sampling (overridden by the general seed)", range=(0, 2**63 - 1))
    tangential_weight: float = _p(
        0.01,
        "weight of the along-surface offset of a match against its offset along the normal (1 = point-to-point)",
        "fraction",
        range=(0.0, 1.0),
    )
    solver_iterations: int = _p(
        10,
        "conjugate-gradient steps per point-to-plane update; 0 = plain point-to-point fit",
        "steps",
        range=(0, 1000),
    )
    matching: ElasticMatching = field(
        default_factory=ElasticMatching, metadata={"help": "correspondence tuning", "unit": ""}
    )

    def __post_init__(self) -> None:
        check_fields(self, "elastic ")
        if not isinstance(self.matching, ElasticMatching):
            raise ConfigError(f"elastic matching must be an ElasticMatching, got {self.matching!r}")
