"""Viewports of the segmentation workflow: the editor's :class:`~app.viewport.Viewport` plus a
scalar bar, a title, camera focus and camera linking. Like ``app.viewport`` this is the only
segmentation code that creates or changes VTK actors; it runs on the GUI thread only.

Like every :class:`~app.viewport.Viewport`, a stage view that is not on screen (another
workspace, the other tab) renders when it is shown. Setting the title or the view direction
never renders.
"""

from __future__ import annotations

import numpy as np
import pyvista as pv
from PySide6 import QtWidgets
from vtkmodules.vtkCommonCore import vtkCommand

from atlasseg.app.viewport import Viewport


class SegmentViewport(Viewport):
    """A :class:`Viewport` with a corner title, one headlight and focus-on-points."""

    def __init__(self, parent: QtWidgets.QWidget | None = None, *, title: str = "") -> None:
        super().__init__(parent)
        self._title = None
        self.plotter.setMinimumSize(120, 100)
        # software GL is bound by per-fragment lighting: the stage views have one headlight
        # instead of the light kit's five, so a stage update costs a fraction of the render
        self.plotter.remove_all_lights()
        self.plotter.add_light(pv.Light(light_type="headlight", intensity=1.0))
        if title:
            self.set_title(title)

    def set_order_independent(self, on: bool) -> None:
        """Translucent meshes blended order-independently (VTK's OIT pass), or in drawing order.

        Drawing order is right for a translucent mesh that does not overlap itself, such as a
        run's outward-facing preview with its back faces culled, and saves the OIT pass's
        extra full-view passes: 10-15 ms of a stage render with software GL.
        """
        self.plotter.renderer.SetUseOIT(bool(on))

    def set_title(self, text: str, *, render: bool = False) -> None:
        """The corner title (one text actor, its text replaced)."""
        if self._title is None and text:
            self._title = self.plotter.add_text(text, position="upper_left", font_size=9, color="white", name="__title")
        elif self._title is not None:
            self._title.SetText(2, text)  # vtkCornerAnnotation's upper-left corner
        if render:
            self.render()

    @property
    def title(self) -> str:
        return self._title.GetText(2) if self._title is not None else ""

    # -- camera -----------------------------------------------------------------------------
    def focus_bounds(self, bounds, *, render: bool = True) -> None:
        """Point the camera at the box ``bounds`` (keeping the view direction)."""
        self.plotter.renderer.ResetCamera(*[float(b) for b in bounds])
        self.plotter.renderer.ResetCameraClippingRange()
        if render:
            self.render()

    def close(self) -> None:
        self._bar = None
        self._title = None
        super().close()


class CameraLink:
    """Keep two viewports' cameras in step although their meshes differ in place and size.

    Each view has a reference centre and size (its mesh's bounding-box centre and diagonal),
    and ``rotation`` turns view 0's frame into view 1's (the ICP rotation: atlas to patient).
    When one camera moves, the other gets the same view direction and up vector and the same
    focal point and distance *relative* to its own centre and size (turned by ``rotation``),
    so both views show the same anatomical side of their mesh at the same zoom.
    """

    def __init__(self, a: Viewport, b: Viewport) -> None:
        self.views = (a, b)
        self.frames = [(np.zeros(3), 1.0), (np.zeros(3), 1.0)]
        self.rotation = np.eye(3)
        self._busy = False
        self.enabled = True
        self._tags = []
        for i, v in enumerate(self.views):
            cam = v.plotter.renderer.GetActiveCamera()
            self._tags.append((cam, cam.AddObserver(vtkCommand.ModifiedEvent, lambda *_a, i=i: self._moved(i))))

    def set_frame(self, index: int, points: np.ndarray) -> None:
        lo, hi = points.min(axis=0), points.max(axis=0)
        self.frames[index] = ((lo + hi) / 2, float(np.linalg.norm(hi - lo)) or 1.0)

    def sync(self, source: int = 0) -> None:
        self._moved(source)

    def _moved(self, i: int) -> None:
        if self._busy or not self.enabled:
            return
        src, dst = self.views[i], self.views[1 - i]
        if src._closed or dst._closed:
            return
        (c_s, s_s), (c_d, s_d) = self.frames[i], self.frames[1 - i]
        k = s_d / s_s
        rot = self.rotation if i == 0 else self.rotation.T
        cs = src.plotter.renderer.GetActiveCamera()
        cd = dst.plotter.renderer.GetActiveCamera()
        self._busy = True
        try:
            f = rot @ (np.array(cs.GetFocalPoint()) - c_s)
            p = rot @ (np.array(cs.GetPosition()) - c_s)
            cd.SetFocalPoint(*(c_d + f * k))
            cd.SetPosition(*(c_d + p * k))
            cd.SetViewUp(*(rot @ np.array(cs.GetViewUp())))
            cd.SetViewAngle(cs.GetViewAngle())
            cd.SetParallelProjection(cs.GetParallelProjection())
            cd.SetParallelScale(cs.GetParallelScale() * k)
            dst.plotter.renderer.ResetCameraClippingRange()
            dst.render()
        finally:
            self._busy = False

    def close(self) -> None:
        for cam, tag in self._tags:
            cam.RemoveObserver(tag)
        self._tags = []
