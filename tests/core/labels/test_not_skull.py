"""The not-skull class (atlasseg.core.labels.not_skull): surface without a counterpart on
the registered atlas is label 0, "other"; it never eats bone that the atlas has, a cropped
skull's edge included; on synthetic CTs with a holder, a table, a cradle and C1-C3 it takes
>= 95 % of the non-skull surface and <= 0.5 % of the skull."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest
import pyvista as pv
from scipy.spatial import cKDTree

from atlasseg.core.errors import ConfigError
from atlasseg.core.geometry import median_edge_length
from atlasseg.core.labels.not_skull import (
    OTHER,
    OTHER_NAME,
    far_cutoff,
    kept_part,
    matching_mask,
    not_skull_mask,
)
from atlasseg.core.labels.transfer import NotSkullParams, TransferParams, transfer_labels


def _mesh(poly: pv.PolyData) -> tuple[np.ndarray, np.ndarray]:
    poly = poly.triangulate().clean()
    return np.asarray(poly.points, dtype=np.float64), poly.faces.reshape(-1, 4)[:, 1:].astype(np.int64)


def _join(*meshes):
    pts, faces, offset = [], [], 0
    for p, f in meshes:
        pts.append(p)
        faces.append(f + offset)
        offset += len(p)
    return np.concatenate(pts), np.concatenate(faces)


@pytest.fixture(scope="module")
def scene():
    """Atlas: a sphere of radius 50 labelled by octant. Patient: another tessellation of it,
    jittered, with a bump pushed 25 out of its top (fused: a far region), a separate plate 30
    below (the table), a far speck (a stray piece) and a speck touching the skull (kept)."""
    rng = np.random.default_rng(3)
    ap, af = _mesh(pv.Sphere(radius=50.0, theta_resolution=60, phi_resolution=60))
    al = (1 + (ap[:, 0] > 0) + 2 * (ap[:, 1] > 0) + 4 * (ap[:, 2] > 0)).astype(np.int32)
    sp, sf = _mesh(pv.Sphere(radius=50.0, theta_resolution=83, phi_resolution=77))
    sp = sp + rng.normal(0.0, 0.2, sp.shape)
    cap = sp[:, 2] > 42.0
    sp[cap] *= (1.0 + 0.5 * ((sp[cap, 2] - 42.0) / 8.0))[:, None]  # up to 25 further out
    plate = _mesh(pv.Plane(center=(0, 0, -80), i_size=120, j_size=120, i_resolution=40, j_resolution=40))
    far_speck = _mesh(pv.Sphere(radius=3.0, center=(0, 90, 0), theta_resolution=8, phi_resolution=8))
    near_speck = _mesh(pv.Sphere(radius=2.0, center=(51, 0, 0), theta_resolution=8, phi_resolution=8))
    pts, faces = _join((sp, sf), plate, far_speck, near_speck)
    n_s, n_p, n_f = len(sp), len(plate[0]), len(far_speck[0])
    kind = np.zeros(len(pts), dtype=np.int64)  # 0 skull, 1 bump, 2 plate, 3 far speck, 4 near speck
    kind[:n_s][cap] = 1
    kind[n_s : n_s + n_p] = 2
    kind[n_s + n_p : n_s + n_p + n_f] = 3
    kind[n_s + n_p + n_f :] = 4
    return ap, af, al, pts, faces, kind


def test_not_skull_mask_components_regions_and_specks(scene):
    ap, _, _al, pts, faces, kind = scene
    d, _ = cKDTree(ap).query(pts)
    result = not_skull_mask(d, pts, faces)
    m = result.mask
    assert m.dtype == bool and m.shape == (len(pts),)
    assert m[kind == 2].all() and m[kind == 3].all()  # the plate and the far speck, whole
    assert not m[kind == 4].any()  # a piece touching the skull has atlas counterparts
    bump_far = (kind == 1) & (d > 2 * result.cutoff)
    assert m[bump_far].all()  # the fused far region
    skull = kind == 0
    assert m[skull].mean() <= 0.005
    assert result.n_components == 2 and result.n_regions == 1
    # the skull's residual (~0.3) is far below the mesh resolution: 4 median edges decide
    assert result.cutoff == pytest.approx(4 * median_edge_length(pts, faces))
    # switched off: nothing
    assert not not_skull_mask(d, pts, faces, params=NotSkullParams(enabled=False)).mask.any()
    # a patient with nothing far (the sphere alone) has nothing "other"
    sphere = kind <= 1
    keep = np.flatnonzero(kind == 0)
    remap = -np.ones(len(pts), dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    sub_faces = remap[faces[(kind[faces] == 0).all(axis=1)]]
    assert sphere.any()
    assert not not_skull_mask(d[keep], pts[keep], sub_faces).mask.any()


def test_cropped_skull_keeps_its_edge(scene):
    """The bottom third of the atlas is cut off the patient: the cut edge lies on the atlas,
    so none of it is other."""
    ap, _af, al, _, _, _ = scene
    pp, pf = _mesh(pv.Sphere(radius=50.0, theta_resolution=83, phi_resolution=77).clip("z", origin=(0, 0, -20)))
    d, _ = cKDTree(ap).query(pp)
    assert not not_skull_mask(d, pp, pf).mask.any()
    r = transfer_labels(ap, al, pp, pf)
    assert r.n_other == 0 and np.all(r.labels > 0)


def test_transfer_labels_other_class(scene):
    ap, _af, al, pts, faces, kind = scene
    r = transfer_labels(ap, al, pts, faces)
    assert OTHER == 0 and OTHER_NAME == "other"
    assert np.all(r.labels[r.other] == OTHER)
    assert np.all(r.labels[~r.other] > 0)  # everything else is filled as before
    assert r.other[kind == 2].all() and r.other[kind == 3].all()
    assert r.other[kind == 0].mean() <= 0.005
    assert r.n_unlabelled == 0 and r.n_other == int(r.other.sum())
    info = r.to_dict()
    assert info["n_other"] == r.n_other and info["other_share"] == pytest.approx(r.n_other / len(pts), abs=1e-6)
    assert info["label_counts"][0] == r.n_other
    # the skull keeps its octant labels where it is not the bump
    truth = 1 + (pts[:, 0] > 0) + 2 * (pts[:, 1] > 0) + 4 * (pts[:, 2] > 0)
    skull = kind == 0
    assert np.mean(r.labels[skull] == truth[skull]) > 0.95
    # without the class, the plate and the speck get bone labels (the fault)
    plain = transfer_labels(ap, al, pts, faces, params=TransferParams(not_skull=NotSkullParams(enabled=False)))
    assert not plain.other.any() and np.all(plain.labels > 0)
    # and the skull's accuracy is no worse with it
    assert np.mean(r.labels[skull] == truth[skull]) >= np.mean(plain.labels[skull] == truth[skull]) - 0.005


def test_matching_mask_drops_far_components(scene):
    ap, _, _al, pts, faces, kind = scene
    keep = matching_mask(ap, pts, faces)
    assert not keep[(kind == 2) | (kind == 3)].any()
    assert keep[kind <= 1].all() and keep[kind == 4].all()  # the bump is a region, not a piece
    assert matching_mask(ap, pts, faces, params=NotSkullParams(enabled=False)).all()
    # the part left for the matching: the kept vertices and the faces among them
    sub_points, sub_faces = kept_part(pts, faces, keep)
    assert np.array_equal(sub_points, pts[keep]) and sub_faces.max() < len(sub_points)
    kept_faces = faces[keep[faces].all(axis=1)]
    assert np.array_equal(sub_points[sub_faces], pts[kept_faces])
    assert len(sub_faces) == np.count_nonzero(kind[faces[:, 0]] != 2) - np.count_nonzero(kind[faces[:, 0]] == 3)


def test_far_cutoff_ignores_a_large_object():
    """Two passes of median + MAD: an object on 40 % of the surface does not widen the cutoff."""
    rng = np.random.default_rng(0)
    d = np.concatenate([np.abs(rng.normal(0, 1.0, 6000)), rng.uniform(20, 80, 4000)])
    pts = np.zeros((3, 3))
    c = far_cutoff(d, pts, np.zeros((0, 3), dtype=np.int64), NotSkullParams(edge_factor=0.0))
    assert 2.0 < c < 8.0


@pytest.mark.parametrize(
    "key, bad",
    [
        ("edge_factor", -1.0),
        ("mad_factor", 0.5),
        ("component_share", 0.0),
        ("region_min_share", 1.5),
        ("grow_factor", float("nan")),
        ("grow_factor", 1.01),
    ],
)
def test_params_checked(key, bad):
    with pytest.raises(ConfigError, match=rf"transfer not_skull\.{key} must be"):
        NotSkullParams(**{key: bad})
    lo, hi = {f.name: f.metadata for f in fields(NotSkullParams)}[key]["range"]
    assert NotSkullParams(**{key: lo}) != NotSkullParams(**{key: hi})  # the bounds pass
    # and through a config file's transfer section
    from atlasseg.core.runs.params import SegmentParams

    with pytest.raises(ConfigError, match=rf"not_skull\.{key} must be"):
        SegmentParams.from_dict({"transfer": {"not_skull": {key: bad}}})
    ok = SegmentParams.from_dict({"transfer": {"not_skull": {key: hi}}})
    assert getattr(ok.transfer.not_skull, key) == hi


# -- CT level: synthetic head CTs with known truth (slow) --------------------------------------

SPACING = 2.5  # mm; 2-3 mm keeps a run under half a minute


def _segment_ct(ct):
    """(vertex truth (n,) int, vertex is clutter (n,) bool, SegmentResult, label map array)
    of the bundled atlas on ``ct``'s bone surface; a vertex is clutter when the nearest
    object voxel (skull or clutter) is clutter."""
    from atlasseg.core.bundled import default_atlas
    from atlasseg.core.io import read_mesh
    from atlasseg.core.runs.pipeline import segment
    from atlasseg.core.volumes.labelmap import labelmap_from_surface
    from atlasseg.core.volumes.surface import bone_surface

    surf = bone_surface(ct.volume)
    result = segment(read_mesh(default_atlas()), surf.mesh)
    truth = ct.truth.array
    clutter = ct.clutter if ct.clutter is not None else np.zeros(truth.shape, dtype=bool)
    idx = np.argwhere((truth > 0) | clutter)  # k, j, i
    _, nn = cKDTree(ct.volume.world(idx[:, ::-1])).query(result.mesh.points)
    near = tuple(idx[nn].T)
    labelmap = labelmap_from_surface(ct.volume, surf.mask, result.mesh).array
    return truth[near].astype(np.int32), clutter[near], result, labelmap, surf.mask


@pytest.fixture(scope="module")
def clean_ct():
    from tests.synthetic_ct import make_synthetic_ct

    ct = make_synthetic_ct(spacing=SPACING)
    truth, _, result, _, _ = _segment_ct(ct)
    return ct, float(np.mean(result.mesh.labels == truth)), result


@pytest.mark.slow
def test_clean_ct_has_no_other(clean_ct):
    _, accuracy, result = clean_ct
    assert result.transfer.n_other == 0 and accuracy > 0.95


@pytest.mark.slow
@pytest.mark.parametrize(
    "kinds",
    [
        ("holder",),
        ("table",),
        ("cradle",),
        ("vertebrae",),
        ("holder", "table", "cradle", "vertebrae"),
    ],
    ids="+".join,
)
def test_clutter_ct_objects_are_other(clean_ct, kinds):
    """Issue 21.2's targets: >= 95 % of the non-skull surface 0, <= 0.5 % of the skull 0,
    skull accuracy no worse than without the objects; the label map keeps them 0."""
    from tests.synthetic_ct import add_clutter

    ct0, clean_accuracy, _ = clean_ct
    ct = add_clutter(ct0, kinds)
    truth, clutter, result, labelmap, mask = _segment_ct(ct)
    labels = result.mesh.labels
    assert clutter.mean() > 0.01  # the objects are in the surface
    assert np.mean(labels[clutter] == 0) >= 0.95
    assert np.mean(labels[~clutter] == 0) <= 0.005
    assert np.mean(labels[~clutter] == truth[~clutter]) >= clean_accuracy - 0.002
    # the label map leaves the objects' voxels 0
    assert np.mean(labelmap[ct.clutter & mask] == 0) >= 0.95
    # the report counts the class by name
    report = result.report()
    other = [e for e in report["labels"] if e["id"] == 0]
    assert other and other[0]["name"] == "other" and other[0]["vertices"] == result.transfer.n_other
    assert report["transfer"]["other_share"] == pytest.approx(result.transfer.n_other / len(labels), abs=1e-6)
    assert report["other"] == {
        "id": 0,
        "name": "other",
        "vertices": result.transfer.n_other,
        "share": pytest.approx(result.transfer.n_other / len(labels), abs=1e-6),
    }
    # the objects were kept out of the matching, and the report says so
    assert any("kept out of the matching" in w for w in result.warnings)
    assert not result.rigid.failed


@pytest.mark.slow
def test_cropped_skull_edge_is_not_other():
    """validate's "missing top" case: the cut skull's edge has atlas counterparts, so at
    most 0.5 % of the (all true skull) surface is labelled 0."""
    from atlasseg.core.bundled import default_atlas
    from atlasseg.core.io import read_mesh
    from atlasseg.core.runs.pipeline import segment
    from atlasseg.core.runs.validate import CaseSpec, make_case

    atlas = read_mesh(default_atlas())
    case = make_case(atlas, CaseSpec(seed=2, missing="top"))
    result = segment(atlas, case.patient)
    assert np.mean(result.mesh.labels == 0) <= 0.005
    assert np.mean(result.mesh.labels == case.truth) > 0.95
