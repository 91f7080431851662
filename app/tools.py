"""Paint, erase, fill and pick tools: mouse events in, core calls out.

:class:`PaintTools` is an event filter on the viewport widget. It tells a click from a drag
(a press and release within :data:`CLICK_SLOP` pixels is a click), so that rotating the
camera never paints: click tools (flood, fill, eyedropper) let every event through to the
camera and act only on a click; drag tools (brush, eraser) take over the left button only
when the press lands on the mesh, and group the whole drag into one undo step. Mouse moves
are coalesced (at most one dab or hover update per :data:`MOVE_INTERVAL_MS`). Each click, dab
and stroke end renders once: the camera control's release render is skipped
(:meth:`app.viewport.Viewport.skip_camera_render`).

Every computation is a ``core.labels.paint`` function; the result goes to
:meth:`app.model.document.Document.paint`, which records the undoable diff.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from PySide6 import QtCore, QtGui

from atlasseg.app.viewport import Pick, Viewport
from atlasseg.core.labels import paint

CLICK_SLOP = 4  # pixels: press and release closer than this are a click
MOVE_INTERVAL_MS = 15

TOOLS = ("navigate", "flood", "brush", "erase", "fill", "eyedropper", "landmark")
TOOL_TITLES = {
    "navigate": "Navigate",
    "flood": "Flood (region grow)",
    "brush": "Brush",
    "erase": "Eraser",
    "fill": "Fill unlabelled region",
    "eyedropper": "Eyedropper",
    "landmark": "Landmark",
}
DRAG_TOOLS = ("brush", "erase")
MASKED_CLICK_TOOLS = ("flood", "fill")  # click tools that paint only visible vertices
TOOL_HELP = {
    "navigate": "Drag to rotate, right-drag or wheel to zoom, middle-drag to pan.",
    "flood": "Click a vertex: it and its N nearest neighbours over the surface take the current label "
    "(the paper's tool). [ / ] change N.",
    "brush": "Drag over the mesh: every vertex within the brush radius takes the current label. "
    "[ / ] change the radius; a drag from the background rotates.",
    "erase": "Drag over the mesh to make vertices unlabelled.",
    "fill": "Click an unlabelled patch to label all of it, up to the labelled border.",
    "eyedropper": "Click a vertex to make its label the current one.",
    "landmark": "Click the atlas surface to place a landmark; drag a landmark to move it along the "
    "surface; rename or delete it in the Landmarks panel (all undoable).",
}
#: shown when a click or a stroke starts on the background
MISSED = "nothing under the cursor: click on the mesh (a drag on the background rotates the camera)"


@dataclass
class ToolSettings:
    """The options the tool panel edits."""

    tool: str = "flood"
    grow_mode: str = "neighbours"  # "neighbours" | "rings" | "radius"
    n_neighbours: int = 50
    rings: int = 3
    radius_mm: float = 5.0
    brush_radius_mm: float = 3.0
    stop_at_labels: bool = False
    stop_at_creases: bool = False
    crease_angle_deg: float = 60.0
    front_only: bool = True
    visible_only: bool = True


class PaintTools(QtCore.QObject):
    """Turns mouse events on ``viewport`` into edits of the active document.

    Parameters
    ----------
    viewport : Viewport
    active : callable returning (key, Document) or (None, None)
    current_label : callable returning the label id to paint with (0: none chosen)
    """

    status = QtCore.Signal(str)
    hovered = QtCore.Signal(object)  # Pick or None
    label_picked = QtCore.Signal(int)
    tool_changed = QtCore.Signal(str)
    edited = QtCore.Signal()

    def __init__(self, viewport: Viewport, active: Callable, current_label: Callable[[], int]):
        super().__init__(viewport)
        self.viewport = viewport
        self.active = active
        self.current_label = current_label
        self.settings = ToolSettings()
        self._press_pos: QtCore.QPointF | None = None
        self._dragging = False
        self._stroke_key: str | None = None
        self._last_dab: tuple[float, float] | None = None
        self._pending_move: tuple[float, float, bool] | None = None
        self._mask_cache: tuple | None = None
        self._move_timer = QtCore.QTimer(self)
        self._move_timer.setSingleShot(True)
        self._move_timer.setInterval(MOVE_INTERVAL_MS)
        self._move_timer.timeout.connect(self._flush_move)
        viewport.widget.installEventFilter(self)

    # -- settings ------------------------------------------------------------------------
    def set_tool(self, tool: str) -> None:
        if tool not in TOOLS:
            raise ValueError(f"unknown tool {tool!r}")
        if self._dragging:
            self.end_drag()
        self.settings.tool = tool
        if tool not in DRAG_TOOLS:
            self.viewport.hide_ring()
        self.tool_changed.emit(tool)

    @property
    def tool(self) -> str:
        return self.settings.tool

    # -- masks ----------------------------------------------------------------------------
    def allowed_mask(self, key: str, doc) -> np.ndarray | None:
        """(n,) bool of paintable vertices: not hidden, front-facing, not occluded.

        Cached until the camera, the window size or the hidden labels change.
        """
        s = self.settings
        cam = self.viewport.camera
        hidden = tuple(sorted(doc.view.hidden))
        size = tuple(self.viewport.plotter.render_window.GetSize())
        # the camera pose, not its MTime: every render resets the clipping range (a Modified())
        pose = (
            cam.GetPosition(),
            cam.GetFocalPoint(),
            cam.GetViewUp(),
            cam.GetViewAngle(),
            cam.GetParallelProjection(),
            cam.GetParallelScale(),
        )
        cache_key = (
            key,
            id(doc),
            pose,
            size,
            hidden,
            s.front_only,
            s.visible_only,
            tuple(self.viewport.offset(key)) if self.viewport.has(key) else None,
        )
        if self._mask_cache is not None and self._mask_cache[0] == cache_key:
            return self._mask_cache[1]
        mask = None
        if hidden:
            mask = ~np.isin(doc.labels, hidden)
        if s.front_only:
            if self.viewport.is_parallel():
                ff = paint.front_facing_mask(doc.normals, self.viewport.view_direction())
            else:
                ff = paint.front_facing_mask(
                    doc.normals,
                    points=doc.points,
                    camera_position=self.viewport.camera_position(key),
                )
            mask = ff if mask is None else mask & ff
        if s.visible_only and self.viewport.has(key):
            idx = np.arange(doc.n_points) if mask is None else np.flatnonzero(mask)
            vis = self.viewport.depth_visible(key, idx, doc.points)
            full = np.zeros(doc.n_points, dtype=bool)
            full[idx[vis]] = True
            mask = full
        self._mask_cache = (cache_key, mask)
        return mask

    def invalidate(self) -> None:
        self._mask_cache = None

    def _allowed_with_seed(self, key, doc, seed: int) -> np.ndarray | None:
        mask = self.allowed_mask(key, doc)
        if mask is not None and not mask[seed]:
            # the picked vertex is visible by definition: tolerate depth-test noise at it
            mask = mask.copy()
            mask[seed] = True
        return mask

    # -- actions on a pick (the tests call these directly) ------------------------------
    def click(self, pick: Pick | None):
        """Apply the current click tool at ``pick``; returns the recorded step or None."""
        key, doc = self.active()
        if doc is not None and pick is None:
            self.status.emit(MISSED)
            return None
        if pick is None or doc is None or pick.key != key:
            return None
        tool = self.settings.tool
        v = int(pick.vertex)
        if tool == "eyedropper":
            lid = int(doc.labels[v])
            self.label_picked.emit(lid)
            self.status.emit(f"picked {doc.table.name_of(lid)}")
            return None
        if tool in DRAG_TOOLS:
            self.begin_drag(pick)
            return self.end_drag()
        value = self.current_label()
        if tool == "flood":
            if value <= 0:
                self.status.emit("choose a label first")
                return None
            idx = self.flood_indices(key, doc, v, value)
            name = f"Flood '{doc.table.name_of(value)}'"
        elif tool == "fill":
            if value <= 0:
                self.status.emit("choose a label first")
                return None
            idx = paint.fill_connected(
                doc.adjacency,
                doc.labels,
                v,
                allowed_mask=self._allowed_with_seed(key, doc, v),
                crease_mask=self._crease(doc),
            )
            name = f"Fill '{doc.table.name_of(value)}'"
        else:
            return None
        step = doc.paint(f"{name} ({len(idx)} vertices)", idx, value)
        if step is not None:
            self.edited.emit()
            self.hovered.emit(pick)  # the status line names the label now under the cursor
        return step

    def flood_indices(self, key, doc, seed: int, value: int) -> np.ndarray:
        s = self.settings
        extent = {
            "neighbours": {"n_neighbours": s.n_neighbours},
            "rings": {"rings": s.rings},
            "radius": {"radius": s.radius_mm},
        }[s.grow_mode]
        return paint.grow_region(
            doc.adjacency,
            seed,
            points=doc.points,
            labels=doc.labels,
            value=value,
            stop_at_labels=s.stop_at_labels,
            locked=doc.view.locked,
            crease_mask=self._crease(doc),
            allowed_mask=self._allowed_with_seed(key, doc, seed),
            **extent,
        )

    def _crease(self, doc):
        return doc.crease_mask(self.settings.crease_angle_deg) if self.settings.stop_at_creases else None

    def begin_drag(self, pick: Pick) -> bool:
        """Start a brush/eraser stroke at ``pick``; False if there is nothing to paint."""
        key, doc = self.active()
        if doc is None or pick is None or pick.key != key:
            return False
        value = 0 if self.settings.tool == "erase" else self.current_label()
        if self.settings.tool == "brush" and value <= 0:
            self.status.emit("choose a label first")
            return False
        name = "Erase" if value == 0 else f"Brush '{doc.table.name_of(value)}'"
        doc.begin_stroke(name)
        self._stroke_key = key
        self._dragging = True
        self.dab(pick)  # (its visibility mask comes from the full mesh's depth buffer)
        self.viewport.begin_interaction()  # the stroke draws the light proxy (big meshes)
        return True

    def dab(self, pick: Pick | None) -> None:
        """One brush dab inside the open stroke."""
        key, doc = self.active()
        if not self._dragging or pick is None or doc is None or pick.key != self._stroke_key:
            return
        value = 0 if self.settings.tool == "erase" else self.current_label()
        idx = paint.brush(
            doc.points,
            doc.adjacency,
            pick.vertex,
            self.settings.brush_radius_mm,
            self._allowed_with_seed(key, doc, pick.vertex),
            labels=doc.labels,
            locked=doc.view.locked,
            crease_mask=self._crease(doc),
            center_point=pick.position if pick.cell >= 0 else None,
        )
        doc.paint("dab", idx, value)

    def end_drag(self):
        """Close the stroke as one undo step; returns it (None if nothing changed)."""
        if not self._dragging:
            return None
        self._dragging = False
        self._last_dab = None
        self.viewport.end_interaction()
        _key, doc = self.active()
        if doc is None:
            return None
        step = doc.end_stroke()
        if step is not None:
            name = f"{step.name} ({step.n_vertices} vertices)"
            object.__setattr__(step, "name", name)
            self.edited.emit()
        return step

    # -- Qt event plumbing --------------------------------------------------------------
    def eventFilter(self, obj, ev) -> bool:  # noqa: N802 - Qt API
        et = ev.type()
        E = QtCore.QEvent.Type
        vp = self.viewport
        if et == E.MouseButtonRelease and ev.button() == self._camera_button:
            # the full meshes back first, so that a click acts on them and renders once
            self._camera_button = None
            n0 = vp.render_count
            owed = vp.end_interaction(render=False)
            consumed = self._filter(ev, et, E)
            if owed and vp.render_count == n0:
                vp.render()  # a drag drew the proxy: the full meshes, once
            # the last move, the click or the line above has drawn the frame: the camera
            # control's own release render would only draw it again
            vp.skip_camera_render()
            return consumed
        consumed = self._filter(ev, et, E)
        if et == E.MouseButtonPress and not consumed and self._camera_button is None:
            self._camera_button = ev.button()  # the camera moves: draw the light proxy meanwhile
            vp.begin_interaction()
        return consumed

    _camera_button = None

    def _mask_from_this_frame(self) -> None:
        """The click's visibility mask from the frame on screen at the press, the full
        mesh's: the press may draw the light proxy before the release (the focus repaint),
        and the proxy's depth buffer is not the mesh's (~2 % of the visible vertices judged
        wrong, and a flood grown around them)."""
        key, doc = self.active()
        if doc is not None and self.viewport.has(key):
            self.allowed_mask(key, doc)

    def _on_left_press(self, pos) -> bool:
        """A left press: a brush or eraser stroke starts (True: the camera does not see it),
        or a click tool's visibility mask is taken from the frame on screen."""
        self._press_pos = pos
        if self.settings.tool in DRAG_TOOLS:
            pick = self.viewport.pick(pos.x(), pos.y())
            if pick is not None and self.begin_drag(pick):
                self._last_dab = (pos.x(), pos.y())
                return True
        elif self.settings.tool in MASKED_CLICK_TOOLS:
            self._mask_from_this_frame()
        return False

    def _filter(self, ev, et, E) -> bool:
        if et == E.MouseButtonPress and ev.button() == QtCore.Qt.MouseButton.LeftButton:
            return self._on_left_press(ev.position())
        if et == E.MouseMove:
            pos = ev.position()
            buttons = ev.buttons()
            self._pending_move = (
                pos.x(),
                pos.y(),
                bool(buttons & QtCore.Qt.MouseButton.LeftButton),
            )
            if not self._move_timer.isActive():
                self._move_timer.start()
            return self._dragging
        if et == E.MouseButtonRelease and ev.button() == QtCore.Qt.MouseButton.LeftButton:
            pos = ev.position()
            press, self._press_pos = self._press_pos, None
            if self._dragging:
                self._flush_move()
                self.end_drag()
                return True
            if press is not None and self.settings.tool != "navigate":
                moved = abs(pos.x() - press.x()) + abs(pos.y() - press.y())
                if moved <= CLICK_SLOP and self.settings.tool not in DRAG_TOOLS:
                    self.click(self.viewport.pick(pos.x(), pos.y()))
                elif moved <= CLICK_SLOP and self.active()[1] is not None:
                    self.status.emit(MISSED)  # a brush press that missed the mesh
            self.invalidate()  # the camera may have moved
            return False
        if et == E.Leave:
            self.viewport.hide_ring()
            self.hovered.emit(None)
        return False

    def _flush_move(self) -> None:
        if self._pending_move is None:
            return
        x, y, left = self._pending_move
        self._pending_move = None
        with self.viewport.hold():  # dabs, recolouring and the ring: one render
            if self._dragging and left:
                # fill gaps between fast moves: a dab every few pixels along the path
                points = [(x, y)]
                if self._last_dab is not None:
                    lx, ly = self._last_dab
                    steps = int(min(np.hypot(x - lx, y - ly) // 6, 20))
                    points = [(lx + (x - lx) * t, ly + (y - ly) * t) for t in np.linspace(0, 1, steps + 2)[1:]]
                pick = None
                for px, py in points:
                    pick = self.viewport.pick(px, py)
                    self.dab(pick)
                self._last_dab = (x, y)
            else:
                pick = self.viewport.pick(x, y)
            self._show_hover(pick, render=True)

    def _show_hover(self, pick: Pick | None, *, render: bool) -> None:
        self.hovered.emit(pick)
        _key, doc = self.active()
        if pick is None or doc is None or self.settings.tool not in DRAG_TOOLS:
            self.viewport.hide_ring(render=render)
            return
        centre = pick.position if pick.cell >= 0 else doc.points[pick.vertex]
        self.viewport.show_ring(
            pick.key,
            centre,
            doc.normals[pick.vertex],
            self.settings.brush_radius_mm,
            color=(1.0, 0.4, 0.4) if self.settings.tool == "erase" else (1, 1, 1),
            render=render,
        )


def tool_shortcuts() -> dict[str, QtGui.QKeySequence]:
    return {
        "navigate": QtGui.QKeySequence("N"),
        "flood": QtGui.QKeySequence("F"),
        "brush": QtGui.QKeySequence("B"),
        "erase": QtGui.QKeySequence("E"),
        "fill": QtGui.QKeySequence("G"),
        "eyedropper": QtGui.QKeySequence("I"),
        "landmark": QtGui.QKeySequence("K"),
    }
