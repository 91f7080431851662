"""Rigid and similarity registration: robust ICP with a unit-quaternion closed form.

The stage follows the paper ("Automatic mesh segmentation using atlas projection and thin
plate spline"): iterate closest-point matching and the closed-form absolute-orientation step
of Horn (1987) / Besl & McKay (1992), with a unit quaternion for the rotation, until the
relative change of the RMS distance falls under a tolerance or ``kmax`` iterations are done.

Additions that make it work on real skulls and CT surfaces from any start (the tuning of
each is a documented field of :class:`atlasseg.core.registration.rigid.RigidSearch`,
:class:`atlasseg.core.registration.rigid.RigidTrim` or
:class:`atlasseg.core.registration.rigid.RigidCheck`, reachable from a JSON config as
``rigid.search.*`` and so on):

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
* **Largest piece.** Objects in a scan that are not skull (a head holder's bars, a plate, a
  table) move its centroid, RMS radius and principal axes. When the best principal-axis
  pose fails the pose check and the target's largest connected piece holds under
  ``search.piece_fraction`` of its vertices, the search goes on with that piece as the
  target; its pose is refined on the whole target and on the piece, the better on the
  piece kept, and judged on the whole.
* **Fallback search.** The principal axes of a partial cloud can be far from those of the
  whole. When the best principal-axis pose fails the pose check, ``search.spread_rotations``
  rotations spread evenly over SO(3) are tried the same way, first as if the target were a
  part of the source: matching from the target only (so that the unmatched rest of the
  source cannot shrink the source into the part while the pose is far off), at
  ``search.part_scales`` times the pre-estimated scale (a part's RMS radius is the
  smaller) and with the target's centroid on the source's centroid and on
  ``search.part_anchors`` points around it (a face's centroid is not the skull's), ranked
  by the score of both directions. That part search is skipped for a target that looks
  whole: its shape (the quantiles of the distance from its centroid and its principal
  extents, in units of its RMS radius) within ``search.whole_shape`` of the source's, and
  ``search.whole_coverage`` of its points already inliers of the best principal-axis pose
  (so its centroid and RMS radius do not mislead as a part's do). Only if the pose still
  fails the check are the same
  rotations tried with both directions at ``search.spread_scales``. Between two poses that
  both fail the check, the lower score of the target->source matches alone wins (a
  partial target is not punished for the parts of the source it lacks).
* **Part polish.** When the final pose says that the target is a part of the source (the
  source->target median distance is over ``trim.part_ratio`` times the other, and at least
  ``trim.min_overlap`` of the source is matched), the source points next to the part's rim
  still pull the source into it; a last one-way refinement from the target removes that
  bias of the scale (kept unless the verdict's pose rules fail it and not the two-way pose).
* **Verdict.** The search's pose check only ranks poses; the final pose is judged where the
  two surfaces come close to each other, so that parts missing from the scan and objects
  in it that are not skull do not count (:mod:`atlasseg.core.registration.rigid.verdict`):
  it is ``failed`` when, in either direction and in some octant, under
  ``check.min_agreement`` of the points near the other surface lie on it, when under
  ``check.min_coverage`` of both clouds is matched, when the matched normals point
  opposite ways (a mirrored atlas; ``check.min_orientation``), when the scale is on its
  bound, the RMS over ``check.fail_rms_fraction`` of the target radius or too few
  correspondences are kept.
* **Acceleration.** Point-to-point ICP creeps along sliding directions; while successive
  steps point the same way they are stretched (Besl & McKay's idea), falling back to the
  plain step when that raises the RMS.
* **Speed.** The KD-trees of both clouds and of their samples are built once and shared by
  every start; queries use the thread setting (:mod:`atlasseg.core.threads`); the
  iterations use spatially even subsamples (one random point per occupied voxel, seeded).

The transform maps source to target: ``x' = s R x + t``.

The package re-exports its public names; its modules hold one step each: ``params`` (the
sections and the result), ``transforms`` (quaternions and the closed form), ``sampling``,
``normals`` and ``matching`` (what the matching uses), ``icp`` (the problem and the ICP
runs), ``global_search`` (initial poses, the search, the refinement), ``verdict`` (the pose
check, the verdict, :func:`atlasseg.core.registration.rigid.assess_pose`) and ``register`` (the stage).
"""

from __future__ import annotations

from atlasseg.core.registration.rigid.matching import matching_vertices
from atlasseg.core.registration.rigid.params import (
    STAGE,
    RigidCheck,
    RigidParams,
    RigidResult,
    RigidSearch,
    RigidTrim,
)
from atlasseg.core.registration.rigid.register import iter_register_rigid, register_rigid
from atlasseg.core.registration.rigid.transforms import (
    matrix_to_quaternion,
    quaternion_to_matrix,
    similarity_from_correspondences,
)
from atlasseg.core.registration.rigid.verdict import assess_pose

__all__ = [
    "STAGE",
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
