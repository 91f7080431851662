"""The rigid stage on CT-like surfaces: structures in one mesh only are no reason to fail,
a wrong pose always is.

The surfaces come from the bundled atlas with what a CT bone surface carries besides the
outer cortex (tests/ct_like.py: an inner cortex, specks, ossicles, a vertebra, the table,
streaks), at random poses and scales, and from the mouse micro-CT scans when
../shared/data/mouse-ct is present.
"""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.registration.rigid import (
    RigidParams,
    RigidSearch,
    assess_pose,
    matching_vertices,
    quaternion_to_matrix,
    register_rigid,
    similarity_from_correspondences,
)
from tests import ct_like


@pytest.fixture(scope="module")
def atlas():
    return ct_like.atlas_surface()


def rotation_error_deg(Ra, Rb) -> float:
    c = (np.trace(Ra @ Rb.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def ct_case(atlas, seed: int, extras=ct_like.EXTRAS, deform: float = 0.04):
    """(target points, target faces, R, t, s) of the atlas bent smoothly, with CT extras,
    at a random pose and a scale of 0.7-1.4, plus 0.2% noise; (R, t, s) is the similarity
    that best maps the atlas onto its bent copy, then the pose."""
    from atlasseg.core.runs.validate import smooth_deformation

    points, faces = atlas
    rng = np.random.default_rng(7100 + seed)
    bend = smooth_deformation(points, deform, seed)
    bent = bend(points)
    R_d, t_d, s_d = similarity_from_correspondences(points, bent, with_scale=True)
    body, body_faces = ct_like.ct_like(bent, faces, rng, extras)
    R = quaternion_to_matrix(rng.normal(size=4))
    s = float(rng.uniform(0.7, 1.4))
    t = rng.normal(0.0, 100.0, 3)
    target = ct_like.moved(body, R, t, s)
    target += rng.normal(0.0, 0.002 * np.linalg.norm(np.ptp(target, axis=0)), target.shape)
    return target, body_faces, R @ R_d, s * R @ t_d + t, s * s_d


def pose_matrix(R, t, s) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = t
    return M


# wrong poses, applied to the atlas before the true pose, about its centroid (atlas axes:
# x left-right, y front-back, z up). A mirror across the mid-sagittal plane (x) is left
# out: a skull is nearly symmetric, so that pose fits about as well as the right one.
WRONG = {
    "flipped 180 about x (upside down, facing back)": np.diag([1.0, -1.0, -1.0]),
    "flipped 180 about y (upside down)": np.diag([-1.0, 1.0, -1.0]),
    "turned 180 about z (facing back)": np.diag([-1.0, -1.0, 1.0]),
    "mirrored front to back": np.diag([1.0, -1.0, 1.0]),
    "mirrored top to bottom": np.diag([1.0, 1.0, -1.0]),
    "90 deg about x": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    "90 deg about y": np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]),
    "90 deg about z": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),
}


def about_centroid(G: np.ndarray, points: np.ndarray) -> np.ndarray:
    c = points.mean(axis=0)
    W = np.eye(4)
    W[:3, :3] = G
    W[:3, 3] = c - G @ c
    return W


# ---------------------------------------------------------------------------------------
# the right pose is found and never flagged
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "seed, extras",
    [
        (0, ct_like.EXTRAS),
        (1, ct_like.EXTRAS),
        (2, ("shell", "specks", "slab")),
        (3, ("specks", "ossicles", "vertebra", "streaks")),
    ],
)
@pytest.mark.slow
def test_right_pose_is_not_flagged(atlas, seed, extras):
    points, faces = atlas
    target, target_faces, R, t, s = ct_case(atlas, seed, extras)
    res = register_rigid(points, target, source_faces=faces, target_faces=target_faces)
    assert not res.failed, res.message
    assert rotation_error_deg(res.rotation, R) < 2.0
    assert abs(res.scale / s - 1.0) < 0.03
    assert not res.extra["explored"], "the principal-axis start should have been accepted"
    # the check itself agrees, on the true pose too
    assert assess_pose(points, target, pose_matrix(R, t, s), source_faces=faces, target_faces=target_faces) == ""


@pytest.mark.slow
def test_right_pose_with_an_inner_cortex_in_both(atlas):
    """Two CT surfaces (both with an inner cortex, the target with specks and a table)."""
    points, faces = atlas
    rng = np.random.default_rng(5)
    src, src_faces = ct_like.ct_like(points, faces, rng, ("shell", "specks"))
    target, target_faces, R, _t, s = ct_case(atlas, 4, ("shell", "specks", "slab"))
    res = register_rigid(src, target, source_faces=src_faces, target_faces=target_faces)
    assert not res.failed, res.message
    assert rotation_error_deg(res.rotation, R) < 2.0
    assert abs(res.scale / s - 1.0) < 0.03


# ---------------------------------------------------------------------------------------
# a wrong pose is always flagged
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1])
def test_wrong_poses_are_flagged(atlas, seed):
    points, faces = atlas
    target, target_faces, R, t, s = ct_case(atlas, seed)
    right = pose_matrix(R, t, s)
    poses = np.stack([right] + [right @ about_centroid(G, points) for G in WRONG.values()])
    reasons = assess_pose(points, target, poses, source_faces=faces, target_faces=target_faces)
    assert reasons[0] == ""
    for name, why in zip(WRONG, reasons[1:]):
        assert why, f"{name}: not flagged"
        assert "lie near the other surface" in why


@pytest.mark.slow
@pytest.mark.parametrize("name", [k for k in WRONG if "mirrored" not in k])
def test_wrong_local_minimum_is_flagged(atlas, name):
    """ICP started in a wrong basin (no global search) either finds its way to the right
    pose or is reported failed."""
    points, faces = atlas
    target, target_faces, R, t, s = ct_case(atlas, 1)
    W = pose_matrix(R, t, s) @ about_centroid(WRONG[name], points)
    start = points @ W[:3, :3].T + W[:3, 3]
    res = register_rigid(
        start,
        target,
        params=RigidParams(global_init=False),
        source_faces=faces,
        target_faces=target_faces,
    )
    total = res.rotation @ W[:3, :3] / np.cbrt(np.linalg.det(W[:3, :3]))
    if rotation_error_deg(total, R) > 10.0:
        assert res.failed, f"{name}: a wrong pose passed: {res.message}"
    else:
        assert not res.failed, res.message


@pytest.mark.slow
def test_point_clouds_without_faces(atlas):
    """Without faces the check uses principal-component normals: the same verdicts."""
    points, _ = atlas
    rng = np.random.default_rng(3)
    src = points[rng.choice(len(points), 15000, replace=False)]
    target, _, R, t, s = ct_case(atlas, 2, ("specks", "ossicles"))
    res = register_rigid(src, target[rng.choice(len(target), 25000, replace=False)])
    assert not res.failed, res.message
    assert rotation_error_deg(res.rotation, R) < 2.0
    right = pose_matrix(R, t, s)
    assert assess_pose(src, target, right) == ""
    for name in ("turned 180 about z (facing back)", "mirrored top to bottom", "90 deg about x"):
        assert assess_pose(src, target, right @ about_centroid(WRONG[name], src)), name


@pytest.mark.slow
def test_sphere_against_rod_is_flagged():
    """Shapes that no pose can match fail the check (no faces: principal-component normals)."""
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(2000, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    rod = np.c_[rng.uniform(-10, 10, 2000), rng.normal(0, 0.05, (2000, 2))]
    params = RigidParams(n_samples=500, search=RigidSearch(spread_rotations=12))
    res = register_rigid(sphere, rod, params=params)
    assert res.failed and res.message.startswith("failed:")


# ---------------------------------------------------------------------------------------
# specks
# ---------------------------------------------------------------------------------------
def test_specks_are_left_out_of_the_matching(atlas):
    points, faces = atlas
    rng = np.random.default_rng(1)
    body, body_faces = ct_like.ct_like(points, faces, rng, ("specks", "vertebra"))
    keep = matching_vertices(body, body_faces, RigidParams().trim.speck_fraction)
    n_specks = 300 * 20  # ct_like.specks: 300 blobs of 20 vertices
    n_ring = 48 * 12
    assert keep[: len(points)].mean() > 0.999  # the skull (its 5 loose vertices aside)
    assert not keep[len(points) : len(points) + n_specks].any()
    assert keep[len(points) + n_specks :].sum() == n_ring  # the vertebra is big enough
    assert matching_vertices(body, None, 0.002).all()  # without faces: everything
    assert matching_vertices(body, body_faces, 0.0).all()
    res = register_rigid(
        points,
        body,
        source_faces=faces,
        target_faces=body_faces,
        params=RigidParams(n_candidates=4),
    )
    kept_atlas = int(matching_vertices(points, faces, 0.002).sum())
    assert res.extra["matched_points"] == [kept_atlas, int(keep.sum())]
    assert not res.failed, res.message
    assert rotation_error_deg(res.rotation, np.eye(3)) < 0.5


# ---------------------------------------------------------------------------------------
# the mouse micro-CT scans
# ---------------------------------------------------------------------------------------
@pytest.mark.slow
@pytest.mark.shared_data("mouse-ct")
def test_mouse_pair_is_not_flagged():
    """A_J onto DBA_2J, bone surfaces at threshold 40 (outer and inner cortex, ossicles,
    hundreds of specks): a right pose, not flagged, found without the fallback search."""
    src, src_faces = ct_like.mouse_surface("A_J")
    tgt, tgt_faces = ct_like.mouse_surface("DBA_2J")
    res = register_rigid(src, tgt, source_faces=src_faces, target_faces=tgt_faces)
    assert not res.failed, res.message
    assert not res.extra["explored"]
    err = np.linalg.norm(res.apply(ct_like.mouse_landmarks("A_J")) - ct_like.mouse_landmarks("DBA_2J"), axis=1)
    assert err.mean() < 0.6  # mm; 0.41 measured (rigid only; ALPACA's full run: 0.41)
    # turned around, the same surfaces are flagged
    wrong = res.matrix @ about_centroid(np.diag([-1.0, -1.0, 1.0]), src)
    assert assess_pose(src, tgt, wrong, source_faces=src_faces, target_faces=tgt_faces)
