"""The parameters panel: a form generated from the fields of :class:`core.runs.params.SegmentParams`.

Every field of ``SegmentParams`` and of its sections (``rigid``, ``elastic``, ``transfer``,
``landmarks`` and their nested groups) gets an editor chosen from its type annotation. Its
label, tooltip (help, unit, allowed range), spin-box bounds and choices come from the field's
metadata (:func:`core.fields.param_field`, read with :func:`core.fields.field_meta`). The
panel holds no parameter logic of its own: it builds a dict from the editors and parses it
with ``SegmentParams.from_dict`` (strict; a bad value is shown in the panel, and
:meth:`ParamsPanel.params` raises the :class:`~core.errors.ConfigError`).
Save / load go through ``SegmentParams.to_json`` / ``from_json``.
"""

from __future__ import annotations

import dataclasses
import html
import types
import typing
from pathlib import Path
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from atlasseg.core.errors import AtlassegError, ConfigError
from atlasseg.core.fields import field_meta
from atlasseg.core.runs.params import SECTIONS, SegmentParams, preset_params

SECTION_TITLES = {
    "": "General",
    "rigid": "Rigid registration (ICP)",
    "elastic": "Elastic registration (thin-plate spline)",
    "transfer": "Label transfer",
    "landmarks": "Landmarks (local refinement)",
}
#: a QSpinBox holds a C int
INT_LIMIT = 2**31 - 1


# ---------------------------------------------------------------------------------------
# field metadata -> what the form shows (Qt-free)
# ---------------------------------------------------------------------------------------
def type_text(tp: Any) -> str:
    """A short name of a field's annotation: ``int``, ``float | None``, ``tuple[float, ...]``."""
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _number(v) -> str:
    if isinstance(v, int) and abs(v) < 10**9:
        return str(v)
    return f"{v:g}"


def range_text(rng: tuple | None) -> str:
    """``"1 … 24"``, ``"≥ 0"``, ``"≤ 1"``; empty for no range."""
    lo, hi = rng if rng is not None else (None, None)
    if lo is not None and hi is not None:
        return f"{_number(lo)} … {_number(hi)}"
    if lo is not None:
        return f"≥ {_number(lo)}"
    return f"≤ {_number(hi)}" if hi is not None else ""


def field_label(name: str, meta: dict[str, Any]) -> str:
    """The form label: the field name in words, its unit in brackets (``n control (points)``)."""
    words = name.replace("_", " ")
    return f"{words} ({meta['unit']})" if meta.get("unit") else words


def field_tooltip(key: str, tp: Any, meta: dict[str, Any]) -> str:
    """Rich-text tooltip: the dotted key, its type, the help sentence, unit and range."""
    lines = [
        f"<b>{html.escape(key)}</b> ({html.escape(type_text(tp))})",
        html.escape(meta.get("help") or ""),
    ]
    facts = []
    if meta.get("unit"):
        facts.append(f"unit: {html.escape(meta['unit'])}")
    if range_text(meta.get("range")):
        facts.append(f"range: {range_text(meta.get('range'))}")
    if meta.get("choices"):
        facts.append("one of: " + ", ".join(html.escape(_choice_text(c)) for c in meta["choices"]))
    if facts:
        lines.append("; ".join(facts))
    return "<br>".join(line for line in lines if line)


def spin_range(rng: tuple | None) -> tuple[int, int]:
    """QSpinBox bounds of an ``int`` field from its metadata range (open ends: the C int limits)."""
    lo, hi = rng if rng is not None else (None, None)
    lo = -INT_LIMIT if lo is None else max(int(lo), -INT_LIMIT)
    hi = INT_LIMIT if hi is None else min(int(hi), INT_LIMIT)
    return lo, hi


def _choice_text(c: Any) -> str:
    return {True: "true", False: "false"}.get(c, str(c)) if isinstance(c, bool) else str(c)


def _get(obj, key: str):
    """The value at dotted ``key`` of a (nested) params dataclass ("" is ``obj`` itself)."""
    for part in [p for p in key.split(".") if p]:
        obj = getattr(obj, part)
    return obj


# ---------------------------------------------------------------------------------------
# editors
# ---------------------------------------------------------------------------------------
class FloatEdit(QtWidgets.QLineEdit):
    """A float in a line edit (shows 1e-05 rather than 0.0000100)."""

    changed = QtCore.Signal()

    def __init__(self, parent=None) -> None:
        super().__init__(parent)
        v = QtGui.QDoubleValidator(self)
        v.setNotation(QtGui.QDoubleValidator.Notation.ScientificNotation)
        v.setLocale(QtCore.QLocale.c())
        self.setValidator(v)
        self.editingFinished.connect(self.changed)

    def value(self) -> float:
        try:
            return float(self.text())
        except ValueError:
            raise ConfigError(f"{self.objectName() or 'value'}: {self.text()!r} is not a number") from None

    def setValue(self, v: float) -> None:  # noqa: N802 - overrides Qt's method
        self.setText(repr(float(v)) if abs(float(v)) < 1e16 else f"{float(v):g}")


class FieldEditor(QtWidgets.QWidget):
    """One field's editor: ``value()`` / ``set_value(v)`` / ``changed``."""

    changed = QtCore.Signal()

    def __init__(  # noqa: C901 - one widget kind per field type, from its metadata
        self,
        name: str,
        tp: Any,
        default: Any,
        meta: dict[str, Any] | None = None,
        parent=None,
    ) -> None:
        super().__init__(parent)
        meta = meta or {}
        choices = list(meta.get("choices") or ())
        self.name = name
        self.kind = "text"
        lay = QtWidgets.QHBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        origin = typing.get_origin(tp)
        args = [a for a in typing.get_args(tp)]
        is_union = origin in (typing.Union, types.UnionType)
        self.widgets: list[QtWidgets.QWidget] = []
        if tp is bool:
            self.kind = "bool"
            w = QtWidgets.QCheckBox()
            w.toggled.connect(self.changed)
        elif is_union and set(args) == {bool, str}:
            self.kind = "bool_or_str"
            w = QtWidgets.QComboBox()
            self._items: list[Any] = choices or [True, False]
            if isinstance(default, str) and default not in self._items:
                self._items.append(default)
            for item in self._items:
                w.addItem(_choice_text(item))
            w.currentIndexChanged.connect(self.changed)
        elif is_union and type(None) in args and float in args:
            self.kind = "optional_float"
            self.auto = QtWidgets.QCheckBox("auto")
            self.auto.setToolTip("None: chosen automatically")
            w = FloatEdit()
            w.setObjectName(name)
            self.auto.toggled.connect(lambda on: w.setEnabled(not on))
            self.auto.toggled.connect(self.changed)
            w.changed.connect(self.changed)
            lay.addWidget(self.auto)
        elif tp is int:
            self.kind = "int"
            w = QtWidgets.QSpinBox()
            w.setRange(*spin_range(meta.get("range")))
            w.setKeyboardTracking(False)
            w.valueChanged.connect(self.changed)
        elif tp is float:
            self.kind = "float"
            w = FloatEdit()
            w.setObjectName(name)
            w.changed.connect(self.changed)
        elif origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            self.kind = "number_list"  # tuple[float, ...]: comma-separated
            self._item = args[0]
            w = QtWidgets.QLineEdit()
            w.setObjectName(name)
            w.editingFinished.connect(self.changed)
        elif origin is tuple and all(a is float for a in args):
            self.kind = "float_tuple"
            self.parts = [FloatEdit() for _ in args]
            for p in self.parts:
                p.setObjectName(name)
                p.changed.connect(self.changed)
                lay.addWidget(p)
            w = None
        elif tp is str and choices:
            self.kind = "choice"
            w = QtWidgets.QComboBox()
            w.addItems(choices)
            w.currentIndexChanged.connect(self.changed)
        else:
            w = QtWidgets.QLineEdit()
            w.editingFinished.connect(self.changed)
        self.w = w
        if w is not None:
            lay.addWidget(w, 1)
        self.set_value(default)

    def set_value(self, v: Any) -> None:  # noqa: C901 - one widget kind per field type
        blockers = [QtCore.QSignalBlocker(x) for x in self.findChildren(QtWidgets.QWidget)]
        blockers.append(QtCore.QSignalBlocker(self))
        k = self.kind
        if k == "bool":
            self.w.setChecked(bool(v))
        elif k == "bool_or_str":
            idx = next(
                (i for i, it in enumerate(self._items) if it is v or (not isinstance(it, bool) and it == v)),
                -1,
            )
            if idx < 0:
                self._items.append(v)
                self.w.addItem(str(v))
                idx = len(self._items) - 1
            self.w.setCurrentIndex(idx)
        elif k == "optional_float":
            self.auto.setChecked(v is None)
            self.w.setEnabled(v is not None)
            if v is not None:
                self.w.setValue(v)
        elif k == "int":
            self.w.setValue(int(min(max(v, -INT_LIMIT), INT_LIMIT)))
        elif k == "float":
            self.w.setValue(v)
        elif k == "float_tuple":
            for p, x in zip(self.parts, v):
                p.setValue(x)
        elif k == "number_list":
            self.w.setText(", ".join(repr(x) for x in v))
        elif k == "choice":
            i = self.w.findText(str(v))
            if i < 0:
                self.w.addItem(str(v))
                i = self.w.findText(str(v))
            self.w.setCurrentIndex(i)
        else:
            self.w.setText(str(v))
        del blockers

    def value(self) -> Any:
        k = self.kind
        if k == "bool":
            return self.w.isChecked()
        if k == "bool_or_str":
            return self._items[self.w.currentIndex()]
        if k == "optional_float":
            return None if self.auto.isChecked() else self.w.value()
        if k == "int":
            return int(self.w.value())
        if k == "float":
            return self.w.value()
        if k == "float_tuple":
            return [p.value() for p in self.parts]
        if k == "number_list":
            try:
                return [self._item(x) for x in self.w.text().replace(";", ",").split(",") if x.strip()]
            except ValueError:
                raise ConfigError(f"{self.name}: {self.w.text()!r} is not a list of numbers") from None
        if k == "choice":
            return self.w.currentText()
        return self.w.text()


# ---------------------------------------------------------------------------------------
# the panel
# ---------------------------------------------------------------------------------------
class ParamsPanel(QtWidgets.QWidget):
    """Edits a :class:`SegmentParams`; ``params_changed(params)`` after every valid edit."""

    params_changed = QtCore.Signal(object)
    error = QtCore.Signal(str)
    #: ``propose(name, near) -> path`` the save dialog starts at (the window's, away from the
    #: installed resources and the package); None: ``name`` in :attr:`last_dir`
    propose_path = None

    def __init__(self, params: SegmentParams | None = None, parent=None) -> None:
        super().__init__(parent)
        self.editors: dict[str, FieldEditor] = {}  # "seed", "rigid.n_samples", ...
        self._params = params or SegmentParams()
        self._error: str | None = None
        self.last_dir = ""

        inner = QtWidgets.QWidget()
        form_lay = QtWidgets.QVBoxLayout(inner)
        form_lay.setContentsMargins(2, 2, 2, 2)
        sections = [("", SegmentParams), *SECTIONS.items()]
        while sections:  # nested sections (a dataclass-valued field) get their own box
            prefix, cls = sections.pop(0)
            box = QtWidgets.QGroupBox(SECTION_TITLES.get(prefix, prefix))
            box.setObjectName(f"section_{prefix or 'general'}")
            form = QtWidgets.QFormLayout(box)
            form.setFieldGrowthPolicy(QtWidgets.QFormLayout.FieldGrowthPolicy.AllNonFixedFieldsGrow)
            metas = field_meta(cls)
            hints = typing.get_type_hints(cls)
            obj = _get(self._params, prefix)
            nested = []
            for f in dataclasses.fields(cls):
                if not prefix and f.name in SECTIONS:
                    continue
                key = f"{prefix}.{f.name}" if prefix else f.name
                if dataclasses.is_dataclass(hints[f.name]):
                    nested.append((key, hints[f.name]))
                    continue
                meta = metas[f.name]
                ed = FieldEditor(f.name, hints[f.name], getattr(obj, f.name), meta)
                ed.setObjectName(f"param_{key}")
                tip = field_tooltip(key, hints[f.name], meta)
                ed.setToolTip(tip)
                for child in ed.findChildren(QtWidgets.QWidget):
                    child.setToolTip(tip)
                label = QtWidgets.QLabel(field_label(f.name, meta))
                label.setToolTip(tip)
                ed.label = label
                form.addRow(label, ed)
                self.editors[key] = ed
                if prefix and f.name == "seed":  # SegmentParams.seed overrides the stage seeds
                    ed.setEnabled(False)
                    ed.setToolTip(tip + "<br><i>Overridden by the general seed.</i>")
                if key == "preset":
                    ed.changed.connect(self._preset_chosen)
                else:
                    ed.changed.connect(self._edited)
            form_lay.addWidget(box)
            sections[:0] = nested
        form_lay.addStretch(1)
        scroll = QtWidgets.QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setWidget(inner)

        self.status = QtWidgets.QLabel("")
        self.status.setWordWrap(True)
        self.status.setStyleSheet("color: #d04040")
        self.load_button = QtWidgets.QPushButton("Load…")
        self.load_button.setToolTip("Read parameters from a JSON file (unknown keys are errors)")
        self.save_button = QtWidgets.QPushButton("Save…")
        self.save_button.setToolTip("Write these parameters as JSON (atlasseg segment --config reads it)")
        self.reset_button = QtWidgets.QPushButton("Reset")
        self.reset_button.setToolTip("Back to the defaults")
        self.load_button.clicked.connect(self.choose_load)
        self.save_button.clicked.connect(self.choose_save)
        self.reset_button.clicked.connect(self.reset)
        buttons = QtWidgets.QHBoxLayout()
        for b in (self.load_button, self.save_button, self.reset_button):
            buttons.addWidget(b)
        lay = QtWidgets.QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(scroll, 1)
        lay.addWidget(self.status)
        lay.addLayout(buttons)

    # -- model <-> view ---------------------------------------------------------------------
    def params(self) -> SegmentParams:
        """The parameters shown; raises ConfigError when an editor holds a bad value."""
        if self._error:
            raise ConfigError(self._error)
        return self._params

    def set_params(self, params: SegmentParams) -> None:
        """Show ``params`` (editors mirror it with their signals blocked)."""
        self._params = params
        for key, ed in self.editors.items():
            ed.set_value(_get(params, key))
        self._set_error(None)
        self.params_changed.emit(params)

    def _form_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {s: {} for s in SECTIONS}
        for key, ed in self.editors.items():
            *path, name = key.split(".")
            d = out
            for part in path:
                d = d.setdefault(part, {})
            d[name] = ed.value()
        return out

    def _edited(self) -> None:
        try:
            params = SegmentParams.from_dict(self._form_dict(), base=SegmentParams())
        except (ConfigError, AtlassegError) as exc:
            self._set_error(str(exc))
            return
        self._params = params
        self._set_error(None)
        self.params_changed.emit(params)

    def _preset_chosen(self) -> None:
        name = self.editors["preset"].value()
        try:
            params = preset_params(name)
        except ConfigError as exc:
            self._set_error(str(exc))
            return
        seed = self.editors["seed"].value()
        self.set_params(dataclasses.replace(params, seed=seed))

    def _set_error(self, message: str | None) -> None:
        self._error = message
        self.status.setText(message or "")
        self.status.setVisible(bool(message))

    # -- files ------------------------------------------------------------------------------
    def reset(self) -> None:
        self.set_params(SegmentParams())

    def load(self, path: str | Path) -> SegmentParams:
        params = SegmentParams.from_json(path)
        self.set_params(params)
        return params

    def save(self, path: str | Path) -> Path:
        params = self.params()
        params.to_json(path)
        return Path(path)

    def choose_load(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self, "Load parameters", str(Path(self._proposed("params.json")).parent), "JSON (*.json)"
        )
        if path:
            self.last_dir = str(Path(path).parent)
            try:
                self.load(path)
            except AtlassegError as exc:
                self.error.emit(str(exc))

    def _proposed(self, name: str) -> str:
        """Where a parameters dialog starts: the folder of the last parameters file when the
        window's :attr:`propose_path` accepts it, never a bare name (the working directory,
        possibly inside the package)."""
        near = Path(self.last_dir) / name if self.last_dir else None
        if self.propose_path is not None:
            return self.propose_path(name, near)
        return str(near) if near is not None else str(Path.home() / name)

    def choose_save(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self, "Save parameters", self._proposed("params.json"), "JSON (*.json)"
        )
        if path:
            self.last_dir = str(Path(path).parent)
            try:
                self.save(path)
            except AtlassegError as exc:
                self.error.emit(str(exc))
