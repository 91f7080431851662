"""The generated parameters panel, the worker's signals and ``atlasseg-gui --run --stage``."""

from __future__ import annotations

import dataclasses
import html
import json
import threading
import time

import numpy as np
import pytest

pytestmark = pytest.mark.gui

from PySide6 import QtCore

from atlasseg.core.errors import AtlassegError, ConfigError
from atlasseg.core.progress import Progress
from atlasseg.core.runs.params import SECTIONS, SegmentParams, preset_params


# ----------------------------------------------------------------------------- params panel
@pytest.fixture
def panel(qtbot):
    from atlasseg.app.segment.params_panel import ParamsPanel

    p = ParamsPanel()
    qtbot.addWidget(p)
    return p


def all_keys():
    """Every leaf parameter, nested sections (``rigid.search``, ...) flattened."""
    import typing

    def leaves(cls, prefix):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            key = f"{prefix}.{f.name}" if prefix else f.name
            if dataclasses.is_dataclass(hints[f.name]):
                yield from leaves(hints[f.name], key)
            else:
                yield key

    keys = [f.name for f in dataclasses.fields(SegmentParams) if f.name not in SECTIONS]
    for sec, cls in SECTIONS.items():
        keys += list(leaves(cls, sec))
    return keys


def test_every_field_shows_its_metadata(panel):
    """Label, tooltip, spin-box bounds and choices are the field's param_field metadata."""
    from atlasseg.core.runs.params import field_help

    meta = field_help(SegmentParams)
    assert sorted(panel.editors) == sorted(all_keys()) == sorted(meta)
    for key, ed in panel.editors.items():
        m = meta[key]
        tip = ed.toolTip()
        assert tip.startswith(f"<b>{key}</b>"), key
        assert m["help"] and html.escape(m["help"]) in tip, key
        if m["unit"]:
            assert f"unit: {html.escape(m['unit'])}" in tip and ed.label.text().endswith(f"({m['unit']})"), key
        assert ed.label.text().startswith(key.rsplit(".", 1)[-1].replace("_", " ")), key
        assert tip.startswith(ed.label.toolTip())  # a stage seed adds "overridden by the general seed"
    # the spin boxes' bounds are the metadata ranges (clipped to a C int)
    k = panel.editors["transfer.k"].w
    assert (k.minimum(), k.maximum()) == (1, 100)
    assert "range: 1 … 100" in panel.editors["transfer.k"].toolTip()
    island = panel.editors["transfer.min_island_size"].w
    assert island.minimum() == -1
    seed = panel.editors["rigid.seed"].w
    assert (seed.minimum(), seed.maximum()) == (0, 2**31 - 1)
    cand = panel.editors["rigid.n_candidates"].w
    cand.setValue(99)  # the spin box refuses a value outside the range
    assert cand.value() == 24 and panel.params().rigid.n_candidates == 24
    # the choices are the metadata's, in its order
    kernel = panel.editors["elastic.kernel"].w
    assert [kernel.itemText(i) for i in range(kernel.count())] == ["r", "r2logr"]
    assert "biharmonic" in panel.editors["elastic.kernel"].toolTip()
    preset = panel.editors["preset"].w
    assert [preset.itemText(i) for i in range(preset.count())] == list(meta["preset"]["choices"])
    scale = panel.editors["rigid.scale"].w
    assert [scale.itemText(i) for i in range(scale.count())] == ["true", "false", "auto"]
    assert "one of: true, false, auto" in panel.editors["rigid.scale"].toolTip()


def test_the_form_starts_at_the_defaults(panel):
    assert panel.params() == SegmentParams()
    assert panel.editors["elastic.kernel"].w.currentText() == SegmentParams().elastic.kernel
    assert panel.editors["rigid.n_samples"].w.value() == SegmentParams().rigid.n_samples


def test_model_and_view_stay_in_step(panel, qtbot):
    # view -> model
    with qtbot.waitSignal(panel.params_changed) as blocker:
        panel.editors["rigid.n_samples"].w.setValue(1234)
    assert blocker.args[0].rigid.n_samples == 1234 and panel.params().rigid.n_samples == 1234
    ed = panel.editors["transfer.max_distance"]
    ed.auto.setChecked(False)
    ed.w.setText("2.5")
    ed.w.editingFinished.emit()
    assert panel.params().transfer.max_distance == 2.5
    panel.editors["rigid.scale"].w.setCurrentIndex(0)  # True
    assert panel.params().rigid.scale is True
    lo, _hi = panel.editors["rigid.scale_bounds"].parts
    lo.setText("0.5")
    lo.editingFinished.emit()
    assert panel.params().rigid.scale_bounds == (0.5, 5.0)
    # model -> view (no feedback: one signal per set)
    paper = preset_params("paper")
    seen = []
    panel.params_changed.connect(seen.append)
    panel.set_params(paper)
    assert seen == [paper]
    assert panel.editors["elastic.kernel"].value() == "r2logr"
    assert panel.editors["transfer.cleanup"].value() is False
    # choosing a preset loads it, keeping the seed
    panel.editors["seed"].w.setValue(9)
    panel.editors["preset"].w.setCurrentText("fast")
    assert panel.params() == dataclasses.replace(preset_params("fast"), seed=9)


def test_bad_value_is_shown_and_refused(panel):
    ed = panel.editors["rigid.trim_fraction"]
    ed.w.setText("0")
    ed.w.editingFinished.emit()
    assert panel.status.isVisibleTo(panel) and "trim_fraction" in panel.status.text()
    with pytest.raises(ConfigError):
        panel.params()
    ed.w.setText("0.8")
    ed.w.editingFinished.emit()
    assert panel.params().rigid.trim_fraction == 0.8 and not panel.status.text()


def test_save_load_reset(panel, tmp_path):
    panel.set_params(dataclasses.replace(preset_params("fast"), seed=5))
    path = panel.save(tmp_path / "p.json")
    data = json.loads(path.read_text())
    assert data["seed"] == 5 and data["preset"] == "fast"
    assert SegmentParams.from_json(path) == panel.params()
    panel.reset()
    assert panel.params() == SegmentParams()
    assert panel.load(path) == dataclasses.replace(preset_params("fast"), seed=5)
    assert panel.editors["seed"].value() == 5
    bad = tmp_path / "bad.json"
    bad.write_text('{"rigid": {"nope": 1}}')
    with pytest.raises(ConfigError, match="nope"):
        panel.load(bad)
    assert panel.params().seed == 5  # unchanged


# ----------------------------------------------------------------------------- worker
def gen_ok(n=3):
    for i in range(n):
        yield Progress("rigid", i / n, f"step {i}")
    yield "stage"
    return 42


class Relay(QtCore.QObject):
    """Lives on the GUI thread: the worker's signals arrive here queued, in order."""

    started = QtCore.Signal()
    progress = QtCore.Signal()
    stage = QtCore.Signal()
    finished = QtCore.Signal(object)
    failed = QtCore.Signal(str)
    cancelled = QtCore.Signal()
    done = QtCore.Signal()

    def attach(self, w) -> None:
        w.started.connect(self.on_started)
        w.progress.connect(self.on_progress)
        w.stage.connect(self.on_stage)
        w.finished.connect(self.on_finished)
        w.failed.connect(self.on_failed)
        w.cancelled.connect(self.on_cancelled)
        w.done.connect(self.on_done)

    @QtCore.Slot()
    def on_started(self):
        self.started.emit()

    @QtCore.Slot(object)
    def on_progress(self, _p):
        self.progress.emit()

    @QtCore.Slot(object)
    def on_stage(self, _s):
        self.stage.emit()

    @QtCore.Slot(object)
    def on_finished(self, v):
        self.finished.emit(v)

    @QtCore.Slot(str)
    def on_failed(self, m):
        self.failed.emit(m)

    @QtCore.Slot()
    def on_cancelled(self):
        self.cancelled.emit()

    @QtCore.Slot()
    def on_done(self):
        self.done.emit()


def test_worker_signals_in_order(qtbot):
    from atlasseg.app.segment.worker import ThreadRunner

    runner, relay = ThreadRunner(), Relay()
    values = []
    relay.finished.connect(values.append)
    with qtbot.waitSignals(
        [relay.started, relay.progress, relay.stage, relay.finished, relay.done],
        order="strict",
        timeout=10_000,
    ):
        runner.start(lambda: gen_ok(1), connect=relay.attach)
    assert values == [42]
    qtbot.waitUntil(lambda: not runner.running)
    assert runner.wait(5000)


def test_worker_failure_and_cancel(qtbot):
    from atlasseg.app.segment.worker import ThreadRunner

    def bad():
        yield Progress("input", 0.0)
        raise AtlassegError("patient.stl: not a surface")

    runner, relay = ThreadRunner(), Relay()
    messages = []
    relay.failed.connect(messages.append)
    with qtbot.waitSignals([relay.started, relay.failed, relay.done], order="strict", timeout=10_000):
        runner.start(bad, connect=relay.attach)
    assert messages == ["patient.stl: not a surface"]
    qtbot.waitUntil(lambda: not runner.running)

    closed = threading.Event()

    def endless():
        try:
            while True:
                yield Progress("elastic", 0.0)
                time.sleep(0.002)
        finally:
            closed.set()

    relay2 = Relay()
    with qtbot.waitSignal(relay2.progress, timeout=10_000):
        runner.start(endless, connect=relay2.attach)
    with qtbot.waitSignals([relay2.cancelled, relay2.done], order="strict", timeout=10_000):
        runner.cancel()
    assert closed.wait(5)  # the generator was closed
    qtbot.waitUntil(lambda: not runner.running)
    runner.start(gen_ok)
    with pytest.raises(RuntimeError):
        runner.start(gen_ok)  # one run at a time
    qtbot.waitUntil(lambda: not runner.running)
    assert runner.wait(5000)


def test_overall_progress_is_monotonic():
    from atlasseg.app.segment.controller import overall_fraction

    seq = [overall_fraction(s, f) for s in ("input", "rigid", "elastic", "labels") for f in (0, 0.5, 1)]
    assert seq == sorted(seq) and seq[0] == 0.0 and seq[-1] == pytest.approx(1.0)


# ----------------------------------------------------------------------------- the command line
@pytest.mark.slow
def test_cli_run_stage_screenshot(qtbot, tmp_path):
    """``atlasseg-gui --atlas A --patient P --run --stage labels --screenshot out.png``."""
    from atlasseg.app.__main__ import STARTUP_HOOKS, main
    from atlasseg.core.io import read_mesh, write_mesh
    from atlasseg.core.runs.validate import CaseSpec, make_case
    from tests.helpers import RESOURCES, decimated_atlas

    atlas = decimated_atlas(read_mesh(RESOURCES / "skull_atlas.vtp", require_labels=True), 2000)
    case = make_case(atlas, CaseSpec(seed=2, patient_points=2400, deform=0.04))
    a, p = tmp_path / "a.vtp", tmp_path / "p.vtp"
    write_mesh(atlas, a)
    write_mesh(case.patient, p)
    out = tmp_path / "labels.png"
    code = main(
        [
            "--atlas",
            str(a),
            "--patient",
            str(p),
            "--run",
            "--stage",
            "labels",
            "--preset",
            "fast",
            "--seed",
            "3",
            "--screenshot",
            str(out),
            "--size",
            "1400x900",
        ]
    )
    assert code == 0 and out.exists()
    from PySide6 import QtGui

    img = QtGui.QImage(str(out)).convertToFormat(QtGui.QImage.Format.Format_RGB888)
    arr = np.frombuffer(img.constBits(), np.uint8).reshape(img.height(), img.bytesPerLine())[:, : 3 * img.width()]
    arr = arr.reshape(img.height(), img.width(), 3)
    # the label colours of the biggest bones are on the picture
    from tests.helpers import distinctive, label_pixels

    ids = distinctive(atlas.table, atlas.labels)
    found = label_pixels(arr, [atlas.table.get(i).color for i in ids])
    assert sum(1 for c in found.values() if c > 200) >= 3, found
    assert len(STARTUP_HOOKS) == 1
    # a bad stage name is refused by the parser
    with pytest.raises(SystemExit):
        main(["--stage", "warp", "--screenshot", str(out)])
