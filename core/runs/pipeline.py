"""The paper's method as one generator: rigid ICP, thin-plate spline, label transfer.

``iter_segment`` yields :class:`~core.progress.Progress` events and one
:class:`StageResult` per stage (``input``, ``rigid``, ``elastic``, ``labels``) and returns a
:class:`SegmentResult`. Closing the generator cancels between steps; nothing is written to
disk here, so a cancelled run leaves no partial output.

For each stage the result carries the atlas vertex positions at that stage and the labels
the patient would get from them by plain nearest-neighbour transfer: "no registration",
"rigid only" and "elastic" (the paper's Figures 6c, 5c and 5d, as data).
"""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from atlasseg.core.errors import AtlassegError, ConfigError, MissingLabelsError
from atlasseg.core.geometry import SurfaceGeometry, signed_volume, vertex_normals
from atlasseg.core.labels.not_skull import kept_part, matching_mask
from atlasseg.core.labels.transfer import (
    TransferResult,
    absent_labels,
    donor_query,
    label_coverage,
    nearest_labels,
    patient_graph,
    transfer_labels,
)
from atlasseg.core.mesh import LabelledMesh, LabelTable, without_unused
from atlasseg.core.progress import Progress, run_to_end
from atlasseg.core.registration.elastic import (
    ElasticResult,
    ElasticTarget,
    control_points,
    iter_register_elastic,
    prepare_target,
)
from atlasseg.core.registration.rigid import RigidResult, iter_register_rigid
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.unused import on_input_vertices

STAGES = ("input", "rigid", "elastic", "labels")


@dataclass(frozen=True, eq=False)
class StageResult:
    """One stage's outcome.

    Attributes
    ----------
    stage : "input", "rigid", "elastic" or "labels"
    atlas_points : (n_atlas, 3) float64
        Atlas vertices at this stage, in the patient's frame (for ``input``: as loaded).
    patient_labels : (n_patient,) int32
        Plain nearest-neighbour labels of the patient from ``atlas_points`` (for
        ``labels``: the final, cleaned labels). Built the first time it is read when the
        stage was given a function for it (``input`` and ``rigid``: a run that never shows
        those views does not pay a nearest-neighbour search of every patient vertex).
    info : dict
        JSON-able figures of the stage (RMS, scale, iterations, control points, ...).
    """

    stage: str
    atlas_points: np.ndarray
    labels: np.ndarray | Callable[[], np.ndarray]
    info: dict = field(default_factory=dict)

    @property
    def patient_labels(self) -> np.ndarray:
        if callable(self.labels):
            object.__setattr__(self, "labels", np.asarray(self.labels()))
        return self.labels


def with_stage_labels(gen: Generator) -> Generator:
    """``gen`` (an :func:`iter_segment`) with every StageResult's labels built before it is
    yielded, so that they are computed where the generator runs (a GUI worker), not where
    they are first shown; returns what ``gen`` returns."""
    while True:
        try:
            item = next(gen)
        except StopIteration as stop:
            return stop.value
        if isinstance(item, StageResult):
            item.patient_labels  # noqa: B018 (builds them)
        try:
            yield item
        except GeneratorExit:
            gen.close()
            raise


@dataclass(frozen=True, eq=False)
class SegmentResult:
    """Everything a run produced, with one atlas or several: the labelled patient and each
    stage's record.

    ``mesh`` is the patient (input vertex order) with ``label``, ``confidence`` and
    ``distance``. A fused run (:func:`atlasseg.core.runs.fusion.iter_segment_multi`) has
    the best atlas's ``rigid``, the vote as ``transfer``, no ``elastic`` or ``stages``, and
    its per-atlas details in ``fusion`` (a :class:`atlasseg.core.runs.fusion.FusedAtlases`);
    ``fusion`` is None for one atlas.
    """

    mesh: LabelledMesh
    rigid: RigidResult
    elastic: ElasticResult | None
    transfer: TransferResult
    stages: dict[str, StageResult]
    timings: dict[str, float]
    params: SegmentParams
    warnings: tuple[str, ...] = ()
    absent_labels: tuple[int, ...] = ()
    excluded_labels: tuple[int, ...] = ()
    coverage: dict[int, float] = field(default_factory=dict)
    #: (n_patient, 3) the patient's unit vertex normals (as computed once for the stages;
    #: the landmark refinement reuses them)
    patient_normals: np.ndarray | None = None
    #: the atlas landmarks carried onto the patient (``landmarks=`` of :func:`iter_segment`)
    landmarks: Any = None
    #: the per-atlas side of a fused run (FusedAtlases), None for one atlas
    fusion: Any = None

    @property
    def fused(self) -> bool:
        """Several atlases voted for the labels."""
        return self.fusion is not None

    def report(self) -> dict[str, Any]:
        """The JSON report: parameters, stage times, ICP/TPS figures, label counts (a fused
        run's: :meth:`atlasseg.core.runs.fusion.FusedAtlases.report`)."""
        if self.fusion is not None:
            return self.fusion.report(self)
        counts = self.mesh.label_counts()
        return {
            "atlasseg_report": 1,
            "params": self.params.to_dict(),
            "config_hash": self.params.config_hash(),
            "timings_s": {k: round(v, 4) for k, v in self.timings.items()},
            "rigid": self.rigid.to_dict(),
            "elastic": self.elastic.to_dict() if self.elastic is not None else None,
            "transfer": self.transfer.to_dict(),
            "patient": {
                "points": self.mesh.n_points,
                "faces": self.mesh.n_faces,
                "units": self.mesh.units or None,
            },
            "labels": [
                {"id": lid, "name": self.mesh.table.name_of(lid), "vertices": int(n)}
                for lid, n in sorted(counts.items())
            ],
            "unlabelled_vertices": int(counts.get(0, 0)),
            "other": {
                "id": 0,
                "name": self.mesh.table.name_of(0),
                "vertices": self.transfer.n_other,
                "share": round(self.transfer.n_other / max(self.mesh.n_points, 1), 6),
            },
            "absent_labels": [
                {
                    "id": lid,
                    "name": self.mesh.table.name_of(lid),
                    "coverage": round(float(self.coverage.get(lid, 0.0)), 4),
                }
                for lid in self.absent_labels
            ],
            "excluded_labels": [{"id": lid, "name": self.mesh.table.name_of(lid)} for lid in self.excluded_labels],
            "warnings": list(self.warnings),
        }


def check_inputs(atlas: LabelledMesh, patient: LabelledMesh) -> None:
    """Refuse an atlas without labels; everything else was checked by LabelledMesh."""
    if not atlas.has_labels or not np.any(atlas.labels > 0):
        raise MissingLabelsError(
            "the atlas has no labelled vertices; paint labels in atlasseg-gui or build an atlas "
            "with 'atlasseg atlas-from-parts'"
        )
    if patient.n_points < 10 or atlas.n_points < 10:
        raise AtlassegError("atlas and patient need at least 10 vertices each")


def resolve_labels(table: LabelTable, items, what: str = "transfer.exclude_labels") -> tuple[int, ...]:
    """Label ids for ``items`` (ids, or names matched case-insensitively), sorted.

    A name or id that is not in ``table`` is a ConfigError naming ``what``."""
    by_name = {lab.name.lower(): lab.id for lab in table}
    ids = {lab.id for lab in table}
    out = set()
    for item in items:
        text = str(item).strip()
        if text.lstrip("-").isdigit() and int(text) in ids:
            out.add(int(text))
        elif text.lower() in by_name:
            out.add(by_name[text.lower()])
        else:
            raise ConfigError(f"{what}: the atlas has no label {item!r}")
    return tuple(sorted(out))


def outward_normals(points: np.ndarray, faces: np.ndarray, normals=None, volume=None) -> np.ndarray:
    """(n, 3) unit vertex normals (``normals`` if given), flipped if the mesh's signed
    volume (``volume`` if given) is negative."""
    n = vertex_normals(points, faces) if normals is None else normals
    v = signed_volume(points, faces) if volume is None else volume
    return -n if v < 0 else n


def _rigid_stage(atlas, patient, params, notes, patient_normals=None, graph=None):
    """Rigid ICP: yields its progress, returns (result, aligned points, StageResult, keep);
    ``graph`` is the patient's vertex graph or a callable giving it when first needed.

    ``keep`` (n,) bool, or None when all is kept: the patient vertices left for the
    matching. Pieces far from the aligned atlas (not skull: a holder, the table, vertebrae;
    :func:`atlasseg.core.labels.not_skull.matching_mask`) are dropped, and the rigid fit is
    run again without them (kept if it lies closer to the rest)."""
    rigid = yield from iter_register_rigid(
        atlas.points,
        patient.points,
        params=params.rigid,
        source_faces=atlas.faces,
        target_faces=patient.faces,
        target_normals=patient_normals,
    )
    aligned = rigid.apply(atlas.points)
    keep = None
    if params.transfer.not_skull.enabled:
        keep = matching_mask(
            aligned[atlas.labels > 0],
            patient.points,
            patient.faces,
            params=params.transfer.not_skull,
            graph=graph() if callable(graph) else graph,
        )
        keep = None if keep.all() or keep.mean() < 0.5 else keep
    if keep is not None:
        points, faces = kept_part(patient.points, patient.faces, keep)
        again = yield from iter_register_rigid(
            atlas.points,
            points,
            params=params.rigid,
            source_faces=atlas.faces,
            target_faces=faces,
            target_normals=None if patient_normals is None else patient_normals[keep],
        )
        notes.append(
            f"{int((~keep).sum())} patient vertices in pieces far from the atlas (not skull) "
            "were kept out of the matching"
        )
        labelled = atlas.labels > 0
        if _median_gap(again.apply(atlas.points)[labelled], points) <= _median_gap(aligned[labelled], points):
            rigid, aligned = again, again.apply(atlas.points)
    if rigid.failed:
        notes.append(f"rigid registration looks poor: {rigid.message}")
    return (
        rigid,
        aligned,
        StageResult(
            "rigid",
            aligned,
            lambda: nearest_labels(aligned, atlas.labels, patient.points),
            rigid.to_dict(),
        ),
        keep,
    )


def _matching_target(patient, keep, geometry: SurfaceGeometry, params: SegmentParams, target):
    """(points, ElasticTarget) the elastic stage matches: the patient's ``target`` made while
    the rigid stage ran, or, when pieces were kept out of the matching (``keep`` (n,) bool,
    :func:`_rigid_stage`), the kept part alone."""
    if keep is None:
        return patient.points, target
    points, faces = kept_part(patient.points, patient.faces, keep)
    return points, prepare_target(points, faces, geometry.normals[keep], params=params.elastic)


def _median_gap(atlas_points: np.ndarray, points: np.ndarray) -> float:
    """Median distance from ``points`` (k, 3) to the nearest of ``atlas_points`` (s, 3)."""
    from scipy.spatial import cKDTree

    return float(np.median(cKDTree(atlas_points).query(points)[0]))


def _labels_stage(
    atlas,
    patient,
    warped,
    params,
    notes,
    geometry: SurfaceGeometry | None = None,
    graph=None,
    groups=(),
):
    """Absent labels (closed under the atlas's structure ``groups``), then the transfer:
    (TransferResult, absent, excluded, coverage)."""
    p = params.transfer
    geometry = geometry or SurfaceGeometry.of(patient.points, patient.faces)
    excluded = resolve_labels(atlas.table, p.exclude_labels)
    atlas_normals = outward_normals(warped, atlas.faces)
    coverage: dict[int, float] = {}
    absent: tuple[int, ...] = ()
    # one nearest-donor search from every patient vertex, shared by the coverage and the vote
    nearest = donor_query(warped, atlas.labels, patient.points)
    if p.absent.enabled:
        coverage = label_coverage(
            warped,
            atlas.labels,
            atlas_normals,
            patient.points,
            patient.faces,
            outward_normals(patient.points, patient.faces, geometry.normals, geometry.volume),
            params=p.absent,
            atlas_faces=atlas.faces,
            nearest=nearest,
            patient_areas=geometry.areas,
        )
        absent = tuple(i for i in absent_labels(coverage, p.absent, groups) if i not in excluded)
    if absent:
        names = ", ".join(atlas.table.name_of(i) for i in absent)
        notes.append(f"atlas labels without a patient counterpart left out: {names}")
    transfer = transfer_labels(
        warped,
        atlas.labels,
        patient.points,
        patient.faces,
        params=p,
        source_normals=atlas_normals,
        exclude=excluded + absent,
        nearest=nearest,
        graph=graph,
    )
    return transfer, absent, excluded, coverage


@dataclass(frozen=True)
class _PoseFree:
    """What the elastic stage and the transfer need that does not depend on the rigid
    pose: the elastic control points (a farthest-point order, similarity-invariant), the
    patient's elastic side (whose KD-tree the landmark refinement reuses) and its vertex
    graph (None where a stage is off)."""

    control: np.ndarray | None
    target: ElasticTarget | None
    graph: Any


def _pose_free(atlas, patient, params: SegmentParams, geometry: SurfaceGeometry) -> _PoseFree:
    control = target = None
    if params.elastic_enabled:
        control = control_points(atlas.points, params.elastic)
        target = prepare_target(patient.points, patient.faces, geometry.normals, params=params.elastic)
    return _PoseFree(control, target, patient_graph(patient.faces, patient.n_points))


@contextlib.contextmanager
def _during_rigid(atlas, patient, params, geometry):
    """Yields a callable giving the :class:`_PoseFree` work, done on a thread while the
    rigid stage runs when more than one thread is allowed (120k vertices: 0.2 s of FPS,
    normal smoothing, KD-tree and graph off the critical path), else when first asked for.
    The thread is waited for on exit (a cancelled run included)."""
    from atlasseg.core.threads import n_threads

    if n_threads() < 2:
        yield functools.cache(functools.partial(_pose_free, atlas, patient, params, geometry))
        return
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(1, thread_name_prefix="atlasseg-prepare") as ex:
        future = ex.submit(_pose_free, atlas, patient, params, geometry)
        try:
            yield future.result
        finally:
            future.cancel()


@contextlib.contextmanager
def _landmarks_alongside(anchors, warped, atlas, patient, params, geometry, timings, patient_tree=None):
    """Yields a future of the landmark transfer, run on a thread during the block (None
    without ``anchors``); it is waited for on exit, so no thread outlives the block. The two
    overlap well (KD-tree queries and large numpy operations release the GIL): at 650k
    vertices labels + landmarks took 1.27 s together against 1.53 s one after the other."""
    if anchors is None:
        yield None
        return
    from concurrent.futures import ThreadPoolExecutor

    from atlasseg.core.landmarks import transfer_landmarks
    from atlasseg.core.threads import vtk_smp

    vtk_smp()  # the projection's cell locator runs on the thread, which may not set it

    def run():
        t0 = time.perf_counter()
        out = transfer_landmarks(
            anchors,
            warped,
            atlas.faces,
            patient.points,
            patient.faces,
            refine=params.landmarks,
            patient_normals=geometry.normals,
            patient_tree=patient_tree,
        )
        timings["landmarks"] = time.perf_counter() - t0
        return out

    with ThreadPoolExecutor(1, thread_name_prefix="atlasseg-landmarks") as ex:
        yield ex.submit(run)


def _labelled_patient(atlas, patient, transfer: TransferResult, notes: list[str]) -> LabelledMesh:
    """The patient with the transferred labels, confidence and distance (and the notes)."""
    n_zero = int(np.count_nonzero(transfer.labels == 0)) - transfer.n_other
    if transfer.n_other:
        notes.append(
            f"{transfer.n_other} patient vertices ({transfer.n_other / len(transfer.labels):.1%}) "
            "have no counterpart on the atlas: label 0, other (not skull)"
        )
    if n_zero:
        notes.append(f"{n_zero} patient vertices are unlabelled (label 0)")
    if transfer.n_uncertain:
        # "far", as the GUI says: the uncertain flag is the confidence's (likely wrong), not this
        notes.append(f"{transfer.n_uncertain} vertices were far from the warped atlas")
    return LabelledMesh(
        patient.points,
        patient.faces,
        transfer.labels,
        atlas.table.with_other(),  # a result's table: entry 0 "other" (atlasseg.core.mesh)
        {
            "confidence": transfer.confidence.astype(np.float32),
            "distance": transfer.distance.astype(np.float32),
        },
        units=patient.units,
    )


def _input_stage(atlas, patient, patient_geometry, stage, timings):
    """Generator: the input stage's events; returns the patient's SurfaceGeometry (shared by
    the three stages), computed here unless ``patient_geometry`` is given."""
    yield Progress("input", 0.0, f"atlas {atlas.n_points} vertices, patient {patient.n_points} vertices")
    yield stage(
        StageResult(
            "input",
            atlas.points,
            lambda: nearest_labels(atlas.points, atlas.labels, patient.points, eps=0.5),
            {"atlas_points": atlas.n_points, "patient_points": patient.n_points},
        )
    )
    yield Progress("input", 1.0, "inputs checked")
    t0 = time.perf_counter()
    geometry = (
        patient_geometry.check(patient.n_points)
        if patient_geometry is not None
        else SurfaceGeometry.of(patient.points, patient.faces)
    )
    timings["input"] = time.perf_counter() - t0
    return geometry


def _elastic_stage(atlas, patient, aligned, keep, geometry, params, pose_free, timings):
    """Generator: the thin-plate spline from the rigidly aligned atlas onto the patient's
    matching part (the not-skull pieces left out); returns the ElasticResult, or None when the
    elastic stage is off."""
    if not params.elastic_enabled:
        return None
    t0 = time.perf_counter()
    ahead = pose_free()
    target_points, target = _matching_target(patient, keep, geometry, params, ahead.target)
    elastic = yield from iter_register_elastic(
        aligned,
        target_points,
        params=params.elastic,
        source_faces=atlas.faces,
        target=target,
        control_idx=ahead.control,
    )
    timings["elastic"] = time.perf_counter() - t0
    return elastic


def _placed_landmarks(lm, absent, atlas, notes):
    """The transferred landmarks with those on absent bones marked missing (a note says
    which), or None without landmarks."""
    placed = lm.result().without_bones(absent, atlas.table) if lm is not None else None
    if placed is not None and placed.missing:
        notes.append(placed.note())
    return placed


def iter_segment(
    atlas: LabelledMesh,
    patient: LabelledMesh,
    params: SegmentParams | None = None,
    *,
    patient_geometry: SurfaceGeometry | None = None,
    landmarks=None,
    groups=(),
) -> Generator[Progress | StageResult, None, SegmentResult]:
    """Segment ``patient`` with ``atlas``: ICP, then TPS, then label transfer.

    Parameters
    ----------
    atlas : LabelledMesh with labels (n_atlas vertices)
    patient : LabelledMesh (n_patient vertices); its labels are ignored
    params : SegmentParams, optional
    patient_geometry : SurfaceGeometry of the patient, optional, keyword-only
        If already computed (the CLI computes it while the registration imports).
    landmarks : SurfaceAnchors on the atlas, optional, keyword-only
        Carried onto the patient (:func:`~atlasseg.core.landmarks.transfer_landmarks` with
        ``params.landmarks``) on a thread while the labels are transferred; the result's
        ``landmarks`` is the LandmarkTransfer and ``timings["landmarks"]`` its time; a
        landmark whose anchoring bone is absent is ``missing``
        (:meth:`atlasseg.core.landmarks.LandmarkTransfer.without_bones`).
    groups : sequence of StructureGroup, keyword-only
        The atlas's structure groups (:func:`atlasseg.core.labels.groups.atlas_groups`):
        labels absent together (no mandible, no lower teeth).

    Yields
    ------
    Progress events and a StageResult per stage, in the order of ``STAGES``.

    Returns
    -------
    SegmentResult whose ``mesh`` is the patient (input vertex order) with ``label``,
    ``confidence`` and ``distance`` and the atlas's label table. Patient vertices no face
    uses are left out of the matching (:mod:`atlasseg.core.runs.unused`). Atlas labels the patient
    does not cover (``transfer.absent``) or excluded (``transfer.exclude_labels``) are
    given to no vertex and listed in the result.
    """
    params = (params or SegmentParams()).seeded()
    check_inputs(atlas, patient)
    compact, kept = without_unused(patient)
    if compact is not patient:  # unused vertices carry no surface: matched on the used ones only
        inner = iter_segment(atlas, compact, params, landmarks=landmarks, groups=groups)
        return (yield from on_input_vertices(inner, patient, kept, StageResult))
    timings: dict[str, float] = {}
    notes: list[str] = []
    stages: dict[str, StageResult] = {}
    t_all = time.perf_counter()

    def stage(result: StageResult) -> StageResult:
        stages[result.stage] = result
        return result

    geometry = yield from _input_stage(atlas, patient, patient_geometry, stage, timings)
    with _during_rigid(atlas, patient, params, geometry) as pose_free:
        t0 = time.perf_counter()
        rigid, aligned, rigid_stage, keep = yield from _rigid_stage(
            atlas, patient, params, notes, geometry.normals, lambda: pose_free().graph
        )
        timings["rigid"] = time.perf_counter() - t0
        yield stage(rigid_stage)

        elastic = yield from _elastic_stage(atlas, patient, aligned, keep, geometry, params, pose_free, timings)
        warped = elastic.warped_points if elastic is not None else aligned

        yield Progress(
            "labels",
            0.0,
            "transferring labels" + (" and landmarks" if landmarks is not None else ""),
        )
        t0 = time.perf_counter()
        target = pose_free().target
        # the elastic stage's KD-tree of the patient, unless it was built on a subset
        tree = target.tree if target is not None and len(target.points) == patient.n_points else None
        with _landmarks_alongside(landmarks, warped, atlas, patient, params, geometry, timings, tree) as lm:
            transfer, absent, excluded, coverage = _labels_stage(
                atlas, patient, warped, params, notes, geometry, pose_free().graph, groups
            )
        timings["labels"] = time.perf_counter() - t0
    if elastic is not None:
        # the transfer's first step is the plain nearest-neighbour vote from the warped atlas
        yield stage(StageResult("elastic", warped, transfer.nearest, elastic.to_dict()))
    else:
        yield stage(StageResult("elastic", aligned, rigid_stage.patient_labels, {"skipped": True}))
    result_mesh = _labelled_patient(atlas, patient, transfer, notes)
    timings["total"] = time.perf_counter() - t_all
    yield stage(StageResult("labels", warped, transfer.labels, transfer.to_dict()))
    yield Progress("labels", 1.0, f"done in {timings['total']:.2f} s")
    placed = _placed_landmarks(lm, absent, atlas, notes)
    return SegmentResult(
        result_mesh,
        rigid,
        elastic,
        transfer,
        stages,
        timings,
        params,
        tuple(notes),
        absent,
        excluded,
        coverage,
        geometry.normals,
        placed,
    )


def segment(
    atlas: LabelledMesh,
    patient: LabelledMesh,
    params: SegmentParams | None = None,
    on_event: Callable[[Any], None] | None = None,
    *,
    patient_geometry: SurfaceGeometry | None = None,
    landmarks=None,
    groups=(),
) -> SegmentResult:
    """Blocking :func:`iter_segment`; ``on_event`` sees every Progress and StageResult.

    The returned result's ``stages`` maps stage name to its StageResult.
    """
    return run_to_end(
        iter_segment(
            atlas,
            patient,
            params,
            patient_geometry=patient_geometry,
            landmarks=landmarks,
            groups=groups,
        ),
        on_event,
    )
