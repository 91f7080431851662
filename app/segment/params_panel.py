"""The parameters panel: a form generated from the fields of :class:`core.params.SegmentParams`.

Every field of ``SegmentParams`` and of its sections (``rigid``, ``elastic``, ``transfer``, ``landmarks``)
gets an editor chosen from its type annotation, with the numpy-docstring description of the
field as its tooltip. The panel holds no parameter logic of its own: it builds a dict from the
editors and parses it with ``SegmentParams.from_dict`` (strict; a bad value is shown in the
panel, and :meth:`ParamsPanel.params` raises the :class:`~core.errors.ConfigError`).
Save / load go through ``SegmentParams.to_json`` / ``from_json``.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
import types
import typing
from pathlib import Path
from typing import Any

from PySide6 import QtCore, QtGui, QtWidgets

from atlasseg.core.errors import AtlassegError, ConfigError
from atlasseg.core.runs.params import PRESETS, SECTIONS, SegmentParams, preset_params

SECTION_TITLES = {"": "General", "rigid": "Rigid registration (ICP)",
                  "elastic": "Elastic registration (thin-plate spline)", "transfer": "Label transfer",
                  "landmarks": "Landmarks (local refinement)"}


# ---------------------------------------------------------------------------------------
# docstrings -> per-field help (Qt-free)
# ---------------------------------------------------------------------------------------
def field_docs(cls: type) -> dict[str, tuple[str, str]]:
    """{field: (type text, description)} from the numpy ``Attributes`` section of ``cls``."""
    doc = inspect.getdoc(cls) or ""
    lines = doc.splitlines()
    out: dict[str, tuple[str, str]] = {}
    try:
        start = next(i for i, ln in enumerate(lines) if ln.strip() == "Attributes")
    except StopIteration:
        return out
    i = start + 2  # skip the dashes
    names: list[str] = []
    typ = ""
    desc: list[str] = []

    def flush() -> None:
        for n in names:
            out[n] = (typ, " ".join(desc).strip())

    while i < len(lines):
        ln = lines[i]
        if ln and not ln.startswith(" "):
            if re.match(r"^[A-Z][a-z]+$", ln.strip()) and i + 1 < len(lines) and set(lines[i + 1].strip()) == {"-"}:
                break  # next section
            flush()
            head, _, typ = ln.partition(" : ")
            names = [n.strip() for n in head.split(",") if n.strip()]
            typ = typ.strip()
            desc = []
        elif ln.strip():
            desc.append(ln.strip())
        i += 1
    flush()
    return out


def choices_from(type_text: str) -> list[str]:
    """The quoted names of a ``{"a", "b"}`` type description (empty if none)."""
    m = re.search(r"\{([^}]*)\}", type_text)
    if not m:
        return []
    return re.findall(r"[\"']([^\"']+)[\"']", m.group(1))


def _plain(text: str) -> str:
    return text.replace("``", "").replace(":class:", "").replace(":func:", "").replace("`", "")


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

    def setValue(self, v: float) -> None:
        self.setText(repr(float(v)) if abs(float(v)) < 1e16 else f"{float(v):g}")


class FieldEditor(QtWidgets.QWidget):
    """One field's editor: ``value()`` / ``set_value(v)`` / ``changed``."""

    changed = QtCore.Signal()

    def __init__(self, name: str, tp: Any, default: Any, choices: list[str], parent=None) -> None:
        super().__init__(parent)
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
            self._items: list[Any] = [True, False] + ([default] if isinstance(default, str) else [])
            for item in self._items:
                w.addItem({True: "true", False: "false"}.get(item, str(item)) if isinstance(item, bool) else str(item))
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
            w.setRange(-(2**31 - 1), 2**31 - 1)
            if (name in ("seed", "n_control", "k", "rounds", "iterations", "chunk_size")
                    or name.startswith(("n_", "max_", "min_"))):
                w.setRange(-1 if name == "min_island_size" else 0, 2**31 - 1)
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

    def set_value(self, v: Any) -> None:
        blockers = [QtCore.QSignalBlocker(x) for x in self.findChildren(QtWidgets.QWidget)]
        blockers.append(QtCore.QSignalBlocker(self))
        k = self.kind
        if k == "bool":
            self.w.setChecked(bool(v))
        elif k == "bool_or_str":
            idx = next((i for i, it in enumerate(self._items) if it is v or (not isinstance(it, bool) and it == v)), -1)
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
            self.w.setValue(int(min(v, 2**31 - 1)))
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
            docs = field_docs(cls)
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
                typ_text, desc = docs.get(f.name, ("", ""))
                meta = f.metadata or {}
                if meta.get("help"):  # the dataclass field's own help text, where it has one
                    desc = str(meta["help"]) + (f" ({meta['unit']})" if meta.get("unit") else "")
                if f.name == "preset":
                    choices = list(PRESETS)
                else:
                    choices = choices_from(typ_text)
                ed = FieldEditor(f.name, hints[f.name], getattr(obj, f.name), choices)
                ed.setObjectName(f"param_{key}")
                tip = f"<b>{key}</b> ({_plain(typ_text) or hints[f.name]})<br>{_plain(desc)}"
                ed.setToolTip(tip)
                for child in ed.findChildren(QtWidgets.QWidget):
                    child.setToolTip(tip)
                label = QtWidgets.QLabel(f.name.replace("_", " "))
                label.setToolTip(tip)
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
        path, _ = QtWidgets.QFileDialog.getOpenFileName(self, "Load parameters", self.last_dir, "JSON (*.json)")
        if path:
            self.last_dir = str(Path(path).parent)
            try:
                self.load(path)
            except AtlassegError as exc:
                self.error.emit(str(exc))

    def choose_save(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(self, "Save parameters",
                                                        str(Path(self.last_dir) / "params.json"), "JSON (*.json)")
        if path:
            try:
                self.save(path)
            except AtlassegError as exc:
                self.error.emit(str(exc))
