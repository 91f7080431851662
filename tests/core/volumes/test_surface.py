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
    n_comp, comp = components(surf.mesh.faces, surf.mesh.n_points)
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
    with pytest.raises(VolumeError, match=r"no voxel reaches the threshold 5000 HU \(values -1000 to 1000\); "
                                          r"try --threshold 300"):
        bone_surface(vol, threshold=5000)
    with pytest.raises(VolumeError, match="takes 100.0% of the volume"):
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
