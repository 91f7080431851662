"""core.history: label diffs, strokes, bounded undo/redo."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.core.labels.history import History, LabelEdit, Step, make_edit
from atlasseg.core.mesh import Label, LabelTable


def apply_new(hist, labels, name, idx, value):
    edit = make_edit(name, labels, idx, value)
    edit.apply(labels)
    return hist.push(Step(name, (edit,)))


def test_make_edit_keeps_only_changes():
    labels = np.array([0, 1, 1, 2, 0], np.int32)
    e = make_edit("x", labels, [0, 1, 1, 4], 1)
    np.testing.assert_array_equal(e.indices, [0, 4])
    np.testing.assert_array_equal(e.old, [0, 0])
    np.testing.assert_array_equal(e.new, [1, 1])
    np.testing.assert_array_equal(labels, [0, 1, 1, 2, 0])  # input untouched


def test_label_edit_validates_shapes():
    with pytest.raises(ValueError):
        LabelEdit("x", [1, 2], [0], 3)
    e = LabelEdit("x", [1, 2, 3], [0, 0, 0], 5)
    np.testing.assert_array_equal(e.new, [5, 5, 5])


def test_random_edits_undo_redo_round_trip(rng):
    labels = np.zeros(1000, np.int32)
    hist = History()
    states = [labels.copy()]
    for i in range(30):
        idx = rng.integers(0, 1000, size=int(rng.integers(1, 200)))
        apply_new(hist, labels, f"edit {i}", idx, int(rng.integers(0, 6)))
        states.append(labels.copy())
    for _ in range(len(states) - 1, 0, -1):
        step = hist.undo()
        if step is None:  # an edit that changed nothing was never recorded
            continue
        step.revert(labels)
    np.testing.assert_array_equal(labels, states[0])
    while (step := hist.redo()) is not None:
        step.apply(labels)
    np.testing.assert_array_equal(labels, states[-1])


def test_stroke_is_one_step_with_first_old_and_last_new():
    labels = np.zeros(20, np.int32)
    labels[5] = 9
    hist = History()
    hist.begin_stroke("Brush 'a'")
    for idx, val in (([1, 2, 3, 5], 1), ([3, 4, 5], 2), ([4, 6], 1)):
        e = make_edit("dab", labels, idx, val)
        e.apply(labels)
        hist.add(e)
    after = labels.copy()
    step = hist.commit()
    assert len(hist) == 1 and step.name == "Brush 'a'"
    step2 = hist.undo()
    step2.revert(labels)
    expected = np.zeros(20, np.int32)
    expected[5] = 9
    np.testing.assert_array_equal(labels, expected)
    hist.redo().apply(labels)
    np.testing.assert_array_equal(labels, after)


def test_abort_gives_the_revert_and_records_nothing():
    labels = np.zeros(10, np.int32)
    hist = History()
    hist.begin_stroke("x")
    e = make_edit("dab", labels, [1, 2], 4)
    e.apply(labels)
    hist.add(e)
    hist.abort().revert(labels)
    assert not labels.any() and len(hist) == 0
    with pytest.raises(RuntimeError):
        hist.commit()


def test_bounded_stack_and_clean_marker():
    labels = np.zeros(10, np.int32)
    hist = History(max_steps=3)
    for i in range(5):
        apply_new(hist, labels, f"e{i}", [i], 1)
    assert len(hist) == 3 and [s.name for s in hist.undo_steps] == ["e2", "e3", "e4"]
    hist.mark_clean()
    assert hist.is_clean
    hist.undo().revert(labels)
    assert not hist.is_clean
    hist.redo().apply(labels)
    assert hist.is_clean
    hist.undo().revert(labels)
    apply_new(hist, labels, "branch", [9], 2)  # the saved state is gone for good
    assert not hist.is_clean and not hist.can_redo


def test_table_snapshots_are_restored():
    t0 = LabelTable()
    t1 = t0.with_label(Label(1, "frontal bone", (200, 100, 0)))
    labels = np.zeros(4, np.int32)
    hist = History()
    hist.push(Step("Add label", (), t0, t1))
    assert hist.undo_name == "Add label"
    assert hist.undo().revert(labels) is t0
    assert hist.redo().apply(labels) is t1
