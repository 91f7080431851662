"""What the stage views draw, prepared on the worker thread: numpy arrays, no Qt, no VTK.

A run's generator is wrapped by :func:`with_frames`. Before the pipeline starts it yields the
inputs' :class:`StageFrames` (the atlas in label colours, the patient in grey), then, for each
``core.runs.pipeline.StageResult``, a :class:`StageFrames` with the stage's meshes: points,
faces, per-vertex RGBA colours and vertex normals. The GUI thread only hands these arrays to
VTK (:meth:`app.viewport.Viewport.show_mesh` with ``normals=``), so drawing a stage costs it
the VTK hand-over and one render per view, not the colour look-ups, the normals or the
nearest-neighbour labels.

Mesh names in :attr:`StageFrames.meshes`:

``atlas``            the atlas as loaded, label colours (inputs)
``patient``          the patient in grey (inputs)
``atlas@rigid``      the rigidly aligned atlas, label colours (rigid)
``atlas@elastic``    the warped atlas, label colours (elastic)
``labels@input``     the patient coloured by plain nearest-neighbour labels, no registration
``labels@rigid``     the same after the rigid stage only
``labels@labels``    the patient coloured by the transferred labels (labels)
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass, field

import numpy as np

from atlasseg.app.model import review
from atlasseg.core.geometry import vertex_normals
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.runs.pipeline import StageResult

PATIENT_GREY = (205, 200, 190)


def grey(n: int, color=PATIENT_GREY) -> np.ndarray:
    """(n, 4) uint8 opaque RGBA of one colour."""
    out = np.full((n, 4), 255, dtype=np.uint8)
    out[:, :3] = color
    return out


@dataclass(frozen=True, eq=False)
class MeshFrame:
    """One mesh ready for VTK.

    Attributes
    ----------
    points : (n, 3) float64
    faces : (m, 3) int64
    rgba : (n, 4) uint8
    normals : (n, 3) float32 unit vertex normals
    """

    points: np.ndarray
    faces: np.ndarray
    rgba: np.ndarray
    normals: np.ndarray


def mesh_frame(points: np.ndarray, faces: np.ndarray, rgba: np.ndarray, normals: np.ndarray | None = None) -> MeshFrame:
    """A :class:`MeshFrame`; ``normals`` (n, 3) are computed (area-weighted) when not given."""
    points = np.asarray(points, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if normals is None:
        normals = vertex_normals(points, faces)
    return MeshFrame(
        points,
        faces,
        np.ascontiguousarray(rgba, dtype=np.uint8),
        np.asarray(normals, dtype=np.float32),
    )


@dataclass(frozen=True, eq=False)
class StageFrames:
    """The meshes of one stage (``stage`` "inputs" before the run's first stage).

    ``result`` is the stage's ``StageResult`` (None for the inputs); ``atlas`` and
    ``patient`` are the run's input meshes (set on the inputs' frames only).
    """

    stage: str
    result: StageResult | None
    meshes: dict[str, MeshFrame] = field(default_factory=dict)
    atlas: LabelledMesh | None = None
    patient: LabelledMesh | None = None


def input_frames(atlas: LabelledMesh, patient: LabelledMesh) -> StageFrames:
    """The inputs' frames: ``atlas`` in label colours and ``patient`` in grey."""
    return StageFrames(
        "inputs",
        None,
        {
            "atlas": mesh_frame(atlas.points, atlas.faces, review.label_rgba(atlas)),
            "patient": mesh_frame(patient.points, patient.faces, grey(patient.n_points)),
        },
        atlas,
        patient,
    )


def stage_frames(result: StageResult, inputs: StageFrames) -> StageFrames:
    """The frames of one finished stage, drawn on the ``inputs`` meshes."""
    atlas = inputs.atlas
    p = inputs.meshes["patient"]
    meshes: dict[str, MeshFrame] = {}
    if result.stage in ("rigid", "elastic"):
        a = inputs.meshes["atlas"]
        meshes[f"atlas@{result.stage}"] = mesh_frame(result.atlas_points, a.faces, a.rgba)
    if result.stage in ("input", "rigid", "labels"):
        rgba = review.label_rgba(atlas, result.patient_labels)
        meshes[f"labels@{result.stage}"] = MeshFrame(p.points, p.faces, rgba, p.normals)
    return StageFrames(result.stage, result, meshes)


def with_frames(gen: Generator, atlas: LabelledMesh, patient: LabelledMesh) -> Generator:
    """``gen`` (a ``core.runs.pipeline.iter_segment``) with the inputs' :class:`StageFrames`
    first and every ``StageResult`` replaced by its :class:`StageFrames` (the result inside);
    returns what ``gen`` returns."""
    inputs = input_frames(atlas, patient)
    yield inputs
    while True:
        try:
            item = next(gen)
        except StopIteration as stop:
            return stop.value
        if isinstance(item, StageResult):
            item = stage_frames(item, inputs)
        try:
            yield item
        except GeneratorExit:
            gen.close()
            raise
