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
    kind[n_s:n_s + n_p] = 2
    kind[n_s + n_p:n_s + n_p + n_f] = 3
    kind[n_s + n_p + n_f:] = 4
    return ap, af, al, pts, faces, kind


def test_not_skull_mask_components_regions_and_specks(scene):
    ap, _, al, pts, faces, kind = scene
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
    ap, af, al, _, _, _ = scene
    pp, pf = _mesh(pv.Sphere(radius=50.0, theta_resolution=83, phi_resolution=77).clip("z", origin=(0, 0, -20)))
    d, _ = cKDTree(ap).query(pp)
    assert not not_skull_mask(d, pp, pf).mask.any()
    r = transfer_labels(ap, al, pp, pf)
    assert r.n_other == 0 and np.all(r.labels > 0)


def test_transfer_labels_other_class(scene):
    ap, af, al, pts, faces, kind = scene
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
    truth = (1 + (pts[:, 0] > 0) + 2 * (pts[:, 1] > 0) + 4 * (pts[:, 2] > 0))
    skull = kind == 0
    assert np.mean(r.labels[skull] == truth[skull]) > 0.95
    # without the class, the plate and the speck get bone labels (the fault)
    plain = transfer_labels(ap, al, pts, faces, params=TransferParams(not_skull=NotSkullParams(enabled=False)))
    assert not plain.other.any() and np.all(plain.labels > 0)
    # and the skull's accuracy is no worse with it
    assert np.mean(r.labels[skull] == truth[skull]) >= np.mean(plain.labels[skull] == truth[skull]) - 0.005


def test_matching_mask_drops_far_components(scene):
    ap, _, al, pts, faces, kind = scene
    keep = matching_mask(ap, pts, faces)
    assert not keep[(kind == 2) | (kind == 3)].any()
    assert keep[kind <= 1].all() and keep[kind == 4].all()  # the bump is a region, not a piece
    assert matching_mask(ap, pts, faces, params=NotSkullParams(enabled=False)).all()


def test_far_cutoff_ignores_a_large_object():
    """Two passes of median + MAD: an object on 40 % of the surface does not widen the cutoff."""
    rng = np.random.default_rng(0)
    d = np.concatenate([np.abs(rng.normal(0, 1.0, 6000)), rng.uniform(20, 80, 4000)])
    pts = np.zeros((3, 3))
    c = far_cutoff(d, pts, np.zeros((0, 3), dtype=np.int64), NotSkullParams(edge_factor=0.0))
    assert 2.0 < c < 8.0


@pytest.mark.parametrize("key, bad", [("edge_factor", -1.0), ("mad_factor", 0.5), ("component_share", 0.0),
                                      ("region_min_share", 1.5), ("grow_factor", float("nan")),
                                      ("grow_factor", 1.01)])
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
