"""Thin-plate spline fit/evaluation and elastic registration (core.registration.elastic)."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.errors import ConfigError, RegistrationError
from atlasseg.core.progress import Progress, run_to_end
from atlasseg.core.registration.elastic import (
    ElasticMatching,
    ElasticParams,
    ElasticResult,
    ThinPlateSpline,
    TPSSystem,
    Warp,
    farthest_point_sampling,
    fit_tps,
    iter_register_elastic,
    max_control_for,
    register_elastic,
)

CENTRE = np.array([0.0, -100.0, 1500.0])  # far from the origin, like the BodyParts3D frame


def smooth_warp(x: np.ndarray, amp: float = 5.0) -> np.ndarray:
    """A known smooth non-affine warp (mm) plus an anisotropic scaling."""
    y = x - CENTRE
    d = np.stack([np.sin(y[:, 1] / 40.0), np.cos(y[:, 2] / 30.0), np.sin(y[:, 0] / 50.0 + 0.3)], axis=1)
    return CENTRE + y @ np.diag([1.03, 0.98, 1.01]) + amp * d


@pytest.fixture
def cloud(rng):
    return CENTRE + rng.uniform(-100.0, 100.0, size=(400, 3))


@pytest.mark.parametrize("kernel", ["r", "r2logr"])
def test_interpolates_control_points_and_generalises(cloud, rng, kernel):
    spline = fit_tps(cloud, smooth_warp(cloud), kernel=kernel, smoothing=0.0)
    assert isinstance(spline, ThinPlateSpline)
    assert spline.kernel == kernel and spline.control.shape == (400, 3)
    np.testing.assert_allclose(spline(cloud), smooth_warp(cloud), atol=1e-6)
    held_out = CENTRE + rng.uniform(-80.0, 80.0, size=(2000, 3))
    err = np.linalg.norm(spline(held_out) - smooth_warp(held_out), axis=1)
    moved = np.linalg.norm(smooth_warp(held_out) - held_out, axis=1)
    assert np.median(err) < 0.05 * np.median(moved)
    assert err.max() < 0.2 * moved.max()


@pytest.mark.parametrize("kernel", ["r", "r2logr"])
def test_large_smoothing_is_affine_only(cloud, rng, kernel):
    a = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    b = rng.normal(size=3) * 10.0
    noisy = smooth_warp(cloud)
    spline = fit_tps(cloud, noisy, kernel=kernel, smoothing=1e9)
    # the non-affine part vanishes: the result is the least-squares affine fit
    design = np.hstack([cloud, np.ones((len(cloud), 1))])
    best, *_ = np.linalg.lstsq(design, noisy, rcond=None)
    np.testing.assert_allclose(spline.affine, best, atol=1e-5)
    assert np.abs(spline.weights).max() < 1e-6
    # and a pure affine map is recovered exactly (any smoothing)
    exact = fit_tps(cloud, cloud @ a + b, kernel=kernel, smoothing=1e3)
    np.testing.assert_allclose(exact.affine[:3], a, atol=1e-9)
    np.testing.assert_allclose(exact(cloud), cloud @ a + b, atol=1e-8)


def test_smoothing_is_scale_invariant(cloud):
    big = fit_tps(cloud, smooth_warp(cloud), smoothing=1e-2)
    small_src, small_dst = cloud / 1000.0, smooth_warp(cloud) / 1000.0
    small = fit_tps(small_src, small_dst, smoothing=1e-2)
    np.testing.assert_allclose(small(small_src) * 1000.0, big(cloud), atol=1e-6)
    # smoothing really smooths: residuals grow with it
    soft = fit_tps(cloud, smooth_warp(cloud), smoothing=1e-4)
    r1 = np.abs(soft(cloud) - smooth_warp(cloud)).max()
    r2 = np.abs(big(cloud) - smooth_warp(cloud)).max()
    assert 0 < r1 < r2


@pytest.mark.parametrize("kernel", ["r", "r2logr"])
def test_chunked_evaluation_equals_unchunked(cloud, rng, kernel):
    spline = fit_tps(cloud, smooth_warp(cloud), kernel=kernel, smoothing=1e-3)
    pts = CENTRE + rng.uniform(-120.0, 120.0, size=(5003, 3))
    whole = spline(pts, chunk_size=10**7)
    np.testing.assert_allclose(spline(pts, chunk_size=7), whole, rtol=0, atol=1e-9)
    np.testing.assert_allclose(spline(pts, chunk_size=1000), whole, rtol=0, atol=1e-9)
    # a direct, unchunked formula agrees too
    u = np.linalg.norm(pts[:50, None, :] - spline.control[None], axis=2)
    if kernel == "r2logr":
        u = np.where(u > 0, u**2 * np.log(np.where(u > 0, u, 1.0)), 0.0)
    direct = np.hstack([pts[:50], np.ones((50, 1))]) @ spline.affine + u @ spline.weights
    np.testing.assert_allclose(whole[:50], direct, atol=1e-8)


def test_warp_composes_splines(cloud):
    first = fit_tps(cloud, smooth_warp(cloud, 2.0))
    second = fit_tps(first(cloud), smooth_warp(first(cloud), 1.0))
    warp = Warp((first, second))
    np.testing.assert_allclose(warp(cloud), second(first(cloud)))
    np.testing.assert_array_equal(Warp()(cloud), cloud)


def test_memory_guard_raises_before_allocating(rng):
    src = rng.normal(size=(3000, 3))
    with pytest.raises(RegistrationError, match="memory_limit_mb"):
        fit_tps(src, src, memory_limit_mb=10.0)
    assert max_control_for(10.0, 1024) < 3000


def test_memory_guard_reduces_control_points(rng):
    src = CENTRE + rng.normal(size=(3000, 3)) * 30.0
    params = ElasticParams(n_control=2000, memory_limit_mb=20.0, rounds=1, iterations=1)
    result = register_elastic(src, smooth_warp(src, 1.0), params=params)
    assert result.n_control < 2000
    assert result.n_control <= max_control_for(20.0, 1024)
    assert "reduced control points" in result.message
    with pytest.raises(RegistrationError, match="memory_limit_mb"):
        register_elastic(src, src, params=ElasticParams(memory_limit_mb=0.001))


@pytest.mark.parametrize("kernel", ["r", "r2logr"])
def test_degenerate_control_sets_do_not_crash(rng, kernel):
    # coplanar: interpolates in the plane, identity across it
    plane = np.column_stack([rng.uniform(-50, 50, (200, 2)), np.full(200, 7.0)])
    target = plane + np.column_stack([np.sin(plane[:, 0] / 20), np.zeros(200), np.zeros(200)])
    spline = fit_tps(plane, target, kernel=kernel)
    np.testing.assert_allclose(spline(plane), target, atol=1e-6)
    assert np.all(np.isfinite(spline(plane + [0, 0, 5.0])))
    # duplicates with conflicting targets: averaged (least squares), finite everywhere
    dup = np.vstack([plane, plane[:20]])
    dup_target = np.vstack([target, target[:20] + 1.0])
    spline = fit_tps(dup, dup_target, kernel=kernel)
    np.testing.assert_allclose(spline(plane[:20]), target[:20] + 0.5, atol=1e-6)
    # collinear and fully coincident sets
    line = np.outer(np.linspace(0, 1, 30), [1.0, 2.0, 3.0])
    assert np.all(np.isfinite(fit_tps(line, line + 1.0, kernel=kernel)(rng.normal(size=(10, 3)))))
    same = np.repeat(line[:1], 5, axis=0)
    np.testing.assert_allclose(fit_tps(same, same + 2.0, kernel=kernel)(line), line + 2.0)
    with pytest.raises(RegistrationError):
        fit_tps(np.zeros((0, 3)), np.zeros((0, 3)))
    with pytest.raises(RegistrationError):
        fit_tps(plane, target[:10])


def test_farthest_point_sampling_spreads_and_is_deterministic(rng):
    pts = rng.normal(size=(5000, 3))
    idx = farthest_point_sampling(pts, 100, seed=3)
    assert idx.shape == (100,) and len(np.unique(idx)) == 100
    np.testing.assert_array_equal(idx, farthest_point_sampling(pts, 100, seed=3))
    rand = rng.choice(5000, 100, replace=False)

    def min_spacing(sel):
        d = np.linalg.norm(pts[sel, None] - pts[None, sel], axis=2)
        return d[~np.eye(len(sel), dtype=bool)].min()

    assert min_spacing(idx) > 3 * min_spacing(rand)
    dup = np.repeat(pts[:3], 10, axis=0)
    assert len(farthest_point_sampling(dup, 10)) == 3


def test_params_validation():
    with pytest.raises(ConfigError, match="kernel"):
        ElasticParams(kernel="gauss")
    with pytest.raises(ConfigError, match="trim_fraction"):
        ElasticParams(trim_fraction=0.0)
    with pytest.raises(ConfigError, match="smoothing"):
        ElasticParams(smoothing=-1.0)
    with pytest.raises(ConfigError, match="tangential_weight"):
        ElasticParams(tangential_weight=1.5)
    with pytest.raises(ConfigError, match="solver_iterations"):
        ElasticParams(solver_iterations=-1)
    with pytest.raises(ConfigError, match=r"^elastic n_control must be a whole number >= 8 "):
        ElasticParams(n_control=7.5)
    with pytest.raises(
        ConfigError,
        match=r"^elastic matching\.flip_vote must be >= 0.0 and "
        r"<= 1.0, got 1.5$",
    ):
        ElasticMatching(flip_vote=1.5)
    with pytest.raises(ConfigError, match="max_distance"):
        ElasticParams(max_distance=0.0)
    assert ElasticParams(max_distance=None).max_distance is None
    assert ElasticParams(max_distance=5).max_distance == 5


@pytest.mark.parametrize("cls", [ElasticParams, ElasticMatching])
def test_every_numeric_knob_is_bounded(cls):
    """Issue 20: every number of the elastic sections has a finite range in its metadata,
    the default lies in it, and a value past either end is refused naming the key."""
    import dataclasses
    import math

    from atlasseg.core.fields import field_meta

    meta = field_meta(cls)
    default = cls()
    numeric = [f for f in dataclasses.fields(cls) if f.type in ("int", "float", "float | None")]
    assert len(numeric) >= 7
    for f in numeric:
        lo, hi = meta[f.name]["range"]
        assert math.isfinite(lo) and math.isfinite(hi) and lo < hi, f.name
        value = getattr(default, f.name)
        assert value is None or lo <= value <= hi, f.name
        for bad in (lo - 1, hi * 2 + 1, float("nan")):
            with pytest.raises(ConfigError, match=rf"^elastic (matching\.)?{f.name} must be "):
                cls(**{f.name: bad})


@pytest.mark.parametrize("kernel", ["r", "r2logr"])
@pytest.mark.parametrize("smoothing", [0.0, 1e-4, 1e-1, 1e3])
def test_fitted_displacement_equals_evaluating_the_fit(cloud, rng, kernel, smoothing):
    disp = rng.normal(scale=3.0, size=cloud.shape)
    weights = rng.uniform(0.5, 1.5, len(cloud))
    system = TPSSystem(cloud, kernel=kernel, smoothing=smoothing, weights=weights)
    spline = system.fit(cloud + disp)
    np.testing.assert_allclose(system.fitted_displacement(disp), spline(cloud) - cloud, atol=1e-5)


def test_point_to_plane_solver_reaches_the_fixed_point(cloud, rng):
    from atlasseg.core.registration.elastic.matching import pcg_point_to_plane, plane_terms

    k = len(cloud)
    system = TPSSystem(cloud, smoothing=1e-3)
    normals = rng.normal(size=(k, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    targets = cloud + rng.normal(scale=2.0, size=(k, 3))
    mask = np.ones(k, dtype=bool)
    mask[:20] = False  # a few hold their position
    am, ay = plane_terms(k, 0.01, cloud, [(mask, normals[mask], targets[mask])])
    wcol = system.weights[:, None]
    b = ay - np.einsum("kij,kj->ki", am, cloud)
    x0 = np.zeros((k, 3))
    x, xq, cx = pcg_point_to_plane(system, am, b, x0, np.zeros((k, 3)), wcol, 400, tol=1e-10, cx=np.zeros((k + 4, 3)))
    # optimality of (data metric + bending): one more smoother step changes nothing
    step = system.fitted_displacement(x + (b - np.einsum("kij,kj->ki", am, x)) / wcol)
    np.testing.assert_allclose(step, x, atol=1e-6 * np.abs(x).max())
    # and the spline through the tracked right-hand side has exactly those values
    spline = system.fit(cloud + xq / wcol)
    np.testing.assert_allclose(spline(cloud) - cloud, x, atol=1e-5)
    # the solution tracked through the CG steps is that spline's, without another solve
    tracked = system.spline(cx)
    np.testing.assert_allclose(tracked.weights, spline.weights, atol=1e-9 * np.abs(spline.weights).max())
    np.testing.assert_allclose(tracked(cloud), spline(cloud), atol=1e-8)
    # it fits the normal offsets better than the isotropic fit to the same points
    iso = system.fitted_displacement(np.where(mask[:, None], targets - cloud, 0.0))

    def normal_rms(d):
        return np.sqrt(np.mean(np.einsum("ij,ij->i", cloud + d - targets, normals)[mask] ** 2))

    assert normal_rms(x) < 0.9 * normal_rms(iso)


# ---------------------------------------------------------------------------------------
# registration on a real skull
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def yahoo_pair(sample_pair):
    """``(low, high)``: two meshings of one skull, the sample patient and its decimation to
    ~5k vertices (conftest ``sample_pair``, the in-repo stand-in for the Yahoo skull's OBJs)."""
    return sample_pair


def skull_warp(points: np.ndarray, ref: np.ndarray, amp: float = 0.04) -> np.ndarray:
    c = ref.mean(axis=0)
    s = np.sqrt(((ref - c) ** 2).sum(axis=1).mean())
    y = (points - c) / s
    d = np.stack([np.sin(2 * y[:, 1] + 0.3), 0.8 * np.cos(2 * y[:, 2]), np.sin(1.5 * y[:, 0] + y[:, 1])], 1)
    return c + s * (y @ np.diag([1.03, 0.98, 1.02]) + amp * d)


@pytest.mark.slow
def test_register_skull_recovers_known_warp(yahoo_pair):
    low, high = yahoo_pair  # two different meshings of the same skull
    target = skull_warp(high.points, high.points)
    truth = skull_warp(low.points, high.points)
    params = ElasticParams(n_control=400, seed=1)
    gen = iter_register_elastic(low.points, target, params=params, source_faces=low.faces, target_faces=high.faces)
    events = []
    while True:
        try:
            events.append(next(gen))
        except StopIteration as stop:
            result = stop.value
            break
    assert all(isinstance(e, Progress) and e.stage == "elastic" for e in events)
    fractions = [e.fraction for e in events]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    assert isinstance(result, ElasticResult)
    before = np.linalg.norm(low.points - truth, axis=1)
    after = np.linalg.norm(result.warped_points - truth, axis=1)
    assert np.median(after) < 0.4 * np.median(before)
    assert np.percentile(after, 95) < 0.8 * np.percentile(before, 95)
    # the RMS of the trimmed matches drops, and more control points find a match
    assert result.rms_after < 0.8 * result.rms_before
    assert result.matched_fraction_after >= result.matched_fraction_before
    # the returned warp reproduces the warped vertices (those come from a float32 kernel
    # evaluation: ~1e-6 of the skull's size off the float64 one), and the record serialises
    size = float(np.linalg.norm(np.ptp(low.points, axis=0)))
    np.testing.assert_allclose(result.warp(low.points), result.warped_points, atol=1e-5 * size)
    info = result.to_dict()
    assert info["n_control"] == 400 and len(info["lambdas"]) == params.rounds
    assert info["lambdas"][-1] == pytest.approx(params.smoothing)
    # point-to-plane matching (the default) beats plain closest-point matching
    plain = register_elastic(
        low.points,
        target,
        params=ElasticParams(n_control=400, seed=1, solver_iterations=0),
        source_faces=low.faces,
        target_faces=high.faces,
    )
    plain_err = np.linalg.norm(plain.warped_points - truth, axis=1)
    assert np.mean(after) < np.mean(plain_err)
    # deterministic for a seed
    again = register_elastic(low.points, target, params=params, source_faces=low.faces, target_faces=high.faces)
    np.testing.assert_array_equal(again.warped_points, result.warped_points)


@pytest.mark.slow
def test_register_partial_overlap_does_not_drag_missing_part(yahoo_pair):
    low, high = yahoo_pair
    target_full = skull_warp(high.points, high.points)
    # crop the patient: drop the lowest 25 % (along the longest-variance axis)
    axis = np.argmax(np.ptp(high.points, axis=0))
    cut = np.quantile(high.points[:, axis], 0.25)
    keep = high.points[:, axis] > cut
    target = target_full[keep]
    truth = skull_warp(low.points, high.points)
    result = register_elastic(low.points, target, params=ElasticParams(n_control=400))
    present = low.points[:, axis] > cut + 0.05 * np.ptp(high.points[:, axis])
    missing = low.points[:, axis] < cut - 0.05 * np.ptp(high.points[:, axis])
    before = np.linalg.norm(low.points - truth, axis=1)
    after = np.linalg.norm(result.warped_points - truth, axis=1)
    assert np.median(after[present]) < 0.5 * np.median(before[present])
    # the missing part is not collapsed onto the crop edge: it stays near its true place
    assert np.median(after[missing]) < 1.5 * np.median(before[missing])


def test_large_patient_is_matched_on_a_subset():
    import pyvista as pv

    from atlasseg.core.registration.elastic import ElasticMatching

    src_mesh = pv.Sphere(radius=50.0, theta_resolution=40, phi_resolution=40)
    tgt_mesh = pv.Sphere(radius=50.0, theta_resolution=120, phi_resolution=120)
    src = np.asarray(src_mesh.points, dtype=np.float64)
    sf = src_mesh.faces.reshape(-1, 4)[:, 1:]
    tp = np.asarray(tgt_mesh.points, dtype=np.float64)
    tf = tgt_mesh.faces.reshape(-1, 4)[:, 1:]
    stretch = np.diag([1.1, 0.95, 1.0])
    target = tp @ stretch
    params = ElasticParams(n_control=200, matching=ElasticMatching(samples=500, max_target_points=2000))
    result = register_elastic(src, target, params=params, source_faces=sf, target_faces=tf)
    assert f"matched on 2000 of the patient's {len(tp)} vertices" in result.message
    # the warped sphere lies on the stretched one: |stretch^-1 x| = 50
    radius = np.linalg.norm(result.warped_points @ np.linalg.inv(stretch), axis=1)
    assert np.percentile(np.abs(radius - 50.0), 95) < 0.5
    before = np.linalg.norm(src @ np.linalg.inv(stretch), axis=1)
    assert np.percentile(np.abs(before - 50.0), 95) > 3.0  # the warp had work to do
    with pytest.raises(ConfigError, match="max_target_points"):
        ElasticMatching(samples=500, max_target_points=100)


@pytest.mark.parametrize("kernel", ["r", "r2logr"])
def test_single_precision_and_stored_kernel_evaluations_match_the_spline(cloud, rng, kernel):
    from atlasseg.core.registration.elastic.kernel import FixedPointWarp

    system = TPSSystem(cloud, kernel=kernel, smoothing=1e-4)
    spline = system.fit(cloud + rng.normal(scale=3.0, size=cloud.shape))
    pts = np.vstack([cloud, CENTRE + rng.uniform(-120.0, 120.0, size=(3000, 3))])
    exact = spline(pts)
    size = 200.0 * np.sqrt(3.0)
    single = spline(pts, single=True)
    assert single.dtype == np.float64 and single.shape == exact.shape
    assert np.abs(single - exact).max() < 1e-6 * size
    if kernel == "r2logr":  # its large terms cancel the affine part: float64 only
        np.testing.assert_array_equal(single, exact)
    stored = FixedPointWarp(pts, spline.control, kernel, 20000)
    assert np.abs(stored(spline) - exact).max() < 1e-5 * size
    # the same stored kernel serves every spline of the control set
    other = system.fit(cloud + rng.normal(scale=3.0, size=cloud.shape))
    assert np.abs(stored(other) - other(pts)).max() < 1e-5 * size
    with pytest.raises(RegistrationError):
        stored(fit_tps(cloud[:50], cloud[:50] + 1.0))


def test_farthest_point_sampling_is_the_greedy_order(rng):
    pts = rng.normal(size=(3000, 3)) * [3.0, 2.0, 1.0]
    got = farthest_point_sampling(pts, 150, seed=4)
    first = int(np.random.default_rng(4).integers(len(pts)))  # all points are candidates
    ref = [first]
    mind = np.linalg.norm(pts - pts[first], axis=1)
    for _ in range(149):
        ref.append(int(np.argmax(mind)))
        mind = np.minimum(mind, np.linalg.norm(pts - pts[ref[-1]], axis=1))
    np.testing.assert_array_equal(got, ref)


def _textbook_tps(src, dst, kernel, smoothing, weights):
    """The smoothing TPS as the textbook bordered system, solved densely: in coordinates
    centred on the control points' centroid and divided by their RMS radius ``s``,
    ``[[Phi + smoothing * k * diag(1 / w), P], [P^T, 0]] [w; a] = [d; 0]``, with ``Phi``
    the conditionally positive definite kernel (``-r`` or ``r^2 log r``). Returns the
    spline as a function of (n, 3) points in input units."""
    from scipy.linalg import solve

    k = len(src)
    centre = src.mean(axis=0)
    scale = np.sqrt(np.mean(np.sum((src - centre) ** 2, axis=1)))

    def phi(a, b):
        r = np.linalg.norm(a[:, None] - b[None], axis=2)
        if kernel == "r":
            return -r
        return np.where(r > 0, r**2 * np.log(np.where(r > 0, r, 1.0)), 0.0)

    xn, dn = (src - centre) / scale, (dst - centre) / scale
    basis = np.hstack([np.ones((k, 1)), xn])
    full = np.block([[phi(xn, xn) + np.diag(smoothing * k / weights), basis], [basis.T, np.zeros((4, 4))]])
    coef = solve(full, np.vstack([dn, np.zeros((4, 3))]))

    def spline(points):
        pn = (points - centre) / scale
        vals = phi(pn, xn) @ coef[:k] + np.hstack([np.ones((len(pn), 1)), pn]) @ coef[k:]
        return centre + scale * vals

    return spline


@pytest.mark.parametrize("kernel", ["r", "r2logr"])
@pytest.mark.parametrize("smoothing", [0.0, 1e-4, 10.0])
def test_fit_equals_the_textbook_dense_system(rng, kernel, smoothing):
    # the null-space Cholesky of the fit (Householder basis, equilibration, sign flip of
    # the r kernel, back to input units) gives the spline of the textbook bordered system
    src = CENTRE + rng.normal(scale=40.0, size=(300, 3))
    dst = smooth_warp(src) + rng.normal(scale=0.5, size=src.shape)
    weights = rng.uniform(0.5, 2.0, 300)
    spline = fit_tps(src, dst, kernel=kernel, smoothing=smoothing, weights=weights)
    want = _textbook_tps(src, dst, kernel, smoothing, weights)
    probe = np.vstack([src[:50], CENTRE + rng.normal(scale=60.0, size=(200, 3))])
    moved = np.abs(want(probe) - probe).max()
    assert np.abs(spline(probe) - want(probe)).max() <= 1e-7 * moved
    assert spline.smoothing == smoothing and spline.lam == pytest.approx(smoothing * 300)


def test_singular_null_space_block_falls_back_to_least_squares(rng, monkeypatch):
    # a Cholesky that always fails (as on a numerically singular block) leaves the dense
    # system, with a tiny added diagonal, solved by least squares: the fit stays within
    # that diagonal's effect of the well-posed one and consistent with its own values
    import scipy.linalg

    src = rng.normal(size=(120, 3))
    dst = src + rng.normal(scale=0.05, size=src.shape)
    good = TPSSystem(src, smoothing=1e-3).fit(dst)
    real = scipy.linalg.lapack.dpotrf
    calls = []

    def failing(c, **kw):
        calls.append(len(c))
        return real(c, **kw)[0], 1

    monkeypatch.setattr(scipy.linalg.lapack, "dpotrf", failing)
    system = TPSSystem(src, smoothing=1e-3)
    assert len(calls) == 4  # no smoothing added, then three growing diagonals, all refused
    fallback = system.fit(dst)
    probe = rng.normal(size=(50, 3))
    assert np.all(np.isfinite(fallback(probe)))
    assert np.allclose(fallback(probe), good(probe), atol=1e-4)
    np.testing.assert_allclose(system.fitted_displacement(dst - src), fallback(src) - src, atol=1e-8)


def _random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_control_points_do_not_depend_on_the_pose(small_atlas, rng):
    """The pipeline picks the control points on the atlas in its own frame, while the rigid
    stage runs: the farthest-point order is the same after a rotation, shift and scale."""
    from atlasseg.core.registration.elastic import control_points

    params = ElasticParams(n_control=300)
    own = control_points(small_atlas.points, params)
    moved = 1.37 * small_atlas.points @ _random_rotation(rng).T + np.array([40.0, -7.0, 900.0])
    np.testing.assert_array_equal(own, control_points(moved, params))
    assert len(own) == 300 and len(np.unique(own)) == 300


@pytest.mark.slow
def test_a_prepared_target_and_control_points_give_the_same_registration(small_atlas):
    """Passing the pipeline's prepared patient side and control points is the same as the
    stage making them; ones of another mesh are refused with a clear error."""
    from atlasseg.core.registration.elastic import control_points, prepare_target
    from atlasseg.core.runs.validate import CaseSpec, make_case

    case = make_case(small_atlas, CaseSpec(seed=4, deform=0.06, patient_points=5000))
    src, p = small_atlas.points, case.patient
    params = ElasticParams(n_control=200, matching=ElasticMatching(samples=1500))
    kw = dict(params=params, source_faces=small_atlas.faces)
    plain = register_elastic(src, p.points, target_faces=p.faces, **kw)
    target = prepare_target(p.points, p.faces, params=params)
    given = run_to_end(
        iter_register_elastic(src, p.points, target=target, control_idx=control_points(src, params), **kw)
    )
    np.testing.assert_array_equal(plain.warped_points, given.warped_points)
    assert plain.message == given.message
    other = prepare_target(src, small_atlas.faces, params=params)
    with pytest.raises(RegistrationError, match="prepared target has"):
        run_to_end(iter_register_elastic(src, p.points, target=other, **kw))
    for bad in (
        np.array([0, 0, 1]),
        np.array([-1, 2]),
        np.array([len(src)]),
        np.zeros(0, int),
        np.arange(201),
        np.array([0.5, 1.0]),
    ):
        with pytest.raises(RegistrationError, match="control point indices"):
            run_to_end(iter_register_elastic(src, p.points, target=target, control_idx=bad, **kw))


def test_control_points_are_picked_once_per_atlas(small_atlas):
    from atlasseg.core.registration.elastic import control_points

    params = ElasticParams(n_control=150)
    first = control_points(small_atlas.points, params)
    assert control_points(small_atlas.points.copy(), params) is first  # same points: kept
    assert not first.flags.writeable
    other_seed = control_points(small_atlas.points, ElasticParams(n_control=150, seed=1))
    assert other_seed is not first and not np.array_equal(other_seed, first)
    edited = small_atlas.points.copy()
    edited[int(first[0])] += 50.0  # another atlas
    again = control_points(edited, params)
    assert again is not first
    np.testing.assert_array_equal(again, farthest_point_sampling(edited, 150, seed=0))
