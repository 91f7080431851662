"""core.render: offscreen PNGs of labelled meshes (label colours, anatomical pose, stage montage)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from atlasseg.core.runs.render import anatomical_rotation, render_mesh, render_stages


def test_anatomical_rotation_follows_the_pose(small_atlas):
    assert np.degrees(Rotation.from_matrix(anatomical_rotation(small_atlas)).magnitude()) < 2.0
    rot = Rotation.random(random_state=4).as_matrix()
    moved = small_atlas.with_points(small_atlas.points @ rot.T * 0.01 + 5.0)
    err = Rotation.from_matrix(anatomical_rotation(moved) @ rot.T).magnitude()
    assert np.degrees(err) < 2.0


def test_unlabelled_mesh_has_no_anatomical_frame(small_atlas):
    assert anatomical_rotation(small_atlas.with_labels(np.zeros(small_atlas.n_points, dtype=np.int32))) is None


def test_render_shows_label_colours(tmp_path, small_atlas):
    import pyvista as pv

    png = render_mesh(small_atlas, tmp_path / "a.png", size=(400, 320))
    img = pv.read(str(png))
    rgb = np.asarray(img.point_data[img.point_data.keys()[0]])[:, :3]
    colours = {tuple(lab.color) for lab in small_atlas.table}
    # shaded pixels are darker/lighter versions of the label colours: the hue of the
    # largest bones must dominate the non-white pixels
    body = rgb[(rgb < 250).any(axis=1)]
    assert len(body) > 0.1 * len(rgb)
    lut = np.array(sorted(colours), dtype=float)
    norm = lambda a: a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1)  # noqa: E731
    sim = norm(body.astype(float)) @ norm(lut).T
    assert np.mean(sim.max(axis=1) > 0.98) > 0.8


def test_render_stages_needs_stage_files(tmp_path):
    from atlasseg.core.errors import AtlassegError

    with pytest.raises(AtlassegError, match="no stage files"):
        render_stages(tmp_path, tmp_path / "m.png")
