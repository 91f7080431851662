"""Synthetic validation: patients with known labels made from a labelled atlas.

Each case re-tessellates the atlas (so no vertex coincides with an atlas vertex), applies a
smooth random non-rigid deformation, optionally removes a part (the mandible, or the top of
the skull), adds noise and puts the result in a random pose (any rotation) and scale.

The true label of a patient vertex is the label of the atlas vertex nearest to it *before*
deformation. Three references are reported beside each parameter set:

* **ideal**: labels transferred by plain nearest neighbour through the *true* deformation:
  the ceiling of any registration followed by FNN.
* **rigid only**: plain FNN after the rigid stage (the paper's Figure 5c).
* **no cleanup**: plain FNN after the elastic stage, before fill and island removal
  (the paper's Figure 5d); the final labels add the cleanup.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from atlasseg.core.errors import AtlassegError, ConfigError
from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.progress import Progress
from atlasseg.core.runs.evaluate import evaluate_labels
from atlasseg.core.runs.params import SegmentParams, read_json_file

MISSING_MODES = ("none", "mandible", "top")


@dataclass(frozen=True)
class CaseSpec:
    """How to make one synthetic patient.

    Attributes
    ----------
    seed : int
    deform : float
        Amplitude of the smooth deformation as a fraction of the atlas's RMS radius.
    noise : float
        Gaussian noise sigma as a fraction of the bounding-box diagonal.
    scale_range : (float, float)
        The patient's scale relative to the atlas is drawn uniformly from this range.
    missing : "none", "mandible" or "top"
        "mandible" removes the regions named mandible/lower teeth; "top" removes the top
        ``crop_fraction`` of the skull along the atlas's +z (superior) axis.
    crop_fraction : float
    patient_points : int or None
        Vertex count of the re-tessellated patient (None: about 1.3x the atlas).
    """

    seed: int = 0
    deform: float = 0.08
    noise: float = 0.002
    scale_range: tuple[float, float] = (0.7, 1.4)
    missing: str = "none"
    crop_fraction: float = 0.25
    patient_points: int | None = None


@dataclass(frozen=True, eq=False)
class SyntheticCase:
    """A patient with its truth.

    Attributes
    ----------
    patient : LabelledMesh (unlabelled)
    truth : (n,) int32 true labels
    ideal : (n,) int32 labels via the true deformation (the ceiling)
    spec : CaseSpec
    scale : float  the applied scale
    rotation : (3, 3) the applied rotation
    """

    patient: LabelledMesh
    truth: np.ndarray
    ideal: np.ndarray
    spec: CaseSpec
    scale: float
    rotation: np.ndarray
    #: the true map from atlas space to the patient (deformation, then pose), (k, 3) -> (k, 3)
    true_map: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)

    def describe(self) -> str:
        angle = np.degrees(Rotation.from_matrix(self.rotation).magnitude())
        return (
            f"seed {self.spec.seed}: {self.patient.n_points} vertices, rotation {angle:.0f} deg, "
            f"scale {self.scale:.2f}, deform {self.spec.deform:.2f}, missing {self.spec.missing}"
        )


def smooth_deformation(points: np.ndarray, amplitude: float, seed: int, n_bumps: int = 10):
    """A random smooth displacement field, a sum of Gaussian bumps.

    Parameters
    ----------
    points : (n, 3) reference points that set the centre, radius and bump positions
    amplitude : peak displacement as a fraction of the RMS radius

    Returns
    -------
    callable mapping (k, 3) -> (k, 3)
    """
    rng = np.random.default_rng(seed)
    center = points.mean(axis=0)
    radius = float(np.sqrt(((points - center) ** 2).sum(axis=1).mean()))
    centers = points[rng.choice(len(points), size=n_bumps, replace=False)]
    vectors = rng.normal(size=(n_bumps, 3))
    vectors /= np.linalg.norm(vectors, axis=1, keepdims=True)
    vectors *= amplitude * radius
    sigma = 0.6 * radius
    # a mild random stretch along one axis adds a global non-rigid component
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    stretch = 1.0 + rng.uniform(-1, 1) * amplitude

    def deform(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        out = x.copy()
        rel = x - center
        out += np.outer(rel @ axis, axis) * (stretch - 1.0)
        for c, v in zip(centers, vectors):
            w = np.exp(-((x - c) ** 2).sum(axis=1) / (2 * sigma**2))
            out += w[:, None] * v
        return out

    return deform


def subdivide_midpoint(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split every triangle into four at its edge midpoints (works on any triangle soup).

    Returns
    -------
    points : (n + e, 3), faces : (4m, 3)
    """
    from atlasseg.core.graph import edges

    e = edges(faces)
    n = len(points)
    key = e[:, 0] * n + e[:, 1]
    order = np.argsort(key)
    key_sorted = key[order]

    def mid(a, b):
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        return n + order[np.searchsorted(key_sorted, lo * n + hi)]

    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
    new_points = np.concatenate([points, 0.5 * (points[e[:, 0]] + points[e[:, 1]])])
    new_faces = np.concatenate(
        [
            np.stack([a, ab, ca], 1),
            np.stack([ab, b, bc], 1),
            np.stack([ca, bc, c], 1),
            np.stack([ab, bc, ca], 1),
        ]
    )
    return new_points, new_faces


def retessellate(atlas: LabelledMesh, target_points: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A new triangulation of the atlas surface with about ``target_points`` vertices.

    Linear subdivision followed by quadric decimation moves the vertices off the atlas
    vertices; the few that would still coincide are nudged along an edge.

    Returns
    -------
    points : (k, 3) float64, faces : (f, 3) int64
    """
    import pyvista as pv

    pts, faces = atlas.points, atlas.faces
    while True:
        pts, faces = subdivide_midpoint(pts, faces)
        if len(pts) >= 1.5 * target_points:
            break
    fine = pv.PolyData(pts, np.hstack([np.full((len(faces), 1), 3), faces]).ravel())
    reduction = 1.0 - target_points / fine.n_points
    coarse = fine.decimate(reduction) if reduction > 0 else fine
    coarse = coarse.clean()
    pts = np.asarray(coarse.points, dtype=np.float64)
    faces = coarse.faces.reshape(-1, 4)[:, 1:].astype(np.int64)
    d, _ = cKDTree(atlas.points).query(pts, workers=-1)
    same = np.flatnonzero(d < 1e-9 * max(atlas.diagonal(), 1.0))
    if len(same):
        rng = np.random.default_rng(seed)
        nb = {}
        for a, b in np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]):
            nb.setdefault(a, b)
            nb.setdefault(b, a)
        for i in same:
            j = nb.get(i, i)
            pts[i] = pts[i] + rng.uniform(0.2, 0.4) * (pts[j] - pts[i])
    return pts, faces


def _remove_vertices(points, faces, keep: np.ndarray):
    keep_faces = keep[faces].all(axis=1)
    faces = faces[keep_faces]
    used = np.zeros(len(points), dtype=bool)
    used[faces.ravel()] = True
    new_index = -np.ones(len(points), dtype=np.int64)
    new_index[used] = np.arange(used.sum())
    return used, new_index[faces]


def make_case(atlas: LabelledMesh, spec: CaseSpec) -> SyntheticCase:
    """Build one synthetic patient from ``atlas`` following ``spec``."""
    if spec.missing not in MISSING_MODES:
        raise ConfigError(f"unknown missing mode {spec.missing!r}; use one of {', '.join(MISSING_MODES)}")
    rng = np.random.default_rng(spec.seed)
    target = spec.patient_points or int(1.3 * atlas.n_points)
    p0, faces = retessellate(atlas, target, spec.seed)
    _, nearest = cKDTree(atlas.points).query(p0, workers=-1)
    truth = atlas.labels[nearest].astype(np.int32)

    keep = np.ones(len(p0), dtype=bool)
    if spec.missing == "mandible":
        gone = [lab.id for lab in atlas.table if "mandible" in lab.name.lower() or "lower teeth" in lab.name.lower()]
        if not gone:
            raise AtlassegError("missing='mandible' needs a label named 'mandible' in the atlas")
        keep &= ~np.isin(truth, gone)
    elif spec.missing == "top":
        z = p0[:, 2]
        keep &= z <= np.quantile(atlas.points[:, 2], 1.0 - spec.crop_fraction)
    if not keep.all():
        used, faces = _remove_vertices(p0, faces, keep)
        p0, truth = p0[used], truth[used]

    deform = smooth_deformation(atlas.points, spec.deform, spec.seed + 7919)
    rot = Rotation.random(random_state=int(rng.integers(2**31))).as_matrix()
    scale = float(rng.uniform(*spec.scale_range))
    radius = float(np.sqrt(((atlas.points - atlas.points.mean(0)) ** 2).sum(1).mean()))
    shift = rng.normal(size=3) * radius

    def pose(x):
        return scale * (x @ rot.T) + shift

    moved = pose(deform(p0))
    moved += rng.normal(size=moved.shape) * spec.noise * atlas.diagonal() * scale
    atlas_true = pose(deform(atlas.points))
    _, idx = cKDTree(atlas_true).query(moved, workers=-1)
    ideal = atlas.labels[idx].astype(np.int32)
    patient = LabelledMesh(moved, faces, None, has_labels=False)
    return SyntheticCase(patient, truth, ideal, spec, scale, rot, lambda x: pose(deform(x)))


@dataclass(frozen=True)
class CaseScore:
    """One parameter set on one case."""

    params_name: str
    case: str
    accuracy: float
    mean_dice: float
    rigid_accuracy: float
    no_cleanup_accuracy: float
    ideal_accuracy: float
    seconds: float
    rigid_failed: bool
    scale_error: float
    extra: dict = field(default_factory=dict)


def flag_capture(result, truth: np.ndarray) -> dict[str, float]:
    """The uncertain flag (confidence below ``transfer.confidence.flag_below``) against the
    truth: ``flagged``, its share of the surface, and ``capture``, the share of the wrong
    labels it holds (1 when none is wrong)."""
    flag_below = result.params.transfer.confidence.flag_below
    flagged = np.asarray(result.mesh.point_data["confidence"]) < flag_below
    wrong = np.asarray(result.mesh.labels) != np.asarray(truth)
    return {
        "flagged": float(flagged.mean()),
        "capture": float((flagged & wrong).sum() / wrong.sum()) if wrong.any() else 1.0,
    }


def landmark_truth(case: SyntheticCase, anchors, atlas: LabelledMesh) -> np.ndarray:
    """(k, 3) true patient positions of the atlas landmarks: their anchor points on the atlas
    through the case's true deformation and pose."""
    return case.true_map(anchors.positions(atlas.points, atlas.faces))


def _landmark_error(positions: np.ndarray, case: SyntheticCase, truth: np.ndarray) -> float:
    """Mean distance of ``positions`` (k, 3), put on the patient surface, from ``truth``."""
    from atlasseg.core.landmarks import closest_on_surface

    _, on_surface, _ = closest_on_surface(case.patient.points, case.patient.faces, positions)
    return float(np.linalg.norm(on_surface - truth, axis=1).mean())


def score_case(
    atlas: LabelledMesh,
    case: SyntheticCase,
    params: SegmentParams,
    name: str,
    anchors=None,
    groups=(),
):
    """Generator: run the pipeline on ``case``; yields Progress; returns CaseScore.

    With ``anchors`` (the atlas landmarks attached to ``atlas``), ``extra`` gets the mean
    landmark error through the true deformation (``landmark_error``, patient units, of the
    landmarks as ``segment`` writes them, locally refined; ``landmark_error_rigid`` after the
    rigid stage only, unrefined). ``groups``: the atlas's structure groups."""
    from atlasseg.core.runs.pipeline import iter_segment

    t0 = time.perf_counter()
    result = yield from iter_segment(atlas, case.patient, params, groups=groups)
    seconds = time.perf_counter() - t0
    pts, faces = case.patient.points, case.patient.faces

    def acc(labels):
        return float(np.mean(labels == case.truth))

    final = evaluate_labels(pts, faces, result.mesh.labels, case.truth, table=atlas.table)
    no_cleanup = result.stages["elastic"].patient_labels
    extra = {"boundary_error": final.boundary_error, **flag_capture(result, case.truth)}
    if anchors is not None and case.true_map is not None:
        from atlasseg.core.landmarks import transfer_landmarks

        truth = landmark_truth(case, anchors, atlas)
        # the final landmarks as `segment` writes them (warp, local refinement, surface)
        final_lm = transfer_landmarks(
            anchors,
            result.stages["labels"].atlas_points,
            atlas.faces,
            pts,
            faces,
            refine=result.params.landmarks,
            patient_normals=result.patient_normals,
        ).landmarks.points
        extra["landmark_error"] = float(np.linalg.norm(final_lm - truth, axis=1).mean())
        extra["landmark_error_rigid"] = _landmark_error(
            anchors.positions(result.stages["rigid"].atlas_points, atlas.faces), case, truth
        )
    return CaseScore(
        params_name=name,
        case=case.describe(),
        accuracy=final.accuracy,
        mean_dice=final.mean_dice,
        rigid_accuracy=acc(result.stages["rigid"].patient_labels),
        no_cleanup_accuracy=acc(no_cleanup),
        ideal_accuracy=acc(case.ideal),
        seconds=seconds,
        rigid_failed=bool(result.rigid.failed),
        scale_error=abs(result.rigid.scale / case.scale - 1.0),
        extra=extra,
    )


def perturbed_atlases(atlas: LabelledMesh, n: int, amplitude: float = 0.04, seed: int = 1000) -> list[LabelledMesh]:
    """``n`` other "individuals": the atlas under smooth random deformations of ``amplitude``
    (fraction of the RMS radius), same faces and labels (so the same landmark anchors)."""
    out = []
    for i in range(int(n)):
        warp = smooth_deformation(atlas.points, amplitude, seed + 7 * i)
        out.append(LabelledMesh(warp(atlas.points), atlas.faces, atlas.labels, atlas.table))
    return out


def score_case_multi(
    atlas: LabelledMesh,
    atlases: Sequence[LabelledMesh],
    case: SyntheticCase,
    params: SegmentParams,
    name: str,
    anchors=None,
    fusion=None,
):
    """Generator: the perturbed ``atlases`` fused on ``case``; returns two CaseScores: the
    fused result (``"<name>: N fused"``) and the mean of the same atlases used one by one
    (``"<name>: single perturbed"``). Landmark errors as in :func:`score_case`."""
    from atlasseg.core.runs.fusion import FusionParams, iter_segment_multi

    fusion = fusion or FusionParams(workers=1)
    members = [(f"perturbed{i}", m, anchors) for i, m in enumerate(atlases)]
    t0 = time.perf_counter()
    result = yield from iter_segment_multi(members, case.patient, params, fusion)
    runs, dropped = result.fusion.runs, result.fusion.dropped
    seconds = time.perf_counter() - t0
    pts, faces = case.patient.points, case.patient.faces
    truth = landmark_truth(case, anchors, atlas) if anchors is not None and case.true_map else None
    final = evaluate_labels(pts, faces, result.mesh.labels, case.truth, table=atlas.table)
    ideal = float(np.mean(case.ideal == case.truth))
    fused_extra = {"boundary_error": final.boundary_error, "dropped": sorted(dropped)}
    if truth is not None and result.landmarks is not None:
        fused_extra["landmark_error"] = float(np.linalg.norm(result.landmarks.landmarks.points - truth, axis=1).mean())
    singles = [evaluate_labels(pts, faces, r.labels, case.truth, table=atlas.table) for r in runs]
    single_extra = {"boundary_error": float(np.mean([e.boundary_error for e in singles]))}
    if truth is not None:
        single_extra["landmark_error"] = float(
            np.mean([_landmark_error(r.landmarks_warped, case, truth) for r in runs])
        )
    common = dict(
        case=case.describe(),
        rigid_accuracy=float("nan"),
        no_cleanup_accuracy=float("nan"),
        ideal_accuracy=ideal,
        scale_error=float("nan"),
    )
    return [
        CaseScore(
            params_name=f"{name}: {len(atlases)} fused",
            accuracy=final.accuracy,
            mean_dice=final.mean_dice,
            seconds=seconds,
            rigid_failed=bool(dropped),
            extra=fused_extra,
            **common,
        ),
        CaseScore(
            params_name=f"{name}: single perturbed",
            accuracy=float(np.mean([e.accuracy for e in singles])),
            mean_dice=float(np.mean([e.mean_dice for e in singles])),
            seconds=seconds / len(atlases),
            rigid_failed=any(r.rigid_failed for r in runs),
            extra=single_extra,
            **common,
        ),
    ]


def load_param_grid(path: str | os.PathLike | None) -> dict[str, SegmentParams]:
    """``{name: SegmentParams}`` from a JSON grid: an object of name -> config, or a list of
    configs (named "set 1", ...). None gives the default parameters."""
    if path is None:
        return {"default": SegmentParams()}
    path = Path(path)
    data = read_json_file(path, "parameter grid file")
    if isinstance(data, list):
        data = {f"set {i + 1}": d for i, d in enumerate(data)}
    if not isinstance(data, dict) or not data:
        raise ConfigError(f"{path}: the grid must be a non-empty object or list of configs")
    grid = {}
    for name, cfg in data.items():
        try:
            grid[str(name)] = SegmentParams.from_dict(cfg)
        except ConfigError as exc:
            raise ConfigError(f"{path}: set {name!r}: {exc}") from None
    return grid


def iter_validate(
    atlas: LabelledMesh,
    specs: Sequence[CaseSpec],
    grid: dict[str, SegmentParams],
    *,
    anchors=None,
    atlases: Sequence[LabelledMesh] = (),
    fusion=None,
    groups=(),
) -> Iterator[Progress | CaseScore]:
    """Generator over every (case, parameter set): yields Progress and CaseScore.

    ``anchors``: the atlas landmarks attached to ``atlas`` (landmark errors are reported);
    ``atlases``: perturbed atlases (:func:`perturbed_atlases`) fused on every case as well,
    beside the same atlases one by one (:func:`score_case_multi`); ``groups``: the atlas's
    structure groups (:func:`atlasseg.core.labels.groups.atlas_groups`)."""
    total = len(specs) * len(grid) * (2 if len(atlases) else 1)
    done = 0
    for spec in specs:
        yield Progress("validate", done / max(total, 1), f"making case seed {spec.seed}")
        case = make_case(atlas, spec)
        for name, params in grid.items():
            score = yield from score_case(atlas, case, params, name, anchors, groups)
            done += 1
            yield score
            if len(atlases):
                scores = yield from score_case_multi(atlas, atlases, case, params, name, anchors, fusion)
                done += 1
                yield from scores
    yield Progress("validate", 1.0, "done")


def default_specs(
    n_cases: int,
    *,
    deform: float = 0.08,
    noise: float = 0.002,
    scale_range=(0.7, 1.4),
    missing: Sequence[str] = MISSING_MODES,
    patient_points: int | None = None,
    seed: int = 0,
) -> list[CaseSpec]:
    """``n_cases`` specs cycling through the ``missing`` modes, with seeds seed, seed+1, ..."""
    return [
        CaseSpec(
            seed=seed + i,
            deform=deform,
            noise=noise,
            scale_range=tuple(scale_range),
            missing=missing[i % len(missing)],
            patient_points=patient_points,
        )
        for i in range(n_cases)
    ]


def summarise(scores: Sequence[CaseScore]) -> str:
    """The validation table: per parameter set, mean/min accuracy beside the references."""
    lines = []
    header = (
        f"{'parameters':<16} {'cases':>5} {'accuracy':>9} {'min acc':>8} {'Dice':>7} "
        f"{'ideal':>7} {'gap':>6} {'rigid':>7} {'no-clean':>8} {'fails':>5} {'time s':>7}"
    )
    lines.append(header)
    lines.append("-" * len(header))
    names = list(dict.fromkeys(s.params_name for s in scores))
    with_lm = any("landmark_error" in s.extra for s in scores)
    if with_lm:
        lines[0] += f" {'lm err':>8}"
    lines[0] += f" {'flagged':>7} {'capture':>7}"
    lines[1] = "-" * len(lines[0])
    for name in names:
        rows = [s for s in scores if s.params_name == name]
        acc = np.array([s.accuracy for s in rows])
        ideal = np.array([s.ideal_accuracy for s in rows])
        lines.append(
            f"{name:<16} {len(rows):>5} {acc.mean():9.4f} {acc.min():8.4f} "
            f"{np.mean([s.mean_dice for s in rows]):7.4f} {ideal.mean():7.4f} "
            f"{100 * (ideal.mean() - acc.mean()):6.2f} {np.mean([s.rigid_accuracy for s in rows]):7.4f} "
            f"{np.mean([s.no_cleanup_accuracy for s in rows]):8.4f} {sum(s.rigid_failed for s in rows):>5} "
            f"{np.mean([s.seconds for s in rows]):7.2f}"
        )
        if with_lm:
            lm = [s.extra["landmark_error"] for s in rows if "landmark_error" in s.extra]
            lines[-1] += f" {np.mean(lm):8.4g}" if lm else f" {'':>8}"
        flags = [(s.extra["flagged"], s.extra["capture"]) for s in rows if "flagged" in s.extra]
        lines[-1] += (
            f" {np.mean([f for f, _ in flags]):7.2%} {np.mean([c for _, c in flags]):7.1%}"
            if flags
            else f" {'':>7} {'':>7}"
        )
    lines.append("")
    lines.append(
        "accuracy: final labels; ideal: FNN through the true deformation (ceiling); gap: ideal - "
        "accuracy in points; rigid: FNN after ICP only; no-clean: FNN after TPS, before cleanup"
    )
    lines.append(
        "flagged: share of the surface flagged uncertain (confidence below transfer.confidence."
        "flag_below); capture: share of the wrong labels that are flagged"
    )
    if with_lm:
        lines.append(
            "lm err: mean landmark error through the true deformation (patient units); 'N fused': "
            "N perturbed atlases fused; 'single perturbed': the same atlases one by one (mean)"
        )
    return "\n".join(lines)


def scores_to_json(scores: Sequence[CaseScore]) -> list[dict[str, Any]]:
    from dataclasses import asdict

    return [asdict(s) for s in scores]
