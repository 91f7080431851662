"""The scan-opening dialog (app.volume_open): threshold slider and spin box mirror each other,
the preview follows the threshold, a threshold nothing reaches disables Build, accepting
builds the full surface in the scan's LPS mm."""

from __future__ import annotations

import numpy as np
import pytest

from tests.synthetic_ct import balls, centre_of_grid

pytestmark = pytest.mark.gui


@pytest.fixture
def scan():
    g = balls([[0, 0, 0]], [1])
    c = centre_of_grid(g)
    return balls([c], [11.0], noise=20.0), c


def test_block_mean_keeps_the_frame(scan):
    from atlasseg.app.volume_open import block_mean

    vol, _ = scan
    small = block_mean(vol, 3)
    assert small.size == tuple(s // 3 for s in vol.size)
    assert np.isclose(small.array[0, 0, 0], vol.array[:3, :3, :3].astype(np.float32).mean())
    assert np.allclose(small.world([[0, 0, 0]]), vol.world([[1, 1, 1]]))
    assert np.allclose(small.world([[2, 1, 0]]), vol.world([[7, 4, 1]]))


@pytest.mark.slow
def test_dialog_slider_preview_and_full_surface(qtbot, scan):
    from PySide6 import QtWidgets

    from atlasseg.app.volume_open import VolumeOpenDialog

    vol, c = scan
    dlg = VolumeOpenDialog(vol, None)
    qtbot.addWidget(dlg)
    dlg.show()
    ok = dlg.buttons.button(QtWidgets.QDialogButtonBox.StandardButton.Ok)
    assert dlg.threshold == 300 and ok.isEnabled()  # CT default
    assert "preview" in dlg.status.text()
    assert "preview" in dlg.viewport._meshes
    # the slider drives the spin box (and back), without loops
    dlg.slider.setValue(1000)
    assert dlg.threshold == pytest.approx(vol.value_range()[1], abs=1)
    dlg.spin.setValue(5000)  # clamped to the range
    dlg.spin.setValue(-2000)
    assert dlg.slider.value() == 0
    dlg.update_preview()
    assert not ok.isEnabled() and "takes 100.0% of the volume" in dlg.status.text()
    dlg.spin.setValue(0)
    qtbot.waitUntil(ok.isEnabled, timeout=3000)
    ok.click()
    assert dlg.result() == QtWidgets.QDialog.DialogCode.Accepted
    surf = dlg.surface
    r = np.linalg.norm(surf.mesh.points - c, axis=1)
    assert surf.threshold == 0 and abs(r.mean() - 11.0) < 0.3
    assert dlg.viewport._closed
