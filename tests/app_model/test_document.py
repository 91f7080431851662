"""The document model: painting, strokes, undo / redo, label-table edits, save and reopen."""

from __future__ import annotations

import numpy as np
import pytest

from atlasseg.app.model.document import MERGE_ARRAY, Document, Workspace
from atlasseg.app.model.units import ARBITRARY, default_size, diagonal
from atlasseg.core.io import read_mesh


def test_paint_undo_redo_restore_the_labels_exactly(grid_mesh):
    doc = Document(grid_mesh)
    seen = []
    doc.listeners.append(lambda what, idx: seen.append((what, None if idx is None else sorted(idx.tolist()))))
    before = doc.labels.copy()
    step = doc.paint("Paint", np.array([0, 1, 2, 40]), 2)
    assert step is not None and step.name == "Paint"
    assert doc.labels[[0, 1, 2, 40]].tolist() == [2, 2, 2, 2]
    assert doc.dirty
    assert seen[-1] == ("labels", [0, 1, 2])  # vertex 40 was label 2 already: not in the diff
    assert doc.undo() is step
    np.testing.assert_array_equal(doc.labels, before)
    assert not doc.dirty
    assert doc.redo() is step
    assert doc.labels[[0, 1, 2]].tolist() == [2, 2, 2]
    assert doc.redo() is None  # nothing left to redo


def test_painting_the_same_value_records_no_step(grid_mesh):
    doc = Document(grid_mesh)
    assert doc.paint("Paint", np.flatnonzero(grid_mesh.labels == 1), 1) is None
    assert not doc.dirty and doc.undo() is None


def test_a_stroke_is_one_undo_step_and_abort_reverts_it(grid_mesh):
    doc = Document(grid_mesh)
    before = doc.labels.copy()
    doc.begin_stroke("Brush")
    for i in (0, 9, 18):
        assert doc.paint("Brush", np.array([i, i + 1]), 2) is None  # inside a stroke
    assert doc.labels[[0, 1, 9, 10, 18, 19]].tolist() == [2] * 6
    step = doc.end_stroke()
    assert step is not None and len(step.indices) == 6
    doc.undo()
    np.testing.assert_array_equal(doc.labels, before)
    doc.redo()
    doc.begin_stroke("Eraser")
    doc.paint("Eraser", np.array([0, 1]), 0)
    doc.abort_stroke()
    assert doc.labels[[0, 1]].tolist() == [2, 2]  # the aborted stroke left no trace
    assert doc.history.undo_name == "Brush"


def test_locked_labels_are_not_painted(grid_mesh):
    doc = Document(grid_mesh)
    doc.view.locked.add(2)
    doc.paint("Paint", np.arange(grid_mesh.n_points), 3)
    np.testing.assert_array_equal(doc.labels, np.where(grid_mesh.labels == 2, 2, 3))
    doc.view.locked.clear()
    doc.undo()
    np.testing.assert_array_equal(doc.labels, grid_mesh.labels)


def test_table_edits_are_undoable(grid_mesh):
    doc = Document(grid_mesh)
    new = doc.add_label("nose", (1, 2, 3))
    assert new.id == 3 and doc.table.get(3).name == "nose"
    doc.rename_label(3, "nasal bone")
    doc.recolor_label(1, (9, 9, 9))
    doc.delete_label(2)
    assert 2 not in doc.table and not np.any(doc.labels == 2)
    assert doc.history.undo_name == "Delete label 'right'"
    doc.undo()
    assert doc.table.get(2).name == "right"
    np.testing.assert_array_equal(doc.labels, grid_mesh.labels)
    doc.undo()
    assert doc.table.get(1).color == (200, 30, 30)
    doc.undo()
    assert doc.table.get(3).name == "nose"


def test_merge_then_split_gives_the_members_back(grid_mesh):
    doc = Document(grid_mesh)
    group = doc.merge_labels([1, 2], "skull")
    assert group is not None and set(np.unique(doc.labels)) == {group.id}
    assert doc.can_split(group.id)
    assert doc.split_label(group.id)
    np.testing.assert_array_equal(doc.labels, grid_mesh.labels)
    assert {lab.name for lab in doc.table} == {"left", "right"}


def test_save_and_open_round_trip(grid_mesh, tmp_path):
    doc = Document(grid_mesh)
    doc.paint("Paint", np.array([0, 1, 2]), 2)
    doc.add_label("extra", (10, 20, 30))
    target = doc.save(tmp_path / "edited.vtp")
    assert target == tmp_path / "edited.vtp" and (tmp_path / "edited.ctbl").exists()
    assert not doc.dirty and doc.name == "edited.vtp"
    back = Document.open(target)
    np.testing.assert_array_equal(back.labels, doc.labels)
    np.testing.assert_allclose(back.points, grid_mesh.points)
    np.testing.assert_array_equal(back.faces, grid_mesh.faces)
    assert [(lab.id, lab.name, lab.color) for lab in back.table] == [(lab.id, lab.name, lab.color) for lab in doc.table]
    assert back.units == ARBITRARY and not back.dirty


def test_a_merge_survives_save_and_reopen(grid_mesh, tmp_path):
    doc = Document(grid_mesh)
    group = doc.merge_labels([1, 2], "skull")
    doc.save(tmp_path / "merged.vtp")
    assert MERGE_ARRAY in read_mesh(tmp_path / "merged.vtp").point_data
    back = Document.open(tmp_path / "merged.vtp")
    assert back.can_split(group.id)
    assert back.split_label(group.id)
    np.testing.assert_array_equal(back.labels, grid_mesh.labels)


def test_save_without_a_path_is_refused(grid_mesh):
    with pytest.raises(ValueError, match="no file name"):
        Document(grid_mesh).save()


def test_label_stats_and_colours(grid_mesh):
    doc = Document(grid_mesh)
    stats = doc.label_stats()
    assert stats[1][0] == 36 and stats[2][0] == 45 and stats[0] == (0, 0.0)
    assert stats[1][1] + stats[2][1] == pytest.approx(64.0)  # the 8 x 8 grid's area
    doc.view.opacity[2] = 0.5
    rgba = doc.colors()
    assert tuple(rgba[0]) == (200, 30, 30, 255) and tuple(rgba[80]) == (30, 30, 200, 128)


def test_workspace_keeps_the_atlas_active_and_lists_dirty_documents(grid_mesh):
    ws = Workspace()
    patient, atlas = Document(grid_mesh, name="p"), Document(grid_mesh, name="a")
    ws.set("patient", patient)
    ws.set("atlas", atlas)
    assert ws.active is atlas
    patient.paint("Paint", np.array([0]), 2)
    assert ws.dirty_docs() == [patient]
    ws.set("atlas", None)
    assert ws.active is patient and ws.get("atlas") is None


def test_default_tool_size_follows_the_mesh_size(grid_mesh):
    assert diagonal(grid_mesh.points) == pytest.approx(8 * np.sqrt(2))
    assert default_size(grid_mesh.points) == pytest.approx(0.23)
    assert default_size(grid_mesh.points * 100) == pytest.approx(23.0)
