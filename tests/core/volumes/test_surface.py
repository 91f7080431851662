"""Bone surfaces from scans (core.volume_surface): thresholds, components, LPS frame."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.graph import components
from atlasseg.core.progress import Progress
from atlasseg.core.volumes.reading import VolumeError, read_volume
from atlasseg.core.volumes.surface import (
    CT_BONE_HU,
    BoneSurface,
    SurfaceParams,
    bone_surface,
    iter_bone_surface,
    otsu_threshold,
    suggest_threshold,
)
from tests.helpers import MOUSE_DIR
from tests.synthetic_ct import BALL_DIRECTION, BALL_SPACING, balls, centre_of_grid

SPACING, DIRECTION = BALL_SPACING, BALL_DIRECTION


def test_ball_surface_is_in_lps_mm_on_an_oblique_grid():
    vol0 = balls([[0, 0, 0]], [1])  # only for the grid
    c = centre_of_grid(vol0)
    vol = balls([c], [12.0])
    surf = bone_surface(vol, threshold=0.0)
    r = np.linalg.norm(surf.mesh.points - c, axis=1)
    assert abs(r.mean() - 12.0) < 0.15 and r.std() < 0.2
    assert surf.method == "given" and surf.components == (1, 1)
    assert not surf.mesh.has_labels
    # the mask holds the voxels >= threshold
    assert surf.mask.sum() == (vol.array >= 0).sum()


def test_small_components_are_dropped_separate_large_ones_stay():
    g = balls([[0, 0, 0]], [1])
    c = centre_of_grid(g)
    axis = DIRECTION[:, 2]
    left, right = c - 12 * DIRECTION[:, 0], c + 12 * DIRECTION[:, 0]  # two "hemimandibles"
    speck = c + 20 * axis
    vol = balls([left, right, speck], [7.0, 6.0, 1.2])
    surf = bone_surface(vol, threshold=0.0, min_component_fraction=0.05)
    assert surf.components == (2, 3)
    n_comp, _ = components(surf.mesh.faces, surf.mesh.n_points)
    assert n_comp == 2
    dist_speck = np.linalg.norm(surf.mesh.points - speck, axis=1)
    assert dist_speck.min() > 5.0
    keep_all = bone_surface(vol, threshold=0.0, min_component_fraction=0.0)
    assert keep_all.components == (3, 3)


def test_ct_default_and_otsu_thresholds():
    g = balls([[0, 0, 0]], [1])
    c = centre_of_grid(g)
    ct = balls([c], [10.0], noise=30.0)
    assert ct.units == "HU"
    assert suggest_threshold(ct) == (CT_BONE_HU, "CT default")
    micro = balls([c], [10.0], inside=90, outside=10, noise=4.0, dtype=np.uint8)
    assert micro.units == "raw"
    thr, how = suggest_threshold(micro)
    assert how == "Otsu" and 35 < thr < 65
    surf = bone_surface(micro)
    assert surf.method == "Otsu"
    r = np.linalg.norm(surf.mesh.points - c, axis=1)
    assert abs(np.median(r) - 10.0) < 0.4
    # Otsu on a plainly bimodal sample splits the modes
    rng = np.random.default_rng(1)
    vals = np.concatenate([rng.normal(0, 5, 5000), rng.normal(100, 5, 2000)])
    t = otsu_threshold(vals)
    assert (vals[:5000] < t).mean() > 0.99 and (vals[5000:] >= t).mean() > 0.99


def test_decimation_target_and_smoothing_keep_the_shape():
    g = balls([[0, 0, 0]], [1])
    c = centre_of_grid(g)
    vol = balls([c], [14.0], noise=80.0)
    full = bone_surface(vol, threshold=0.0, target_points=0)
    small = bone_surface(vol, threshold=0.0, target_points=800, smooth_iterations=15)
    assert full.mesh.n_points > 3000
    assert 600 <= small.mesh.n_points <= 900
    r_full = np.linalg.norm(full.mesh.points - c, axis=1)
    r = np.linalg.norm(small.mesh.points - c, axis=1)
    assert abs(r.mean() - 14.0) < 0.4 and r.std() < r_full.std()  # smoother, same size


def test_generator_yields_progress_and_returns_the_surface():
    g = balls([[0, 0, 0]], [1])
    vol = balls([centre_of_grid(g)], [8.0])
    gen = iter_bone_surface(vol, SurfaceParams(threshold=0.0))
    events = []
    while True:
        try:
            events.append(next(gen))
        except StopIteration as stop:
            result = stop.value
            break
    assert all(isinstance(e, Progress) and e.stage == "surface" for e in events)
    assert events[-1].fraction == 1.0 and isinstance(result, BoneSurface)


def test_nothing_above_or_everything_above_the_threshold():
    g = balls([[0, 0, 0]], [1])
    vol = balls([centre_of_grid(g)], [8.0])
    with pytest.raises(
        VolumeError,
        match=r"no voxel reaches the threshold 5000 HU \(values -1000 to 1000\); "
        r"try --threshold 300",
    ):
        bone_surface(vol, threshold=5000)
    with pytest.raises(VolumeError, match=r"takes 100\.0% of the volume"):
        bone_surface(vol, threshold=-2000)


@pytest.mark.slow
@pytest.mark.skipif(not MOUSE_DIR.exists(), reason=f"shared data not found at {MOUSE_DIR}")
def test_mouse_micro_ct_keeps_cranium_and_both_hemimandibles():
    vol = read_volume(MOUSE_DIR / "A_J.nii.gz")
    assert vol.units == "raw" and vol.array.dtype == np.uint8
    assert np.allclose(vol.spacing, 0.1411, atol=5e-4)
    thr, how = suggest_threshold(vol)
    assert how == "Otsu" and 30 <= thr <= 60  # SOURCE.md: bone is roughly >= 40
    surf = bone_surface(vol, threshold=40, target_points=40_000)
    n_comp, comp = components(surf.mesh.faces, surf.mesh.n_points)
    sizes = np.sort(np.bincount(comp))[::-1]
    assert surf.components[0] >= 3 and n_comp >= 3
    assert sizes[2] > 0.03 * sizes[0]  # the smaller hemimandible is a real piece


# ---------------------------------------------------------------------------------------
# thick slices (issue 21, item 6)
# ---------------------------------------------------------------------------------------
BALL_R = 30.0


def thick_ball(spacing=(0.8, 0.8, 5.0), sub: int = 10, seed: int = 0):
    """A ball of radius :data:`BALL_R` mm at the LPS origin, scanned with slices that average
    their whole slice distance (a box profile, ``sub`` samples), on an oblique grid."""
    from atlasseg.core.volumes.volume import Volume
    from tests.synthetic_ct import rotation

    sp = np.asarray(spacing, dtype=np.float64)
    n = np.ceil(2 * (BALL_R + 8) / sp).astype(int)
    d = rotation((20.0, -10.0, 30.0))
    grid = Volume(np.zeros(n[::-1], np.int16), sp, -d @ ((n - 1) / 2 * sp), d)
    k, j, i = np.meshgrid(*[np.arange(m) for m in n[::-1]], indexing="ij")
    frac = np.zeros(k.shape)
    for t in (np.arange(sub) + 0.5) / sub - 0.5:
        w = grid.world(np.stack([i.ravel(), j.ravel(), k.ravel() + t], axis=1))
        frac += np.clip(BALL_R + 0.5 - np.linalg.norm(w, axis=1), 0, 1).reshape(k.shape) / sub
    hu = -1000 + 2200 * frac + np.random.default_rng(seed).normal(0, 20, frac.shape)
    return grid.with_array(np.round(hu).astype(np.int16), units="HU")


def ball_errors(mesh) -> tuple[np.ndarray, np.ndarray]:
    """((n,) distance to the true sphere in mm, (n,) angle in degrees between each vertex
    normal and the sphere's)."""
    pv = mesh.to_pyvista().compute_normals(auto_orient_normals=True, cell_normals=False)
    p = np.asarray(pv.points)
    r = np.linalg.norm(p, axis=1)
    cos = np.abs((np.asarray(pv.point_data["Normals"]) * (p / r[:, None])).sum(axis=1))
    return np.abs(r - BALL_R), np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def test_thick_slices_are_smoothed_so_the_terraces_go():
    vol = thick_ball()
    events = []
    before = bone_surface(vol, threshold=100.0, thick_slice_iterations=0)
    after = bone_surface(vol, threshold=100.0, on_event=events.append)
    d0, a0 = ball_errors(before.mesh)
    d1, a1 = ball_errors(after.mesh)
    # 5 mm slices over 0.8 mm pixels: the terraces tilt the normals by 6 degrees (median);
    # smoothed at the slice distance they are within 4, and the surface is no farther off
    assert np.median(a0) > 5.0 and np.median(a1) < 4.0 and np.percentile(a1, 90) < 0.7 * np.percentile(a0, 90)
    assert np.median(d1) <= np.median(d0) + 0.01 and np.percentile(d1, 90) < 0.35
    assert np.array_equal(after.mask, before.mask)  # the label map's voxels do not move
    said = [e.message for e in events if "thick slices" in e.message]
    assert said == [
        "thick slices (5 mm apart, 6.2 x the in-plane 0.8 mm): windowed-sinc smoothing, "
        "40 iterations at passband 0.0256"
    ]


def test_slices_up_to_twice_the_pixel_are_left_alone():
    from atlasseg.core.volumes.surface import smoothing, thick_slices

    vol = thick_ball(spacing=(0.8, 0.8, 1.6), sub=4)
    assert thick_slices(vol, 2.0) is None
    plain = bone_surface(vol, threshold=100.0, thick_slice_iterations=0)
    default = bone_surface(vol, threshold=100.0)
    assert np.array_equal(plain.mesh.points, default.mesh.points)
    # the user's stronger smoothing wins over the thick-slice default
    thick = thick_ball(spacing=(0.5, 0.6, 3.0), sub=2)
    assert thick_slices(thick, 2.0) == (3.0, 0.6)
    assert smoothing(thick, SurfaceParams())[:2] == (40, pytest.approx(0.04))
    assert smoothing(thick, SurfaceParams(smooth_iterations=80, smooth_passband=0.01))[:2] == (
        80,
        0.01,
    )
    assert smoothing(thick, SurfaceParams(thick_slice_iterations=0)) == (0, 0.1, "")


@pytest.mark.parametrize(
    "key, value, rule",
    [
        ("thick_slice_ratio", 0.5, ">= 1.0"),
        ("thick_slice_iterations", 2.5, "a whole number >= 0 and <= 1000"),
        ("smooth_passband", 0.0, ">= 0.001 and <= 2.0"),
        ("min_component_fraction", 1.5, ">= 0.0 and <= 1.0"),
        ("target_points", -1, "a whole number >= 0"),
    ],
)
def test_surface_params_are_checked_from_their_fields(key, value, rule):
    from atlasseg.core.errors import ConfigError

    with pytest.raises(ConfigError, match=rf"^surface\.{key} must be {rule}, got {value}$"):
        SurfaceParams(**{key: value})


def _whole_volume_contour(vol, mask, threshold):
    """Flying edges on a copy of the whole volume (the dropped components and the border
    below the threshold): what the cropped contour must reproduce."""
    import vtk
    from vtk.util.numpy_support import numpy_to_vtk, vtk_to_numpy

    scal = vol.array.copy()
    scal[(vol.array >= threshold) & ~mask] = vol.array.min()
    for axis in range(3):
        face = [slice(None)] * 3
        face[axis] = [0, -1]
        scal[tuple(face)] = vol.array.min()
    img = vtk.vtkImageData()
    img.SetDimensions(*vol.size)
    img.GetPointData().SetScalars(numpy_to_vtk(scal.ravel(), deep=True))
    fe = vtk.vtkFlyingEdges3D()
    fe.SetInputData(img)
    fe.SetValue(0, float(np.ceil(threshold)) - 0.5)
    fe.ComputeNormalsOff()
    fe.Update()
    out = fe.GetOutput()
    return vtk_to_numpy(out.GetPoints().GetData()), vtk_to_numpy(out.GetPolys().GetConnectivityArray())


@pytest.mark.parametrize("cut", ["inside", "cut by the field of view"])
def test_the_contour_of_the_bone_box_is_the_whole_volumes(cut):
    """Components are labelled, and the surface contoured, in the bone's bounding box only:
    the same mask, the same vertices in the same order as on the whole volume, with a
    dropped speck outside the kept bone's box and bone cut by the volume's border."""
    from vtk.util.numpy_support import vtk_to_numpy

    from atlasseg.core.volumes.surface import _bone_mask, _flying_edges, bone_box, bone_mask

    g = balls([[0, 0, 0]], [1])
    c = centre_of_grid(g)
    big = c + (0.0 if cut == "inside" else 22.0) * DIRECTION[:, 2]  # the grid is 56 mm along k
    speck = c - 18 * DIRECTION[:, 2] - 8 * DIRECTION[:, 0]
    vol = balls([big, speck], [9.0, 1.5], noise=40.0)
    mask, comps, box = _bone_mask(vol, 0.0, 0.05)
    assert comps == (1, 2) and bone_mask(vol, 0.0, 0.05)[1] == comps
    kept = bone_box(mask)
    assert (kept[0].stop == vol.array.shape[0]) == (cut != "inside")
    from scipy import ndimage

    lab, _ = ndimage.label(vol.array >= 0, structure=np.ones((3, 3, 3), dtype=bool))
    ref_mask = lab == np.bincount(lab.ravel())[1:].argmax() + 1  # the big ball's component
    assert np.array_equal(mask, ref_mask)
    poly = _flying_edges(vol, mask, 0.0, box)
    points, conn = _whole_volume_contour(vol, mask, 0.0)
    assert np.array_equal(vtk_to_numpy(poly.GetPoints().GetData()), points)
    assert np.array_equal(vtk_to_numpy(poly.GetPolys().GetConnectivityArray()), conn)
    assert bone_box(np.zeros((2, 3, 4), dtype=bool)) == (slice(None),) * 3


def test_the_bone_surface_is_in_millimetres():
    """A scan's grid is in LPS mm, so its bone surface says so (a result written from it keeps
    "mm", and the GUI shows mm areas)."""
    import numpy as np

    from atlasseg.core.volumes.surface import bone_surface
    from atlasseg.core.volumes.volume import Volume

    k, j, i = np.mgrid[:24, :24, :24]
    ball = np.where((i - 12) ** 2 + (j - 12) ** 2 + (k - 12) ** 2 < 64, 1200, -1000).astype(np.int16)
    vol = Volume(ball, np.full(3, 0.5), np.zeros(3), units="HU")
    surf = bone_surface(vol)
    assert surf.mesh.units == "mm" and surf.mesh.n_points > 100
