"""Right and wrong rigid fits of the bundled atlas, for the verdict's tests and benchmark.

Right fits: the atlas against synthetic patients of :func:`atlasseg.core.runs.validate.make_case`
(new tessellation, random rotation and scale, smooth deformation, noise) and against parts
of them cut here (cranium only, face only, cut at the maxilla, top cropped), with and
without clutter that is not skull (head-holder bars, a curved plate under the occiput,
rings below the skull: the shapes of ``tests.synthetic_ct._clutter_masks`` as meshes), each
at the true pose and at the pose :func:`atlasseg.core.registration.rigid.register_rigid`
finds. Wrong fits: the same patients with the fit started reversed (180 deg about the
vertical axis), upside down or turned 90 deg and refined by ICP from there, the atlas
mirrored (points reflected, faces kept) and registered, and other objects (a sphere, a box,
a torus, a blob of the skull's size) registered as the patient.

Every case is labelled by where its atlas lands, not by how it was made: a fit is right when
the atlas's vertices lie within :data:`RIGHT_ERROR` of the patient's RMS radius of their
true positions (RMS over the vertices), wrong when farther than :data:`WRONG_ERROR`; a
mirrored atlas or another object is always wrong. Fits in between are reported as
``unclear`` and left out of the counts.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numpy as np

from atlasseg.core.mesh import LabelledMesh
from atlasseg.core.registration.rigid import RigidParams, assess_pose, register_rigid
from atlasseg.core.registration.rigid.transforms import similarity_from_correspondences
from atlasseg.core.runs.validate import CaseSpec, make_case

#: a fit is right when the atlas is this close (RMS, x patient RMS radius) to its true place
RIGHT_ERROR = 0.1
#: ... and wrong when farther than this
WRONG_ERROR = 0.3

#: facial skeleton of the bundled atlas (the "face only" part)
FACE_BONES = (
    "right zygomatic bone",
    "left zygomatic bone",
    "right lacrimal bone",
    "left lacrimal bone",
    "right nasal bone",
    "left nasal bone",
    "right maxilla",
    "left maxilla",
    "right palatine bone",
    "left palatine bone",
    "right inferior nasal concha",
    "left inferior nasal concha",
    "vomer",
    "mandible",
    "upper teeth",
    "lower teeth",
    "ethmoid",
)
JAW = ("mandible", "upper teeth", "lower teeth")


@dataclass(frozen=True)
class Patient:
    """A synthetic patient: its mesh, per vertex its true label and atlas-frame position, and
    the true pose (atlas -> patient, the similarity closest to the true map)."""

    name: str
    points: np.ndarray
    faces: np.ndarray
    labels: np.ndarray
    atlas_frame: np.ndarray
    pose: np.ndarray

    def part(self, name: str, keep: np.ndarray) -> Patient:
        """The faces whose corners all pass ``keep`` (n,) bool, compacted."""
        faces = self.faces[keep[self.faces].all(axis=1)]
        used = np.zeros(len(self.points), dtype=bool)
        used[faces.ravel()] = True
        new = np.cumsum(used) - 1
        return Patient(
            f"{self.name} {name}",
            self.points[used],
            new[faces],
            self.labels[used],
            self.atlas_frame[used],
            self.pose,
        )

    def with_mesh(self, name: str, points: np.ndarray, faces: np.ndarray) -> Patient:
        """Extra surface (atlas frame, not skull: label -1) added to the patient."""
        moved = points @ self.pose[:3, :3].T + self.pose[:3, 3]
        return Patient(
            f"{self.name} {name}",
            np.r_[self.points, moved],
            np.r_[self.faces, faces + len(self.points)],
            np.r_[self.labels, np.full(len(points), -1)],
            np.r_[self.atlas_frame, points],
            self.pose,
        )


@dataclass(frozen=True, eq=False)
class Case:
    """One fit to judge. ``kind`` says how it was made; ``right`` is None when unclear."""

    name: str
    kind: str
    right: bool | None
    failed: bool
    message: str
    error: float = math.nan
    extra: dict = field(default_factory=dict, repr=False)
    #: (source points, source faces, target points, target faces, pose (4, 4)) of the fit
    fit: tuple = field(default=(), repr=False)


def ids(atlas: LabelledMesh, names) -> list[int]:
    return [lab.id for lab in atlas.table if lab.name in names]


def true_pose(atlas: LabelledMesh, case) -> np.ndarray:
    """(4, 4) the similarity closest (least squares) to ``case.true_map`` on the atlas."""
    R, t, s = similarity_from_correspondences(atlas.points, case.true_map(atlas.points), with_scale=True)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = s * R, t
    return M


def patient(atlas: LabelledMesh, spec: CaseSpec) -> Patient:
    """The validation case of ``spec`` with its truth (atlas-frame positions by the inverse
    of the true pose)."""
    case = make_case(atlas, spec)
    M = true_pose(atlas, case)
    frame = (case.patient.points - M[:3, 3]) @ np.linalg.inv(M[:3, :3]).T
    return Patient(
        f"seed {spec.seed} missing {spec.missing}",
        case.patient.points,
        case.patient.faces,
        case.truth,
        frame,
        M,
    )


def ct_patient(
    atlas: LabelledMesh,
    name: str,
    clutter_kinds=(),
    drop_jaw: bool = False,
    slice_step: int = 1,
    seed: int = 0,
) -> Patient:
    """The bone surface of ``tests.synthetic_ct.make_synthetic_ct`` (2 mm voxels), without the
    jaw (mandible and teeth set to soft tissue) when ``drop_jaw``, with the clutter of
    ``tests.synthetic_ct.add_clutter`` (``clutter_kinds``), keeping every ``slice_step``-th
    slice (thick slices: a terraced surface with noisy normals)."""
    from scipy.spatial import cKDTree

    from atlasseg.core.volumes.reading import Volume
    from atlasseg.core.volumes.surface import bone_surface
    from tests.synthetic_ct import TISSUE_HU, add_clutter, make_synthetic_ct

    ct = make_synthetic_ct(spacing=2.0, seed=seed)
    if drop_jaw:
        jaw = np.isin(ct.truth.array, ids(atlas, JAW))
        ct = replace(
            ct,
            volume=ct.volume.with_array(np.where(jaw, np.int16(TISSUE_HU), ct.volume.array)),
            truth=ct.truth.with_array(np.where(jaw, 0, ct.truth.array).astype(np.uint8)),
        )
    if clutter_kinds:
        ct = add_clutter(ct, clutter_kinds, seed=seed)
    vol = ct.volume
    if slice_step > 1:
        vol = Volume(
            vol.array[::slice_step].copy(),
            vol.spacing * np.array([1, 1, slice_step]),
            vol.origin,
            vol.direction,
            units="HU",
            source="synthetic CT",
            modality="CT",
        )
    mesh = bone_surface(vol).mesh
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = ct.rotation, ct.centre - ct.rotation @ ct.centre
    d, nn = cKDTree(ct.skull.points).query(mesh.points)
    labels = np.where(d <= 4.0, ct.skull.labels[nn], -1)
    frame = (mesh.points - ct.centre) @ ct.rotation + ct.centre
    return Patient(f"CT {name}", mesh.points, mesh.faces, labels, frame, M)


def _tri(poly) -> tuple[np.ndarray, np.ndarray]:
    poly = poly.triangulate().clean()
    return np.asarray(poly.points, dtype=np.float64), poly.faces.reshape(-1, 4)[:, 1:].astype(np.int64)


def _join(meshes) -> tuple[np.ndarray, np.ndarray]:
    pts, faces, n = [], [], 0
    for p, f in meshes:
        pts.append(p)
        faces.append(f + n)
        n += len(p)
    return np.concatenate(pts), np.concatenate(faces)


def clutter(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """A mesh (points (k, 3) in the atlas frame, faces (f, 3)) of one clutter ``kind``:
    "bars" (a head holder's two rods by the temples), "plate" (a curved table 6 mm thick
    under the occiput) or "rings" (three rings where C1-C3 are)."""
    import pyvista as pv

    if kind == "bars":
        return _join(
            _tri(
                pv.Cylinder(
                    center=(side * 86.0, -57.5, 1545.0),
                    direction=(0, 1, 0),
                    radius=4.0,
                    height=145.0,
                    resolution=24,
                    capping=True,
                )
                .triangulate()
                .subdivide(3, "linear")
            )
            for side in (-1.0, 1.0)
        )
    if kind == "plate":
        sheets = []
        for off in (0.0, 6.0):
            pts, faces = _tri(
                pv.Plane(
                    center=(0, 0, 1540.0),
                    direction=(0, 1, 0),
                    i_size=200,
                    j_size=280,
                    i_resolution=70,
                    j_resolution=100,
                )
            )
            pts[:, 1] = 32.0 + off + pts[:, 0] ** 2 / 600.0
            sheets.append((pts, faces if off else faces[:, ::-1]))
        return _join(sheets)
    if kind == "rings":
        return _join(
            _tri(
                pv.ParametricTorus(ringradius=15.5, crosssectionradius=2.5, u_res=60, v_res=16).translate(
                    (0, -40.0, zc)
                )
            )
            for zc in (1474.0, 1454.0, 1434.0)
        )
    raise ValueError(f"unknown clutter {kind!r}")


def variants(atlas: LabelledMesh, base: Patient, parts=None) -> list[Patient]:
    """Right patients cut from ``base``: whole, cranium only, face only, cut at the maxilla,
    top cropped, and the cranium only / whole / cut at the maxilla with clutter."""
    z = base.atlas_frame[:, 2]
    zs = atlas.points[:, 2]
    jaw = np.isin(base.labels, ids(atlas, JAW))
    maxilla_top = float(
        np.quantile(
            atlas.points[np.isin(atlas.labels, ids(atlas, ("right maxilla", "left maxilla"))), 2],
            0.5,
        )
    )
    out = {
        "whole": base,
        "cranium only": base.part("cranium only", ~jaw),
        "face only": base.part("face only", np.isin(base.labels, ids(atlas, FACE_BONES))),
        "cut at the maxilla": base.part("cut at the maxilla", z >= maxilla_top),
        "top cropped": base.part("top cropped", z <= np.quantile(zs, 0.7)),
    }
    bars, plate, rings = clutter("bars"), clutter("plate"), clutter("rings")
    out["cranium only, holder bars"] = out["cranium only"].with_mesh("holder bars", *bars)
    out["whole, plate and rings"] = _cluttered(base, "plate and rings", (plate, rings))
    out["cut at the maxilla, bars and plate"] = _cluttered(out["cut at the maxilla"], "bars and plate", (bars, plate))
    return [out[k] for k in (parts or out)]


def _cluttered(p: Patient, name: str, meshes) -> Patient:
    return p.with_mesh(name, *_join(meshes))


def pose_error(atlas: LabelledMesh, p: Patient, M: np.ndarray) -> float:
    """RMS distance of the atlas's vertices under ``M`` from their true places, as a fraction
    of the patient's RMS radius."""
    d = atlas.points @ (M[:3, :3] - p.pose[:3, :3]).T + (M[:3, 3] - p.pose[:3, 3])
    r = math.sqrt(float(((p.points - p.points.mean(0)) ** 2).sum(1).mean()))
    return math.sqrt(float((d**2).sum(1).mean())) / r


def label(error: float) -> bool | None:
    return True if error <= RIGHT_ERROR else False if error >= WRONG_ERROR else None


def turn(axis: str, degrees: float, centre: np.ndarray) -> np.ndarray:
    """(4, 4) rotation by ``degrees`` about the atlas-frame ``axis`` through ``centre``."""
    from scipy.spatial.transform import Rotation

    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler(axis, degrees, degrees=True).as_matrix()
    M[:3, 3] = centre - M[:3, :3] @ centre
    return M


WRONG_STARTS = {"reversed": ("z", 180.0), "upside down": ("y", 180.0), "turned 90 deg": ("x", 90.0)}


def at_pose(atlas, p: Patient, M, kind: str, params: RigidParams) -> Case:
    why = assess_pose(atlas.points, p.points, M, params=params, source_faces=atlas.faces, target_faces=p.faces)
    err = pose_error(atlas, p, M)
    return Case(
        f"{p.name}: {kind}",
        kind,
        label(err),
        bool(why),
        why or "ok",
        err,
        fit=(atlas.points, atlas.faces, p.points, p.faces, M),
    )


def registered(atlas, p: Patient, kind: str, params: RigidParams, start=None, source=None) -> Case:
    """Register (the atlas, or ``source`` (points, faces) standing in for it) onto ``p``;
    from ``start`` (4, 4; ICP only, no global search) when given."""
    src, faces = source if source is not None else (atlas.points, atlas.faces)
    pts = src
    if start is not None:
        pts = src @ start[:3, :3].T + start[:3, 3]
        params = replace(params, global_init=False)
    r = register_rigid(pts, p.points, params=params, source_faces=faces, target_faces=p.faces)
    M = r.matrix @ start if start is not None else r.matrix
    err = pose_error(atlas, p, M)
    right = label(err) if source is None else False
    return Case(
        f"{p.name}: {kind}",
        kind,
        right,
        r.failed,
        r.message,
        err,
        r.extra,
        (src, faces, p.points, p.faces, M),
    )


def other_object(kind: str, p: Patient, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed surface that is not a skull, of the patient's RMS radius, at its centroid."""
    import pyvista as pv

    if kind == "sphere":
        pts, faces = _tri(pv.Sphere(radius=1.0, theta_resolution=120, phi_resolution=120))
    elif kind == "box":
        pts, faces = _tri(pv.Box(bounds=(-1.2, 1.2, -0.9, 0.9, -0.7, 0.7), level=40))
    elif kind == "torus":
        pts, faces = _tri(pv.ParametricTorus(ringradius=1.0, crosssectionradius=0.4, u_res=150, v_res=60))
    elif kind == "blob":
        pts, faces = _tri(pv.Sphere(radius=1.0, theta_resolution=120, phi_resolution=120))
        rng = np.random.default_rng(seed)
        dirs = rng.normal(size=(8, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        u = pts / np.linalg.norm(pts, axis=1, keepdims=True)
        bumps = (rng.uniform(-0.35, 0.35, 8) * np.exp(-(1 - u @ dirs.T) / 0.15)).sum(1)
        pts = pts * (1.0 + bumps)[:, None] * np.array([1.1, 1.3, 0.8])
    else:
        raise ValueError(f"unknown object {kind!r}")
    c = p.points.mean(0)
    r_p = math.sqrt(float(((p.points - c) ** 2).sum(1).mean()))
    pts = pts - pts.mean(0)
    pts *= r_p / math.sqrt(float((pts**2).sum(1).mean()))
    return pts + c, faces


OBJECTS = ("sphere", "box", "torus", "blob")

#: the base patients (seeds and missing modes of make_case) of the whole set
BASE_SPECS = (
    CaseSpec(seed=0, patient_points=30000),
    CaseSpec(seed=3, missing="mandible", patient_points=30000),
)
#: more patients of make_case, whole and at both poses (balance the objects' wrong fits)
EXTRA_SPECS = (
    CaseSpec(seed=2, missing="top", patient_points=30000),
    CaseSpec(seed=5, missing="mandible", patient_points=30000),
    CaseSpec(seed=1, patient_points=30000),
    CaseSpec(seed=4, missing="top", patient_points=30000),
)


#: the first extra patients that also get one wrong fit each: with them, the whole set has
#: as many right fits as wrong ones when every found pose lands right (50 and 50)
EXTRA_WRONG = 2

#: synthetic CTs: (name, clutter kinds, drop the jaw, slice step)
CT_SPECS = (
    ("cranium only, holder", ("holder",), True, 1),
    ("whole, cradle", ("cradle",), False, 1),
    ("cranium only, holder, 6 mm slices", ("holder",), True, 3),
    ("whole, table and vertebrae, 6 mm slices", ("table", "vertebrae"), False, 3),
)


@lru_cache(maxsize=16)
def cached_patient(atlas_key: int, spec) -> Patient:
    if isinstance(spec, CaseSpec):
        return patient(_ATLAS[atlas_key], spec)
    return ct_patient(_ATLAS[atlas_key], *spec)


_ATLAS: dict[int, LabelledMesh] = {}


def _patient(atlas, spec) -> Patient:
    _ATLAS[id(atlas)] = atlas
    return cached_patient(id(atlas), spec)


def mirrored(atlas: LabelledMesh) -> tuple[np.ndarray, np.ndarray]:
    """The atlas reflected left-right about its centroid (points only; faces kept)."""
    pts = atlas.points.copy()
    c = pts[:, 0].mean()
    pts[:, 0] = 2 * c - pts[:, 0]
    return pts, atlas.faces


def iter_cases(
    atlas: LabelledMesh,
    *,
    params: RigidParams = RigidParams(),
    base_specs=BASE_SPECS,
    extra_specs=EXTRA_SPECS,
    parts=None,
    objects=OBJECTS,
    ct_specs=CT_SPECS,
    sample: bool = True,
) -> Iterator[Case]:
    """Every case of the set, judged with ``params``: per base patient and part, the right
    fits (true pose, found pose) and two wrong ones (cycling through reversed, upside down,
    turned 90 deg and the mirrored atlas), the same for each synthetic CT of ``ct_specs``;
    per extra patient the two right fits (and one wrong fit for the first
    :data:`EXTRA_WRONG`); another person's skull
    (:func:`tests.verdict_cases.sample_cases`) when ``sample``; per object one wrong fit
    (registered onto the first base patient)."""
    wrong_kinds = (*WRONG_STARTS, "mirrored atlas")
    i = 0
    patients = [p for spec in base_specs for p in variants(atlas, _patient(atlas, spec), parts)]
    for p in patients + [_patient(atlas, spec) for spec in ct_specs]:
        yield at_pose(atlas, p, p.pose, "true pose", params)
        yield registered(atlas, p, "found pose", params)
        for kind in (wrong_kinds[i % 4], wrong_kinds[(i + 1) % 4]):
            yield _wrong(atlas, p, kind, params)
        i += 1
    for j, spec in enumerate(extra_specs):
        p = _patient(atlas, spec)
        yield at_pose(atlas, p, p.pose, "true pose", params)
        yield registered(atlas, p, "found pose", params)
        if j < EXTRA_WRONG:
            yield _wrong(atlas, p, wrong_kinds[(i + j) % 4], params)
    if sample:
        yield from sample_cases(atlas, params)
    if objects:
        base = _patient(atlas, base_specs[0])
        for j, kind in enumerate(objects):
            obj = other_object(kind, base, j)
            r = register_rigid(atlas.points, obj[0], params=params, source_faces=atlas.faces, target_faces=obj[1])
            yield Case(
                f"{kind}: registered",
                "other object",
                False,
                r.failed,
                r.message,
                extra=r.extra,
                fit=(atlas.points, atlas.faces, *obj, r.matrix),
            )


def _wrong(atlas: LabelledMesh, p: Patient, kind: str, params: RigidParams) -> Case:
    """The wrong fit ``kind`` onto ``p``: the mirrored atlas registered, or ICP from a start
    of :data:`WRONG_STARTS`."""
    if kind == "mirrored atlas":
        return registered(atlas, p, kind, params, source=mirrored(atlas))
    axis, deg = WRONG_STARTS[kind]
    return registered(atlas, p, kind, params, start=p.pose @ turn(axis, deg, atlas.points.mean(0)))


def fixed_cases(
    atlas: LabelledMesh,
    spec: CaseSpec = BASE_SPECS[0],
    *,
    params: RigidParams = RigidParams(),
    parts=("whole", "cranium only, holder bars", "top cropped"),
) -> Iterator[Case]:
    """The quick set, no registration: per part of the patient of ``spec``, the true pose
    (right) and, at fixed poses, reversed, upside down, turned 90 deg and the mirrored atlas
    laid exactly over the true place (only its inward normals tell; all wrong)."""
    c = atlas.points.mean(0)
    F = np.diag([-1.0, 1.0, 1.0, 1.0])
    F[0, 3] = 2 * c[0]
    src, faces = mirrored(atlas)
    for p in variants(atlas, _patient(atlas, spec), parts):
        yield at_pose(atlas, p, p.pose, "true pose", params)
        for kind, (axis, deg) in WRONG_STARTS.items():
            yield at_pose(atlas, p, p.pose @ turn(axis, deg, c), kind, params)
        why = assess_pose(src, p.points, p.pose @ F, params=params, source_faces=faces, target_faces=p.faces)
        yield Case(
            f"{p.name}: mirrored atlas in place",
            "mirrored atlas",
            False,
            bool(why),
            why or "ok",
            fit=(src, faces, p.points, p.faces, p.pose @ F),
        )


def sample_cases(atlas: LabelledMesh, params: RigidParams = RigidParams()) -> Iterator[Case]:
    """Another person's skull: the atlas against ``resources/sample_patient.vtp`` (the Yahoo
    skull, other units and pose; no truth, so the pose found is the reference and right),
    as meshes and as point clouds (20% of the atlas's skull vertices, 8000 of the sample's:
    principal-component normals); the fit started reversed, upside down and turned 90 deg
    and refined (labelled by their distance from the reference)."""
    from atlasseg.core.io import read_mesh
    from tests.helpers import RESOURCES, skull_points

    sample = read_mesh(RESOURCES / "sample_patient.vtp")
    r = register_rigid(
        atlas.points,
        sample.points,
        params=params,
        source_faces=atlas.faces,
        target_faces=sample.faces,
    )
    p = Patient(
        "sample patient",
        sample.points,
        sample.faces,
        np.zeros(sample.n_points, dtype=np.int64),
        sample.points,
        r.matrix,
    )
    yield Case(
        "sample patient: found pose",
        "found pose",
        True,
        r.failed,
        r.message,
        0.0,
        r.extra,
        (atlas.points, atlas.faces, p.points, p.faces, r.matrix),
    )
    for kind, (axis, deg) in WRONG_STARTS.items():
        yield registered(atlas, p, kind, params, start=p.pose @ turn(axis, deg, atlas.points.mean(0)))
    # no mirrored atlas here: the sample's normals agree in orientation with the atlas's for
    # only about half of the matches even at the right pose (the same as mirrored), and a
    # skull is too nearly symmetric for the geometry to tell
    pts, _ = skull_points(atlas, fraction=0.2)
    cloud = sample.points[np.random.default_rng(3).choice(sample.n_points, 8000, replace=False)]
    r = register_rigid(pts, cloud, params=params)
    yield Case(
        "sample patient, point clouds: found pose",
        "found pose",
        True,
        r.failed,
        r.message,
        0.0,
        r.extra,
        (pts, None, cloud, None, r.matrix),
    )
    M = r.matrix @ turn("z", 180.0, pts.mean(0))
    why = assess_pose(pts, cloud, M, params=params)
    yield Case(
        "sample patient, point clouds: reversed",
        "reversed",
        False,
        bool(why),
        why or "ok",
        fit=(pts, None, cloud, None, M),
    )


def confusion(cases) -> dict[tuple[bool, bool], int]:
    """Counts per (right, failed) of the cases whose rightness is clear."""
    out = {(r, f): 0 for r in (True, False) for f in (False, True)}
    for c in cases:
        if c.right is not None:
            out[(c.right, c.failed)] += 1
    return out
