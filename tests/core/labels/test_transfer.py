"""Label transfer: FNN / k-NN vote, fill, island removal, confidence, and the options
(atlasseg.core.labels.transfer, atlasseg.core.labels.transfer_params)."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.errors import ConfigError, MeshValidationError
from atlasseg.core.graph import adjacency
from atlasseg.core.labels.transfer import (
    ConfidenceParams,
    NotSkullParams,
    TransferParams,
    TransferResult,
    transfer_labels,
)


@pytest.fixture(scope="module")
def atlas_and_patient(transfer_bones):
    """Labelled atlas = five bones of the bundled atlas, each decimated on its own (exact
    labels: frontal 1, mandible 2, ...); patient = the bones at full resolution, jittered so
    that no vertex coincides with an atlas vertex (conftest ``transfer_bones``)."""
    return transfer_bones


def test_plain_fnn_is_the_paper_method(atlas_and_patient):
    sp, sl, tp, tf, truth = atlas_and_patient
    result = transfer_labels(sp, sl, tp, tf, params=TransferParams(cleanup=False))
    assert isinstance(result, TransferResult)
    assert result.labels.dtype == np.int32 and result.labels.shape == (len(tp),)
    # every vertex takes its nearest donor's label: check against a brute-force reference
    sample = np.arange(0, len(tp), 97)
    d = np.linalg.norm(tp[sample, None, :] - sp[None, :, :], axis=2)
    np.testing.assert_array_equal(result.labels[sample], sl[np.argmin(d, axis=1)])
    np.testing.assert_allclose(result.distance[sample], d.min(axis=1), rtol=1e-5)
    assert result.n_filled == 0 and result.n_islands_removed == 0
    assert np.mean(result.labels == truth) >= 0.99


def test_cleanup_labels_remeshed_copy(atlas_and_patient):
    sp, sl, tp, tf, truth = atlas_and_patient
    result = transfer_labels(sp, sl, tp, tf)
    assert np.mean(result.labels == truth) >= 0.99
    assert np.all(result.labels > 0)
    assert result.confidence.dtype == np.float32 and result.distance.dtype == np.float32
    assert result.confidence.min() >= 0.0 and result.confidence.max() <= 1.0
    assert np.mean(result.confidence) > 0.5
    # wrong vertices are less confident than right ones
    wrong = result.labels != truth
    if wrong.any():
        assert result.confidence[wrong].mean() < result.confidence[~wrong].mean()
    info = result.to_dict()
    assert info["n_vertices"] == len(tp) and info["n_unlabelled"] == 0


def test_k_nearest_vote(atlas_and_patient):
    sp, sl, tp, tf, truth = atlas_and_patient
    result = transfer_labels(sp, sl, tp, tf, params=TransferParams(k=5))
    assert np.mean(result.labels == truth) >= 0.99
    # a vote overrules a single wrong nearest donor
    donors = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1], [0.05, 0.05, 0.0]], float)
    labels = np.array([2, 1, 1, 1, 1])
    tri = np.array([[0.0, 0.0, 0.04], [1, 0, 0], [0, 1, 0]])
    faces = np.array([[0, 1, 2]])
    one = transfer_labels(donors, labels, tri, faces, params=TransferParams(k=1, cleanup=False))
    five = transfer_labels(donors, labels, tri, faces, params=TransferParams(k=5, cleanup=False))
    assert one.labels[0] == 2 and five.labels[0] == 1


def test_unlabelled_donors_are_ignored(atlas_and_patient):
    sp, sl, tp, tf, truth = atlas_and_patient
    sl = sl.copy()
    sl[::3] = 0
    result = transfer_labels(sp, sl, tp, tf)
    assert np.all(result.labels > 0)
    assert np.mean(result.labels == truth) >= 0.98
    empty = transfer_labels(sp, np.zeros_like(sl), tp, tf)
    assert np.all(empty.labels == 0) and empty.n_unlabelled == len(tp)


def test_fill_uncertain_region_over_graph(atlas_and_patient):
    sp, sl, tp, tf, truth = atlas_and_patient
    # the atlas lacks the front half of the mandible (label 2): those patient vertices are
    # far from every donor, so they are uncertain and filled from the rest of the mandible
    # (with the not-skull class off: with it, a region that large is "other", see below)
    mand = sl == 2
    y_cut = np.median(sp[mand, 1])
    drop = mand & (sp[:, 1] < y_cut)
    off = NotSkullParams(enabled=False)
    result = transfer_labels(sp[~drop], sl[~drop], tp, tf, params=TransferParams(not_skull=off))
    hole = (truth == 2) & (tp[:, 1] < y_cut - 5.0)
    assert result.n_uncertain > 0 and result.n_filled >= result.n_uncertain
    assert np.all(result.labels > 0) and result.n_other == 0
    assert np.mean(result.labels[hole] == 2) > 0.95
    # far from the atlas is not likely wrong: the filled hole, right, is not flagged uncertain
    assert np.mean(result.confidence[hole] >= ConfidenceParams().flag_below) > 0.9
    # without fill the uncertain vertices are reported as 0, never silently labelled
    nofill = transfer_labels(sp[~drop], sl[~drop], tp, tf, params=TransferParams(fill=False, not_skull=off))
    assert np.count_nonzero(nofill.labels == 0) == nofill.n_uncertain == nofill.n_unlabelled
    # plain FNN labels them anyway but still counts them
    plain = transfer_labels(sp[~drop], sl[~drop], tp, tf, params=TransferParams(cleanup=False, not_skull=off))
    assert plain.n_uncertain == result.n_uncertain and np.all(plain.labels > 0)
    # with the not-skull class on, the far part of the hole has no atlas counterpart:
    # "other" (0), not counted as unlabelled, confidence 1; the rest keeps its labels
    other = transfer_labels(sp[~drop], sl[~drop], tp, tf)
    assert other.n_other > 0 and other.n_unlabelled == 0
    assert np.all(other.labels[other.other] == 0) and np.all(other.labels[~other.other] > 0)
    assert np.all(other.confidence[other.other] == 1.0)
    assert np.all(other.distance[other.other] > other.cutoff / 2)
    assert np.mean(other.other[hole & (result.distance > 2 * result.cutoff)]) > 0.95
    assert other.to_dict()["n_other"] == other.n_other


def test_islands_removed(atlas_and_patient):
    sp, sl, tp, tf, truth = atlas_and_patient
    # plant a few wrong donors inside the frontal bone: FNN copies them as islands
    rng = np.random.default_rng(3)
    frontal = np.flatnonzero(sl == 1)
    bad = rng.choice(frontal, 15, replace=False)
    noisy = sl.copy()
    noisy[bad] = 4
    plain = transfer_labels(sp, noisy, tp, tf, params=TransferParams(cleanup=False))
    cleaned = transfer_labels(sp, noisy, tp, tf)
    frontal_t = truth == 1
    assert np.mean(plain.labels[frontal_t] == 1) < np.mean(cleaned.labels[frontal_t] == 1)
    assert cleaned.n_islands_removed >= 10
    assert np.mean(cleaned.labels == truth) >= 0.99
    # every label keeps at least its largest patch; islands off keeps the noise
    assert set(np.unique(cleaned.labels)) == set(np.unique(truth))
    off = transfer_labels(sp, noisy, tp, tf, params=TransferParams(min_island_size=-1))
    assert off.n_islands_removed == 0


def test_component_without_confident_vertex_takes_nearest_donor():
    # two separate triangles; the second is far from all donors
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [50, 0, 0], [51, 0, 0], [50, 1, 0]], float)
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    donors = np.array([[0.1, 0.1, 0.0], [45.0, 0.0, 0.0]])
    params = TransferParams(max_distance=2.0)
    result = transfer_labels(donors, np.array([3, 5]), pts, faces, params=params)
    np.testing.assert_array_equal(result.labels, [3, 3, 3, 5, 5, 5])
    # far from every donor but with one label around it: uncertain (filled), not flagged
    assert result.n_uncertain == 3 and np.all(result.confidence[3:] >= ConfidenceParams().flag_below)


def test_confidence_drops_at_label_boundaries(atlas_and_patient):
    sp, sl, tp, tf, truth = atlas_and_patient
    # split the frontal bone into left / right halves: a boundary inside one surface
    sl = np.where((sl == 1) & (sp[:, 0] > 0), 6, sl)
    truth = np.where((truth == 1) & (tp[:, 0] > 0), 6, truth)
    result = transfer_labels(sp, sl, tp, tf)
    assert np.mean(result.labels == truth) >= 0.99
    graph = adjacency(tf, len(tp)).tocoo()
    boundary = np.zeros(len(tp), dtype=bool)
    diff = result.labels[graph.row] != result.labels[graph.col]
    boundary[graph.row[diff]] = True
    assert boundary.sum() > 10
    assert result.confidence[boundary].mean() < 0.8 * result.confidence[~boundary].mean()


def test_input_validation():
    pts = np.zeros((3, 3))
    with pytest.raises(MeshValidationError):
        transfer_labels(pts, np.ones(2), pts, np.array([[0, 1, 2]]))
    with pytest.raises(MeshValidationError, match=r"target faces index vertices outside 0\.\.2"):
        transfer_labels(pts, np.ones(3), pts, np.array([[0, 1, 5]]))
    with pytest.raises(MeshValidationError, match=r"target faces must be an \(m, 3\) array"):
        transfer_labels(pts, np.ones(3), pts, np.array([[0, 1, 2, 0]]))
    with pytest.raises(MeshValidationError, match="target faces are not integer indices"):
        transfer_labels(pts, np.ones(3), pts, np.array([[0, 1, 2.5]]))
    with pytest.raises(ConfigError, match="k must be"):
        TransferParams(k=0)


def _sections():
    from atlasseg.core.labels.transfer import AbsentParams, CutoffParams, InnerParams

    return [
        (TransferParams, "transfer "),
        (CutoffParams, "transfer cutoff."),
        (InnerParams, "transfer inner."),
        (AbsentParams, "transfer absent."),
    ]


@pytest.mark.parametrize("cls, prefix", _sections(), ids=lambda v: getattr(v, "__name__", v))
def test_every_numeric_option_has_a_finite_range_that_is_checked(cls, prefix):
    """The ranges live in the metadata: each bound passes, just past it is a ConfigError of
    the form "<section><key> must be ..., got ..."; so do NaN and a bool."""
    from dataclasses import fields

    from atlasseg.core.fields import field_meta

    numeric = [f for f in fields(cls) if f.type in ("int", "float", "float | None")]
    assert numeric
    for f in numeric:
        lo, hi = field_meta(cls)[f.name]["range"]
        assert np.isfinite(lo) and np.isfinite(hi) and lo < hi, f.name
        assert getattr(cls(**{f.name: lo}), f.name) == lo and getattr(cls(**{f.name: hi}), f.name) == hi
        step = 1 if f.type == "int" else max(1e-9, 1e-6 * abs(hi - lo))
        for bad in (lo - step, hi + step, float("nan"), True):
            with pytest.raises(ConfigError) as info:
                cls(**{f.name: bad})
            assert str(info.value).startswith(f"{prefix}{f.name} must be "), str(info.value)
            assert str(info.value).endswith(f", got {bad!r}")


def test_transfer_options_keep_their_import_path_and_one_home():
    import atlasseg.core.labels.transfer as transfer
    import atlasseg.core.labels.transfer_params as home

    for name in ("TransferParams", "CutoffParams", "InnerParams", "AbsentParams"):
        assert getattr(transfer, name) is getattr(home, name)
    with pytest.raises(ConfigError, match="transfer exclude_labels must be a list"):
        TransferParams(exclude_labels="mandible")
    assert TransferParams(max_distance=None).max_distance is None


@pytest.mark.slow
def test_one_shared_donor_search_gives_the_same_transfer_and_coverage():
    from atlasseg.core.bundled import default_atlas
    from atlasseg.core.geometry import vertex_normals
    from atlasseg.core.io import read_mesh
    from atlasseg.core.labels.transfer import donor_query, label_coverage, nearest_labels
    from atlasseg.core.runs.pipeline import nearest_labels as reexported

    assert reexported is nearest_labels
    atlas = read_mesh(default_atlas())
    rng = np.random.default_rng(3)
    src = atlas.points + rng.normal(scale=0.5, size=atlas.points.shape)
    lab = atlas.labels.copy()
    lab[::50] = 0  # unlabelled vertices are never donors
    tgt, faces = atlas.points, atlas.faces
    near = donor_query(src, lab, tgt)
    dist, donor = near
    assert dist.shape == (len(tgt),) and np.all(lab[donor] > 0)
    np.testing.assert_array_equal(lab[donor], nearest_labels(src, lab, tgt))
    np.testing.assert_allclose(dist, np.linalg.norm(tgt - src[donor], axis=1))
    a = transfer_labels(src, lab, tgt, faces)
    b = transfer_labels(src, lab, tgt, faces, nearest=near)
    np.testing.assert_array_equal(a.labels, b.labels)
    np.testing.assert_array_equal(a.confidence, b.confidence)
    np.testing.assert_array_equal(a.distance, b.distance)
    assert (a.n_uncertain, a.n_filled) == (b.n_uncertain, b.n_filled)
    # with a label excluded the shared search is not step 1's, and is not used
    gone = int(lab.max())
    c = transfer_labels(src, lab, tgt, faces, exclude=(gone,), nearest=near)
    assert not np.any(c.labels == gone) and np.any(a.labels == gone)
    an, pn = vertex_normals(src, faces), vertex_normals(tgt, faces)
    cov = label_coverage(src, lab, an, tgt, faces, pn, atlas_faces=faces)
    assert cov == label_coverage(src, lab, an, tgt, faces, pn, atlas_faces=faces, nearest=near)
    assert min(cov.values()) > 0.5


@pytest.mark.slow
def test_a_given_graph_is_used_and_a_wrong_one_refused(small_atlas):
    import scipy.sparse as sp

    from atlasseg.core.errors import MeshValidationError
    from atlasseg.core.labels.transfer import patient_graph, transfer_labels

    a = small_atlas
    plain = transfer_labels(a.points, a.labels, a.points + 0.1, a.faces)
    given = transfer_labels(a.points, a.labels, a.points + 0.1, a.faces, graph=patient_graph(a.faces, a.n_points))
    np.testing.assert_array_equal(plain.labels, given.labels)
    np.testing.assert_array_equal(plain.confidence, given.confidence)
    with pytest.raises(MeshValidationError, match="vertex graph is 3x3"):
        transfer_labels(a.points, a.labels, a.points, a.faces, graph=sp.csr_matrix((3, 3)))


def test_confidence_margin_flags_the_boundary():
    """A vertex whose nearest donor of another label is barely farther than its own is
    flagged (confidence below confidence.flag_below); one deep inside its label is not."""
    rng = np.random.default_rng(5)
    grid = np.stack(np.meshgrid(np.arange(40.0), np.arange(40.0), indexing="ij"), -1).reshape(-1, 2)
    src = np.column_stack([grid, np.zeros(len(grid))])
    lab = np.where(src[:, 0] < 19.5, 1, 2).astype(np.int32)
    tgt = src + np.column_stack([rng.uniform(-0.49, 0.49, (len(src), 2)), np.full(len(src), 0.25)])
    n = 40
    idx = np.arange(n * n).reshape(n, n)
    faces = np.concatenate(
        [
            np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()], 1),
            np.stack([idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1),
        ]
    )
    r = transfer_labels(src, lab, tgt, faces)
    flag = r.confidence < ConfidenceParams().flag_below
    gap = np.abs(tgt[:, 0] - 19.5)
    edge = gap < 0.1
    assert edge.sum() >= 3 and flag[edge].all()  # on the boundary: a residual's shift changes the label
    assert not flag[(gap > 3) & (tgt[:, 0] > 1) & (tgt[:, 0] < 38) & (tgt[:, 1] > 1) & (tgt[:, 1] < 38)].any()
    # without the margin term the boundary is confident wherever the neighbours agree
    plain = transfer_labels(src, lab, tgt, faces, params=TransferParams(confidence=ConfidenceParams(margin_factor=0.0)))
    assert np.all(plain.confidence >= r.confidence - 1e-6)
    assert (plain.confidence[edge] >= ConfidenceParams().flag_below).any()


@pytest.mark.slow
def test_uncertain_flag_is_calibrated_on_a_validation_case():
    """issue 21.3: the flagged vertices are <= 8 % of the surface and hold >= 60 % of the
    wrong labels (validate seed 0: 5.1 % and 62 %)."""
    from atlasseg.core.bundled import default_atlas
    from atlasseg.core.io import read_mesh
    from atlasseg.core.runs.pipeline import segment
    from atlasseg.core.runs.validate import CaseSpec, flag_capture, make_case

    atlas = read_mesh(default_atlas())
    case = make_case(atlas, CaseSpec(seed=0))
    figures = flag_capture(segment(atlas, case.patient), case.truth)
    assert figures["flagged"] <= 0.08 and figures["capture"] >= 0.60


def _two_label_sheet(n: int = 40):
    """An ``n`` x ``n`` grid sheet in z = 0 labelled 1 left of x = 19.5 and 2 right of it, and
    its triangles: (points (n*n, 3), labels (n*n,), faces (m, 3))."""
    grid = np.stack(np.meshgrid(np.arange(float(n)), np.arange(float(n)), indexing="ij"), -1).reshape(-1, 2)
    src = np.column_stack([grid, np.zeros(len(grid))])
    lab = np.where(src[:, 0] < 19.5, 1, 2).astype(np.int32)
    idx = np.arange(n * n).reshape(n, n)
    faces = np.concatenate(
        [
            np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel()], 1),
            np.stack([idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1),
        ]
    )
    return src, lab, faces


def test_shape_difference_is_not_flagged_noise_widens_the_band():
    """issue 21.3: the flag means "likely wrong". A patient that lies a smooth 3 atlas
    spacings off the atlas (real anatomy unlike it) has right labels and keeps the band of a
    close fit, in any units; scatter about the atlas (noise, which moves labels along the
    surface) widens the band."""
    rng = np.random.default_rng(7)
    src, lab, faces = _two_label_sheet()
    normals = np.tile([0.0, 0.0, 1.0], (len(src), 1))
    jitter = np.column_stack([rng.uniform(-0.3, 0.3, (len(src), 2)), np.zeros(len(src))])
    close = src + jitter + [0.0, 0.0, 0.1]
    bump = 3.0 * np.exp(-(((src[:, 1] - 20.0) / 12.0) ** 2))  # smooth, up to 3 spacings off
    shaped = close + np.column_stack([np.zeros((len(src), 2)), bump])
    flag = ConfidenceParams().flag_below
    gap = np.abs(close[:, 0] - 19.5)
    inside = (gap > 2) & (close[:, 1] > 1) & (close[:, 1] < 38) & (close[:, 0] > 1) & (close[:, 0] < 38)

    def flagged(points, scale=1.0):
        r = transfer_labels(src * scale, lab, points * scale, faces, source_normals=normals)
        return r.confidence < flag

    near, far = flagged(close), flagged(shaped)
    assert near[gap < 0.2].all() and far[gap < 0.2].all()  # the boundary itself, both
    assert not near[inside].any() and not far[inside].any()
    assert far.sum() <= near.sum() + 5  # the bump adds (almost) no flags
    np.testing.assert_array_equal(flagged(shaped, scale=25.4), far)  # units do not matter
    noisy = shaped + np.column_stack([np.zeros((len(src), 2)), rng.normal(0.0, 0.5, len(src))])
    assert flagged(noisy).sum() > 1.5 * far.sum()


@pytest.mark.slow
def test_uncertain_flag_is_rare_on_a_right_fit_of_a_real_skull(sample_segmented):
    """issue 21.3: on the bundled sample patient (a real skull of another person, in its own
    units and pose; a right fit) at most 3 % of the surface is flagged uncertain (2.0 %; the
    margin over the residual flagged 8.9 %, mostly where the skull differs from the atlas)."""
    result = sample_segmented
    assert not result.rigid.failed
    flagged = result.mesh.point_data["confidence"] < result.params.transfer.confidence.flag_below
    assert flagged.mean() <= 0.03, flagged.mean()
