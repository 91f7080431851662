"""Tests of atlasseg.core.registration.rigid: closed form, quaternions, robust ICP on real skull data."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from atlasseg.core.errors import AtlassegError, ConfigError, RegistrationError
from atlasseg.core.progress import Progress
from atlasseg.core.registration.rigid import (
    RigidCheck,
    RigidParams,
    RigidResult,
    RigidSearch,
    RigidTrim,
    iter_register_rigid,
    matrix_to_quaternion,
    quaternion_to_matrix,
    register_rigid,
    similarity_from_correspondences,
)


# ---------------------------------------------------------------------------------------
# fixtures and helpers
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def skull():
    """(points, is_mandible): ~11k vertices of the bundled atlas's cranium bones and mandible
    (a real skull, mm)."""
    from tests.helpers import skull_points

    return skull_points(fraction=0.2)


@pytest.fixture(scope="module")
def yahoo_skull(sample_skull):
    """~8k vertices of the second skull (arbitrary units and pose): the sample patient in
    resources/, bit-identical to the Yahoo skull's skull.obj, sampled as before (seed 3)."""
    return sample_skull


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform on SO(3) (normalised Gaussian quaternion)."""
    return quaternion_to_matrix(rng.normal(size=4))


def random_similarity(rng, points, *, scale_range=(0.5, 2.0)):
    R = random_rotation(rng)
    s = float(np.exp(rng.uniform(np.log(scale_range[0]), np.log(scale_range[1]))))
    t = rng.normal(0.0, 1.0, 3) * np.ptp(points, axis=0).max()
    return R, t, s


def diagonal(points) -> float:
    return float(np.linalg.norm(np.ptp(points, axis=0)))


def rotation_error_deg(Ra, Rb) -> float:
    c = (np.trace(Ra @ Rb.T) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def check_pose(res: RigidResult, R, t, s, source, *, rot_deg=0.5, scale_rel=0.005, pos_rel=0.005):
    """Rotation, scale and mapped-position errors within tolerance (positions relative to the
    target's diagonal)."""
    assert np.linalg.det(res.rotation) == pytest.approx(1.0, abs=1e-9)
    assert rotation_error_deg(res.rotation, R) < rot_deg
    assert abs(res.scale / s - 1.0) < scale_rel
    truth = s * source @ R.T + t
    err = np.sqrt(((res.apply(source) - truth) ** 2).sum(axis=1).mean())
    assert err < pos_rel * diagonal(truth)


# ---------------------------------------------------------------------------------------
# quaternions and the closed form
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(5))
def test_quaternion_round_trip(seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quaternion_to_matrix(q)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
        q2 = matrix_to_quaternion(R)
        assert q2[0] >= 0
        assert np.linalg.norm(q2) == pytest.approx(1.0)
        assert np.allclose(q2, q * np.sign(q[0]), atol=1e-9)
        assert np.allclose(quaternion_to_matrix(q2), R, atol=1e-12)


def test_quaternion_special_cases():
    assert np.allclose(quaternion_to_matrix([2.0, 0, 0, 0]), np.eye(3))  # normalised first
    # 180 degrees about x: scalar part 0
    R = np.diag([1.0, -1.0, -1.0])
    q = matrix_to_quaternion(R)
    assert np.allclose(np.abs(q), [0, 1, 0, 0])
    with pytest.raises(RegistrationError):
        matrix_to_quaternion(np.diag([1.0, 1.0, -1.0]))  # a reflection
    with pytest.raises(RegistrationError):
        quaternion_to_matrix([0, 0, 0, 0])


@pytest.mark.parametrize("with_scale", [True, False])
@pytest.mark.parametrize("seed", range(3))
def test_similarity_exact(seed, with_scale):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(50, 3))
    R = random_rotation(rng)
    s = 1.7 if with_scale else 1.0
    t = rng.normal(size=3) * 10
    dst = s * src @ R.T + t
    R2, t2, s2 = similarity_from_correspondences(src, dst, with_scale=with_scale)
    assert np.allclose(R2, R, atol=1e-9)
    assert np.allclose(t2, t, atol=1e-8)
    assert s2 == pytest.approx(s, rel=1e-9)
    # weights: outliers with zero weight do not matter
    dst_bad = dst.copy()
    dst_bad[:5] += 100.0
    w = np.ones(len(src))
    w[:5] = 0.0
    R3, _, s3 = similarity_from_correspondences(src, dst_bad, w, with_scale=with_scale)
    assert np.allclose(R3, R, atol=1e-9) and s3 == pytest.approx(s, rel=1e-9)


def test_similarity_never_reflects():
    """A mirrored point set is best fitted by a reflection; the closed form gives a rotation."""
    rng = np.random.default_rng(0)
    src = rng.normal(size=(100, 3)) * [3.0, 2.0, 1.0]
    dst = src * [-1.0, 1.0, 1.0]
    R, _, s = similarity_from_correspondences(src, dst, with_scale=True)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    assert s > 0


def test_similarity_bad_input():
    with pytest.raises(RegistrationError):
        similarity_from_correspondences(np.zeros((5, 3)), np.zeros((4, 3)), with_scale=False)
    with pytest.raises(RegistrationError):
        similarity_from_correspondences(np.zeros((5, 3)), np.zeros((5, 3)), with_scale=True)
    with pytest.raises(RegistrationError):
        similarity_from_correspondences(np.eye(3), np.eye(3), weights=[-1.0, 1.0, 1.0], with_scale=False)


# ---------------------------------------------------------------------------------------
# ICP on real skulls
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_recovers_random_similarity(skull, seed):
    """Any rotation, scale 0.5-2x, 0.2% noise: the pose is found from the global start."""
    points, _ = skull
    rng = np.random.default_rng(1000 + seed)
    R, t, s = random_similarity(rng, points)
    # target: other vertices of the same bones, moved, with noise
    target = s * points @ R.T + t
    target = target + rng.normal(0.0, 0.002 * diagonal(target), target.shape)
    res = register_rigid(points, target, params=RigidParams(scale=True, seed=seed))
    assert not res.failed, res.message
    check_pose(res, R, t, s, points)
    assert np.allclose(res.matrix[:3, :3], res.scale * res.rotation)
    assert np.allclose(res.matrix[3], [0, 0, 0, 1])


@pytest.mark.parametrize("seed", range(2))
def test_recovers_pose_on_second_skull(yahoo_skull, seed):
    rng = np.random.default_rng(2000 + seed)
    R, t, s = random_similarity(rng, yahoo_skull)
    target = s * yahoo_skull @ R.T + t
    target = target + rng.normal(0.0, 0.002 * diagonal(target), target.shape)
    res = register_rigid(yahoo_skull, target)
    assert not res.failed, res.message
    check_pose(res, R, t, s, yahoo_skull)


def test_scale_false_keeps_scale_one(skull):
    points, _ = skull
    rng = np.random.default_rng(5)
    R, t, _ = random_similarity(rng, points)
    target = 1.02 * points @ R.T + t  # slightly scaled: a rigid fit must still say scale 1
    res = register_rigid(points, target, params=RigidParams(scale=False))
    assert res.scale == 1.0
    assert np.linalg.det(res.rotation) == pytest.approx(1.0, abs=1e-9)
    assert np.allclose(res.matrix[:3, :3], res.rotation)
    assert rotation_error_deg(res.rotation, R) < 0.5


@pytest.mark.slow
def test_scale_auto_falls_back_to_one(skull):
    points, _ = skull
    rng = np.random.default_rng(6)
    R, t, _ = random_similarity(rng, points)
    target = points @ R.T + t + rng.normal(0.0, 0.002 * diagonal(points), points.shape)
    res = register_rigid(points, target, params=RigidParams(scale="auto"))
    assert res.scale == 1.0
    check_pose(res, R, t, 1.0, points)
    res2 = register_rigid(points, 1.5 * target, params=RigidParams(scale="auto"))
    assert res2.scale == pytest.approx(1.5, rel=0.005)


@pytest.mark.slow
@pytest.mark.parametrize("direction", ["full_to_partial", "partial_to_full"])
@pytest.mark.parametrize("seed", range(2))
def test_partial_overlap_without_mandible(skull, direction, seed):
    """One cloud lacks the mandible; the other is the whole skull."""
    points, is_mandible = skull
    rng = np.random.default_rng(3000 + seed)
    R, t, s = random_similarity(rng, points)
    cranium = points[~is_mandible]
    if direction == "full_to_partial":
        source, target0 = points, cranium
    else:
        source, target0 = cranium, points
    target = s * target0 @ R.T + t
    target = target + rng.normal(0.0, 0.002 * diagonal(target), target.shape)
    res = register_rigid(source, target, params=RigidParams(scale=True, seed=seed))
    assert not res.failed, res.message
    check_pose(res, R, t, s, source)


@pytest.mark.parametrize("direction", ["full_to_partial", "partial_to_full"])
def test_partial_overlap_cropped_top(skull, direction):
    """One cloud is the skull with everything above a z level cut away."""
    points, _ = skull
    rng = np.random.default_rng(4000)
    R, t, s = random_similarity(rng, points)
    z = points[:, 2]
    cropped = points[z < np.quantile(z, 0.8)]
    source, target0 = (points, cropped) if direction == "full_to_partial" else (cropped, points)
    target = s * target0 @ R.T + t
    target = target + rng.normal(0.0, 0.002 * diagonal(target), target.shape)
    res = register_rigid(source, target, params=RigidParams(scale=True))
    assert not res.failed, res.message
    check_pose(res, R, t, s, source)


@pytest.fixture(scope="module")
def atlas_points(default_atlas_path):
    """The bundled atlas's vertices (bones only, mm, +z superior)."""
    from atlasseg.core.io import read_mesh

    return read_mesh(default_atlas_path).points


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(2))
def test_deep_crop_of_the_top(atlas_points, seed):
    """The target is 40% of the atlas's height short (the top cropped away), at any rotation
    and a scale of 0.7-1.4x. The cropped part's RMS radius biases the scale pre-estimate,
    and matching the whole atlas into the part once shrank it into a flipped pose."""
    from atlasseg.core.runs.validate import smooth_deformation

    rng = np.random.default_rng(6000 + seed)
    source = atlas_points[rng.choice(len(atlas_points), 20000, replace=False)]
    part = atlas_points[rng.choice(len(atlas_points), 20000, replace=False)]
    part = part[part[:, 2] <= np.quantile(atlas_points[:, 2], 0.6)]
    R, t, _ = random_similarity(rng, atlas_points)
    s = float(rng.uniform(0.7, 1.4))
    target = s * part @ R.T + t
    target = target + rng.normal(0.0, 0.002 * diagonal(target), target.shape)
    res = register_rigid(source, target, params=RigidParams(scale=True))
    assert not res.failed, res.message
    check_pose(res, R, t, s, source, rot_deg=0.5, scale_rel=0.005)
    # a smooth deformation (as in core.validate): within reach of the best similarity
    bend = smooth_deformation(atlas_points, 0.06, seed)
    R_d, _t_d, s_d = similarity_from_correspondences(part, bend(part), with_scale=True)
    target = s * bend(part) @ R.T + t
    target = target + rng.normal(0.0, 0.002 * diagonal(target), target.shape)
    res = register_rigid(source, target, params=RigidParams(scale=True))
    assert not res.failed, res.message
    assert rotation_error_deg(res.rotation, R @ R_d) < 2.0
    assert abs(res.scale / (s * s_d) - 1.0) < 0.02


@pytest.mark.slow
def test_coarse_batch_matches_only_the_starts_still_moving(skull, monkeypatch):
    """The short runs from many starts at once: a start that has converged is not matched
    again, and each start ends where its own run alone ends (the batch is only bookkeeping)."""
    from atlasseg.core.registration.rigid.icp import Problem, prepare

    points, _ = skull
    rng = np.random.default_rng(21)
    R, t, s = random_similarity(rng, points)
    prob, _ = prepare(points, s * points @ R.T + t, RigidParams(scale=True))
    # the true pose converges at once; turned starts take longer
    starts = [prob.start(random_rotation(rng), f) for f in (1.0, 1.2) for _ in range(3)]
    true = prob.start(R, 1.0)
    true.t, true.s = t, s
    starts.insert(0, true)
    sizes = []
    match = Problem._match_batch
    monkeypatch.setattr(Problem, "_match_batch", lambda self, R_, *a: (sizes.append(len(R_)), match(self, R_, *a))[1])
    batch = prob.coarse_batch(starts, 10)
    assert sizes[0] == len(starts) and sizes[-1] < sizes[0], sizes
    assert batch[0].converged and batch[0].iterations < 10
    assert rotation_error_deg(batch[0].R, R) < 0.5
    for st, alone in zip(batch, (prob.coarse_batch([start], 10)[0] for start in starts)):
        np.testing.assert_allclose(st.R, alone.R, atol=1e-9)
        np.testing.assert_allclose(st.t, alone.t, atol=1e-9 * np.abs(t).max())
        assert st.iterations == alone.iterations and st.converged == alone.converged
        assert st.score == pytest.approx(alone.score, rel=1e-9)


# ---------------------------------------------------------------------------------------
# generator, record, determinism
# ---------------------------------------------------------------------------------------
def test_generator_progress_and_result(skull):
    points, _ = skull
    rng = np.random.default_rng(8)
    R, t, s = random_similarity(rng, points)
    target = s * points @ R.T + t
    gen = iter_register_rigid(points, target, params=RigidParams(n_candidates=4))
    events = []
    while True:
        try:
            events.append(next(gen))
        except StopIteration as stop:
            res = stop.value
            break
    assert isinstance(res, RigidResult)
    assert events and all(isinstance(e, Progress) and e.stage == "rigid" for e in events)
    fractions = [e.fraction for e in events]
    assert fractions == sorted(fractions)
    assert fractions[0] == 0.0 and fractions[-1] == 1.0
    assert all(0.0 <= f <= 1.0 for f in fractions)
    # the blocking wrapper gives the same, and so does a rerun with the same seed
    again = register_rigid(points, target, params=RigidParams(n_candidates=4))
    assert np.array_equal(again.matrix, res.matrix)
    assert again.rms == res.rms and again.iterations == res.iterations
    # the record
    d = res.to_dict()
    json.dumps(d)
    assert np.allclose(d["matrix"], res.matrix)
    assert d["quaternion"][0] >= 0
    assert np.allclose(quaternion_to_matrix(res.quaternion), res.rotation)
    assert np.allclose(res.apply(points), points @ res.matrix[:3, :3].T + res.matrix[:3, 3])
    assert "RigidResult(" in repr(res)


def test_generator_can_be_closed(skull):
    points, _ = skull
    gen = iter_register_rigid(points, points + 1.0)
    first, second = next(gen), next(gen)
    assert 0.0 <= first.fraction <= second.fraction < 1.0
    gen.close()  # cancelling between steps must not raise ...
    with pytest.raises(StopIteration):  # ... and leaves the generator finished
        next(gen)


def test_without_global_init_small_motion(skull):
    points, _ = skull
    rng = np.random.default_rng(9)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = np.radians(10.0)
    R = quaternion_to_matrix(np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis])
    t = np.array([5.0, -3.0, 2.0])
    target = points @ R.T + t
    res = register_rigid(points, target, params=RigidParams(global_init=False, scale=False))
    assert res.converged
    check_pose(res, R, t, 1.0, points)


# ---------------------------------------------------------------------------------------
# bad input, impossible fits
# ---------------------------------------------------------------------------------------
def _good(n=100, seed=0):
    return np.random.default_rng(seed).normal(size=(n, 3))


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.full((10, 3), np.nan), "NaN"),
        (np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), "needs >= 4"),
        (np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 3.0]), "collinear"),
        (np.ones((20, 3)), "coincide"),
        (np.zeros((20, 2)), r"\(n, 3\)"),
        ([["a", "b", "c"]] * 5, "numeric"),
    ],
)
@pytest.mark.parametrize("which", ["source", "target"])
def test_bad_input_raises(bad, match, which):
    args = (bad, _good()) if which == "source" else (_good(), bad)
    with pytest.raises(RegistrationError, match=match) as info:
        register_rigid(*args)
    assert which in str(info.value)
    assert isinstance(info.value, AtlassegError)


def test_one_nan_point_is_reported():
    pts = _good()
    pts[17, 1] = np.inf
    with pytest.raises(RegistrationError, match="index 17"):
        register_rigid(pts, _good(seed=1))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"scale": "yes"},
        {"scale_bounds": (2.0, 5.0)},
        {"max_iterations": 0},
        {"trim_fraction": 0.0},
        {"trim_fraction": 1.5},
        {"max_distance": -1.0},
        {"n_candidates": 25},
        {"n_candidates": 0},
        {"n_samples": 3},
    ],
)
def test_bad_params_raise(kwargs):
    with pytest.raises(ConfigError):
        RigidParams(**kwargs)


def _numeric_fields(cls):
    return [f for f in dataclasses.fields(cls) if any(t in str(f.type) for t in ("int", "float")) and f.name != "scale"]


@pytest.mark.parametrize(
    ("cls", "section"),
    [
        (RigidParams, "rigid "),
        (RigidSearch, "rigid search."),
        (RigidTrim, "rigid trim."),
        (RigidCheck, "rigid check."),
    ],
)
def test_every_numeric_field_has_a_finite_range_that_is_checked(cls, section):
    # issue 20: every knob is bounded, and the bound in its metadata is the one enforced
    numeric = _numeric_fields(cls)
    assert numeric
    for f in numeric:
        lo, hi = f.metadata["range"]
        assert np.isfinite([lo, hi]).all() and lo < hi, f.name
        too_big = hi * 2 + 1
        bad = (too_big, too_big) if str(f.type).startswith("tuple") else too_big
        with pytest.raises(ConfigError, match=rf"^{section}{f.name}\b.* must be "):
            cls(**{f.name: bad})


def test_range_is_inclusive_and_whole_numbers_are_required():
    from atlasseg.core.registration.rigid.params import MAX_ITERATIONS

    assert RigidParams(max_iterations=MAX_ITERATIONS).max_iterations == MAX_ITERATIONS
    assert RigidParams(max_distance=None).max_distance is None  # optional: no limit
    with pytest.raises(ConfigError, match=r"rigid search.coarse_iterations must be a whole number"):
        RigidSearch(coarse_iterations=2.5)
    assert RigidSearch(part_scales=[1, 2]).part_scales == (1.0, 2.0)  # normalised to floats
    with pytest.raises(ConfigError, match="rigid scale_bounds"):
        RigidParams(scale_bounds=(0.5,))


def test_faces_out_of_range_are_a_registration_error(skull):
    points, _ = skull
    faces = np.array([[0, 1, len(points)]])
    with pytest.raises(RegistrationError, match="source faces index vertices outside"):
        register_rigid(points, points, source_faces=faces)
    with pytest.raises(RegistrationError, match=r"target faces must be an \(m, 3\) array"):
        register_rigid(points, points, target_faces=np.zeros((4, 2), dtype=int))


@pytest.mark.slow
def test_sphere_against_rod_fails():
    rng = np.random.default_rng(0)
    sphere = rng.normal(size=(500, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    rod = np.c_[rng.uniform(-10, 10, 500), rng.normal(0, 0.05, (500, 2))]
    res = register_rigid(sphere, rod, params=RigidParams(n_samples=200))
    assert res.failed
    assert res.message.startswith("failed:")
    assert np.linalg.det(res.rotation) == pytest.approx(1.0, abs=1e-9)


def test_tiny_max_distance_fails(skull):
    points, _ = skull
    rng = np.random.default_rng(11)
    R, t, s = random_similarity(rng, points)
    target = s * points @ R.T + t
    params = RigidParams(max_distance=1e-9 * diagonal(target), global_init=False, max_iterations=5)
    res = register_rigid(points, target, params=params)
    assert res.failed
    assert "correspondence" in res.message


@pytest.mark.slow
def test_cross_subject_fit_is_pose_independent(skull, yahoo_skull):
    """Atlas (bodyparts3d, mm) onto another person's skull (other units, other pose): there
    is no ground truth, but moving the target must move the fitted pose with it."""
    points, _ = skull
    base = register_rigid(points, yahoo_skull)
    assert not base.failed, base.message
    rng = np.random.default_rng(77)
    R, t, s = random_similarity(rng, yahoo_skull)
    moved = register_rigid(points, s * yahoo_skull @ R.T + t)
    assert not moved.failed, moved.message
    # different people: the optimum is flatter and the samples differ with the pose, so
    # allow a few degrees; a wrong basin (a flipped skull) would be tens of degrees off
    assert rotation_error_deg(moved.rotation, R @ base.rotation) < 3.0
    assert moved.scale == pytest.approx(s * base.scale, rel=0.02)
