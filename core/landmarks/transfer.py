"""Anchored atlas landmarks carried through the warp onto the patient.

:func:`transfer_landmarks` moves the anchors
(:class:`~atlasseg.core.landmarks.anchoring.SurfaceAnchors`) with the warped atlas vertices
(the same triangle and the same barycentric weights, so the rigid + elastic warp carries
them exactly as it carries the surface), refines each one locally
(:func:`~atlasseg.core.landmarks.refinement.refine_landmarks`), then puts it onto the
patient surface by closest point (:func:`project_landmarks`).

**Only where the anatomy is.** A landmark is written with Slicer 5's position status of a
skipped point, ``missing`` (``vtkMRMLMarkupsNode::PositionMissing``), never ``defined``,
when

* its position had to move more than ``OFF_SURFACE_SPACINGS`` (2) patient vertex spacings
  (median edge length) to reach the patient surface: the surface it belongs to is not there
  (a cropped scan, a bone the patient lacks). The final position is the closest surface
  point, so every ``defined`` landmark is on the surface.
* one of its anchoring bones (:attr:`atlasseg.core.landmarks.anchoring.SurfaceAnchors.bones`)
  is absent on the patient (:meth:`LandmarkTransfer.without_bones`): prosthion on a scan
  without teeth.

The guessed position is kept (``landmarks.points``, and in the file), and the report says
which landmarks are missing and why (:meth:`LandmarkTransfer.to_dict`).

Shapes: points (n, 3) float64, faces (m, 3) int64.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from atlasseg.core.geometry import check_points, median_edge_length
from atlasseg.core.io.markups import LandmarkError, LandmarkSet
from atlasseg.core.landmarks.anchoring import SurfaceAnchors, closest_on_surface
from atlasseg.core.landmarks.refinement import LandmarkRefineParams, refine_landmarks

#: A landmark that had to move more than this many patient vertex spacings onto the
#: surface is ``missing``.
OFF_SURFACE_SPACINGS = 2.0


@dataclass(frozen=True, eq=False)
class LandmarkTransfer:
    """Landmarks carried onto a patient.

    Attributes
    ----------
    landmarks : LandmarkSet
        Names of the atlas landmarks at their positions on the patient surface; its
        ``status`` is ``missing`` where the landmark is not placed (``reasons``).
    warped : (k, 3) float64
        Positions on the warped atlas (after the local refinement, if any), before projection.
    projection_distance : (k,) float64
        Distance from ``warped`` to the patient surface.
    spread : (k,) float64 or None
        With several atlases: RMS distance of the per-atlas predictions from the fused one.
    extra : dict
        Figures for the report (per-atlas predictions, the refinement, ...).
    refine_shift : (k,) float64 or None
        How far the local refinement moved each landmark (0: kept unrefined); None: not run.
    reasons : tuple of k str
        Why each ``missing`` landmark is missing ("" for a ``defined`` one).
    bones : tuple of k tuples of int
        The anchoring bones of each landmark (empty: unknown).
    """

    landmarks: LandmarkSet
    warped: np.ndarray
    projection_distance: np.ndarray
    spread: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    refine_shift: np.ndarray | None = None
    reasons: tuple[str, ...] = ()
    bones: tuple[tuple[int, ...], ...] = ()

    def __post_init__(self) -> None:
        if not self.reasons:
            object.__setattr__(self, "reasons", ("",) * len(self.landmarks))

    @property
    def missing(self) -> tuple[str, ...]:
        """The labels of the ``missing`` landmarks, in order."""
        return tuple(lab for lab, ok in zip(self.landmarks.labels, self.landmarks.defined) if not ok)

    def without_bones(self, absent, names=None) -> LandmarkTransfer:
        """The landmarks with an anchoring bone among ``absent`` (label ids) made ``missing``.

        ``names``: a LabelTable (or anything with ``name_of(id)``) to name the bones in the
        reasons. Without ``bones`` (anchors made without the atlas's labels) nothing changes.
        """
        gone = {int(i) for i in absent}
        if not gone or not self.bones:
            return self
        status, reasons = list(self.landmarks.status), list(self.reasons)
        for i, bones in enumerate(self.bones):
            hit = [b for b in bones if b in gone]
            if hit:
                named = ", ".join(names.name_of(b) if names is not None else str(b) for b in hit)
                why = f"anchoring bone absent on the patient: {named}"
                status[i] = "missing"
                reasons[i] = f"{reasons[i]}; {why}" if reasons[i] else why
        return replace(self, landmarks=self.landmarks.with_status(tuple(status)), reasons=tuple(reasons))

    def note(self) -> str:
        """One line naming the ``missing`` landmarks and why ("" when none is)."""
        gone = np.flatnonzero(~self.landmarks.defined)
        if not len(gone):
            return ""
        items = "; ".join(f"{self.landmarks.labels[i]} ({self.reasons[i] or 'not defined'})" for i in gone)
        return f"{len(gone)} of {len(self.landmarks)} landmarks not placed (written as 'missing'): {items}"

    def rows(self) -> list[dict]:
        out = []
        for i, label in enumerate(self.landmarks.labels):
            row = {
                "label": label,
                "position": [float(v) for v in self.landmarks.points[i]],
                "projection_distance": float(self.projection_distance[i]),
            }
            if self.spread is not None:
                row["spread"] = float(self.spread[i])
            if self.refine_shift is not None:
                row["refine_shift"] = float(self.refine_shift[i])
            row["status"] = self.landmarks.status[i]
            if self.reasons[i]:
                row["reason"] = self.reasons[i]
            out.append(row)
        return out

    def to_dict(self) -> dict:
        d = {
            "landmarks": len(self.landmarks),
            "coordinate_system": self.landmarks.coordinate_system,
            "mean_projection_distance": float(self.projection_distance.mean()),
            "max_projection_distance": float(self.projection_distance.max()),
            "defined": int(self.landmarks.defined.sum()),
            "missing": [
                {"label": self.landmarks.labels[i], "reason": self.reasons[i]}
                for i in np.flatnonzero(~self.landmarks.defined)
            ],
            "per_landmark": self.rows(),
        }
        if self.spread is not None:
            d["mean_spread"] = float(self.spread.mean())
        d.update(self.extra)
        return d


def project_landmarks(
    landmarks: LandmarkSet,
    positions: np.ndarray,
    patient_points: np.ndarray,
    patient_faces: np.ndarray,
    *,
    spread: np.ndarray | None = None,
    extra: dict | None = None,
    refine_shift: np.ndarray | None = None,
    bones: tuple = (),
    max_spacings: float = OFF_SURFACE_SPACINGS,
) -> LandmarkTransfer:
    """Put ``positions`` (k, 3) onto the patient surface (``patient_points`` (n, 3),
    ``patient_faces`` (m, 3)) by closest point.

    A landmark that moves more than ``max_spacings`` patient vertex spacings (median edge
    length) to get there is ``missing``, with the distance as its reason; ``bones`` (k
    tuples of label ids) are kept for :meth:`LandmarkTransfer.without_bones`.
    """
    positions = check_points(positions, "transferred landmarks", error=LandmarkError)
    _, closest, dist = closest_on_surface(patient_points, patient_faces, positions)
    spacing = median_edge_length(patient_points, patient_faces) or 1.0
    far = dist > max_spacings * spacing
    status = tuple("missing" if f else s for f, s in zip(far, landmarks.status))
    reasons = tuple(
        f"{d:.3g} from the patient surface ({d / spacing:.1f} vertex spacings, more than "
        f"{max_spacings:g}): no surface of it there"
        if f
        else ""
        for f, d in zip(far, dist)
    )
    return LandmarkTransfer(
        landmarks.with_points(closest).with_status(status),
        positions,
        dist,
        spread,
        dict(extra or {}),
        refine_shift,
        reasons,
        tuple(bones),
    )


def transfer_landmarks(
    anchors: SurfaceAnchors,
    warped_atlas_points: np.ndarray,
    atlas_faces: np.ndarray,
    patient_points: np.ndarray,
    patient_faces: np.ndarray,
    *,
    refine: LandmarkRefineParams | None = LandmarkRefineParams(),
    patient_normals: np.ndarray | None = None,
    patient_tree=None,
) -> LandmarkTransfer:
    """Carry anchored atlas landmarks through the warp onto the patient.

    Parameters
    ----------
    anchors : SurfaceAnchors on the atlas
    warped_atlas_points : (n_atlas, 3)
        The atlas vertices after the rigid + elastic warp (``SegmentResult.stages["labels"]
        .atlas_points``), in the patient frame.
    atlas_faces : (m_atlas, 3)
    patient_points : (n_patient, 3), patient_faces : (m_patient, 3)
    refine : LandmarkRefineParams or None, keyword-only
        The local refinement (:func:`refine_landmarks`, on by default); None or
        :data:`~atlasseg.core.landmarks.refinement.NO_REFINE`: the anchors go straight from
        the warped atlas to the surface. ``extra["refinement"]`` says which (``applied``, how
        many refined, mean shift).
    patient_normals : (n_patient, 3) float, optional, keyword-only
        The patient's vertex normals if already computed (``SegmentResult.patient_normals``).
    patient_tree : scipy.spatial.cKDTree, optional, keyword-only
        A KD-tree of ``patient_points`` if already built (for the refinement).
    """
    warped = anchors.positions(warped_atlas_points, atlas_faces)
    if refine is None or not refine.enabled:
        return project_landmarks(
            anchors.landmarks,
            warped,
            patient_points,
            patient_faces,
            extra={"refinement": {"applied": False}},
            bones=anchors.bones,
        )
    ref = refine_landmarks(
        warped,
        warped_atlas_points,
        atlas_faces,
        patient_points,
        patient_faces,
        refine,
        normals=anchors.normals(warped_atlas_points, atlas_faces),
        patient_normals=patient_normals,
        patient_tree=patient_tree,
    )
    return project_landmarks(
        anchors.landmarks,
        ref.positions,
        patient_points,
        patient_faces,
        extra={"refinement": ref.to_dict()},
        refine_shift=ref.shift,
        bones=anchors.bones,
    )


def landmarks_output_path(output):
    """``<OUT stem>.mrk.json`` beside a mesh output ``OUT``."""
    from pathlib import Path

    p = Path(output)
    return p.with_name((p.name[: -len(p.suffix)] if p.suffix else p.name) + ".mrk.json")
