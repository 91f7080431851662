"""The reference picture (app.panels.reference_atlas): drawn on the GUI thread after each camera
move of the editor, so it must cost one plain render. With 4x multisampling and a second render
by the grab it took ~0.4 s of software GL per picture (quiet host; ~85 ms now)."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.gui


def test_one_render_per_picture_and_the_bone_lit_where_it_is():
    from atlasseg.app.panels.reference_atlas import HIGHLIGHT, ReferenceAtlas

    ref = ReferenceAtlas(size=(240, 200))
    try:
        ref.image("frontal bone", (0.0, -1.0, 0.0), (0.0, 0.0, 1.0))  # set up
        rw = ref._plotter.render_window
        assert rw.GetMultiSamples() == 0
        renders = []
        rw.AddObserver("EndEvent", lambda *_a: renders.append(1))
        front = ref.image("frontal bone", (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))  # seen from the front
        back = ref.image("frontal bone", (0.0, -1.0, 0.0), (0.0, 0.0, 1.0))  # from behind
        assert len(renders) == 2
        lit = np.all(np.abs(front.astype(int) - HIGHLIGHT) < 60, axis=2)
        assert front.shape == (200, 240, 3)
        # the frontal bone, lit, fills a good part of the front view and hides from the back
        assert lit.mean() > 0.02
        assert np.all(np.abs(back.astype(int) - HIGHLIGHT) < 60, axis=2).mean() < 0.2 * lit.mean()
        rows = np.nonzero(lit.any(axis=1))[0]
        assert rows.mean() < 0.6 * front.shape[0]  # in the upper part of the picture (+z up)
    finally:
        ref.close()
