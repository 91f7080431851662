"""Landmarks are part of the document: their edits are steps of the one history (interleaved
with label edits), they make the document dirty, and saving the mesh saves them beside it."""

from __future__ import annotations

import json

import numpy as np

from atlasseg.app.model.document import Document


def test_landmark_edits_are_document_steps_in_order(grid_mesh):
    doc = Document(grid_mesh)
    heard = []
    doc.listeners.append(lambda what, idx: heard.append(what))
    layer = doc.landmarks
    assert not doc.dirty and len(layer) == 0
    layer.add([1.0, 2.0, 0.0], "nasion")
    assert doc.dirty and heard == ["landmarks"]
    assert doc.history.undo_name == "Place landmark 'nasion'"
    doc.paint("brush", np.arange(5), 2)
    layer.begin_move(0)
    layer.move_to(0, [3.0, 3.0, 0.0])
    layer.move_to(0, [4.0, 5.0, 0.0])
    assert len(doc.history) == 2  # no step while dragging
    layer.end_move()
    layer.rename(0, "bregma")
    doc.rename_label(1, "links")
    assert [s.name for s in doc.history.undo_steps] == [
        "Place landmark 'nasion'",
        "brush",
        "Move landmark 'nasion'",
        "Rename landmark 'nasion' to 'bregma'",
        "Rename 'left' to 'links'",
    ]

    doc.undo()  # the label rename: the landmarks stay
    assert doc.table.name_of(1) == "left" and layer.labels == ["bregma"]
    doc.undo()
    assert layer.labels == ["nasion"] and heard[-1] == "landmarks"
    doc.undo()
    np.testing.assert_array_equal(layer.points, [[1.0, 2.0, 0.0]])
    doc.undo()  # the brush stroke
    assert (doc.labels[:5] == 1).all() and len(layer) == 1
    assert layer.undo() == "Place landmark 'nasion'"  # the layer's undo is the document's
    assert len(layer) == 0 and not doc.dirty and not layer.dirty
    doc.redo()
    doc.redo()
    doc.redo()
    np.testing.assert_array_equal(layer.points, [[4.0, 5.0, 0.0]])
    assert (doc.labels[:5] == 2).all() and doc.dirty


def test_delete_is_undone_with_its_position_and_name(grid_mesh):
    doc = Document(grid_mesh)
    doc.landmarks.add([1.0, 1.0, 0.0], "a")
    doc.landmarks.add([2.0, 2.0, 0.0], "b")
    doc.landmarks.delete(0)
    assert doc.landmarks.labels == ["b"] and doc.history.undo_name == "Delete landmark 'a'"
    doc.undo()
    assert doc.landmarks.labels == ["a", "b"]
    np.testing.assert_array_equal(doc.landmarks.points, [[1.0, 1.0, 0.0], [2.0, 2.0, 0.0]])


def test_save_writes_the_landmarks_beside_the_mesh_and_open_reads_them(grid_mesh, tmp_path):
    doc = Document(grid_mesh)
    doc.landmarks.add([1.0, 2.0, 0.0], "nasion")
    out = doc.save(tmp_path / "atlas.vtp")
    side = tmp_path / "atlas.mrk.json"
    assert out.is_file() and side.is_file() and not doc.dirty and not doc.landmarks.dirty
    markup = json.loads(side.read_text())["markups"][0]
    assert markup["coordinateUnits"] == "mm" and markup["controlPoints"][0]["label"] == "nasion"
    again = Document.open(out)
    assert again.landmarks.labels == ["nasion"] and not again.dirty
    np.testing.assert_allclose(again.landmarks.points, [[1.0, 2.0, 0.0]])
    # all deleted, saved: the file they came from goes (else reopening would bring them back)
    again.landmarks.delete(0)
    assert again.dirty
    again.save()
    assert not side.exists() and not again.dirty
    assert len(Document.open(out).landmarks) == 0


def test_an_unreadable_landmark_file_opens_the_mesh_without_landmarks(grid_mesh, tmp_path):
    Document(grid_mesh).save(tmp_path / "m.vtp")
    (tmp_path / "m.mrk.json").write_text("{not json")
    doc = Document.open(tmp_path / "m.vtp")
    assert len(doc.landmarks) == 0 and "not valid JSON" in doc.landmark_error
