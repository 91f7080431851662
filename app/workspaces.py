"""Task workspaces: Edit atlas, Segment, Review. Each is a page of the central area and a set
of docks in the right column; each remembers its own dock layout (``QMainWindow.saveState``
per workspace in the window's QSettings).

A dock with nothing to show (no mesh open, no result yet) is hidden and shown again when it
gets something; a dock the user closed stays closed. The right column takes
:data:`COLUMN_FRACTION` of the window width so the 3-D view keeps well over 60 % of it.
The tabs of docks in one group are never cut: when they do not fit, the tab bar scrolls,
and each tab's tooltip is its dock's full title.
"""

from __future__ import annotations

from dataclasses import dataclass

from PySide6 import QtCore, QtWidgets

COLUMN_FRACTION = 0.27  # right dock column, of the window width


@dataclass(frozen=True)
class Layout:
    """One workspace: its title, central page, docks (top to bottom; a tuple is one tab
    group, its first entry raised) and a tooltip."""

    title: str
    page: str
    docks: tuple
    tip: str
    shortcut: str


WORKSPACES: dict[str, Layout] = {
    "edit": Layout(
        "Edit atlas",
        "view",
        ("labels", ("tool_options", "history", "reference_images", "landmarks")),
        "Paint the atlas: 3-D view, label table, tool options (Ctrl+1)",
        "Ctrl+1",
    ),
    "segment": Layout(
        "Segment",
        "stages",
        ("segment",),
        "Segment a patient: inputs, parameters, Run / Cancel, the stages as they finish (Ctrl+2)",
        "Ctrl+2",
    ),
    "review": Layout(
        "Review",
        "view",
        ("review", ("tool_options", "history", "landmarks")),
        "Review and correct the result: maps, ground truth, paint, export (Ctrl+3)",
        "Ctrl+3",
    ),
}
ORDER = ("edit", "segment", "review")


class WorkspaceManager(QtCore.QObject):
    """Switches the window between :data:`WORKSPACES` (``switch(name)``).

    Parameters
    ----------
    window : MainWindow
        Provides ``settings``, ``dock(name)``, ``_docks``, ``show_page(name)``, ``has_page``
        and ``dock_has_content(name)``.
    """

    changed = QtCore.Signal(str)

    def __init__(self, window) -> None:
        super().__init__(window)
        self.window = window
        self.current: str | None = None
        self.bar = QtWidgets.QTabBar()
        self.bar.setObjectName("workspace_bar")
        self.bar.setExpanding(False)
        self.bar.setDrawBase(False)
        for name in ORDER:
            i = self.bar.addTab(WORKSPACES[name].title)
            self.bar.setTabToolTip(i, WORKSPACES[name].tip)
        self.bar.currentChanged.connect(self._tab_clicked)
        self._user_hidden: set[str] = set()
        self._auto_hidden: set[str] = set()
        self._applying = False

    # -- which docks belong where -----------------------------------------------------------
    def dock_names(self, name: str) -> list[str]:
        out = []
        for entry in WORKSPACES[name].docks:
            out += list(entry) if isinstance(entry, tuple) else [entry]
        return [d for d in out if d in self.window._docks]

    def available(self, name: str) -> bool:
        lay = WORKSPACES[name]
        return self.window.has_page(lay.page) and bool(self.dock_names(name))

    def _state_key(self, name: str) -> str:
        return f"workspace/{name}/state"

    # -- switching ------------------------------------------------------------------------
    def _tab_clicked(self, index: int) -> None:
        """A tab of the bar: as View > Workspace, the window's switch (which also makes the
        workspace's document active: the atlas in Edit atlas, the result in Review)."""
        name = ORDER[index]
        switch = getattr(self.window, "switch_workspace", None)
        if switch is not None:
            switch(name)
        else:
            self.switch(name)

    def switch(self, name: str, *, save: bool = True) -> None:
        if name not in WORKSPACES:
            raise ValueError(f"workspace must be one of {', '.join(ORDER)}, got {name!r}")
        if not self.available(name):
            name = "edit"
        if self._applying:
            return
        self._applying = True
        try:
            if save and self.current is not None and self.current != name:
                self.save()
            w = self.window
            lay = WORKSPACES[name]
            self.current = name
            mine = set(self.dock_names(name))
            for key, dock in w._docks.items():
                if key not in mine:
                    dock.hide()
            # no 3-D view on screen while the docks move: each resize of a visible GL view
            # renders it at once (QOpenGLWidget), and the page shown last is resized once
            w.show_page("blank")
            state = w.settings.value(self._state_key(name))
            restored = state is not None and w.restoreState(state)
            if not restored:
                self._default_layout(name)
            for key, dock in w._docks.items():  # restoreState may show another workspace's docks
                if key not in mine:
                    dock.hide()
            self._user_hidden = {k for k in mine if w._docks[k].isHidden()} if restored else set()
            self._auto_hidden = set()
            self.update_visibility()
            w.show_page(lay.page)
            with QtCore.QSignalBlocker(self.bar):
                self.bar.setCurrentIndex(ORDER.index(name))
        finally:
            self._applying = False
        self.changed.emit(name)

    def _default_layout(self, name: str) -> None:
        w = self.window
        right = QtCore.Qt.DockWidgetArea.RightDockWidgetArea
        firsts = []
        prev = None
        for key in self.dock_names(name):  # out of any earlier arrangement (tab groups, splits)
            w.removeDockWidget(w._docks[key])
        for entry in WORKSPACES[name].docks:
            group = [d for d in (entry if isinstance(entry, tuple) else (entry,)) if d in w._docks]
            if not group:
                continue
            head = w._docks[group[0]]
            head.setFloating(False)
            if prev is None:
                w.addDockWidget(right, head)
            else:
                w.splitDockWidget(prev, head, QtCore.Qt.Orientation.Vertical)
            head.show()
            for other in group[1:]:
                d = w._docks[other]
                d.setFloating(False)
                w.tabifyDockWidget(head, d)
                d.show()
            head.raise_()
            firsts.append(head)
            prev = head
        if firsts:
            width = max(int(w.width() * COLUMN_FRACTION), 300)
            w.resizeDocks([firsts[0]], [width], QtCore.Qt.Orientation.Horizontal)
            self._split_column(firsts)

    def _split_column(self, firsts: list) -> None:
        """The default heights of the dock column (``firsts``: the first dock of each entry):
        55 % for the first, 45 % for the second, within their minimum heights."""
        if len(firsts) > 1:
            w = self.window
            h = max(w.height() - 120, 200)
            w.resizeDocks(
                firsts,
                [int(h * 0.55), int(h * 0.45)][: len(firsts)] + [100] * (len(firsts) - 2),
                QtCore.Qt.Orientation.Vertical,
            )

    def save(self) -> None:
        if self.current is not None:
            self.window.settings.setValue(self._state_key(self.current), self.window.saveState())

    def reset(self) -> None:
        """Forget the saved layout of the current workspace and lay it out afresh."""
        if self.current is None:
            return
        self.window.settings.remove(self._state_key(self.current))
        self.switch(self.current, save=False)

    # -- empty docks ------------------------------------------------------------------------
    def update_visibility(self) -> None:
        """Hide this workspace's docks that have nothing to show; show them again when they do."""
        if self.current is None:
            return
        w = self.window
        reshown: set[str] = set()
        for key in self.dock_names(self.current):
            dock = w._docks[key]
            has = w.dock_has_content(key)
            if not has and not dock.isHidden():
                dock.hide()
                self._auto_hidden.add(key)
            elif has and key in self._auto_hidden:
                self._auto_hidden.discard(key)
                if key not in self._user_hidden:
                    dock.show()
                    reshown.add(key)
        heads = []  # the first shown dock of each entry of the column
        for entry in WORKSPACES[self.current].docks:  # a group's first dock on top again
            if (
                isinstance(entry, tuple)
                and reshown & set(entry)
                and entry[0] in w._docks
                and not w._docks[entry[0]].isHidden()
            ):
                w._docks[entry[0]].raise_()
            group = entry if isinstance(entry, tuple) else (entry,)
            head = next((w._docks[k] for k in group if k in w._docks and not w._docks[k].isHidden()), None)
            if head is not None:
                heads.append((head, bool(reshown & set(group))))
        # the whole column came back at once (a first document after the start screen): Qt
        # shares its height anew by the docks' hints, which left the tool options a third
        if len(heads) > 1 and all(back for _, back in heads):
            self._split_column([h for h, _ in heads])
        for i, name in enumerate(ORDER):
            self.bar.setTabEnabled(i, self.available(name) and (name != "review" or w.has_result()))
        self.uncut_dock_tabs()

    def uncut_dock_tabs(self) -> None:
        """The window's dock tab bars: full titles (scroll buttons instead of "Tool optio…")
        with the title as each tab's tooltip."""
        for bar in self.window.findChildren(QtWidgets.QTabBar):
            if bar is self.bar or not isinstance(bar.parent(), QtWidgets.QMainWindow):
                continue
            bar.setElideMode(QtCore.Qt.TextElideMode.ElideNone)
            bar.setUsesScrollButtons(True)
            bar.setExpanding(False)
            for i in range(bar.count()):
                bar.setTabToolTip(i, bar.tabText(i))
