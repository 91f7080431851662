"""Several atlases on one patient: register each, vote the labels locally, fuse landmarks.

:func:`iter_segment_multi` runs the whole pipeline (:func:`atlasseg.core.runs.pipeline.iter_segment`)
once per atlas, in worker processes when there are cores to spare (each worker's BLAS/OpenMP
threads are capped at ``cores // workers``), and then:

1. **Drops outliers.** An atlas whose rigid fit failed, or whose final residual (median
   distance from the patient vertices to its warped surface) is more than
   ``drop_factor`` times the median residual of all atlases, is left out with a warning
   (the best atlas is always kept).
2. **Votes the labels per patient vertex.** Atlas ``a`` gives vertex ``v`` its final label with the
   weight ``w_a(v) = exp(-d^2 / 2 sigma^2) * max(0, n_v . n_a)^2 * (0.25 + 0.75 c_a(v))``:
   ``d`` is the distance from ``v`` to the nearest warped atlas vertex, ``n_v . n_a`` the
   agreement of the patient's and the warped atlas's vertex normals there, ``c_a(v)`` the
   atlas's own transfer confidence, and ``sigma`` the median over the vertices of the best
   atlas's ``d`` (at least half a patient edge). The weights are averaged over the one-ring of each
   vertex (``smooth_passes`` times), so an atlas that fits a region well wins that region.
   The winner's share of the total weight is the vertex's ``confidence``: how strongly
   the atlases agree.
3. **Fuses landmarks** (atlases with landmarks; matched by label). Each atlas's landmarks
   are first refined locally on the patient (``SegmentParams.landmarks``,
   :func:`~atlasseg.core.landmarks.refine_landmarks`). Per landmark, the
   per-atlas predictions on the warped atlases are reduced to their geometric median;
   predictions farther from it than ``max(median + 3 * 1.4826 * MAD, 2 * patient edge)``
   of their distances (``geometry.robust_cutoff``) are
   rejected; the rest are averaged with the atlases' global weights (``method="mean"``)
   or their median is kept (``method="median"``); the result is put on the patient surface
   by closest point. The RMS distance of the kept predictions from the fused one is the
   landmark's ``spread``.

Label ids are taken to mean the same structure in every atlas; the first atlas's label
table is used, extended by any label only another atlas has.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Generator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from atlasseg.core.errors import AtlassegError
from atlasseg.core.geometry import median_edge_length, robust_cutoff, smooth_normals, vertex_normals
from atlasseg.core.io.markups import LandmarkSet
from atlasseg.core.labels.transfer import TransferResult
from atlasseg.core.landmarks import (
    LandmarkTransfer,
    SurfaceAnchors,
    project_landmarks,
    refine_landmarks,
)
from atlasseg.core.mesh import Label, LabelledMesh, LabelTable
from atlasseg.core.progress import Progress, run_to_end
from atlasseg.core.registration.rigid import RigidResult
from atlasseg.core.runs.params import SegmentParams
from atlasseg.core.runs.pipeline import SegmentResult


@dataclass(frozen=True)
class FusionParams:
    """Options of the multi-atlas fusion (see the module docstring).

    Attributes
    ----------
    drop_factor : float
        An atlas whose residual exceeds this multiple of the median residual is dropped.
    smooth_passes : int
        One-ring averaging passes of the per-vertex weights.
    landmark_method : "mean" or "median"
        Weighted mean after outlier rejection, or the median of the kept predictions.
    workers : int or None
        Worker processes (None: one per atlas, at most the cores; 1: in this process).
    vote_on : "final" or "raw"
        The labels each atlas votes with: its cleaned final labels (default), or its plain
        nearest-neighbour labels after the elastic stage ("raw"; better on small atlases of
        a few thousand vertices, where the cleanup costs accuracy, worse on the 60k atlas).
    """

    drop_factor: float = 2.5
    smooth_passes: int = 2
    landmark_method: str = "mean"
    workers: int | None = None
    vote_on: str = "final"

    def __post_init__(self) -> None:
        if self.landmark_method not in ("mean", "median"):
            raise AtlassegError(f"landmark fusion method must be 'mean' or 'median', got {self.landmark_method!r}")
        if self.vote_on not in ("raw", "final"):
            raise AtlassegError(f"vote_on must be 'raw' or 'final', got {self.vote_on!r}")
        if not self.drop_factor > 1:
            raise AtlassegError(f"drop_factor must be > 1, got {self.drop_factor}")


@dataclass(frozen=True, eq=False)
class AtlasRun:
    """One atlas's registration onto the patient, reduced to what the fusion needs.

    Attributes
    ----------
    name : str
    labels, confidence : (n_patient,) final labels and transfer confidence
    distance : (n_patient,) distance to the nearest warped atlas vertex
    normal_agreement : (n_patient,) dot product of patient and warped-atlas normals there
    residual : float  median of ``distance``
    rigid : RigidResult  the atlas's rigid fit
    rigid_failed : bool
    landmarks_warped : (k, 3) or None  the atlas landmarks on the warped atlas (locally refined)
    landmark_labels : tuple of str
    timings : dict ; warnings : tuple of str
    """

    name: str
    labels: np.ndarray
    confidence: np.ndarray
    distance: np.ndarray
    normal_agreement: np.ndarray
    residual: float
    rigid: RigidResult
    rigid_failed: bool
    table: LabelTable
    landmarks_warped: np.ndarray | None
    landmark_labels: tuple[str, ...]
    timings: dict
    warnings: tuple[str, ...]
    warped_points: np.ndarray | None = None
    raw_labels: np.ndarray | None = None


def iter_run_atlas(
    name: str,
    atlas: LabelledMesh,
    patient: LabelledMesh,
    params: SegmentParams | None,
    anchors: SurfaceAnchors | None = None,
    keep_warped: bool = False,
    groups=(),
):
    """Generator: the pipeline with one atlas (and its structure ``groups``), reduced to an
    :class:`AtlasRun`; its landmarks are refined locally on the patient as
    ``params.landmarks`` says."""
    from atlasseg.core.runs.pipeline import iter_segment

    result = yield from iter_segment(atlas, patient, params, groups=groups)
    warped = result.stages["labels"].atlas_points
    tree = cKDTree(warped)
    dist, idx = tree.query(patient.points, workers=-1)
    n_p = smooth_normals(result.patient_normals, patient.faces, 1)
    n_a = vertex_normals(warped, atlas.faces)
    dots = (n_p * n_a[idx]).sum(axis=1)
    if np.median(dots) < 0:  # one of the meshes is wound the other way round
        dots = -dots
    lm = anchors.positions(warped, atlas.faces) if anchors is not None else None
    refine = result.params.landmarks
    if lm is not None and refine.enabled:
        lm = refine_landmarks(
            lm,
            warped,
            atlas.faces,
            patient.points,
            patient.faces,
            refine,
            normals=anchors.normals(warped, atlas.faces),
            patient_normals=result.patient_normals,
        ).positions
    return AtlasRun(
        name=name,
        labels=result.mesh.labels.astype(np.int32),
        confidence=result.transfer.confidence.astype(np.float32),
        distance=dist.astype(np.float32),
        normal_agreement=dots.astype(np.float32),
        residual=float(np.median(dist)),
        rigid=result.rigid,
        rigid_failed=bool(result.rigid.failed),
        table=atlas.table,
        landmarks_warped=lm,
        landmark_labels=anchors.landmarks.labels if anchors is not None else (),
        timings=dict(result.timings),
        warnings=tuple(result.warnings),
        warped_points=warped if keep_warped else None,
        raw_labels=result.stages["elastic"].patient_labels.astype(np.int32),
    )


def _pool_run(name, atlas, patient, params, anchors, groups=()):
    return run_to_end(iter_run_atlas(name, atlas, patient, params, anchors, groups=groups))


def _cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True, eq=False)
class FusedAtlases:
    """The per-atlas side of a fused :class:`~atlasseg.core.runs.pipeline.SegmentResult`
    (its ``fusion``).

    Attributes
    ----------
    runs : tuple of AtlasRun  every atlas, in the order given
    used : tuple of str  names of the atlases that voted
    dropped : dict  name -> reason
    weights : dict  name -> share of the total vote weight
    params : FusionParams
    """

    runs: tuple[AtlasRun, ...]
    used: tuple[str, ...]
    dropped: dict
    weights: dict
    params: FusionParams

    @property
    def best(self) -> AtlasRun:
        """The used atlas with the smallest residual."""
        used = [r for r in self.runs if r.name in self.used]
        return min(used, key=lambda r: r.residual)

    def report(self, result: SegmentResult) -> dict[str, Any]:
        """The JSON report of the fused ``result`` (whose ``fusion`` this is)."""
        counts = result.mesh.label_counts()
        return {
            "atlasseg_report": 1,
            "multi_atlas": True,
            "params": result.params.to_dict(),
            "config_hash": result.params.config_hash(),
            "fusion": {
                "drop_factor": self.params.drop_factor,
                "smooth_passes": self.params.smooth_passes,
                "landmark_method": self.params.landmark_method,
            },
            "timings_s": {k: round(v, 4) for k, v in result.timings.items()},
            "atlases": [
                {
                    "name": r.name,
                    "rigid_rms": float(r.rigid.rms),
                    "rigid_scale": float(r.rigid.scale),
                    "rigid_failed": r.rigid_failed,
                    "residual": r.residual,
                    "weight": self.weights.get(r.name, 0.0),
                    "used": r.name in self.used,
                    "dropped": self.dropped.get(r.name),
                    "timings_s": {k: round(v, 4) for k, v in r.timings.items()},
                }
                for r in self.runs
            ],
            "dropped": dict(self.dropped),
            "rigid": self.best.rigid.to_dict(),
            "patient": {
                "points": result.mesh.n_points,
                "faces": result.mesh.n_faces,
                "units": result.mesh.units or None,
            },
            "labels": [
                {"id": lid, "name": result.mesh.table.name_of(lid), "vertices": int(n)}
                for lid, n in sorted(counts.items())
            ],
            "mean_confidence": float(np.mean(result.mesh.point_data["confidence"])),
            "unlabelled_vertices": int(counts.get(0, 0)),
            "other": {  # label 0 after the vote: not skull for the atlases that vote
                "id": 0,
                "name": result.mesh.table.name_of(0),
                "vertices": int(counts.get(0, 0)),
                "share": round(counts.get(0, 0) / max(result.mesh.n_points, 1), 6),
            },
            "landmarks": result.landmarks.to_dict() if result.landmarks is not None else None,
            "warnings": list(result.warnings),
        }


def merged_table(tables: Sequence[LabelTable]) -> LabelTable:
    """The first table, extended by labels (by id) only later tables have."""
    first = tables[0]
    have = {lab.id for lab in first}
    extra: list[Label] = []
    for t in tables[1:]:
        for lab in t:
            if lab.id not in have:
                extra.append(lab)
                have.add(lab.id)
    return LabelTable(tuple(first) + tuple(extra), first.other) if extra else first


def choose_atlases(runs: Sequence[AtlasRun], drop_factor: float) -> tuple[list[AtlasRun], dict[str, str]]:
    """The atlases that vote, and ``{name: reason}`` of those dropped (never all of them)."""
    dropped: dict[str, str] = {}
    for r in runs:
        if r.rigid_failed:
            dropped[r.name] = f"rigid fit failed ({r.rigid.message})"
    ok = [r for r in runs if r.name not in dropped]
    if ok:
        ref = float(np.median([r.residual for r in ok]))
        for r in ok:
            if r.residual > drop_factor * max(ref, 1e-12):
                dropped[r.name] = f"residual {r.residual:.4g} is {r.residual / ref:.1f}x the median {ref:.4g}"
    used = [r for r in runs if r.name not in dropped]
    if not used:
        best = min(runs, key=lambda r: r.residual)
        dropped.pop(best.name, None)
        used = [best]
    return used, dropped


def vote_weights(runs: Sequence[AtlasRun], patient: LabelledMesh, smooth_passes: int = 2) -> np.ndarray:
    """(a, n) per-atlas, per-vertex vote weights (module docstring, step 2)."""
    d = np.stack([r.distance for r in runs]).astype(np.float64)
    spacing = median_edge_length(patient.points, patient.faces) or 1.0
    sigma = max(float(np.median(d.min(axis=0))), 0.5 * spacing)
    cos = np.clip(np.stack([r.normal_agreement for r in runs]).astype(np.float64), 0.0, 1.0)
    conf = np.stack([r.confidence for r in runs]).astype(np.float64)
    w = np.exp(-0.5 * (d / sigma) ** 2) * cos**2 * (0.25 + 0.75 * conf) + 1e-9
    if smooth_passes > 0 and patient.n_faces:
        from atlasseg.core.graph import adjacency

        adj = adjacency(patient.faces, patient.n_points)
        deg = np.asarray(adj.sum(axis=1)).ravel() + 1.0
        for _ in range(int(smooth_passes)):
            w = (w + (adj @ w.T).T) / deg
    return w


def vote_labels(runs: Sequence[AtlasRun], weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted vote: (n,) int32 winning labels and (n,) float32 winner's weight share."""
    labels = np.stack([r.labels for r in runs])  # (a, n)
    total = weights.sum(axis=0)
    best = np.zeros(labels.shape[1], dtype=np.int32)
    best_w = np.full(labels.shape[1], -1.0)
    for lab in np.unique(labels):
        s = np.where(labels == lab, weights, 0.0).sum(axis=0)
        better = s > best_w
        best[better] = lab
        best_w[better] = s[better]
    return best, (best_w / np.maximum(total, 1e-300)).astype(np.float32)


def geometric_median(points: np.ndarray, iterations: int = 50) -> np.ndarray:
    """(3,) geometric median of (a, 3) points (Weiszfeld)."""
    m = np.median(points, axis=0)
    for _ in range(iterations):
        r = np.linalg.norm(points - m, axis=1)
        if np.any(r < 1e-12):
            return points[np.argmin(r)].copy()
        w = 1.0 / r
        new = (points * w[:, None]).sum(0) / w.sum()
        if np.linalg.norm(new - m) < 1e-12:
            return new
        m = new
    return m


def fuse_points(
    preds: np.ndarray, weights: np.ndarray, floor: float, method: str = "mean"
) -> tuple[np.ndarray, np.ndarray, float]:
    """Robust fusion of one landmark's (a, 3) predictions.

    Returns the fused (3,) point, the (a,) bool mask of the kept predictions, and their RMS
    distance from the fused point (the spread).
    """
    if len(preds) == 1:
        return preds[0].copy(), np.ones(1, dtype=bool), 0.0
    m = geometric_median(preds)
    r = np.linalg.norm(preds - m, axis=1)
    cut = max(robust_cutoff(r, 3.0), floor)  # median + 3 robust sigmas of the distances
    keep = r <= cut
    if method == "median":
        fused = geometric_median(preds[keep])
    else:
        w = weights[keep]
        fused = (preds[keep] * w[:, None]).sum(0) / w.sum()
    spread = float(np.sqrt(np.mean(np.sum((preds[keep] - fused) ** 2, axis=1))))
    return fused, keep, spread


def fuse_landmarks(
    runs: Sequence[AtlasRun],
    weights: np.ndarray,
    patient: LabelledMesh,
    template: LandmarkSet,
    method: str = "mean",
    *,
    refined: bool = False,
    bones: tuple = (),
) -> LandmarkTransfer | None:
    """Fuse the per-atlas landmark predictions (module docstring, step 3); ``refined`` says
    (in the report) whether they were refined locally per atlas; ``bones``: the template's
    anchoring bones (:attr:`atlasseg.core.landmarks.SurfaceAnchors.bones`)."""
    have = [(i, r) for i, r in enumerate(runs) if r.landmarks_warped is not None]
    if not have:
        return None
    spacing = median_edge_length(patient.points, patient.faces) or 1.0
    tree = cKDTree(patient.points)
    out = np.zeros((len(template), 3))
    spread = np.zeros(len(template))
    n_kept = np.zeros(len(template), dtype=int)
    for j, label in enumerate(template.labels):
        preds, ws = [], []
        for i, r in have:
            if label in r.landmark_labels:
                p = r.landmarks_warped[r.landmark_labels.index(label)]
                preds.append(p)
                ws.append(weights[i, tree.query(p)[1]])
        preds_a = np.asarray(preds)
        fused, keep, spread[j] = fuse_points(preds_a, np.asarray(ws), 2.0 * spacing, method)
        out[j] = fused
        n_kept[j] = int(keep.sum())
    extra = {
        "atlases_with_landmarks": [r.name for _, r in have],
        "predictions_kept": n_kept.tolist(),
        "refinement": {"applied": bool(refined), "per_atlas": True},
    }
    return project_landmarks(template, out, patient.points, patient.faces, spread=spread, extra=extra, bones=bones)


def _register_each(atlases, patient, params, workers: int, groups=None):
    """Generator: every atlas's :class:`AtlasRun` (``{name: run}``), in this process
    (``workers == 1``) or in ``workers`` spawned processes with ``cores // workers`` threads each."""
    runs: dict[str, AtlasRun] = {}
    if workers == 1:
        for i, (name, atlas, anchors) in enumerate(atlases):
            gen = iter_run_atlas(name, atlas, patient, params, anchors, groups=(groups or {}).get(name, ()))
            try:
                while True:
                    ev = next(gen)
                    if isinstance(ev, Progress):
                        yield Progress(
                            ev.stage,
                            ev.fraction,
                            f"atlas {i + 1}/{len(atlases)} {name}: {ev.message}",
                        )
            except StopIteration as stop:
                runs[name] = stop.value
        return runs
    from atlasseg.core.threads import limited_thread_env

    yield Progress("atlases", 0.0, f"registering {len(atlases)} atlases in {workers} processes")
    with limited_thread_env(max(1, _cores() // workers)):
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
    try:
        futures = {
            pool.submit(_pool_run, name, atlas, patient, params, anchors, (groups or {}).get(name, ())): name
            for name, atlas, anchors in atlases
        }
        for k, fut in enumerate(as_completed(futures), start=1):
            runs[futures[fut]] = fut.result()
            yield Progress("atlases", k / len(atlases), f"atlas {futures[fut]} registered")
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return runs


def _fuse(ordered: tuple[AtlasRun, ...], atlases, patient, params: SegmentParams, fusion: FusionParams):
    """The vote and the landmark fusion of the registered atlases:
    (fused mesh, the vote as a TransferResult, FusedAtlases, LandmarkTransfer or None, notes)."""
    used, dropped = choose_atlases(ordered, fusion.drop_factor)
    notes = [f"atlas {n} dropped: {why}" for n, why in dropped.items()]
    weights = vote_weights(used, patient, fusion.smooth_passes)
    voters = used
    if fusion.vote_on == "raw" and all(r.raw_labels is not None for r in used):
        voters = [replace(r, labels=r.raw_labels) for r in used]
    labels, agreement = vote_labels(voters, weights)
    share = weights.sum(axis=1) / weights.sum()
    dist = np.min(np.stack([r.distance for r in used]), axis=0)
    table = merged_table([r.table for r in ordered]).with_other()  # a result's table: entry 0 'other'
    dist = dist.astype(np.float32)
    mesh = LabelledMesh(
        patient.points,
        patient.faces,
        labels,
        table,
        {"confidence": agreement, "distance": dist},
        units=patient.units,
    )
    # the vote relabels no vertex afterwards: no uncertain, filled or island counts
    vote = TransferResult(labels, agreement, dist, 0, 0, 0, n_unlabelled=int(np.count_nonzero(labels == 0)))
    lm = None
    template = next((a[2] for a in atlases if a[2] is not None), None)
    if template is not None:
        lm = fuse_landmarks(
            used,
            weights,
            patient,
            template.landmarks,
            fusion.landmark_method,
            refined=params.landmarks.enabled,
            bones=template.bones,
        )
        # a landmark on a bone that no vertex got in the vote is not placed
        present = set(np.unique(labels).tolist())
        lm = (
            lm.without_bones([lab.id for lab in table if lab.id > 0 and lab.id not in present], table)
            if lm is not None
            else None
        )
        if lm is not None and lm.missing:
            notes.append(lm.note())
    for r in used:
        notes.extend(f"atlas {r.name}: {w}" for w in r.warnings if "unlabelled" not in w)
    detail = FusedAtlases(
        ordered,
        tuple(r.name for r in used),
        dropped,
        {r.name: float(s) for r, s in zip(used, share)},
        fusion,
    )
    return mesh, vote, detail, lm, notes


def iter_segment_multi(
    atlases: Sequence[tuple[str, LabelledMesh, SurfaceAnchors | None]],
    patient: LabelledMesh,
    params: SegmentParams | None = None,
    fusion: FusionParams | None = None,
    *,
    groups=None,
) -> Generator[Progress, None, SegmentResult]:
    """Segment ``patient`` with every atlas and fuse (see the module docstring).

    Parameters
    ----------
    atlases : sequence of (name, atlas mesh, anchors or None)
        ``anchors`` are the atlas landmarks attached to that atlas
        (:func:`atlasseg.core.landmarks.attach_landmarks`).
    patient : LabelledMesh (n vertices)
    groups : {atlas name: structure groups}, optional, keyword-only
        Each atlas's structure groups (:func:`atlasseg.core.labels.groups.atlas_groups`).

    Yields
    ------
    Progress, one stage per atlas and a ``fusion`` stage.

    Returns
    -------
    SegmentResult of the fused run: ``mesh`` has the voted ``label``, ``confidence`` (the
    atlases' agreement) and ``distance`` (to the nearest warped vertex of the voting
    atlases); ``rigid`` is the best atlas's fit, ``transfer`` the vote (its confidence the
    agreement, no cleanup counts), ``elastic`` None, ``stages`` empty, ``landmarks`` the
    fused LandmarkTransfer (or None) and ``fusion`` the :class:`FusedAtlases` (every
    atlas's run, the voters, the dropped, the weights).
    """
    params = params or SegmentParams()
    fusion = fusion or FusionParams()
    if not atlases:
        raise AtlassegError("no atlas given")
    names = [a[0] for a in atlases]
    if len(set(names)) != len(names):
        raise AtlassegError(f"atlas names must be unique: {names}")
    t_all = time.perf_counter()
    workers = fusion.workers or min(len(atlases), _cores())
    runs = yield from _register_each(atlases, patient, params, max(1, min(int(workers), len(atlases))), groups)
    ordered = tuple(runs[n] for n in names)
    t_reg = time.perf_counter() - t_all

    yield Progress("fusion", 0.0, "voting labels")
    t0 = time.perf_counter()
    mesh, vote, detail, lm, notes = _fuse(ordered, atlases, patient, params, fusion)
    timings = {
        "registration": t_reg,
        "fusion": time.perf_counter() - t0,
        "total": time.perf_counter() - t_all,
    }
    yield Progress(
        "fusion",
        1.0,
        f"{len(detail.used)} of {len(ordered)} atlases voted in {timings['total']:.2f} s",
    )
    return SegmentResult(
        mesh,
        detail.best.rigid,
        None,
        vote,
        {},
        timings,
        params,
        tuple(notes),
        landmarks=lm,
        fusion=detail,
    )


def segment_multi(atlases, patient, params=None, fusion=None, on_event=None, *, groups=None) -> SegmentResult:
    """Blocking :func:`iter_segment_multi`."""
    return run_to_end(iter_segment_multi(atlases, patient, params, fusion, groups=groups), on_event)
