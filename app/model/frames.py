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

**Previews.** A mesh of more than :data:`PREVIEW_MIN_FACES` triangles also gets a coarse copy
(:attr:`MeshFrame.preview`, about :data:`PREVIEW_FACES` triangles by vertex clustering,
:mod:`atlasseg.core.vertex_clustering`), made here on the worker. The stage views draw the
previews while the run goes on, so each update's render on the GUI thread is a fraction of a
full one; the full meshes are drawn once the run has ended. A moved atlas and a recoloured
patient reuse their input's clustering (a copy of the same coarse geometry).
"""

from __future__ import annotations

from collections.abc import Generator
from dataclasses import dataclass, field, replace

import numpy as np

from atlasseg.app.model import review
from atlasseg.core.geometry import outward_oriented, vertex_normals
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.runs.pipeline import StageResult
from atlasseg.core.vertex_clustering import Clustering, cluster_vertices

PATIENT_GREY = (205, 200, 190)
#: meshes above this many triangles get a preview
PREVIEW_MIN_FACES = 40_000
#: triangles in a preview
PREVIEW_FACES = 20_000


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
    preview : the coarse copy drawn during a run (a MeshFrame without a preview), or None
    clustering : how the preview was made from this mesh (None without a preview)
    outward : a preview's mesh has every triangle facing outward
        (:func:`atlasseg.core.geometry.outward_oriented`), so its back faces need not be
        drawn; found by :func:`with_preview` on the worker (False on other frames)
    """

    points: np.ndarray
    faces: np.ndarray
    rgba: np.ndarray
    normals: np.ndarray
    preview: MeshFrame | None = None
    clustering: Clustering | None = None
    outward: bool = False

    def recoloured(self, rgba: np.ndarray) -> MeshFrame:
        """The same geometry (the very arrays, preview's too) in other colours ``rgba`` (n, 4)."""
        rgba = np.ascontiguousarray(rgba, dtype=np.uint8)
        prev = self.preview
        if prev is not None and self.clustering is not None:
            prev = replace(prev, rgba=np.ascontiguousarray(rgba[self.clustering.source]))
        return replace(self, rgba=rgba, preview=prev)

    def moved(self, points: np.ndarray) -> MeshFrame:
        """The same triangles and colours on other vertex positions ``points`` (n, 3), the
        normals and the preview (same clustering) made for them."""
        out = mesh_frame(points, self.faces, self.rgba)
        if self.clustering is None:
            return out
        return with_preview(out, self.clustering)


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


def with_preview(frame: MeshFrame, clustering: Clustering | None = None) -> MeshFrame:
    """``frame`` with its :attr:`MeshFrame.preview` when it has more than
    :data:`PREVIEW_MIN_FACES` triangles (``clustering`` reused when given, else made)."""
    if len(frame.faces) <= PREVIEW_MIN_FACES:
        return frame
    c = clustering if clustering is not None else cluster_vertices(frame.points, frame.faces, PREVIEW_FACES)
    pts = c.positions(frame.points)
    # the preview's back faces are left undrawn when its mesh faces outward: the clustering
    # keeps the winding (the few sheets it folds are seen from one side during a run)
    outward = outward_oriented(frame.points, frame.faces, normals=frame.normals)
    preview = replace(mesh_frame(pts, c.faces, frame.rgba[c.source]), outward=outward)
    return replace(frame, preview=preview, clustering=c)


def input_frames(atlas: LabelledMesh, patient: LabelledMesh) -> StageFrames:
    """The inputs' frames: ``atlas`` in label colours and ``patient`` in grey, each with its
    preview when large."""
    return StageFrames(
        "inputs",
        None,
        {
            "atlas": with_preview(mesh_frame(atlas.points, atlas.faces, review.label_rgba(atlas))),
            "patient": with_preview(mesh_frame(patient.points, patient.faces, grey(patient.n_points))),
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
        meshes[f"atlas@{result.stage}"] = a.moved(result.atlas_points)
    if result.stage in ("input", "rigid", "labels"):
        meshes[f"labels@{result.stage}"] = p.recoloured(review.label_rgba(atlas, result.patient_labels))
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
