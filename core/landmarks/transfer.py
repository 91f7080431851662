"""Anchored atlas landmarks carried through the warp onto the patient.

:func:`transfer_landmarks` moves the anchors
(:class:`~atlasseg.core.landmarks.anchoring.SurfaceAnchors`) with the warped atlas vertices
(the same triangle and the same barycentric weights, so the rigid + elastic warp carries
them exactly as it carries the surface), refines each one locally
(:func:`~atlasseg.core.landmarks.refinement.refine_landmarks`), then puts it onto the
patient surface by closest point (:func:`project_landmarks`).

Shapes: points (n, 3) float64, faces (m, 3) int64.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from atlasseg.core.geometry import check_points
from atlasseg.core.io.markups import LandmarkError, LandmarkSet
from atlasseg.core.landmarks.anchoring import SurfaceAnchors, closest_on_surface
from atlasseg.core.landmarks.refinement import LandmarkRefineParams, refine_landmarks


@dataclass(frozen=True, eq=False)
class LandmarkTransfer:
    """Landmarks carried onto a patient.

    Attributes
    ----------
    landmarks : LandmarkSet
        Names of the atlas landmarks at their positions on the patient surface.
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
    """

    landmarks: LandmarkSet
    warped: np.ndarray
    projection_distance: np.ndarray
    spread: np.ndarray | None = None
    extra: dict = field(default_factory=dict)
    refine_shift: np.ndarray | None = None

    def rows(self) -> list[dict]:
        out = []
        for i, label in enumerate(self.landmarks.labels):
            row = {"label": label, "position": [float(v) for v in self.landmarks.points[i]],
                   "projection_distance": float(self.projection_distance[i])}
            if self.spread is not None:
                row["spread"] = float(self.spread[i])
            if self.refine_shift is not None:
                row["refine_shift"] = float(self.refine_shift[i])
            out.append(row)
        return out

    def to_dict(self) -> dict:
        d = {"landmarks": len(self.landmarks), "coordinate_system": self.landmarks.coordinate_system,
             "mean_projection_distance": float(self.projection_distance.mean()),
             "max_projection_distance": float(self.projection_distance.max()), "per_landmark": self.rows()}
        if self.spread is not None:
            d["mean_spread"] = float(self.spread.mean())
        d.update(self.extra)
        return d


def project_landmarks(landmarks: LandmarkSet, positions: np.ndarray, patient_points: np.ndarray,
                      patient_faces: np.ndarray, *, spread: np.ndarray | None = None,
                      extra: dict | None = None, refine_shift: np.ndarray | None = None) -> LandmarkTransfer:
    """Put ``positions`` (k, 3) onto the patient surface by closest point."""
    positions = check_points(positions, "transferred landmarks", error=LandmarkError)
    _, closest, dist = closest_on_surface(patient_points, patient_faces, positions)
    return LandmarkTransfer(landmarks.with_points(closest), positions, dist, spread, dict(extra or {}),
                            refine_shift)


def transfer_landmarks(anchors: SurfaceAnchors, warped_atlas_points: np.ndarray, atlas_faces: np.ndarray,
                       patient_points: np.ndarray, patient_faces: np.ndarray, *,
                       refine: LandmarkRefineParams | None = LandmarkRefineParams(),
                       patient_normals: np.ndarray | None = None,
                       patient_tree=None) -> LandmarkTransfer:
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
        return project_landmarks(anchors.landmarks, warped, patient_points, patient_faces,
                                 extra={"refinement": {"applied": False}})
    ref = refine_landmarks(warped, warped_atlas_points, atlas_faces, patient_points, patient_faces, refine,
                           normals=anchors.normals(warped_atlas_points, atlas_faces),
                           patient_normals=patient_normals, patient_tree=patient_tree)
    return project_landmarks(anchors.landmarks, ref.positions, patient_points, patient_faces,
                             extra={"refinement": ref.to_dict()}, refine_shift=ref.shift)


def landmarks_output_path(output):
    """``<OUT stem>.mrk.json`` beside a mesh output ``OUT``."""
    from pathlib import Path

    p = Path(output)
    return p.with_name((p.name[: -len(p.suffix)] if p.suffix else p.name) + ".mrk.json")
