"""The state of a segmentation run, without Qt: the progress bar's share per stage, the
finished :class:`Run`, and the generators a worker thread drives (inputs read, the pipeline or
the fusion, the stage views' frames and the result's editable document made on the worker).

:class:`atlasseg.app.segment.controller.SegmentController` runs these on a thread and emits
their events as signals; tests in ``tests/app_model`` drive them without Qt.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from atlasseg.app.model.document import Document
from atlasseg.app.model.frames import with_frames
from atlasseg.core.bundled import default_atlas, sample_patient
from atlasseg.core.io import read_mesh
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.progress import Progress
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.pipeline import STAGES, SegmentResult, StageResult, iter_segment, with_stage_labels

DEFAULT_ATLAS = default_atlas()
DEFAULT_PATIENT = sample_patient()

#: share of the progress bar per stage
STAGE_WEIGHTS = {"input": 0.05, "rigid": 0.30, "elastic": 0.55, "labels": 0.10}


def overall_fraction(stage: str, fraction: float) -> float:
    """Progress of the whole run in [0, 1] from one stage's fraction."""
    done = 0.0
    for s in STAGES:
        if s == stage:
            return min(1.0, done + STAGE_WEIGHTS[s] * min(max(float(fraction), 0.0), 1.0))
        done += STAGE_WEIGHTS[s]
    return done


@dataclass
class Run:
    """One finished run: the inputs as used and the pipeline's result."""

    atlas: LabelledMesh
    patient: LabelledMesh
    result: SegmentResult
    atlas_name: str
    patient_name: str
    stages_seen: list[str] = field(default_factory=list)
    finished_at: float = field(default_factory=time.time)
    #: (Volume, BoneSurface) when the patient was a scan: the label map goes on its grid
    scan: Any = None
    #: the atlas landmarks carried onto the patient (core.landmarks.LandmarkTransfer) or None
    landmarks: Any = None
    #: the atlases used (names), several for a fused run
    atlas_names: tuple[str, ...] = ()

    @property
    def stages(self) -> dict[str, StageResult]:
        return self.result.stages


def _read_atlas(src):
    return src if isinstance(src, LabelledMesh) else read_mesh(src, require_labels=True)


def _anchors(atlas: LabelledMesh, src, landmarks, name: str):
    """The atlas landmarks anchored to it: ``landmarks`` (a LandmarkSet from the editor) or
    the ``<atlas stem>.mrk.json`` sidecar of a file atlas, else None."""
    from atlasseg.core.landmarks import atlas_anchors, attach_landmarks

    if landmarks is not None and len(landmarks):
        return attach_landmarks(atlas.points, atlas.faces, landmarks, name=name, labels=atlas.labels)
    if isinstance(src, LabelledMesh):
        return None
    return atlas_anchors(atlas, src, name=name)


def _groups(atlas: LabelledMesh, src):
    """The structure groups beside a file atlas (``<atlas stem>.groups.json``), else none."""
    from atlasseg.core.labels.groups import atlas_groups

    return () if isinstance(src, LabelledMesh) else atlas_groups(atlas, src)


def _run_generator(atlas_source, patient_source, params: SegmentParams, landmarks=None):
    """Read the inputs (on the worker thread) and segment; returns (atlas, patient, result,
    transferred landmarks or None)."""
    yield Progress("input", 0.0, "reading the inputs")
    atlas = _read_atlas(atlas_source)
    anchors = _anchors(atlas, atlas_source, landmarks, "atlas")
    yield Progress("input", 0.0, "reading the patient")
    patient = patient_source if isinstance(patient_source, LabelledMesh) else read_mesh(patient_source)
    # the stage views' labels, colours and normals are built here, on the worker, not when
    # first drawn; the landmarks are carried over alongside the labels
    result = yield from with_frames(
        with_stage_labels(iter_segment(atlas, patient, params, landmarks=anchors, groups=_groups(atlas, atlas_source))),
        atlas,
        patient,
    )
    return atlas, patient, result, result.landmarks


def _with_document(gen, name: str):
    """``gen``'s (atlas, patient, result, landmarks) and the result's editable Document,
    made here on the worker with its normals, adjacency and vertex areas (the Review view,
    its label table and the paint tools read them at once: the GUI thread does not compute
    them)."""
    atlas, patient, result, landmarks = yield from gen
    doc = Document(result.mesh, name=name)
    _ = doc.normals, doc.adjacency, doc.vertex_areas
    return atlas, patient, result, landmarks, doc


def _run_multi_generator(atlas_sources, patient_source, params: SegmentParams, fusion=None):
    """Several atlases (paths): each registered on its own, labels voted and landmarks fused
    (``core.runs.fusion``); returns (first atlas, patient, the fused SegmentResult, fused
    landmarks or None)."""
    from atlasseg.core.runs.fusion import iter_segment_multi

    yield Progress("input", 0.0, f"reading {len(atlas_sources)} atlases")
    atlases, groups = [], {}
    for i, src in enumerate(atlas_sources):
        mesh = _read_atlas(src)
        name = Path(src).stem if not isinstance(src, LabelledMesh) else f"atlas{i + 1}"
        if any(a[0] == name for a in atlases):
            name = f"{name}_{i + 1}"
        atlases.append((name, mesh, _anchors(mesh, src, None, f"atlas {src}")))
        groups[name] = _groups(mesh, src)
    if not all(a[2] is not None for a in atlases):  # fused landmarks need every atlas's
        atlases = [(n, m, None) for n, m, _ in atlases]
    patient = patient_source if isinstance(patient_source, LabelledMesh) else read_mesh(patient_source)
    result = yield from with_frames(
        iter_segment_multi(atlases, patient, params, fusion, groups=groups), atlases[0][1], patient
    )
    return atlases[0][1], patient, result, result.landmarks
